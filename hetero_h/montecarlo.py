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

import contextlib
import dataclasses
import hashlib
import io
import math
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.sharding import PartitionSpec as P

from . import _validation as val

__all__ = ["GaussianNoise", "MCResult", "iid", "lapack_primitives", "per_view", "run", "use_devices"]

_HI = jax.lax.Precision.HIGHEST
DEFAULT_CHUNK = 2048
_CHECKPOINT_VERSION = 1


# --------------------------------------------------------------------------------------------
# noise models


class GaussianNoise(eqx.Module):
    """Zero-mean Gaussian noise on every coordinate: `σ1` in view 1, `σ2` in view 2 (pixels).

    Called as `noise(key, x, xp) -> (x_noisy, xp_noisy)`. One draw `e = normal(key, (n, 4))`
    is the SPEC §1 noise vector in point order, `(ε_i1, ε_i2, ε'_i1, ε'_i2)` per point (so
    `e.reshape(4n)` is eq. 22's `e` before scaling). The σ's are array leaves, so one compiled
    Monte Carlo serves every noise level. Build it with [`iid`][] or [`per_view`][].
    For a PyTree of point sets (one (n_k, 2) leaf per plane, `xp` of the same structure) leaf `k`
    draws with `fold_in(key, k)`, so the planes' noise is independent.
    """

    sigma1: jax.Array
    sigma2: jax.Array

    def __call__(self, key, x, xp):
        if isinstance(x, jax.Array | np.ndarray):
            return self._draw(key, x, xp)
        # a PyTree of point sets (several planes): leaf `i` draws with `fold_in(key, i)`
        leaves, tree = jax.tree_util.tree_flatten(x)
        out = [self._draw(jax.random.fold_in(key, i), a, b)
               for i, (a, b) in enumerate(zip(leaves, tree.flatten_up_to(xp), strict=True))]
        return (jax.tree_util.tree_unflatten(tree, [o[0] for o in out]),
                jax.tree_util.tree_unflatten(tree, [o[1] for o in out]))

    def _draw(self, key, x, xp):
        # (n, 2) points, or a stack (..., n, 2) of point sets (e.g. a batch of scenes): one
        # independent draw per coordinate either way (for (n, 2) the draw is unchanged)
        e = jax.random.normal(key, (*x.shape[:-1], 4), dtype=x.dtype)
        s1 = jnp.asarray(self.sigma1, x.dtype)
        s2 = jnp.asarray(self.sigma2, xp.dtype)
        return x + s1 * e[..., :2], xp + s2 * e[..., 2:]

    def describe(self) -> str:
        return f"GaussianNoise(sigma1={float(self.sigma1)!r}, sigma2={float(self.sigma2)!r})"


def _sigma(name, s) -> jax.Array:
    if isinstance(s, bool):
        raise TypeError(f"{name} must be a real number, got bool")
    v = float(s)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be finite and >= 0, got {v}")
    return np.asarray(v)


def iid(sigma: float) -> GaussianNoise:
    """i.i.d. Gaussian noise of standard deviation `sigma` px on all four coordinates."""
    s = _sigma("sigma", sigma)
    return GaussianNoise(s, s.copy())


def per_view(sigma1: float, sigma2: float) -> GaussianNoise:
    """Gaussian noise with `sigma1` px in view 1 and `sigma2` px in view 2 (SPEC §1, §5.3)."""
    return GaussianNoise(_sigma("sigma1", sigma1), _sigma("sigma2", sigma2))


# --------------------------------------------------------------------------------------------
# result


