"""Tests of the synthetic scene generator and the noise model (hetero_h/synthetic.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h
from hetero_h.geometry import transfer
from hetero_h.synthetic import Scene, SceneConfig, add_noise, noise_covariance, random_scene

PRESETS = {
    "szpak": SceneConfig.szpak(),
    "single_plane": SceneConfig.single_plane(),
    "small_patch": SceneConfig.small_patch(),
    "near_collinear": SceneConfig.near_collinear(),
    "strong_perspective": SceneConfig.strong_perspective(),
}

_BATCH = {}
_BATCH_SIZE = 128  # one compiled vmap per preset (compilation dominates the run time)


def batch_keys():
    return jax.random.split(jax.random.PRNGKey(1), _BATCH_SIZE)


def batch(name):
    """A cached vmapped batch of `_BATCH_SIZE` scenes of a preset."""
    if name not in _BATCH:
        cfg = PRESETS[name]
        _BATCH[name] = jax.jit(jax.vmap(lambda key: random_scene(key, cfg)))(batch_keys())
    return _BATCH[name]


def unbatch(scenes, i):
    return jax.tree_util.tree_map(lambda a: a[i], scenes)


def rotation_angle_deg(R):
    c = (np.trace(np.asarray(R), axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


# ------------------------------------------------------------------------------ generator


def test_deterministic_for_a_key():
    cfg = SceneConfig.szpak()
    a = random_scene(jax.random.PRNGKey(3), cfg)
    b = random_scene(jax.random.PRNGKey(3), cfg)
    c = random_scene(jax.random.PRNGKey(4), cfg)
    for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    assert not np.allclose(np.asarray(a.x), np.asarray(c.x))
    assert isinstance(a, Scene)
    assert a.x.dtype == jnp.float64  # the default float (conftest enables x64)


def test_vmap_and_jit_equal_python_loop():
    cfg = PRESETS["szpak"]
    keys = batch_keys()
    batched = batch("szpak")
    jitted = jax.jit(random_scene, static_argnums=1)
    for i in range(3):
        loop = random_scene(keys[i], cfg)
        jit_i = jitted(keys[i], cfg)
        for lb, ll, lj in zip(
            jax.tree_util.tree_leaves(unbatch(batched, i)),
            jax.tree_util.tree_leaves(loop),
            jax.tree_util.tree_leaves(jit_i),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(lb), np.asarray(ll), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(np.asarray(lj), np.asarray(ll), rtol=1e-12, atol=1e-12)


def test_config_is_hashable_and_validated():
    cfg = SceneConfig.szpak()
    assert hash(cfg) == hash(SceneConfig.szpak())
    assert cfg.replace(n_planes=3).n_planes == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.n_planes = 2
    with pytest.raises(ValueError, match="focal_range must be a finite range"):
        SceneConfig(focal_range=(300.0, 200.0))
    with pytest.raises(ValueError, match="n_planes must be a positive int"):
        SceneConfig(n_planes=0)
    with pytest.raises(ValueError, match="exceeds the image size"):
        SceneConfig(region_size_range=(80.0, 600.0))
    with pytest.raises(TypeError, match="cfg must be a SceneConfig"):
        random_scene(jax.random.PRNGKey(0), {"n_planes": 4})


@pytest.mark.parametrize("name", list(PRESETS))
def test_shapes_and_exact_homographies(name):
    cfg = PRESETS[name]
    s = batch(name)
    m, n = cfg.n_planes, cfg.points_per_plane
    B = _BATCH_SIZE
    assert s.x.shape == (B, m, n, 2) and s.xp.shape == (B, m, n, 2)
    assert s.Hs.shape == (B, m, 3, 3) and s.Hs_canonical.shape == (B, m, 3, 3)
    assert s.normals.shape == (B, m, 3) and s.distances.shape == (B, m)
    Hs = np.asarray(s.Hs)
    np.testing.assert_allclose(np.linalg.norm(Hs, axis=(-2, -1)), 1.0, atol=1e-14)
    assert np.all(np.linalg.det(Hs) > 0)
    x, xp = np.asarray(s.x), np.asarray(s.xp)
    xh = np.concatenate([x, np.ones(x.shape[:-1] + (1,))], axis=-1)
    for H in (Hs, np.asarray(s.Hs_canonical)):
        y = np.einsum("bmij,bmnj->bmni", H, xh)
        np.testing.assert_allclose(y[..., :2] / y[..., 2:], xp, rtol=0, atol=1e-10)
    # hetero_h.transfer agrees; Hs is the representative of the canonical form
    sc = unbatch(s, 3)
    for i in range(m):
        np.testing.assert_allclose(np.asarray(transfer(sc.Hs[i], sc.x[i])), np.asarray(sc.xp[i]), atol=1e-10)
    rep = jax.vmap(jax.vmap(hetero_h.representative))(s.Hs_canonical)
    np.testing.assert_allclose(np.asarray(rep), Hs, rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", list(PRESETS))
def test_canonical_form_eq2(name):
    """Hs_canonical = K'(R − t vᵀ)K⁻¹ with vᵀX + 1 = 0 on the plane."""
    s = unbatch(batch(name), 5)
    K, Kp, R, t = (np.asarray(a) for a in (s.K, s.Kp, s.R, s.t))
    v = np.asarray(s.plane_vectors)
    for i in range(s.n_planes):
        np.testing.assert_allclose(
            np.asarray(s.Hs_canonical[i]), Kp @ (R - np.outer(t, v[i])) @ np.linalg.inv(K), rtol=1e-12, atol=1e-12
        )
        # the back-projected points satisfy vᵀX + 1 = 0
        r = np.linalg.inv(K) @ np.c_[np.asarray(s.x[i]), np.ones(s.x.shape[1])].T
        X = r * (-1.0 / (v[i] @ r))
        np.testing.assert_allclose(v[i] @ X + 1, 0.0, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) > 0


