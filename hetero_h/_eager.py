"""Eager calls of the public entry points run as ONE compiled program.

A function of this library called on concrete arrays would otherwise run op by op: hundreds of
tiny XLA programs, each dispatched (and, on its first use, compiled) on its own. Decorated with
[`compiled_when_eager`][], an eager call instead

1. runs the function's host-side checks (`checks`: NumPy, cheap; the same validators its body
   calls, which skip their value checks under tracing). The first call of each signature
   (static arguments, array shapes and dtypes) runs them first, so bad input raises before
   any compilation; once a signature has passed them, later calls dispatch the program first
   and run the checks while it runs (dispatch is asynchronous): a failed check still raises,
   and the program's result is dropped;
2. calls one module-level `jax.jit` of the function, keyed by its static arguments (Python
   scalars, strings, `None`, tuples of them), so a process compiles each program once per
   shape and setting;
   With `unpad=` (functions of point sets that take `mask=`), the point arrays are first padded
   to a *bucket* size (64, 128, 256, …: [`bucket`][]) with masked-out rows, so a session over
   arbitrary point counts compiles one program per bucket, not one per n; `unpad(out, n)` cuts
   the per-point outputs back to the n given. Everything that counts points (degrees of
   freedom, bounds) counts the kept ones, so the answer equals the unpadded call to rounding.
3. returns that result when it is sound: every `status` leaf OK (or, with no status in the
   output, every floating leaf finite). Otherwise (and when the compiled call raises) it
   calls the function eagerly, the original route: errors, warnings and values are then
   exactly those of an op-by-op call.

With `throw=False` (a function that takes it: never raise for a value) the host checks are
skipped and the compiled result is returned whatever its status (the value checks become
statuses, as under `jit`), also with `HETERO_H_EAGER_JIT=0`; only a compiled call that raises
(a structural error) is repeated eagerly. Every `throw` runs the program of the default
`None` (traced, it returns NaN and the status, [`hetero_h.status`][]): `throw=False` returns
its result as is, `throw=True` an OK result, and a result that is not OK goes to `report` or
the eager route, which raise as `throw` says. One compilation serves the three (and an eager
`throw=True` call never runs `equinox.error_if`'s callback, which would log a traceback).

Inside `jit`, `vmap` or autodiff (any argument a tracer) the function runs as written. The
environment variable `HETERO_H_EAGER_JIT=0` turns the compiled route off (debugging).
"""

import collections
import functools
import inspect
import os

import jax
import numpy as np

from ._validation import is_concrete
from .status import Status

_CACHE_SIZE = 64
_SCALARS = (bool, int, float, complex, str, type(None))


def _enabled() -> bool:
    return os.environ.get("HETERO_H_EAGER_JIT", "1") != "0"


def _is_static(v) -> bool:
    """Python scalars, strings, None, and tuples of them: compile-time constants of the call."""
    if isinstance(v, _SCALARS) and not isinstance(v, np.ndarray):
        return True
    return isinstance(v, tuple) and all(_is_static(t) for t in v)


def _is_status(path) -> bool:
    last = path[-1] if path else None
    return getattr(last, "name", None) == "status"


_LEAF_CACHE_SIZE = 256
_status_index = collections.OrderedDict()  # treedef -> indices of its `status` leaves


def _cached(table, key, make):
    """`table[key]`, made by `make()` on a miss; `table` an LRU of `_LEAF_CACHE_SIZE` entries."""
    hit = table.get(key)
    if hit is None:
        hit = table[key] = make()
        if len(table) > _LEAF_CACHE_SIZE:
            table.popitem(last=False)
    return hit


def _paths(out):
    return [p for p, _ in jax.tree_util.tree_flatten_with_path(out)[0]]


def sound(out) -> bool:
    """Whether a compiled result may be returned as is: all `status` leaves OK, or (no status
    in `out`) all floating leaves finite. (The status leaves' positions are found once per
    output structure: a flat `tree_flatten` per call.)"""
    leaves, tree = jax.tree_util.tree_flatten(out)
    idx = _cached(_status_index, tree, lambda: tuple(i for i, p in enumerate(_paths(out)) if _is_status(p)))
    if idx:
        return all(bool(np.all(np.asarray(leaves[i]) == Status.OK)) for i in idx)
    for v in leaves:
        a = np.asarray(v)
        if np.issubdtype(a.dtype, np.floating) and not np.all(np.isfinite(a)):
            return False
    return True


