"""Devices and processes of a Monte Carlo run: its mesh layout, the gather of a multi-process
round, the refusal of batched LAPACK on several CPU devices, and [`use_devices`][]."""

import contextlib
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.flatten_util import ravel_pytree

from . import _validation as val

ROUND_CHUNKS = 64  # chunks per process between two gathers of a multi-process run


def local_mesh(mesh):
    """The devices of `mesh` that belong to this process, as a 1-D mesh (same axis name)."""
    from jax.sharding import Mesh

    mine = [dev for dev in mesh.devices.flat if dev.process_index == jax.process_index()]
    counts = {}
    for dev in mesh.devices.flat:
        counts[dev.process_index] = counts.get(dev.process_index, 0) + 1
    if len(set(counts.values())) > 1:
        raise ValueError(f"devices must hold as many devices of every process, got {counts} "
                         "(process: devices)")
    return Mesh(np.asarray(mine, dtype=object), mesh.axis_names)


def gather_rounds(own: list, slots: int, processes: int, shapes) -> list:
    """Every process's chunk results of a round, in chunk order (`jax.distributed`): `own`
    holds this process's (chunks `me, me + P, ...`), padded to `slots` with zeros of `shapes`
    (a callable giving the result's shapes, for a process without a chunk); one all-gather."""
    from jax.experimental import multihost_utils as mh

    first = own[0] if own else shapes()
    kind = type(first)
    pad = {k: np.zeros(v.shape, v.dtype) for k, v in first._asdict().items() if v is not None}
    stacked = {k: np.stack([np.asarray(getattr(o, k)) for o in own] + [pad[k]] * (slots - len(own)))
               for k in pad}
    stacked["bad"] = stacked["bad"].astype(np.int8)
    allp = mh.process_allgather(stacked, tiled=False)  # (P, slots, ...)
    return [kind(**{k: np.asarray(v)[j % processes, j // processes] for k, v in allp.items()})
            for j in range(slots * processes)]


def fetch(out, sharded: bool):
    """A chunk's result on the host (a replicated sharded result: this process's first copy)."""
    if sharded:
        out = jax.tree.map(lambda v: v.addressable_shards[0].data, out)
    return jax.device_get(out)


def host_arrays(tree):
    """JAX array leaves as NumPy (inputs of a program over a mesh that may span processes)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a) if isinstance(a, jax.Array) else a, tree)


# LAPACK-backed primitives: on jax 0.10.2 CPU their batched kernels split the batch over the
# intra-op pool and wait for the pieces, which deadlocked with several devices or threads.
LAPACK_PRIMITIVES = frozenset({
    "cholesky", "eig", "eigh", "geqp3", "geqrf", "hessenberg", "householder_product", "lu",
    "orgqr", "qr", "schur", "svd", "triangular_solve", "tridiagonal", "tridiagonal_solve",
})


def primitives(jaxpr, acc: set, batched_lapack: bool = False) -> set:
    """Names of every primitive of `jaxpr` and of the jaxprs inside it (loops, conds, calls);
    with `batched_lapack`, only the LAPACK-backed ones whose operand has a batch axis (more
    than its two matrix axes)."""
    from jax.extend import core as jcore

    for eqn in jaxpr.eqns:
        if not batched_lapack:
            acc.add(eqn.primitive.name)
        elif eqn.primitive.name in LAPACK_PRIMITIVES and eqn.invars[0].aval.ndim > 2:
            acc.add(eqn.primitive.name)
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else (v,):
                if isinstance(sub, jcore.ClosedJaxpr):
                    primitives(sub.jaxpr, acc, batched_lapack)
                elif isinstance(sub, jcore.Jaxpr):
                    primitives(sub, acc, batched_lapack)
    return acc


def lapack_primitives(estimator, x, xp, noise) -> list[str]:
    """The batched LAPACK kernels (`montecarlo.LAPACK_PRIMITIVES`: cholesky, eig, eigh, lu, qr
    and its parts, schur, hessenberg, svd, triangular_solve, tridiagonal, with a batch axis)
    that one batched trial (noise model, then estimator, under `vmap`) calls, found by tracing
    it once (no compilation, no FLOPs). An unbatched LAPACK call inside the batch (on a
    constant) runs inline and is not listed. Empty for every estimator of the library (their
    small factorisations and SVDs have written-out batched forms, `hetero_h._linalg`); e.g.
    `["svd"]` for a trial that calls `jnp.linalg.svd` itself."""
    key = jax.random.key(0)

    def trial(k):
        return ravel_pytree(estimator(*noise(k, x, xp)))[0]

    jaxpr = jax.make_jaxpr(jax.vmap(trial))(jax.random.split(key, 2))
    return sorted(primitives(jaxpr.jaxpr, set(), batched_lapack=True))


def check_layout(mesh, estimator, x, xp, noise) -> None:
    """Refuse several CPU devices in one process for an estimator that calls batched LAPACK."""
    per_process: dict[int, int] = {}
    for dev in mesh.devices.flat:
        if dev.platform == "cpu":
            per_process[dev.process_index] = per_process.get(dev.process_index, 0) + 1
    if max(per_process.values(), default=0) < 2:
        return
    found = lapack_primitives(estimator, x, xp, noise)
    if found:
        raise ValueError(
            f"devices: this estimator calls batched LAPACK ({', '.join(found)}), which can deadlock "
            f"with several CPU devices in one process (jax 0.10.2: the devices share one thread "
            f"pool); use one CPU device per process instead (jax.distributed, e.g. `hetero-h ... "
            f"--processes N`; README \"Running on many cores, GPUs and hosts\"), an estimator "
            f"of the library (none calls batched LAPACK), or devices=None"
        )


_DEFAULT_DEVICES: list = []


@contextlib.contextmanager
def use_devices(devices):
    """Within the `with` block, `run(..., devices=None)` runs on `devices` (a sequence of JAX
    devices or a 1-D mesh; `None`: one device, as outside). The CLI's `--devices` and
    `--processes` set it around the experiments, whose calls of `run` then share the layout."""
    mesh = None if devices is None else val.device_mesh(devices)
    _DEFAULT_DEVICES.append(mesh)
    try:
        yield mesh
    finally:
        _DEFAULT_DEVICES.pop()


class Layout(NamedTuple):
    """Where a run computes: the `mesh` (None: one device) and whether it `spans` processes."""

    mesh: Any
    spans: bool


def mesh_layout(devices) -> Layout:
    """The mesh of `devices` (or of an enclosing [`use_devices`][]), and whether it spans
    processes; refused when it holds no device of this process."""
    if devices is None and _DEFAULT_DEVICES:
        devices = _DEFAULT_DEVICES[-1]
    mesh = None if devices is None else val.device_mesh(devices)
    spans = mesh is not None and len({dev.process_index for dev in mesh.devices.flat}) > 1
    if mesh is not None and jax.process_index() not in {dev.process_index for dev in mesh.devices.flat}:
        raise ValueError(f"devices holds no device of this process ({jax.process_index()})")
    return Layout(mesh, spans)