@dataclasses.dataclass(frozen=True)
class MCResult:
    """Result of [`run`][hetero_h.montecarlo.run]. Arrays are NumPy float64 over the flat output.

    - `mean` (d,), `cov` (d, d) unbiased (divisor `n − 1`; NaN when `n < 2`),
    - `n`: finite trials used in the moments, `n_failed`: non-finite trials (excluded),
      `trials`: trials done (`n + n_failed`), `failed`: their trial indices (sorted),
    - `mse` (d, d): `mean((y − r)(y − r)ᵀ)` about `reference` (None without one), `bias` `μ − r`,
    - `samples` (trials, d) in trial order, failed rows included as computed (after sign
      alignment), with `store_samples=True`; else None,
    - `m3` = `S3/n`, `m4` = `S4/n` (d, d): central moments `E[d_i² d_j]`, `E[d_i² d_j²]`,
    - `complete`: False when `max_chunks` stopped the run early; `seconds`: wall time of the
      call; `unravel`: maps a flat (d,) vector to the estimator's output structure.
    """

    mean: np.ndarray
    cov: np.ndarray
    n: int
    n_failed: int
    trials: int
    failed: np.ndarray
    m3: np.ndarray
    m4: np.ndarray
    reference: np.ndarray | None = None
    mse: np.ndarray | None = None
    samples: np.ndarray | None = None
    complete: bool = True
    seconds: float = float("nan")
    unravel: Callable | None = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def bias(self) -> np.ndarray | None:
        return None if self.reference is None else self.mean - self.reference

    @property
    def trace(self) -> float:
        """`tr(cov)`, the total variance (unbiased)."""
        return float(np.trace(self.cov))

    @property
    def mse_trace(self) -> float | None:
        """`E‖y − r‖²` (None without a reference)."""
        return None if self.mse is None else float(np.trace(self.mse))

    def _c(self):
        return self.cov * (self.n - 1) / self.n  # biased, M2 / n

    def _se(self, var: float) -> float:
        """`sqrt(var / n)`, NaN when no trial was valid (like `se_mean`, `se_cov`)."""
        if self.n == 0:
            return math.nan
        return math.sqrt(max(var, 0.0) / self.n)

    def se_mean(self) -> np.ndarray:
        """Standard error of each entry of `mean`: `sqrt(C_ii / n)` (NaN when `n < 2`)."""
        if self.n == 0:
            return np.full(self.mean.shape, np.nan)
        return np.sqrt(np.diag(self.cov) / self.n)

    def se_cov(self) -> np.ndarray:
        """Standard error (d, d) of each entry of `cov`: `sqrt((E[d_i² d_j²] − C_ij²) / n)`
        (NaN when `n < 2`)."""
        if self.n == 0:
            return np.full(self.cov.shape, np.nan)
        c = self._c()
        return np.sqrt(np.maximum(self.m4 - c**2, 0.0) / self.n)

    def se_trace(self) -> float:
        """Standard error of `trace`: `sqrt(Var(‖d‖²) / n)`, `Var(‖d‖²) = Σ_ij E[d_i²d_j²] − T²`."""
        if self.n == 0:
            return math.nan
        c = self._c()
        return self._se(float(self.m4.sum() - np.trace(c) ** 2))

    def se_mse_trace(self) -> float | None:
        """Standard error of `mse_trace`: `sqrt(Var(‖y − r‖²) / n)` (module docstring)."""
        if self.reference is None:
            return None
        if self.n == 0:
            return math.nan
        c = self._c()
        b = self.bias
        return self._se(
            float(self.m4.sum() - np.trace(c) ** 2 + 4.0 * (self.m3 @ b).sum() + 4.0 * b @ c @ b)
        )

    def summary(self) -> str:
        """One line: trials, valid and failed counts, `tr(cov)` and `tr(MSE)` with their s.e."""
        s = (
            f"MCResult: {self.trials} trials, {self.n} valid, {self.n_failed} failed"
            f"{'' if self.complete else ' (stopped early)'}"
        )
        if self.n == 0:
            return s + "; 0 valid trials, no moments"
        s += f"; tr(cov) = {self.trace:.6g} ± {self.se_trace():.2g}"
        if self.mse is not None:
            s += f"; tr(MSE) = {self.mse_trace:.6g} ± {self.se_mse_trace():.2g}"
        return s

    def __repr__(self) -> str:
        fields = [f"n={self.n}", f"n_failed={self.n_failed}", f"trials={self.trials}",
                  f"d={self.mean.shape[0]}", f"trace={self.trace:.6g}",
                  f"se_trace={self.se_trace():.2g}"]
        if self.mse is not None:
            fields += [f"mse_trace={self.mse_trace:.6g}", f"se_mse_trace={self.se_mse_trace():.2g}"]
        if not self.complete:
            fields.append("complete=False")
        if self.samples is not None:
            fields.append(f"samples={self.samples.shape}")
        fields.append(f"seconds={self.seconds:.3g}")
        return f"MCResult({', '.join(fields)})"