_cut_index = collections.OrderedDict()  # (treedef, rule) -> (leaf indices, cuts, jitted cut)
_cut_calls = collections.OrderedDict()  # (treedef, rule, n) -> calls so far (up to JIT_CUT_AFTER)

#: calls of one output structure at one point count after which [`cut_leaves`][] slices on the
#: device, in one jitted program: it compiles in ~50 ms per count and then saves ~80 µs a call
#: against copying each leaf through the host (`jax.device_put`, which compiles nothing:
#: `jnp.asarray` would compile a ~20 ms staging program per new shape). Switching near the
#: break-even count bounds the cost of the switch at about twice the best choice made in
#: hindsight (the ski-rental rule): a loop over many point counts compiles nothing for its
#: cuts, a long loop at one count compiles one.
JIT_CUT_AFTER = 512


def cut_leaves(out, n: int, rule):
    """`out` with some array leaves cut back to `n` points: `rule(path)` gives, for a leaf's key
    path, `None` (kept) or `cut(a, n) -> a[...]` (a basic slice). One flat `tree_flatten`, the
    cut leaves copied through the host (`np.asarray`, sliced, `jax.device_put`) or, once
    the same structure and `n` have been cut [`JIT_CUT_AFTER`][] times, sliced by one jitted
    program; one `tree_unflatten`. The rule runs once per output structure. (Either route gives
    the same arrays.)"""
    leaves, tree = jax.tree_util.tree_flatten(out)
    idx, cuts, jitted = _cached(_cut_index, (tree, rule), lambda: _cut_plan(out, rule))
    key = (tree, rule, n)
    calls = _cut_calls.get(key, 0)
    leaves = list(leaves)
    if calls >= JIT_CUT_AFTER:
        new = jitted(tuple(leaves[i] for i in idx), n)
    else:
        _cut_calls[key] = calls + 1
        if len(_cut_calls) > _LEAF_CACHE_SIZE:
            _cut_calls.popitem(last=False)
        new = [jax.device_put(c(np.asarray(leaves[i]), n)) for i, c in zip(idx, cuts, strict=True)]
    for i, a in zip(idx, new, strict=True):
        leaves[i] = a
    return jax.tree_util.tree_unflatten(tree, leaves)


def _cut_plan(out, rule):
    """`(indices, cuts, jitted)`: the leaves `rule` cuts, their cuts, and one `jax.jit` (`n`
    static) applying all of them."""
    idx, cuts = [], []
    for i, p in enumerate(_paths(out)):
        if (c := rule(p)) is not None:
            idx.append(i)
            cuts.append(c)

    def cut(arrays, n):
        return tuple(c(a, n) for c, a in zip(cuts, arrays, strict=True))

    return tuple(idx), tuple(cuts), jax.jit(cut, static_argnums=1)


def _last_points(a, n):
    return a[..., : 4 * n]


#: the smallest bucket; above it, powers of two (at most 2× the work of the unpadded call, and
#: log2(n_max/64) + 1 programs for point counts up to n_max: 4 for 20–500)
MIN_BUCKET = 64


def bucket(n: int) -> int:
    """The padded size of `n` points: `max(64, 2^⌈log2 n⌉)`."""
    return max(MIN_BUCKET, 1 << max(0, int(n) - 1).bit_length())


def _padded(args, kwargs, n, nb, per_point):
    """`(args, kwargs)` with the two point arrays padded from `n` to `nb` rows (copies of the
    first row, masked out), `mask` extended with False and the `per_point` keyword arrays
    padded with their fill (e.g. identity noise blocks)."""
    pad = nb - n

    def rows(a, fill=None):
        a = np.asarray(a)
        extra = np.repeat(a[:1], pad, 0) if fill is None else np.broadcast_to(fill(a), (pad,) + a.shape[1:])
        return np.concatenate([a, extra.astype(a.dtype)])

    x, xp = rows(args[0]), rows(args[1])
    mask = kwargs.get("mask")
    mask = np.ones(n, bool) if mask is None else np.asarray(mask)
    kwargs = dict(kwargs, mask=np.concatenate([mask, np.zeros(pad, bool)]))
    for name, fill in per_point.items():
        if kwargs.get(name) is not None:
            kwargs[name] = rows(kwargs[name], fill)
    return (x, xp) + tuple(args[2:]), kwargs


def cut_points(out, n: int):
    """`out` with the last axis of every array leaf cut to its first `4n` entries (noise
    Jacobians (9, 4n) of a padded call), on the host ([`cut_leaves`][])."""
    return cut_leaves(out, n, _every_leaf)


