"""The rank tests against the noise level (issue 25 item 5) and the vmap forms of the rank-4 /
WLRA factorisations (issue 25 item 8).

Rank test (`hetero_h._rank_test`): `translation_direction(..., noise_cov=C)` and
`subspace_svd(..., noise_cov=C)` flag `DEGENERATE` unless the weighted distance χ²_r of the
homography matrix to rank r (2, resp. 3) exceeds the χ² quantile at `RANK_TEST_LEVEL` for
`(9 − r)(m − r)` degrees of freedom. Measured (SPEC §5 scenes, `SceneConfig.szpak`, 30 points
per plane, 40 scenes per cell, the joint frame as `joint_homographies` builds it): exactly
parallel planes at σ = 0.01–2 px, m = 3, 4, 6: mean χ²₂/dof 0.93–1.00 (1.9 at m = 4, σ = 2:
first order breaks there), all flagged.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hetero_h import Status, joint_homographies, rank4, wlra
from hetero_h import synthetic as syn
from hetero_h._joint_frame import _noise_factors, _prepare
from hetero_h._rank_test import rank_chi2, rank_dof, rank_threshold
from hetero_h.normalization import representative


@jax.jit
def _joint_frame_inputs(x, xp, sigma):
    mask = jnp.ones(x.shape[:2], bool)
    noise = _noise_factors(x.shape[0], x.shape[1], x.dtype, sigma, None, None, mask)
    prep = _prepare(x, xp, mask, noise.L)
    return prep.ht.reshape(-1, 3, 3), jnp.einsum("mik,mjk->mij", prep.Gt, prep.Gt)


def _inputs(seed, m, sigma, tilt=(0.0, 40.0), noisy=True):
    cfg = syn.SceneConfig.szpak(n_planes=m, points_per_plane=30).replace(tilt_range_deg=tilt)
    sc = syn.random_scene(jax.random.PRNGKey(seed), cfg)
    x, xp = sc.noisy(jax.random.PRNGKey(seed + 1000), sigma=sigma) if noisy else (sc.x, sc.xp)
    return _joint_frame_inputs(x, xp, jnp.asarray(sigma))


def _chi2(Hs, C, r):
    return rank_chi2(jax.vmap(representative)(Hs).reshape(-1, 9), C, r)


@pytest.mark.parametrize("noisy", [True, False])
def test_parallel_planes_flagged_at_noise_level(noisy):
    Hs, C = _inputs(3, 4, 0.01, tilt=(0.0, 0.0), noisy=noisy)
    with pytest.raises(ValueError, match=r"rank\(M\) < 3"):
        rank4.translation_direction(Hs, noise_cov=C)
    with pytest.raises(ValueError, match="rank < 4"):
        rank4.subspace_svd(Hs, noise_cov=C)
    _, ti = jax.jit(lambda H, c: rank4.translation_direction(H, noise_cov=c, return_info=True))(Hs, C)
    _, ri = jax.jit(lambda H, c: rank4.subspace_svd(H, noise_cov=c, return_info=True))(Hs, C)
    assert int(ti.status) == Status.DEGENERATE and int(ri.status) == Status.DEGENERATE
    if noisy:  # the statistic is a χ² value of its degrees of freedom, not a rounding residue
        assert 0.5 < float(ti.rank_chi2) < rank_threshold(4, 2)
    else:
        assert float(ti.rank_chi2) < 1e-6


def test_good_scenes_not_flagged_at_low_noise():
    for seed in range(5):
        Hs, C = _inputs(10 + seed, 4, 0.01)
        _, ti = rank4.translation_direction(Hs, noise_cov=C, return_info=True)
        assert int(ti.status) == Status.OK
        assert float(ti.rank_chi2) > 100 * rank_threshold(4, 2)


@pytest.mark.parametrize("m", [3, 6])
def test_rank_statistic_is_calibrated_on_parallel_planes(m):
    """E χ²₂ = 7(m − 2) at exactly parallel planes (first order): the mean of 200 draws lies
    within 4 standard errors (√(2 dof / 200)) of it. Catches a wrong dof (8(m − 2): 8 or 32)
    and a wrong weighting (C ÷ 2: mean 2 dof)."""
    cfg = syn.SceneConfig.szpak(n_planes=m, points_per_plane=30).replace(tilt_range_deg=(0.0, 0.0))
    sc = syn.random_scene(jax.random.PRNGKey(100 + m), cfg)
    sigma = 0.05

    def one(key):
        k1, k2 = jax.random.split(key)
        x = sc.x + sigma * jax.random.normal(k1, sc.x.shape, sc.x.dtype)
        xp = sc.xp + sigma * jax.random.normal(k2, sc.xp.shape, sc.xp.dtype)
        Hs, C = _joint_frame_inputs(x, xp, jnp.asarray(sigma))
        return _chi2(Hs, C, 2)

    # one draw at a time (`lax.map`): the one-instance program compiles several times faster than
    # the vmapped one, and 200 draws run in well under a second either way
    chi2, status = jax.jit(lambda k: jax.lax.map(one, k))(jax.random.split(jax.random.PRNGKey(7), 200))
    assert np.all(np.asarray(status) == Status.OK)
    dof = rank_dof(m, 2)
    assert dof == 7 * (m - 2)
    assert abs(float(jnp.mean(chi2)) - dof) <= 4 * np.sqrt(2 * dof / 200)


def test_rank_statistic_equals_generic_wlra():
    """The left-kernel LM fit equals the generic Grassmann WLRA (`wlra.weighted_low_rank` on the
    dense block-diagonal covariance, the right kernel) where the latter converges."""
    Hs, C = _inputs(5, 3, 0.2, tilt=(0.0, 0.0))
    h = jax.vmap(representative)(Hs).reshape(-1, 9)
    Cf = jnp.einsum("ikl,ij->kilj", C, jnp.eye(3)).reshape(27, 27)
    ref = wlra.weighted_low_rank(h.T, wlra.DenseCovariance(Cf, (9, 3)), 2)
    chi2, status = rank_chi2(h, C, 2)
    assert int(ref.status) == Status.OK and int(status) == Status.OK
    np.testing.assert_allclose(float(chi2), float(ref.cost), rtol=1e-6)


def test_rank_test_invariant_to_scale_and_order():
    Hs, C = _inputs(21, 4, 0.5)
    _, a = jax.jit(lambda H, c: rank4.translation_direction(H, noise_cov=c, return_info=True))(Hs, C)
    _, b = jax.jit(lambda H, c: rank4.subspace_svd(H, noise_cov=c, return_info=True))(Hs, C)
    perm = np.array([2, 0, 3, 1])
    Hs2 = Hs[perm] * jnp.array([-3.0, 0.5, 2.0, -1.0])[:, None, None]
    _, a2 = jax.jit(lambda H, c: rank4.translation_direction(H, noise_cov=c, return_info=True))(Hs2, C[perm])
    _, b2 = jax.jit(lambda H, c: rank4.subspace_svd(H, noise_cov=c, return_info=True))(Hs2, C[perm])
    np.testing.assert_allclose(a2.rank_chi2, a.rank_chi2, rtol=1e-6)
    np.testing.assert_allclose(a2.singular_values, a.singular_values, rtol=1e-9)
    np.testing.assert_allclose(b2.rank_chi2, b.rank_chi2, rtol=1e-6)


def test_joint_translation_routes_refuse_parallel_planes_within_noise():
    """Issue 25 item 5: exactly parallel planes at σ = 0.01 px gave status OK and 2.07 px RMS
    on the "translation" route; now DEGENERATE under `jit` (NaN) and a ValueError eagerly,
    on both routes through t; the same call on a good scene stays OK."""
    cfg = syn.SceneConfig.szpak(n_planes=4, points_per_plane=30)
    for tilt, expect in (((0.0, 0.0), Status.DEGENERATE), ((0.0, 40.0), Status.OK)):
        sc = syn.random_scene(jax.random.PRNGKey(3), cfg.replace(tilt_range_deg=tilt))
        x, xp = sc.noisy(jax.random.PRNGKey(4), sigma=0.01)
        mask = jnp.ones(x.shape[:2], bool)
        for method in ("translation", "wlra"):
            Hs, info = jax.jit(lambda a, b, k, mt=method: joint_homographies(
                (a, b, k), method=mt, sigma=0.01, return_info=True))(x, xp, mask)
            if expect == Status.DEGENERATE or method == "translation":
                assert int(info.status) == expect, (method, tilt)
                assert bool(np.all(np.isnan(Hs))) == (expect == Status.DEGENERATE)
            else:  # the rank test passes; the report's WLRA solver may stop at its step bound here
                assert int(info.status) in (Status.OK, Status.MAX_STEPS)
        if expect == Status.DEGENERATE:
            with pytest.raises(ValueError, match="within the noise"):
                joint_homographies((x, xp, mask), method="translation", sigma=0.01)


def test_vmap_equals_loop():
    """The written-out batched forms (`hetero_h._linalg_extra`) agree with the per-instance
    LAPACK calls."""
    ins = [_inputs(30 + k, 4, 0.3) for k in range(3)]
    Hs = jnp.stack([h for h, _ in ins])
    C = jnp.stack([c for _, c in ins])
    f = jax.jit(lambda H, c: rank4.translation_direction(H, noise_cov=c, return_info=True))
    g = jax.jit(lambda H, c: rank4.subspace_svd(H, noise_cov=c, return_info=True))
    tb, ib = jax.vmap(f)(Hs, C)
    Ub, jb = jax.vmap(g)(Hs, C)
    for k in range(3):
        t, i = f(Hs[k], C[k])
        U, j = g(Hs[k], C[k])
        np.testing.assert_allclose(tb[k], t, atol=1e-10)
        np.testing.assert_allclose(ib.rank_chi2[k], i.rank_chi2, rtol=1e-8)
        np.testing.assert_allclose(Ub[k] @ Ub[k].T, U @ U.T, atol=1e-10)
        # χ²₃ has local minima (one σ = 0.3 scene: 121.3 or 179.6 from two rounding paths, both
        # far above the threshold 29); the decision is what must agree
        assert int(jb.status[k]) == int(j.status)
    cov = rank4.pair_matrix_covariance(Hs[0], C[0])
    L = cov.plane_factors()
    Lb = jax.vmap(lambda c: rank4.pair_matrix_covariance(Hs[0], c).plane_factors())(C[:1])[0]
    np.testing.assert_allclose(Lb @ jnp.swapaxes(Lb, 1, 2), L @ jnp.swapaxes(L, 1, 2), atol=1e-12 * float(jnp.max(C[0])))
    rng = np.random.default_rng(0)
    Ms = rng.normal(size=(2, 4, 3))
    W = rng.normal(size=(2, 12, 12))
    Cs = W @ np.swapaxes(W, 1, 2)
    rb = jax.vmap(lambda M, c: wlra.weighted_low_rank(M, c, 1))(Ms, Cs)
    for k in range(2):
        r = wlra.weighted_low_rank(Ms[k], Cs[k], 1)
        np.testing.assert_allclose(rb.X[k], r.X, atol=1e-8)