# --------------------------------------------------------------------------------------------
# streaming moments (host side, float64)


@dataclasses.dataclass
class _Moments:
    n: int
    mean: np.ndarray
    M2: np.ndarray
    S3: np.ndarray
    S4: np.ndarray

    @classmethod
    def empty(cls, d):
        z = np.zeros((d, d))
        return cls(0, np.zeros(d), z, z.copy(), z.copy())

    def shifted(self, a):
        """The same sums about the centre `mean + a` (exact algebra; the first sums are 0)."""
        n, M2, S3, S4 = self.n, self.M2, self.S3, self.S4
        m = np.diag(M2)
        a2 = a * a
        M2n = M2 + n * np.outer(a, a)
        S3n = S3 - np.outer(m, a) - 2.0 * a[:, None] * M2 - n * np.outer(a2, a)
        S4n = (
            S4
            - 2.0 * a[None, :] * S3
            - 2.0 * a[:, None] * S3.T
            + np.outer(m, a2)
            + np.outer(a2, m)
            + 4.0 * np.outer(a, a) * M2
            + n * np.outer(a2, a2)
        )
        return M2n, S3n, S4n

    def merge(self, other: "_Moments") -> "_Moments":
        if other.n == 0:
            return self
        if self.n == 0:
            return other
        n = self.n + other.n
        mean = self.mean + (other.mean - self.mean) * (other.n / n)
        A = self.shifted(mean - self.mean)
        B = other.shifted(mean - other.mean)
        return _Moments(n, mean, A[0] + B[0], A[1] + B[1], A[2] + B[2])


# --------------------------------------------------------------------------------------------
# the jitted chunk


def _draw_block(noise, key, first, x, xp, count: int):
    """The noisy points of trials `first … first + count − 1`, trial `t` from `fold_in(key, t)`."""
    idx = first + jnp.arange(count, dtype=jnp.int32)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)
    return jax.vmap(noise, in_axes=(0, None, None))(keys, x, xp)


def _block_moments(estimator, noisy, valid, ref, align, samples: bool):
    """Estimates of a block of trials and the count, mean and central sums of the finite ones
    among `valid` (about the block's own mean, two passes), and which valid ones failed."""
    Y = jax.vmap(lambda a, b: ravel_pytree(estimator(a, b))[0])(*noisy)  # (block, d)
    flip = align & (jnp.matmul(Y, ref.astype(Y.dtype), precision=_HI) < 0)
    Y = jnp.where(flip[:, None], -Y, Y)
    ok = valid & jnp.all(jnp.isfinite(Y), axis=1)
    w = ok.astype(Y.dtype)
    n = jnp.sum(ok)
    Yz = jnp.where(ok[:, None], Y, 0.0)
    mean = jnp.sum(Yz, axis=0) / jnp.maximum(n, 1).astype(Y.dtype)
    D = (Yz - mean) * w[:, None]
    D2 = D * D
    M2 = jnp.matmul(D.T, D, precision=_HI)
    S3 = jnp.matmul(D2.T, D, precision=_HI)
    S4 = jnp.matmul(D2.T, D2, precision=_HI)
    out = dict(n=n, mean=mean, M2=M2, S3=S3, S4=S4, bad=valid & ~ok)
    if samples:
        out["Y"] = Y
    return out


@eqx.filter_jit
def _draw(noise, key, start, x, xp, chunk: int):
    """The noisy points of trials `start … start + chunk − 1` on one device."""
    return _draw_block(noise, key, start, x, xp, chunk)


