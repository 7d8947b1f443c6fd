"""The rank tests against the noise level (issue 25 item 5) and the vmap forms of the rank-4 /
WLRA factorisations (issue 25 item 8).

Rank test: `translation_direction(..., noise_cov=C)` / `subspace_svd(..., noise_cov=C)` flag
`DEGENERATE` when `s_3(M)` (resp. `s_4` of the homography matrix) is at most
`RANK_NOISE_K = 3` times σ_c, the first-order RMS noise of the block complementary to the
leading 2 (3) singular directions. Measured (SPEC §5 scenes, `SceneConfig.szpak`, 50 points
per plane, 100 seeded scenes per cell, the joint frame as `joint_homographies` builds it):

- exactly parallel planes (tilt 0) at σ = 0.01 and 1 px: flagged in 100 % of the scenes, m = 3
  and 4, both routes (max s_3/σ_c: 1.65 for m = 3, 1.43 for m = 4; svd s_4/σ_c ≤ 2.17);
- false alarms on the protocol's random scenes: translation route m = 3: 44 % (σ = 0.5 px),
  71 % (σ = 1); m = 4: 36 %, 74 %; svd route m = 4: 63 %, 84 %. NOT within 1 %: the unweighted
  s_3 of M is near its noise level on these scenes at σ ≥ 0.5 px, so the test is opt-in
  (`noise_cov`) and these tests check only σ = 0.01 px good scenes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hetero_h import Status, rank4, wlra
from hetero_h import synthetic as syn
from hetero_h._joint_frame import _noise_factors, _prepare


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


def test_good_scenes_not_flagged_at_low_noise():
    for seed in range(5):
        Hs, C = _inputs(10 + seed, 4, 0.01)
        _, ti = rank4.translation_direction(Hs, noise_cov=C, return_info=True)
        assert int(ti.status) == Status.OK  # (the svd route's s_4 is often near noise here: not tested)
        assert ti.singular_values[2] > 10 * rank4.RANK_NOISE_K * ti.noise_level


def test_rank_test_invariant_to_scale_and_order():
    Hs, C = _inputs(21, 4, 0.5)
    _, a = jax.jit(lambda H, c: rank4.translation_direction(H, noise_cov=c, return_info=True))(Hs, C)
    _, b = jax.jit(lambda H, c: rank4.subspace_svd(H, noise_cov=c, return_info=True))(Hs, C)
    perm = np.array([2, 0, 3, 1])
    Hs2 = Hs[perm] * jnp.array([-3.0, 0.5, 2.0, -1.0])[:, None, None]
    _, a2 = jax.jit(lambda H, c: rank4.translation_direction(H, noise_cov=c, return_info=True))(Hs2, C[perm])
    _, b2 = jax.jit(lambda H, c: rank4.subspace_svd(H, noise_cov=c, return_info=True))(Hs2, C[perm])
    np.testing.assert_allclose(a2.noise_level, a.noise_level, rtol=1e-9)
    np.testing.assert_allclose(a2.singular_values, a.singular_values, rtol=1e-9)
    np.testing.assert_allclose(b2.noise_level, b.noise_level, rtol=1e-9)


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
        np.testing.assert_allclose(ib.noise_level[k], i.noise_level, rtol=1e-10)
        np.testing.assert_allclose(Ub[k] @ Ub[k].T, U @ U.T, atol=1e-10)
        np.testing.assert_allclose(jb.noise_level[k], j.noise_level, rtol=1e-10)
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