@pytest.mark.parametrize("name", list(PRESETS))
def test_all_points_visible_in_both_images(name):
    cfg = PRESETS[name]
    s = batch(name)
    assert bool(np.all(np.asarray(s.visible)))
    (x0, x1), (y0, y1) = cfg.image_bounds
    for pts in (np.asarray(s.x), np.asarray(s.xp)):
        assert np.all((pts[..., 0] >= x0) & (pts[..., 0] <= x1))
        assert np.all((pts[..., 1] >= y0) & (pts[..., 1] <= y1))
    # positive depth in both cameras (points in front, not behind)
    K, Kp, R, t = (np.asarray(a) for a in (s.K, s.Kp, s.R, s.t))
    nrm, d = np.asarray(s.normals), np.asarray(s.distances)
    xh = np.concatenate([np.asarray(s.x), np.ones(s.x.shape[:-1] + (1,))], axis=-1)
    r = np.einsum("bij,bmnj->bmni", np.linalg.inv(K), xh)
    X = d[:, :, None, None] * r / np.einsum("bmi,bmni->bmn", nrm, r)[..., None]
    assert np.all(X[..., 2] > 0)
    X2 = np.einsum("bij,bmnj->bmni", R, X) + t[:, None, None, :]
    assert np.all(X2[..., 2] > 0)
    # camera 2's centre is on camera 1's side of every plane
    C = np.asarray(s.camera_center)
    assert np.all(np.einsum("bmi,bi->bm", nrm, C) < d)


def test_szpak_protocol_ranges():
    cfg = SceneConfig.szpak()
    assert cfg.n_planes == 4 and cfg.points_per_plane == 50 and cfg.image_size == (500.0, 500.0)
    s = batch("szpak")
    K, Kp = np.asarray(s.K), np.asarray(s.Kp)
    for k in (K, Kp):
        f = k[:, 0, 0]
        assert np.all((f >= 250) & (f <= 350)) and np.ptp(f) > 80  # spans the range
        np.testing.assert_array_equal(k[:, 1, 1], f)
        np.testing.assert_array_equal(k[:, :2, 2], 0.0)  # centred on the principal point
        np.testing.assert_array_equal(k[:, 0, 1], 0.0)
    ang = rotation_angle_deg(s.R)
    assert ang.max() <= 10.0 + 1e-9 and ang.max() > 9.0
    d = np.asarray(s.distances)
    assert np.all((d >= 650) & (d <= 1300)) and d.min() < 700 and d.max() > 1250
    w = np.asarray(s.region_sizes)
    assert np.all((w >= 80) & (w <= 240)) and w.min() < 90 and w.max() > 230
    # the points really fill a square of that width
    x = np.asarray(s.x)
    extent = x.max(axis=2) - x.min(axis=2)  # (B, m, 2)
    assert np.all(extent <= w[..., None] + 1e-9)
    assert np.all(extent >= 0.7 * w[..., None])
    assert np.all(np.abs(x) <= 250) and np.all(np.abs(np.asarray(s.xp)) <= 250)
    tilt = np.degrees(np.arccos(np.asarray(s.normals)[..., 2]))
    assert np.all(tilt <= 40 + 1e-9)
    b = np.linalg.norm(np.asarray(s.t), axis=-1)
    assert np.all((b >= 150 - 1e-9) & (b <= 350 + 1e-9))