@eqx.filter_jit
def _evaluate(estimator, noisy, n_valid, ref, align, samples: bool):
    """Estimates of one chunk and its count, mean and central sums over the finite ones.

    A separate executable from `_draw`: fused with the random-number generation into one XLA
    program, the estimator ran slower on CPU (`docs/design.md`).
    `ref` (d,) and `align` (bool) are traced, so runs that differ only there share a compilation.
    """
    chunk = jax.tree_util.tree_leaves(noisy)[0].shape[0]
    return _block_moments(estimator, noisy, jnp.arange(chunk) < n_valid, ref, align, samples)


def _chunk(estimator, noise, key, start, n_valid, x, xp, ref, align, chunk: int, samples: bool):
    return _evaluate(estimator, _draw(noise, key, start, x, xp, chunk), n_valid, ref, align, samples)


# --------------------------------------------------------------------------------------------
# the sharded chunk (`devices=`): the trial axis split over a 1-D mesh


def _shard(f, mesh, in_specs, out_specs, *args):
    """`shard_map` of `f(*args)` over `mesh`; the non-array leaves of `args` (functions, static
    fields of an `eqx.Module`) stay static, the array leaves are split by `in_specs` (one spec
    prefix per argument)."""
    dyn, static = eqx.partition(args, eqx.is_array)

    def g(*dyn):
        return f(*eqx.combine(dyn, static))

    return jax.shard_map(g, mesh=mesh, in_specs=tuple(in_specs), out_specs=out_specs,
                         check_vma=False)(*dyn)


def _unwrap_key(key):
    """`(key data as NumPy, key implementation or None)`: what crosses a process boundary."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(key)), str(jax.random.key_impl(key))
    return np.asarray(key), None


def _rewrap_key(data, impl):
    return data if impl is None else jax.random.wrap_key_data(data, impl=impl)


@eqx.filter_jit
def _draw_sharded(noise, key_data, start, x, xp, chunk: int, mesh, impl):
    """The noisy points of one chunk, its trial axis split over `mesh`: device `k` draws trials
    `start + k·chunk/D …` (trial `t` from `fold_in(key, t)` as on one device)."""
    ax, per = mesh.axis_names[0], chunk // mesh.size

    def local(noise, key_data, start, x, xp):
        first = start + jax.lax.axis_index(ax).astype(jnp.int32) * per
        return _draw_block(noise, _rewrap_key(key_data, impl), first, x, xp, per)

    return _shard(local, mesh, [P()] * 5, P(ax), noise, key_data, start, x, xp)


@eqx.filter_jit
def _evaluate_sharded(estimator, noisy, n_valid, ref, align, samples: bool, mesh):
    """Each device's estimates and partial moments of its block of the chunk; the partials
    (stacked in device order, (D, …)), the failed flags and the samples (in trial order) are
    then all-gathered, so every device, and every process, holds the whole chunk's result."""
    ax = mesh.axis_names[0]

    def local(estimator, noisy, n_valid, ref, align):
        per = jax.tree_util.tree_leaves(noisy)[0].shape[0]
        pos = jax.lax.axis_index(ax) * per + jnp.arange(per)
        out = _block_moments(estimator, noisy, pos < n_valid, ref, align, samples)
        return {k: jax.lax.all_gather(v, ax, tiled=k in ("bad", "Y")) for k, v in out.items()}

    return _shard(local, mesh, [P(), P(ax), P(), P(), P()], P(), estimator, noisy, n_valid, ref,
                  align)


def _chunk_sharded(estimator, noise, key, start, n_valid, x, xp, ref, align, chunk: int,
                   samples: bool, mesh):
    key_data, impl = key
    noisy = _draw_sharded(noise, key_data, start, x, xp, chunk, mesh, impl)
    return _evaluate_sharded(estimator, noisy, n_valid, ref, align, samples, mesh)


_ROUND_CHUNKS = 64  # chunks per process between two gathers of a multi-process run


