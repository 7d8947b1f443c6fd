"""Monte Carlo engine: many noisy trials of an estimator, with streaming moments.

One entry point, [`run`][hetero_h.montecarlo.run]:

```python
import jax, hetero_h
from hetero_h import montecarlo as mc

est = lambda x, xp: hetero_h.normalized_dlt(x, xp).reshape(9)
res = mc.run(est, x, xp, mc.iid(1.0), trials=100_000, key=jax.random.key(0), reference=h_true)
res.mean, res.cov, res.mse, res.n, res.n_failed, res.se_trace()
```

**Contract.** Trial `t` draws its noise with the key `jax.random.fold_in(key, t)` alone (never
dependent on `chunk_size` or the devices); trials run in chunks (one compiled program per run),
so memory does not grow with `trials`; `devices=` splits each chunk over devices and
processes with the same counts and moments to rounding. How it runs, the streaming moments and
their standard errors are written down in `docs/design.md` ("Monte Carlo engine").

**Outputs.** The estimator may return any PyTree of floating arrays; it is flattened with
`jax.flatten_util.ravel_pytree` (row-major for arrays) into a vector of length `d`, and every
moment refers to that flat vector (`MCResult.unravel` maps a flat vector back).

**Failures.** A trial whose flat output has any NaN or Inf is *failed*: it is counted in
`n_failed`, its index is kept in `failed`, and it is excluded from every moment. A
`RuntimeWarning` says how many failed. Nothing is dropped silently.

**Sign alignment.** A homography vector `h` and `−h` are the same homography. With
`align_sign=True` (needs `reference`) every sample is multiplied by `sign(⟨y, r⟩)` (+1 at 0)
before it is accumulated or stored, so the moments describe the spread on one sheet. The
estimators of this package already return the representative `det H > 0` (SPEC §1), so the
option matters only for estimators that do not fix the sign. It acts on the whole flat output;
for several homographies at once, align each inside the estimator.

**Checkpoints.** With `checkpoint=path` the running state (moments, trials done, failed indices,
the key, stored samples) is saved atomically as `.npz` after every chunk. If the file exists and
was written with the same configuration (key, points, reference, output size and dtype,
`align_sign`, `store_samples`, noise and estimator names), `run` resumes from it: an interrupted
run continues, a finished one returns at once, and a larger `trials` extends it. Any other
mismatch raises `ValueError` rather than overwriting. The check cannot tell two different
lambdas apart: use one file per configuration. `max_chunks` stops a run early on purpose (e.g.
to slice it in time); the result then has `complete=False`.
"""

import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from . import _mc_checkpoint as ckpt
from . import _mc_chunk, _mc_devices
from . import _validation as val
from ._mc_devices import LAPACK_PRIMITIVES as LAPACK_PRIMITIVES
from ._mc_devices import lapack_primitives as lapack_primitives
from ._mc_devices import use_devices as use_devices
from ._mc_noise import GaussianNoise as GaussianNoise
from ._mc_noise import iid as iid
from ._mc_noise import per_view as per_view
from ._mc_result import MCResult as MCResult
from ._mc_result import StreamingMoments

__all__ = ["GaussianNoise", "MCResult", "iid", "lapack_primitives", "per_view", "run", "use_devices"]

DEFAULT_CHUNK = 2048


# --------------------------------------------------------------------------------------------
# run


def _check_noise(noise) -> None:
    if callable(noise):
        return
    if isinstance(noise, (int, float, np.number)) and not isinstance(noise, bool):
        raise TypeError(
            f"noise must be a noise model noise(key, x, xp) -> (x_noisy, xp_noisy), got the number "
            f"{noise!r}; for i.i.d. Gaussian noise of {noise!r} px use montecarlo.iid({noise!r}) "
            f"(or montecarlo.per_view(sigma1, sigma2))"
        )
    raise TypeError(
        "noise must be a noise model noise(key, x, xp) -> (x_noisy, xp_noisy), e.g. "
        f"montecarlo.iid(sigma), got {type(noise).__name__}"
    )


