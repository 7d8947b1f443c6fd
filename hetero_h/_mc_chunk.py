"""The compiled programs of one Monte Carlo chunk: the noisy points of its trials, their estimates
and the moments of the finite ones, on one device or with the trial axis split over a 1-D mesh."""

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jax.sharding import PartitionSpec as P

_HI = jax.lax.Precision.HIGHEST


class ChunkResult(NamedTuple):
    """What one chunk of trials returns: `n` the count of finite estimates among the valid
    trials, `mean` (d,) and the central sums `M2`, `S3`, `S4` (d, d) about it (one partial per
    device, stacked (D, …), on a mesh), `bad` (chunk,) the valid trials whose estimate was not
    finite, `Y` (chunk, d) the estimates when samples are stored, else `None`."""

    n: jax.Array
    mean: jax.Array
    M2: jax.Array
    S3: jax.Array
    S4: jax.Array
    bad: jax.Array
    Y: jax.Array | None = None


def _draw_block(noise, key, first, x, xp, count: int):
    """The noisy points of trials `first … first + count − 1`, trial `t` from `fold_in(key, t)`."""
    idx = first + jnp.arange(count, dtype=jnp.int32)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(idx)
    return jax.vmap(noise, in_axes=(0, None, None))(keys, x, xp)


#: Chunks of at most this many trials (on one device) are estimated trial by trial (`_evaluate`).
MAP_MAX_TRIALS = 16


def _block_moments(estimator, noisy, valid, ref, align, samples: bool, mapped: bool = False):
    """Estimates of a block of trials and the count, mean and central sums of the finite ones
    among `valid` (about the block's own mean, two passes), and which valid ones failed.
    `mapped`: the one-instance estimator in a `lax.map` over the trials, not its `vmap`."""
    one = lambda a, b: ravel_pytree(estimator(a, b))[0]  # noqa: E731
    Y = jax.lax.map(lambda ab: one(*ab), noisy) if mapped else jax.vmap(one)(*noisy)  # (block, d)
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
    return ChunkResult(n, mean, M2, S3, S4, valid & ~ok, Y if samples else None)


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
    A chunk of at most `MAP_MAX_TRIALS` trials runs the one-instance estimator trial by trial
    (`lax.map`), a larger one its `vmap`: the one-instance programs use the LAPACK kernels and
    are several times smaller than the batched rules' written-out solvers, and for a few
    trials compilation, not the run, is the cost (`docs/design.md`). The sharded chunk keeps
    `vmap` on every device (no LAPACK call on several CPU devices).
    """
    chunk = jax.tree_util.tree_leaves(noisy)[0].shape[0]
    return _block_moments(estimator, noisy, jnp.arange(chunk) < n_valid, ref, align, samples,
                          mapped=chunk <= MAP_MAX_TRIALS)


def chunk_on_device(estimator, noise, key, start, n_valid, x, xp, ref, align, chunk: int, samples: bool):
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


def unwrap_key(key):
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
        return ChunkResult(**{k: None if v is None else jax.lax.all_gather(v, ax, tiled=k in ("bad", "Y"))
                              for k, v in out._asdict().items()})

    return _shard(local, mesh, [P(), P(ax), P(), P(), P()], P(), estimator, noisy, n_valid, ref,
                  align)


def chunk_on_mesh(estimator, noise, key, start, n_valid, x, xp, ref, align, chunk: int,
                   samples: bool, mesh):
    key_data, impl = key
    noisy = _draw_sharded(noise, key_data, start, x, xp, chunk, mesh, impl)
    return _evaluate_sharded(estimator, noisy, n_valid, ref, align, samples, mesh)