def test_hard_case_presets():
    s = batch("small_patch")
    x = np.asarray(s.x)
    assert x.shape[-2] == 30
    assert np.all(x.max(axis=2) - x.min(axis=2) <= 80 + 1e-9)

    spread = PRESETS["near_collinear"].line_spread
    s = batch("near_collinear")
    for b in range(8):
        sc = unbatch(s, b)
        x = np.asarray(sc.x[0])
        a = float(sc.region_angles[0])
        normal = np.array([-np.sin(a), np.cos(a)])
        along = np.array([np.cos(a), np.sin(a)])
        rel = x - np.asarray(sc.region_centers[0])
        assert np.all(np.abs(rel @ normal) <= spread + 1e-9)  # within ±spread of the line
        assert np.ptp(rel @ along) > 0.6 * 400 and np.all(np.abs(rel @ along) <= 200 + 1e-9)

    # strong perspective: far larger projective terms than the single-plane preset
    def persp(s):
        Hc = np.asarray(s.Hs_canonical)
        return np.median(np.abs(Hc[..., 2, :2] / Hc[..., 2:3, 2]) * 640)

    sp, ss = batch("strong_perspective"), batch("single_plane")
    assert persp(sp) > 3 * persp(ss)
    assert np.median(rotation_angle_deg(sp.R)) > 20