def _point_sets(x, xp):
    """`x`, `xp` validated as (n, 2) point arrays, or as PyTrees of them with the same structure
    (several planes; each leaf pair holds the same number of points), named by leaf path."""
    if isinstance(x, (list, tuple, dict)) or isinstance(xp, (list, tuple, dict)):
        leaves, tree = jax.tree_util.tree_flatten_with_path(x)
        _, tree_p = jax.tree_util.tree_flatten(xp)
        if tree_p != tree or not leaves:
            raise ValueError(
                "x and xp must be two (n, 2) arrays or two PyTrees of (n_k, 2) arrays with the same "
                f"structure, got {jax.tree_util.tree_structure(x)} and {tree_p}"
            )
        pairs = [
            _point_set(a, b, (f"x{jax.tree_util.keystr(k)}", f"xp{jax.tree_util.keystr(k)}"))
            for (k, a), b in zip(leaves, tree.flatten_up_to(xp), strict=True)
        ]
        return (jax.tree_util.tree_unflatten(tree, [a for a, _ in pairs]),
                jax.tree_util.tree_unflatten(tree, [b for _, b in pairs]))
    return _point_set(x, xp, ("x", "xp"))


def _point_set(x, xp, names):
    """One leaf pair: (n, 2) arrays, or equal stacks (..., n, 2) of them (an estimator that maps
    over a batch of scenes), validated point-wise."""
    shape = getattr(x, "shape", None)
    if shape is not None and len(shape) > 2 and shape[-1] == 2 and getattr(xp, "shape", None) == shape:
        a, b = val.point_pair(jnp.reshape(x, (-1, 2)), jnp.reshape(xp, (-1, 2)), min_points=1,
                              general_position=False, names=names)
        return a.reshape(shape), b.reshape(shape)
    return val.point_pair(x, xp, min_points=1, general_position=False, names=names)


class _Args(NamedTuple):
    """The checked arguments of [`run`][]: `trials`, `chunk_size` (per device), `chunk` (trials
    per step on one device), the PRNG `key` and the validated points."""

    trials: int
    chunk_size: int
    chunk: int
    key: Any
    x: Any
    xp: Any


class _Output(NamedTuple):
    """The estimator's flat output: its size `d`, `dtype`, the map back to its structure
    (`unravel`), and the reference as a float64 vector (`ref`, None without one) and in the
    output's dtype (`ref_dev`, zeros without one)."""

    d: int
    dtype: Any
    unravel: Callable
    ref: np.ndarray | None
    ref_dev: Any


class _Checkpoint(NamedTuple):
    """The checkpoint of a run: its `path` and configuration fingerprint `fp` (both None
    without one), and whether this process is the `writer` (one process writes)."""

    path: Path | None
    fp: str | None
    writer: bool


class _Runner(NamedTuple):
    """What a chunk's program needs, on one device or over a `mesh` (`sharded`; the inputs
    then as NumPy and the key as `(data, implementation)`)."""

    estimator: Any
    noise: Any
    key: Any
    x: Any
    xp: Any
    ref: Any
    align: bool
    chunk: int
    samples: bool
    mesh: Any
    sharded: bool
    trials: int

    def submit(self, s):
        """Dispatch the chunk of trials starting at `s` (asynchronously)."""
        n = min(self.chunk, self.trials - s)
        if self.sharded:
            return _mc_chunk.chunk_on_mesh(self.estimator, self.noise, self.key, np.int32(s), np.int32(n),
                                           self.x, self.xp, self.ref, np.asarray(self.align), self.chunk,
                                           self.samples, self.mesh)
        return _mc_chunk.chunk_on_device(self.estimator, self.noise, self.key, jnp.int32(s), jnp.int32(n),
                                         self.x, self.xp, self.ref, jnp.asarray(self.align), self.chunk,
                                         self.samples)


def _positive_int(name, v) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")


def _check_args(estimator, x, xp, noise, trials, key, chunk_size, max_chunks) -> _Args:
    """The argument checks of [`run`][] (in this order), the key made a PRNG key."""
    _positive_int("trials", trials)
    trials = int(trials)
    if trials >= 2**31:
        raise ValueError(f"trials must be < 2**31, got {trials}")
    if chunk_size is None:
        chunk_size = min(trials, DEFAULT_CHUNK)
    _positive_int("chunk_size", chunk_size)
    if max_chunks is not None and max_chunks < 1:
        raise ValueError(f"max_chunks must be >= 1, got {max_chunks!r}")
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        key = jax.random.key(int(key))
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if not callable(estimator):
        raise TypeError(f"estimator must be a function (x, xp) -> PyTree, got {type(estimator).__name__}")
    _check_noise(noise)
    x, xp = _point_sets(x, xp)
    return _Args(trials, chunk_size, int(min(chunk_size, trials)), key, x, xp)