def _local_mesh(mesh):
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


def _gather_rounds(own: list, slots: int, processes: int, shapes) -> list:
    """Every process's chunk results of a round, in chunk order (`jax.distributed`): `own`
    holds this process's (chunks `me, me + P, ...`), padded to `slots` with zeros of `shapes`
    (a callable giving the result's shapes, for a process without a chunk); one all-gather."""
    from jax.experimental import multihost_utils as mh

    pad = {k: np.zeros(v.shape, v.dtype) for k, v in (own[0] if own else shapes()).items()}
    stacked = {k: np.stack([np.asarray(o[k]) for o in own] + [pad[k]] * (slots - len(own)))
               for k in pad}
    stacked["bad"] = stacked["bad"].astype(np.int8)
    allp = mh.process_allgather(stacked, tiled=False)  # (P, slots, ...)
    return [{k: np.asarray(v)[j % processes, j // processes] for k, v in allp.items()}
            for j in range(slots * processes)]


def _fetch(out, sharded: bool):
    """A chunk's result on the host (a replicated sharded result: this process's first copy)."""
    if sharded:
        out = {k: v.addressable_shards[0].data for k, v in out.items()}
    return jax.device_get(out)


def _host_arrays(tree):
    """JAX array leaves as NumPy (inputs of a program over a mesh that may span processes)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a) if isinstance(a, jax.Array) else a, tree)


# LAPACK-backed primitives: on jax 0.10.2 CPU their batched kernels split the batch over the
# intra-op pool and wait for the pieces, which deadlocked with several devices or threads.
LAPACK_PRIMITIVES = frozenset({
    "cholesky", "eig", "eigh", "geqp3", "geqrf", "hessenberg", "householder_product", "lu",
    "orgqr", "qr", "schur", "svd", "triangular_solve", "tridiagonal", "tridiagonal_solve",
})


def _primitives(jaxpr, acc: set, batched_lapack: bool = False) -> set:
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
                    _primitives(sub.jaxpr, acc, batched_lapack)
                elif isinstance(sub, jcore.Jaxpr):
                    _primitives(sub, acc, batched_lapack)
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
    return sorted(_primitives(jaxpr.jaxpr, set(), batched_lapack=True))


def _check_layout(mesh, estimator, x, xp, noise) -> None:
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


# --------------------------------------------------------------------------------------------
# checkpoints


def _key_data(key) -> np.ndarray:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(key))
    return np.asarray(key)


def _name(f) -> str:
    if hasattr(f, "describe"):
        return f.describe()
    return f"{getattr(f, '__module__', '')}.{getattr(f, '__qualname__', type(f).__name__)}"


def _fingerprint(*, key, x, xp, ref, d, dtype, align, store_samples, noise, estimator) -> str:
    h = hashlib.sha256()
    for a in (_key_data(key), *jax.tree_util.tree_leaves(x), *jax.tree_util.tree_leaves(xp)):
        a = np.asarray(a)
        h.update(str(a.dtype).encode() + str(a.shape).encode() + np.ascontiguousarray(a).tobytes())
    if not isinstance(x, jax.Array):  # several planes: the structure too
        h.update(str(jax.tree_util.tree_structure(x)).encode())
    h.update(b"ref:" + (b"none" if ref is None else np.asarray(ref, np.float64).tobytes()))
    h.update(f"|{d}|{dtype}|{align}|{store_samples}|{_name(noise)}|{_name(estimator)}".encode())
    h.update(f"|v{_CHECKPOINT_VERSION}".encode())
    return h.hexdigest()


class _Saved(NamedTuple):
    """The running state of a run (saved after every chunk, resumed from a checkpoint):
    trials `done`, the moments `mom`, the `failed` trial indices and the stored `samples`
    (a list of (k, d) blocks; None without `store_samples`). `failed` and `samples` grow in
    place as chunks are absorbed."""

    done: int
    mom: _Moments
    failed: list
    samples: list | None


def _save(path: Path, fp: str, trials_done: int, mom: _Moments, failed, samples):
    tmp = path.with_name(path.name + ".tmp")
    arrays = dict(
        fingerprint=np.asarray(fp),
        trials_done=np.asarray(trials_done),
        n=np.asarray(mom.n),
        mean=mom.mean,
        M2=mom.M2,
        S3=mom.S3,
        S4=mom.S4,
        failed=np.asarray(failed, np.int64),
    )
    if samples is not None:
        arrays["samples"] = samples
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def _load(path: Path, fp: str, src=None) -> _Saved:
    """The state saved at `path` (read from `src`, a file-like object, when given); its
    `samples` the saved (k, d) array, or None."""
    with np.load(path if src is None else src, allow_pickle=False) as z:
        if str(z["fingerprint"]) != fp:
            raise ValueError(
                f"checkpoint {path} was written by a different Monte Carlo configuration "
                "(key, points, reference, noise, estimator, output or options differ); "
                "delete it or choose another path"
            )
        mom = _Moments(int(z["n"]), z["mean"], z["M2"], z["S3"], z["S4"])
        samples = z["samples"] if "samples" in z else None
        return _Saved(int(z["trials_done"]), mom, list(z["failed"]), samples)


def _load_everywhere(path: Path, fp: str):
    """`_load` in a run whose mesh spans several processes: process 0 reads the file (it alone
    writes it) and sends its bytes to every process, which all parse them (and raise alike), so
    every process resumes from the same state without a shared file system. `None` when
    process 0 has no file."""
    from jax.experimental import multihost_utils as mh

    raw = path.read_bytes() if jax.process_index() == 0 and path.exists() else None
    size = int(mh.broadcast_one_to_all(np.int32(-1 if raw is None else len(raw))))
    if size < 0:
        return None
    buf = np.frombuffer(raw, np.uint8) if raw is not None else np.zeros(size, np.uint8)
    data = np.asarray(mh.broadcast_one_to_all(buf), np.uint8).tobytes()
    return _load(path, fp, io.BytesIO(data))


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


class _Layout(NamedTuple):
    """Where a run computes: the `mesh` (None: one device) and whether it `spans` processes."""

    mesh: Any
    spans: bool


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
            return _chunk_sharded(self.estimator, self.noise, self.key, np.int32(s), np.int32(n), self.x, self.xp,
                                  self.ref, np.asarray(self.align), self.chunk, self.samples, self.mesh)
        return _chunk(self.estimator, self.noise, self.key, jnp.int32(s), jnp.int32(n), self.x, self.xp,
                      self.ref, jnp.asarray(self.align), self.chunk, self.samples)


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


def _layout(devices) -> _Layout:
    """The mesh of `devices` (or of an enclosing [`use_devices`][]), and whether it spans
    processes; refused when it holds no device of this process."""
    if devices is None and _DEFAULT_DEVICES:
        devices = _DEFAULT_DEVICES[-1]
    mesh = None if devices is None else val.device_mesh(devices)
    spans = mesh is not None and len({dev.process_index for dev in mesh.devices.flat}) > 1
    if mesh is not None and jax.process_index() not in {dev.process_index for dev in mesh.devices.flat}:
        raise ValueError(f"devices holds no device of this process ({jax.process_index()})")
    return _Layout(mesh, spans)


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


def _resume(checkpoint, a: _Args, o: _Output, layout: _Layout, *, align_sign, store_samples, noise,
            estimator) -> tuple[_Checkpoint, _Saved]:
    """The checkpoint of a run and the state to start from: a fresh one, or the checkpoint's
    when it exists (refused when it holds more trials than asked for)."""
    writer = not layout.spans or jax.process_index() == 0  # one process writes the checkpoint
    fresh = _Saved(0, _Moments.empty(o.d), [], [] if store_samples else None)
    if checkpoint is None:
        return _Checkpoint(None, None, writer), fresh
    path = Path(checkpoint)
    fp = _fingerprint(key=a.key, x=a.x, xp=a.xp, ref=o.ref, d=o.d, dtype=o.dtype, align=align_sign,
                      store_samples=store_samples, noise=noise, estimator=estimator)
    saved = _load_everywhere(path, fp) if layout.spans else (_load(path, fp) if path.exists() else None)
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


def _runner(estimator, noise, a: _Args, o: _Output, layout: _Layout, align_sign, store_samples) -> _Runner:
    """The chunk program's inputs: on one device, or the trial axis over the mesh (whole chunks
    of D blocks, inputs as NumPy; refused for batched LAPACK on several CPU devices)."""
    mesh, key, ref, chunk, x, xp = layout.mesh, a.key, o.ref_dev, a.chunk, a.x, a.xp
    if mesh is not None:
        _check_layout(mesh, estimator, x, xp, noise)
        if layout.spans:  # each process steps through its own chunks on its own devices
            mesh = _local_mesh(mesh)
        # `chunk_size` trials per device and step (at most a fair share of `trials`): D devices
        # take D·chunk_size trials between two synchronisations
        chunk = min(int(a.chunk_size), -(-a.trials // mesh.size)) * mesh.size
        estimator, noise, x, xp = _host_arrays((estimator, noise, x, xp))
        key, ref = _unwrap_key(key), np.asarray(ref)
    return _Runner(estimator, noise, key, x, xp, ref, bool(align_sign), chunk, bool(store_samples), mesh,
                   mesh is not None, a.trials)


def _absorb(state: _Saved, out, s, r: _Runner, d, bar) -> _Saved:
    """Merge one chunk's result (on the host) into the running state."""
    m = min(r.chunk, r.trials - s)
    mom = state.mom
    # one partial per device, merged in device (= trial) order
    ns = np.reshape(out["n"], -1)
    parts = [np.reshape(np.asarray(out[k], np.float64), (len(ns), *shape))
             for k, shape in (("mean", (d,)), ("M2", (d, d)), ("S3", (d, d)), ("S4", (d, d)))]
    for j, nj in enumerate(ns):
        mom = mom.merge(_Moments(int(nj), *(a[j] for a in parts)))
    bad = np.flatnonzero(np.asarray(out["bad"])[:m])
    state.failed.extend((bad + s).tolist())
    if r.samples:
        state.samples.append(np.asarray(out["Y"][:m]))
    if bar is not None:
        bar.update(m)
        if state.failed:
            bar.set_postfix(failed=len(state.failed), refresh=False)
    return state._replace(done=s + m, mom=mom)


def _save_state(ck: _Checkpoint, state: _Saved, store_samples) -> None:
    if ck.path is not None and ck.writer:
        _save(ck.path, ck.fp, state.done, state.mom, state.failed,
              np.concatenate(state.samples) if store_samples else None)


def _results(r: _Runner, own):
    """The fetched results of the chunks starting at `own`, the next one always in flight."""
    pending = r.submit(own[0]) if own else None
    for i in range(len(own)):
        out = pending
        # dispatch the next chunk before reading this one back (overlaps host and device)
        pending = r.submit(own[i + 1]) if i + 1 < len(own) else None
        yield _fetch(out, r.sharded)


def _run_chunks(r: _Runner, starts, state: _Saved, ck: _Checkpoint, spans: bool, d, bar) -> _Saved:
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
    size = P_ * (1 if ck.path is not None else _ROUND_CHUNKS)
    for i in range(0, len(starts), size):
        rnd = starts[i:i + size]
        own = list(_results(r, rnd[me::P_]))
        shapes = lambda s0=rnd[0]: jax.eval_shape(lambda: r.submit(s0))  # noqa: E731
        for out, s in zip(_gather_rounds(own, -(-len(rnd) // P_), P_, shapes), rnd, strict=False):
            state = _absorb(state, out, s, r, d, bar)
        _save_state(ck, state, r.samples)
    return state


def _result(state: _Saved, o: _Output, trials, store_samples, t0) -> MCResult:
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
    layout = _layout(devices)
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