@pytest.mark.parametrize("name", list(PRESETS))
def test_normalized_dlt_recovers_Hs(name):
    s = batch(name)
    for b in range(2 if PRESETS[name].n_planes > 1 else 4):
        sc = unbatch(s, b)
        for i in range(sc.n_planes):
            H = hetero_h.normalized_dlt(*sc.plane(i))
            np.testing.assert_allclose(np.asarray(H), np.asarray(sc.Hs[i]), rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------ rank


def _six_plane_scenes():
    cfg = SceneConfig.szpak(n_planes=6)
    return [random_scene(jax.random.PRNGKey(100 + seed), cfg) for seed in range(5)]


def test_canonical_matrix_has_rank_4():
    scenes = [unbatch(batch("szpak"), b) for b in range(5)] + _six_plane_scenes()
    for s in scenes:
        for canonical in (True, False):
            M = np.asarray(s.homography_matrix(canonical=canonical))
            assert M.shape == (9, s.n_planes)
            sv = np.linalg.svd(M, compute_uv=False)
            rel = sv / sv[0]
            assert rel[3] > 1e-6, rel
            assert np.all(rel[4:] < 1e-12), rel


def test_three_planes_lie_in_the_rank4_subspace():
    for s in _six_plane_scenes():
        K, Kp, R, t = (np.asarray(a) for a in (s.K, s.Kp, s.R, s.t))
        Ki = np.linalg.inv(K)
        M = np.asarray(s.homography_matrix(canonical=True))[:, :3]  # a three-plane scene
        sv = np.linalg.svd(M, compute_uv=False)
        assert sv[2] / sv[0] > 1e-6  # rank 3
        basis = [Kp @ R @ Ki] + [Kp @ np.outer(t, e) @ Ki for e in np.eye(3)]
        B = np.stack([b.reshape(9) for b in basis], axis=1)  # (9, 4)
        assert np.linalg.matrix_rank(B) == 4
        coef, *_ = np.linalg.lstsq(B, M, rcond=None)
        np.testing.assert_allclose(B @ coef, M, rtol=0, atol=1e-12 * np.abs(M).max())
        # the coefficients are (1, −v_i) per plane: H_i = K'RK⁻¹ − Σ_k v_ik K' t e_kᵀ K⁻¹
        v = np.asarray(s.plane_vectors)[:3]
        np.testing.assert_allclose(coef, np.vstack([np.ones(3), -v.T]), rtol=1e-8, atol=1e-12)


# ------------------------------------------------------------------------------ noise


def _sample_cov_check(C_true, draws):
    """Sample covariance of `draws` (N, 4) against `C_true` (4, 4), tolerance 5 standard errors:
    Var(S_ij) = (C_ii C_jj + C_ij²) / N for Gaussian data (known zero mean)."""
    N = draws.shape[0]
    S = draws.T @ draws / N
    se = np.sqrt((np.outer(np.diag(C_true), np.diag(C_true)) + C_true**2) / N)
    assert np.all(np.abs(S - C_true) <= 5 * se + 1e-15), (S, C_true, se)
    np.testing.assert_allclose(draws.mean(axis=0), 0.0, atol=5 * np.sqrt(np.diag(C_true).max() / N))


def _draws(n_draws, x, xp, **kw):
    keys = jax.random.split(jax.random.PRNGKey(42), n_draws)
    xn, xpn = jax.jit(jax.vmap(lambda k: add_noise(k, x, xp, **kw)))(keys)
    e = np.concatenate([np.asarray(xn) - np.asarray(x), np.asarray(xpn) - np.asarray(xp)], axis=-1)
    return e  # (N, n, 4)


def _points(n=5):
    x, xp = unbatch(batch("szpak"), 0).plane(0)
    return x[:n], xp[:n]


def test_noise_sigma_and_sigmas_covariance():
    x, xp = _points()
    N = 20000
    e = _draws(N, x, xp, sigma=0.7)
    for p in range(x.shape[0]):
        _sample_cov_check(0.49 * np.eye(4), e[:, p])
    # different points are independent: the joint covariance of (x_0, x'_1) is still 0.49 I
    _sample_cov_check(0.49 * np.eye(4), np.concatenate([e[:, 0, :2], e[:, 1, 2:]], axis=1))
    e = _draws(N, x, xp, sigmas=(0.5, 2.0))
    C = np.diag([0.25, 0.25, 4.0, 4.0])
    for p in range(x.shape[0]):
        _sample_cov_check(C, e[:, p])


def _random_psd(key, n, rank=4):
    A = np.asarray(jax.random.normal(key, (n, 4, rank)))
    return np.einsum("nik,njk->nij", A, A) + (1e-3 * np.eye(4) if rank == 4 else 0.0)


def test_noise_point_cov_covariance():
    x, xp = _points()
    n = x.shape[0]
    C = _random_psd(jax.random.PRNGKey(5), n)
    C[1] = _random_psd(jax.random.PRNGKey(6), 1, rank=2)[0]  # singular PSD: eigh fallback
    e = _draws(20000, x, xp, point_cov=jnp.asarray(C))
    assert np.all(np.isfinite(e))
    for p in range(n):
        _sample_cov_check(C[p], e[:, p])
    np.testing.assert_array_equal(np.asarray(noise_covariance(n, point_cov=C)), C)


def test_noise_modes_share_draws():
    x, xp = _points()
    n = x.shape[0]
    key = jax.random.PRNGKey(9)
    a = add_noise(key, x, xp, sigma=0.3)
    b = add_noise(key, x, xp, point_cov=noise_covariance(n, sigma=0.3))
    c = add_noise(key, x, xp, sigmas=(0.3, 0.3))
    for u, v, w in zip(a, b, c, strict=True):
        np.testing.assert_allclose(np.asarray(u), np.asarray(v), atol=1e-12)
        np.testing.assert_allclose(np.asarray(u), np.asarray(w), atol=1e-12)
    d = add_noise(key, x, xp, sigmas=jnp.array([0.1, 0.4]))
    np.testing.assert_allclose(np.asarray(d[0] - x) * 4, np.asarray(add_noise(key, x, xp, sigma=0.4)[0] - x), atol=1e-12)
    # traced σ under vmap
    out = jax.vmap(lambda s: add_noise(key, x, xp, sigma=s)[0])(jnp.array([0.1, 0.2]))
    np.testing.assert_allclose(np.asarray(out[1] - x), 2 * np.asarray(out[0] - x), atol=1e-12)


def test_noise_covariance_values():
    C = np.asarray(noise_covariance(3, sigma=2.0))
    np.testing.assert_array_equal(C, np.broadcast_to(4 * np.eye(4), (3, 4, 4)))
    C = np.asarray(noise_covariance(3, sigmas=(1.0, 3.0)))
    np.testing.assert_array_equal(C[2], np.diag([1.0, 1.0, 9.0, 9.0]))
    P = np.asarray(noise_covariance(3, sigmas=(1.0, 3.0), dense=True))
    assert P.shape == (12, 12)
    np.testing.assert_array_equal(P, np.kron(np.eye(3), np.diag([1.0, 1.0, 9.0, 9.0])))
    Cp = _random_psd(jax.random.PRNGKey(1), 2)
    P = np.asarray(noise_covariance(2, point_cov=Cp, dense=True))
    np.testing.assert_array_equal(P[:4, :4], Cp[0])
    np.testing.assert_array_equal(P[4:, 4:], Cp[1])
    np.testing.assert_array_equal(P[:4, 4:], 0.0)


def test_scene_noisy():
    s = random_scene(jax.random.PRNGKey(1), SceneConfig.szpak())
    sigma = 2.0  # not 1, so that a variance taken for a standard deviation shows
    xn, xpn = s.noisy(jax.random.PRNGKey(2), sigma=sigma)
    assert xn.shape == s.x.shape and xpn.shape == s.xp.shape
    e = np.concatenate([np.asarray(xn - s.x), np.asarray(xpn - s.xp)], axis=-1).reshape(-1, 4)
    # (4 planes · 50 points, 4 coordinates) zero-mean draws: each coordinate's mean and
    # variance, and the correlation between planes and coordinates, to k = 4 standard errors
    N = e.shape[0]
    assert np.all(np.abs(e.mean(0)) < 4 * sigma / np.sqrt(N))
    e2 = e**2
    assert np.all(np.abs(e2.mean(0) - sigma**2) < 4 * e2.std(0) / np.sqrt(N))
    corr = np.corrcoef(e.T)  # off-diagonal: sd 1/sqrt(N)
    assert np.all(np.abs(corr - np.eye(4)) < 4 / np.sqrt(N))
    ep = np.asarray(xn - s.x)  # planes independent: plane k vs plane k + 1, same point
    r = np.corrcoef(ep[:-1].reshape(-1), ep[1:].reshape(-1))[0, 1]
    assert abs(r) < 4 / np.sqrt(ep[1:].size)
    C = np.broadcast_to(sigma**2 * np.eye(4), (4, 50, 4, 4))
    xn2, _ = s.noisy(jax.random.PRNGKey(2), point_cov=C)
    np.testing.assert_allclose(np.asarray(xn2), np.asarray(xn), atol=1e-12)


def test_bad_noise_arguments():
    x, xp = _points()
    key = jax.random.PRNGKey(0)
    with pytest.raises(ValueError, match="exactly one of sigma.*got none"):
        add_noise(key, x, xp)
    with pytest.raises(ValueError, match="exactly one of sigma.*got sigma and sigmas"):
        add_noise(key, x, xp, sigma=1.0, sigmas=(1.0, 2.0))
    with pytest.raises(ValueError, match="got sigma and point_cov"):
        noise_covariance(5, sigma=1.0, point_cov=np.eye(4)[None].repeat(5, 0))
    with pytest.raises(ValueError, match=r"sigma must be finite and > 0"):
        add_noise(key, x, xp, sigma=-1.0)
    with pytest.raises(ValueError, match=r"sigma must be finite and > 0"):
        add_noise(key, x, xp, sigma=0.0)
    with pytest.raises(TypeError, match="sigma must be a real number"):
        add_noise(key, x, xp, sigma="1")
    with pytest.raises(ValueError, match=r"sigmas must hold two noise levels"):
        add_noise(key, x, xp, sigmas=(1.0,))
    with pytest.raises(ValueError, match=r"sigmas\[1\] must be finite and > 0"):
        add_noise(key, x, xp, sigmas=(1.0, np.nan))
    with pytest.raises(ValueError, match=r"sigmas must have shape \(2,\)"):
        add_noise(key, x, xp, sigmas=jnp.ones(3))
    with pytest.raises(ValueError, match=r"point_cov must have shape \(5, 4, 4\)"):
        add_noise(key, x, xp, point_cov=np.eye(4))
    bad = np.broadcast_to(np.eye(4), (5, 4, 4)).copy()
    bad[2, 0, 0] = -1.0
    with pytest.raises(ValueError, match="point_cov must be positive semi-definite"):
        add_noise(key, x, xp, point_cov=bad)
    bad = np.broadcast_to(np.eye(4), (5, 4, 4)).copy()
    bad[0, 0, 1] = 0.5
    with pytest.raises(ValueError, match="point_cov must be symmetric"):
        add_noise(key, x, xp, point_cov=bad)
    with pytest.raises(ValueError, match=r"x must have shape \(n, 2\)"):
        add_noise(key, x[None], xp, sigma=1.0)
    with pytest.raises(ValueError, match="same number of points"):
        add_noise(key, x, xp[:3], sigma=1.0)
    with pytest.raises(TypeError, match="floating-point dtype"):
        add_noise(key, np.ones((5, 2), int), xp, sigma=1.0)
    with pytest.raises(ValueError, match="n must be a positive int"):
        noise_covariance(0, sigma=1.0)