def _every_leaf(path):
    return _last_points


def _signature(tree):
    """The structure, shapes and dtypes of the array arguments of a call (what `jax.jit` keys
    its compiled programs on, less weak types)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((np.shape(v), getattr(v, "dtype", type(v))) for v in leaves)


def _eye_blocks(a):
    return np.eye(a.shape[-1], dtype=a.dtype)


def compiled_when_eager(checks=None, accept=sound, unpad=None, per_point=None, takes_throw=True, report=None):
    """Decorator: eager calls of the function run its host `checks(*args, **kwargs)` and then one
    cached compiled program (module docstring); `accept(out)` decides whether the compiled
    result stands (default [`sound`][]) or the call is repeated eagerly. `unpad(out, n)`:
    pad the two leading point arrays to [`bucket`][] sizes and cut the result back;
    `per_point`: names of (n, ...) keyword arrays padded alongside (identity blocks).
    `takes_throw=False`: the `throw` keyword only tells the wrapper whether the host checks run
    and is not passed on (the function's program does not depend on it: one program for every
    `throw`). `report(out, *args, **kwargs)`: for a compiled result that is not accepted, raise or
    warn what the eager route would and return the result, or return `None` for the eager route
    (so a status whose message needs no op-by-op run costs no second run)."""
    per_point = {name: _eye_blocks for name in (per_point or ())}

    def deco(fn):
        programs = collections.OrderedDict()
        param = inspect.signature(fn).parameters.get("throw")
        one_program = takes_throw and param is not None and param.default is None

        def program(statics):
            jf = programs.get(statics)
            if jf is None:
                jf = jax.jit(functools.partial(fn, **dict(statics)))
                programs[statics] = jf
                if len(programs) > _CACHE_SIZE:
                    programs.popitem(last=False)
            else:
                programs.move_to_end(statics)
            return jf

        checked = collections.OrderedDict()  # call signatures whose host checks passed once

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            lenient = kwargs.get("throw") is False  # never raise for a value: the compiled result stands
            if not takes_throw:
                kwargs = {k: v for k, v in kwargs.items() if k != "throw"}
            program_kwargs = kwargs
            if one_program and any(kwargs.get("throw") is t for t in (None, False, True)):  # (others: the body's TypeError)
                # every throw runs the default's program; the wrapper does the raising
                program_kwargs = {k: v for k, v in kwargs.items() if k != "throw"}
            if not is_concrete(args, kwargs) or any(_is_static(a) for a in args):
                return fn(*args, **kwargs)
            if not (_enabled() or lenient):
                return fn(*args, **kwargs)
            pending = checks is not None and not lenient  # host checks still to run
            try:
                call_args, call_kwargs, n = args, program_kwargs, None
                if unpad is not None and len(args) >= 2 and np.ndim(args[0]) == 2:
                    n = np.shape(args[0])[0]
                    if np.shape(args[1])[:1] == (n,):  # always a mask: one program per bucket
                        call_args, call_kwargs = _padded(args, call_kwargs, n, bucket(n), per_point)
                statics = tuple(sorted((k, v) for k, v in call_kwargs.items() if _is_static(v)))
                dynamic = {k: v for k, v in call_kwargs.items() if not _is_static(v)}
                signature = (statics, _signature((call_args, dynamic)))
            except Exception:  # noqa: BLE001 - malformed input: the checks or the eager route say how
                signature = None
            if pending and (signature is None or signature not in checked):
                checks(*args, **kwargs)  # a new signature: errors come before any compilation
                pending = False
            if signature is None:
                return fn(*args, **kwargs)
            try:
                out = program(statics)(*call_args, **dynamic)  # dispatched: checks below overlap its run
            except Exception:  # noqa: BLE001 - the eager route raises the precise error
                out = None
            if pending:
                checks(*args, **kwargs)
            if out is None:
                return fn(*args, **kwargs)
            _cached(checked, signature, lambda: True)
            try:
                if call_args is not args:
                    out = unpad(out, n)
                ok = lenient or accept(out)
            except Exception:  # noqa: BLE001
                ok = False
            if ok:
                return out
            said = None if report is None else report(out, *args, **kwargs)
            return fn(*args, **kwargs) if said is None else said

        wrapper.__wrapped_eager__ = fn
        wrapper.programs = programs  # statics -> jitted function (tests, op counts)
        return wrapper

    return deco
