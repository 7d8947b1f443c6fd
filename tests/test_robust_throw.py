"""`throw=` of `robust_homography` (`hetero_h.status`, issue 23 step 4): `None` (default) as
before (eager errors and warnings, traced statuses); `True` raises for a non-OK status, also
under `jit` and `vmap` (`equinox.error_if`); `False` never raises for a value, eagerly too.

One point count (n = 64, the eager bucket: no padding) and σ given everywhere, so that the
calls share a few compiled programs.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import synthetic as syn

N = 64
SIGMA = 1.0


@pytest.fixture(scope="module")
def pairs():
    """(x, xp) of a plane with 25 % outliers, and of uniform outliers only (no consensus)."""
    scene = syn.random_scene(jax.random.key(3), syn.SceneConfig.single_plane(n=N))
    x, xp = (np.asarray(a) for a in syn.add_noise(jax.random.key(4), *scene.plane(0), sigma=SIGMA))
    rng = np.random.default_rng(5)
    x, xp = x.copy(), xp.copy()
    xp[: N // 4] = rng.uniform(0.0, 640.0, (N // 4, 2))
    return (x, xp), (rng.uniform(0.0, 640.0, (N, 2)), rng.uniform(0.0, 640.0, (N, 2)))


def _run(a, b, **kw):
    return hh.robust_homography(a, b, key=jax.random.key(0), sigma=SIGMA, **kw)


def test_throw_true_raises_under_jit_and_passes_ok_results(pairs):
    (x, xp), (ox, oxp) = pairs
    f = jax.jit(lambda a, b: _run(a, b, throw=True)[0])
    with pytest.raises(Exception, match="status is not OK"):
        jax.block_until_ready(f(jnp.asarray(ox), jnp.asarray(oxp)))
    g = jax.jit(lambda a, b: _run(a, b)[0])  # the default under jit: NaN, no raise
    assert np.all(np.isnan(np.asarray(g(jnp.asarray(ox), jnp.asarray(oxp)))))
    H = np.asarray(f(jnp.asarray(x), jnp.asarray(xp)))
    assert np.all(np.isfinite(H)) and np.array_equal(H, np.asarray(g(jnp.asarray(x), jnp.asarray(xp))))


def test_throw_under_vmap(pairs):
    """`throw=True`: one failing pair fails the batch; `throw=False`: a status per pair."""
    (x, xp), (ox, oxp) = pairs
    X, XP = jnp.stack([jnp.asarray(x), jnp.asarray(ox)]), jnp.stack([jnp.asarray(xp), jnp.asarray(oxp)])
    with pytest.raises(Exception, match="status is not OK"):
        jax.block_until_ready(jax.vmap(lambda a, b: _run(a, b, throw=True)[0])(X, XP))
    H, _, info = jax.vmap(lambda a, b: _run(a, b, throw=False, return_info=True))(X, XP)
    assert np.asarray(info.status).tolist() == [hh.Status.OK, hh.Status.NO_CONSENSUS]
    assert np.all(np.isfinite(np.asarray(H[0]))) and np.all(np.isnan(np.asarray(H[1])))


def test_throw_false_returns_the_status_eagerly(pairs):
    (x, xp), (ox, oxp) = pairs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        H, inl, info = _run(ox, oxp, throw=False, return_info=True)
        assert int(info.status) == hh.Status.NO_CONSENSUS
        assert np.all(np.isnan(np.asarray(H))) and not np.any(np.asarray(inl))
        H, inl = _run(ox, oxp, throw=False)  # no status to return: NaN, no raise
        assert np.all(np.isnan(np.asarray(H)))
        bad = x.copy()
        bad[3, 1] = np.nan
        _, _, info = _run(bad, xp, throw=False, return_info=True)
        assert int(info.status) == hh.Status.NONFINITE_INPUT


def test_default_unchanged_and_throw_true_eager(pairs):
    """The default: no consensus raises without `return_info` and is a status with it; a NaN
    point raises. `throw=True`: raises for no consensus with `return_info` too, and for MAX_STEPS
    (a bound of 16 hypotheses at 25 % outliers), which the default returns with H."""
    (x, xp), (ox, oxp) = pairs
    with pytest.raises(ValueError, match="no consensus"):
        _run(ox, oxp)
    _, _, info = _run(ox, oxp, return_info=True)
    assert int(info.status) == hh.Status.NO_CONSENSUS
    bad = x.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN or Inf"):
        _run(bad, xp)
    with pytest.raises(ValueError, match="no consensus.*throw=False"):
        _run(ox, oxp, throw=True, return_info=True)
    H, _, info = _run(x, xp, return_info=True, max_hypotheses=16)
    assert int(info.status) == hh.Status.MAX_STEPS and np.all(np.isfinite(np.asarray(H)))
    with pytest.raises(RuntimeError, match="MAX_STEPS"):
        _run(x, xp, return_info=True, max_hypotheses=16, throw=True)
    with pytest.raises(TypeError, match="throw"):
        _run(x, xp, throw="yes")