def _output(estimator, noise, a: _Args, reference, align_sign) -> _Output:
    """The output structure (no compilation, no FLOPs) and the reference, checked."""
    # (the functions themselves, not lambdas around them: JAX caches their traces across runs)
    probe = jax.eval_shape(noise, jax.random.fold_in(a.key, 0), a.x, a.xp)
    out_shape = jax.eval_shape(estimator, *probe)
    leaves = jax.tree_util.tree_leaves(out_shape)
    if not leaves or not all(jnp.issubdtype(leaf.dtype, jnp.floating) for leaf in leaves):
        raise TypeError("estimator must return a non-empty PyTree of floating-point arrays")
    zeros = jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), out_shape)
    flat0, unravel = ravel_pytree(zeros)
    d, dtype = int(flat0.shape[0]), flat0.dtype
    ref = None
    if reference is not None:
        ref = np.asarray(ravel_pytree(reference)[0], np.float64)
        if ref.shape != (d,):
            raise ValueError(f"reference must have the estimator's output size {d}, got {ref.shape[0]}")
    if align_sign and ref is None:
        raise ValueError("align_sign=True needs a reference (the sign is taken from ⟨y, reference⟩)")
    return _Output(d, dtype, unravel, ref, jnp.asarray(ref if ref is not None else np.zeros(d), dtype))


def _resume(checkpoint, a: _Args, o: _Output, layout: _mc_devices.Layout, *, align_sign,
            store_samples, noise, estimator) -> tuple[_Checkpoint, ckpt.Saved]:
    """The checkpoint of a run and the state to start from: a fresh one, or the checkpoint's
    when it exists (refused when it holds more trials than asked for)."""
    writer = not layout.spans or jax.process_index() == 0  # one process writes the checkpoint
    fresh = ckpt.Saved(0, StreamingMoments.empty(o.d), [], [] if store_samples else None)
    if checkpoint is None:
        return _Checkpoint(None, None, writer), fresh
    path = Path(checkpoint)
    fp = ckpt.fingerprint(key=a.key, x=a.x, xp=a.xp, ref=o.ref, d=o.d, dtype=o.dtype, align=align_sign,
                          store_samples=store_samples, noise=noise, estimator=estimator)
    if layout.spans:
        saved = ckpt.load_everywhere(path, fp)
    else:
        saved = ckpt.load(path, fp) if path.exists() else None
    ck = _Checkpoint(path, fp, writer)
    if saved is None:
        return ck, fresh
    if saved.done > a.trials:
        raise ValueError(
            f"checkpoint {path} holds {saved.done} trials, more than trials={a.trials}; "
            "ask for at least as many trials or use another path"
        )
    samples = None
    if store_samples:
        samples = [saved.samples] if saved.samples is not None and len(saved.samples) else []
    return ck, saved._replace(samples=samples)


def _runner(estimator, noise, a: _Args, o: _Output, layout: _mc_devices.Layout, align_sign,
            store_samples) -> _Runner:
    """The chunk program's inputs: on one device, or the trial axis over the mesh (whole chunks
    of D blocks, inputs as NumPy; refused for batched LAPACK on several CPU devices)."""
    mesh, key, ref, chunk, x, xp = layout.mesh, a.key, o.ref_dev, a.chunk, a.x, a.xp
    if mesh is not None:
        _mc_devices.check_layout(mesh, estimator, x, xp, noise)
        if layout.spans:  # each process steps through its own chunks on its own devices
            mesh = _mc_devices.local_mesh(mesh)
        # `chunk_size` trials per device and step (at most a fair share of `trials`): D devices
        # take D·chunk_size trials between two synchronisations
        chunk = min(int(a.chunk_size), -(-a.trials // mesh.size)) * mesh.size
        estimator, noise, x, xp = _mc_devices.host_arrays((estimator, noise, x, xp))
        key, ref = _mc_chunk.unwrap_key(key), np.asarray(ref)
    return _Runner(estimator, noise, key, x, xp, ref, bool(align_sign), chunk, bool(store_samples), mesh,
                   mesh is not None, a.trials)


def _absorb(state: ckpt.Saved, out, s, r: _Runner, d, bar) -> ckpt.Saved:
    """Merge one chunk's result (on the host) into the running state."""
    m = min(r.chunk, r.trials - s)
    mom = state.mom
    # one partial per device, merged in device (= trial) order
    ns = np.reshape(out.n, -1)
    parts = [np.reshape(np.asarray(getattr(out, k), np.float64), (len(ns), *shape))
             for k, shape in (("mean", (d,)), ("M2", (d, d)), ("S3", (d, d)), ("S4", (d, d)))]
    for j, nj in enumerate(ns):
        mom = mom.merge(StreamingMoments(int(nj), *(a[j] for a in parts)))
    bad = np.flatnonzero(np.asarray(out.bad)[:m])
    state.failed.extend((bad + s).tolist())
    if r.samples:
        state.samples.append(np.asarray(out.Y[:m]))
    if bar is not None:
        bar.update(m)
        if state.failed:
            bar.set_postfix(failed=len(state.failed), refresh=False)
    return state._replace(done=s + m, mom=mom)


def _save_state(ck: _Checkpoint, state: ckpt.Saved, store_samples) -> None:
    if ck.path is not None and ck.writer:
        ckpt.save(ck.path, ck.fp, state.done, state.mom, state.failed,
              np.concatenate(state.samples) if store_samples else None)


def _results(r: _Runner, own):
    """The fetched results of the chunks starting at `own`, the next one always in flight."""
    pending = r.submit(own[0]) if own else None
    for i in range(len(own)):
        out = pending
        # dispatch the next chunk before reading this one back (overlaps host and device)
        pending = r.submit(own[i + 1]) if i + 1 < len(own) else None
        yield _mc_devices.fetch(out, r.sharded)


def _run_chunks(r: _Runner, starts, state: ckpt.Saved, ck: _Checkpoint, spans: bool, d, bar) -> ckpt.Saved:
    """The chunk loop: every chunk of `starts` computed, absorbed and checkpointed."""
    if not spans:
        for s, out in zip(starts, _results(r, starts), strict=True):
            state = _absorb(state, out, s, r, d, bar)
            _save_state(ck, state, r.samples)
        return state
    # several processes: chunk j of a round is computed by process j mod P, with no
    # collective until the round's end; then every process gathers every chunk's result
    # and merges them in trial order. Rounds of 64 chunks per process (bounded memory
    # for large outputs), or of one when a checkpoint is written after each.
    P_, me = jax.process_count(), jax.process_index()
    size = P_ * (1 if ck.path is not None else _mc_devices.ROUND_CHUNKS)
    for i in range(0, len(starts), size):
        rnd = starts[i:i + size]
        own = list(_results(r, rnd[me::P_]))
        shapes = lambda s0=rnd[0]: jax.eval_shape(lambda: r.submit(s0))  # noqa: E731
        for out, s in zip(_mc_devices.gather_rounds(own, -(-len(rnd) // P_), P_, shapes), rnd, strict=False):
            state = _absorb(state, out, s, r, d, bar)
        _save_state(ck, state, r.samples)
    return state


def _result(state: ckpt.Saved, o: _Output, trials, store_samples, t0) -> MCResult:
    """The [`MCResult`][] of the final state (and the warning of failed trials)."""
    mom, d = state.mom, o.d
    n = mom.n
    n_failed = len(state.failed)
    if n_failed:
        warnings.warn(
            f"Monte Carlo: {n_failed} of {state.done} trials gave a non-finite output and were "
            f"excluded from the moments (indices in MCResult.failed)",
            RuntimeWarning,
            stacklevel=3,  # the caller of run
        )
    nan = np.full((d, d), np.nan)
    cov = mom.M2 / (n - 1) if n >= 2 else nan
    mse = None
    if o.ref is not None:
        b = mom.mean - o.ref
        mse = (mom.M2 / n + np.outer(b, b)) if n >= 1 else nan
    return MCResult(
        mean=mom.mean if n >= 1 else np.full(d, np.nan),
        cov=cov,
        n=n,
        n_failed=n_failed,
        trials=state.done,
        failed=np.asarray(sorted(state.failed), np.int64),
        m3=mom.S3 / n if n >= 1 else nan,
        m4=mom.S4 / n if n >= 1 else nan,
        reference=o.ref,
        mse=mse,
        samples=np.concatenate(state.samples) if store_samples and state.samples else
        (np.zeros((0, d), o.dtype) if store_samples else None),
        complete=state.done >= trials,
        seconds=time.perf_counter() - t0,
        unravel=o.unravel,
    )


def run(
    estimator: Callable[[jax.Array, jax.Array], Any],
    x,
    xp,
    noise: Callable,
    *,
    trials: int,
    key,
    chunk_size: int | None = None,
    progress: bool = True,
    store_samples: bool = False,
    reference=None,
    align_sign: bool = False,
    checkpoint: str | os.PathLike | None = None,
    max_chunks: int | None = None,
    desc: str | None = None,
    devices=None,
) -> MCResult:
    """Monte Carlo of `estimator` under `noise` around the points `x`, `xp` (module docstring).

    **Arguments:**
    - `estimator`: `estimator(x_noisy, xp_noisy) -> PyTree` of float arrays, traceable
      (`jit`/`vmap`), e.g. `lambda x, xp: hetero_h.normalized_dlt(x, xp).reshape(9)`.
      Return NaN for a failed instance (the estimators here do); it is counted, not used.
    - `x`, `xp`: (n, 2) noise-free points, float32 or float64 (validated: shape, dtype, finite);
      or, for several-plane estimators, two PyTrees of the same structure with an (n_k, 2) leaf
      pair per plane (each leaf validated; the error names the leaf, e.g. `x[1]`).
    - `noise`: `noise(key, x, xp) -> (x_noisy, xp_noisy)`, e.g. [`iid`][]`(σ)`,
      [`per_view`][]`(σ1, σ2)`, or any traceable function (a bare number is refused: use
      `iid(σ)`).
    - `trials`: number of trials (≥ 1). `key`: a JAX PRNG key (or an int seed); trial `t` uses
      `jax.random.fold_in(key, t)`.
    - `chunk_size`: trials per `jit(vmap)` call (default `min(trials, 2048)`), per device with
      `devices` (a step then takes `D · chunk_size` trials). Results do not depend on it.
    - `progress`: show a tqdm bar. `desc`: its label.
    - `store_samples`: keep every output, (trials, d), in `MCResult.samples`.
    - `reference`: a PyTree like the output (e.g. the true `h`): gives `mse`, `bias`,
      `se_mse_trace()`. `align_sign`: flip each sample to `sign(⟨y, reference⟩)` first.
    - `checkpoint`: `.npz` path to save to after each chunk and resume from.
    - `max_chunks`: stop after this many chunks in this call (the checkpoint keeps the state).
    - `devices`: a sequence of JAX devices or a 1-D `jax.sharding.Mesh`: each chunk's trial axis
      is split over them (docs/design.md, "Devices and processes"). `None`: one device, or
      the layout of an enclosing [`use_devices`][] block. Refused (`ValueError`): an empty
      sequence, a mesh of another rank, mixed platforms, and several CPU devices in one process
      for an estimator that calls batched LAPACK ([`lapack_primitives`][]).

    **Returns:** an [`MCResult`][hetero_h.montecarlo.MCResult].
    """
    t0 = time.perf_counter()
    a = _check_args(estimator, x, xp, noise, trials, key, chunk_size, max_chunks)
    layout = _mc_devices.mesh_layout(devices)
    out = _output(estimator, noise, a, reference, align_sign)
    ck, state = _resume(checkpoint, a, out, layout, align_sign=align_sign, store_samples=store_samples,
                        noise=noise, estimator=estimator)
    r = _runner(estimator, noise, a, out, layout, align_sign, store_samples)
    bar = None
    if progress and ck.writer:
        from tqdm.auto import tqdm

        bar = tqdm(total=a.trials, initial=state.done, desc=desc or "Monte Carlo", unit="trial",
                   disable=state.done >= a.trials, dynamic_ncols=True)
    starts = list(range(state.done, a.trials, r.chunk))
    if max_chunks is not None:
        starts = starts[:max_chunks]
    try:
        state = _run_chunks(r, starts, state, ck, layout.spans, out.d, bar)
    finally:
        if bar is not None:
            bar.close()
    return _result(state, out, a.trials, store_samples, t0)
