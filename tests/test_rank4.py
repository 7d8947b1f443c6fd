"""The rank-4 machinery (report §2–3, App. B, D; SPEC §2, §5): noise-free identities, the
cross-product definition of M, Φ and eq. 43 against jacfwd and dense formulas, the translation
direction (plain, two-plane, weighted), the subspace routes, degenerate inputs."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import hetero_h as hh
from hetero_h import Status, _pair_matrix, rank4, synthetic, wlra

S = 250.0  # a fixed joint scaling of both views (roughly the normalisation of §4.2)


def _angle(a, b):
    """Angle between the lines of `a` and `b` (3,), degrees, from atan2(‖a × b‖, |a·b|): exact to
    rounding at 0, where arccos of the normalised dot product is floored at arccos(1 − eps)
    = 8.5e-7° (the tolerances below are under that floor; one ulp of the dot decided them)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), abs(a @ b)))


@pytest.fixture(scope="module")
def scene():
    return synthetic.random_scene(jax.random.PRNGKey(0), synthetic.SceneConfig.szpak(n_planes=6))


def _epipole(sc):
    return np.asarray(sc.Kp @ sc.t)


def _scaled(Hs):
    """Homographies in the frame x/S of both views: diag(1/S,1/S,1) H diag(S,S,1)."""
    D, Di = np.diag([1 / S, 1 / S, 1.0]), np.diag([S, S, 1.0])
    return jnp.asarray(D @ np.asarray(Hs) @ Di)


# ------------------------------------------------------------------------------ planes input


def test_as_padded_sequence_and_padded_forms_agree():
    rng = np.random.default_rng(0)
    planes = [(rng.normal(size=(n, 2)), rng.normal(size=(n, 2))) for n in (5, 8, 4)]
    x, xp, mask = rank4.as_padded(planes)
    assert x.shape == (3, 8, 2) and mask.dtype == bool
    np.testing.assert_array_equal(mask.sum(1), [5, 8, 4])
    np.testing.assert_array_equal(x[0, :5], planes[0][0])
    assert np.all(np.asarray(x)[~np.asarray(mask)] == 0)
    x2, xp2, mask2 = rank4.as_padded((np.where(mask[..., None], x, np.nan), xp, mask))  # NaN padding
    np.testing.assert_array_equal(x2, x)
    np.testing.assert_array_equal(mask2, mask)


def test_as_padded_errors_name_the_plane_and_route():
    rng = np.random.default_rng(1)
    good = (rng.normal(size=(6, 2)), rng.normal(size=(6, 2)))
    with pytest.raises(ValueError, match=r"planes\[1\] x has 3 points.*route 'svd'"):
        rank4.as_padded([good, (good[0][:3], good[1][:3])], route="svd")
    line = np.stack([np.arange(6.0), 2 * np.arange(6.0)], 1)
    with pytest.raises(ValueError, match=r"planes\[0\] x: all points are collinear"):
        rank4.as_padded([(line, good[1]), good])
    x, xp, mask = rank4.as_padded([good, good])
    mask = np.asarray(mask).copy()
    mask[1, 3:] = False
    with pytest.raises(ValueError, match=r"planes\[1\] has 3 points"):
        rank4.as_padded((x, xp, jnp.asarray(mask)))
    with pytest.raises(ValueError, match="at least 3 are needed"):
        rank4.as_padded([good, good], min_planes=3)
    with pytest.raises(TypeError, match="mask must be boolean"):
        rank4.as_padded((x, xp, jnp.asarray(mask, float)))


# ------------------------------------------------------------------------------ homography matrix


def test_homography_matrix_scale_sign_and_rank(scene):
    rng = np.random.default_rng(2)
    lam = rng.uniform(0.1, 10, size=6) * rng.choice([-1, 1], size=6)
    Hm = rank4.homography_matrix(np.asarray(scene.Hs_canonical) * lam[:, None, None])
    np.testing.assert_allclose(np.linalg.norm(Hm, axis=0), 1, atol=1e-14)
    assert np.all(np.linalg.det(np.asarray(Hm).T.reshape(-1, 3, 3)) > 0)
    # sign consistent with the canonical form (positive λ_i, §2)
    can = np.asarray(scene.Hs_canonical).reshape(6, 9)
    np.testing.assert_allclose(Hm, (can / np.linalg.norm(can, axis=1, keepdims=True)).T, atol=1e-14)
    s = np.linalg.svd(Hm, compute_uv=False)
    assert s[4] < 1e-13 * s[0] and s[3] > 1e-6 * s[0]  # rank 4 (§2)
    U = rank4.subspace_svd(scene.Hs)
    np.testing.assert_allclose(U.T @ U, np.eye(4), atol=1e-13)
    np.testing.assert_allclose(Hm - U @ (U.T @ Hm), 0, atol=1e-13)  # the subspace holds every h_i
    with pytest.raises(ValueError, match="at least 4"):
        rank4.subspace_svd(scene.Hs[:3])


# ------------------------------------------------------------------------------ pair matrix


def _L(l):
    return np.array([l[0] ** 2, l[1] ** 2, l[2] ** 2, l[0] * l[1], l[0] * l[2], l[1] * l[2]])


def test_pair_matrix_is_the_cross_product_identity():
    """Entry by entry: M_ij L(l) = (c_z, −c_y, c_x), c = [H_iᵀl]_× H_jᵀl (SPEC §2), for random l
    (9 > 6 of them determine every entry) and random, inconsistent H; pair order of eq. 8."""
    rng = np.random.default_rng(3)
    Hs = rng.normal(size=(4, 3, 3))
    M = np.asarray(rank4.pair_matrix(Hs))
    h = np.asarray(rank4.homography_matrix(Hs)).T.reshape(4, 3, 3)
    assert M.shape == (18, 6)
    for l in rng.normal(size=(9, 3)):
        for p, (i, j) in enumerate(itertools.combinations(range(4), 2)):
            c = np.cross(h[i].T @ l, h[j].T @ l)
            np.testing.assert_allclose(M[3 * p:3 * p + 3] @ _L(l), [c[2], -c[1], c[0]], atol=1e-14)
    # App. B written out for two entries, 1-based h indices, including the erratum for M^{3,6}
    hi, hj = h[0].reshape(9), h[1].reshape(9)
    e = lambda a, b: hi[a - 1] * hj[b - 1] - hj[a - 1] * hi[b - 1]  # noqa: E731
    np.testing.assert_allclose(M[0, 3], e(1, 5) + e(4, 2), atol=1e-15)
    np.testing.assert_allclose(M[2, 5], e(5, 9) + e(8, 6), atol=1e-15)
    # invariant to the scale and sign of every H (representatives)
    lam = np.array([-2.0, 0.5, 3.0, -0.1])
    np.testing.assert_allclose(rank4.pair_matrix(Hs * lam[:, None, None]), M, atol=1e-14)


@pytest.mark.parametrize("m", [3, 5])
def test_noise_free_M_rank_3_and_exact_translation(scene, m):
    M = np.asarray(rank4.pair_matrix(scene.Hs[:m]))
    s = np.linalg.svd(M, compute_uv=False)
    assert s[3] < 1e-12 * s[0] and s[2] > 1e-8 * s[0]
    e = _epipole(scene)
    t = rank4.translation_direction(scene.Hs[:m])
    assert _angle(t, e) < 1e-9 * 180 / np.pi
    assert np.linalg.norm(t) == pytest.approx(1) and np.asarray(t)[np.argmax(np.abs(t))] > 0
    # any frame: jointly scaled coordinates give the scaled epipole
    assert _angle(rank4.translation_direction(_scaled(scene.Hs[:m])), e * [1 / S, 1 / S, 1]) < 1e-5


def test_two_plane_route_is_exact(scene):
    """m = 2: M is 3×6 of rank 2 even at noise-free data (c ⟂ w), so t comes from the planar
    homology H_2 H_1⁻¹ (docstring); exact, and symmetric in the two planes."""
    s = np.linalg.svd(rank4.pair_matrix(scene.Hs[:2]), compute_uv=False)
    assert s[2] < 1e-12 * s[0]
    for pair in ([0, 1], [3, 2], [1, 5]):
        assert _angle(rank4.translation_direction(scene.Hs[np.array(pair)]), _epipole(scene)) < 1e-7


def test_pair_jacobian_against_jacfwd_and_row_major_vec():
    rng = np.random.default_rng(4)
    Hs = jnp.asarray(rng.normal(size=(4, 3, 3)))
    J = rank4.pair_matrix_jacobian(Hs)
    h = rank4.homography_matrix(Hs).T
    Jd = np.asarray(J.as_matrix())
    ref = jax.jacfwd(lambda h: _pair_matrix.pair_blocks(h)[0].reshape(-1))(h).reshape(Jd.shape[0], -1)
    np.testing.assert_allclose(Jd, ref, atol=1e-14)
    eta = rng.normal(size=36)
    v = rng.normal(size=Jd.shape[0])
    np.testing.assert_allclose(J.mv(eta), Jd @ eta, atol=1e-13)
    np.testing.assert_allclose(J.rmv(v), Jd.T @ v, atol=1e-13)
    # vec(M) is the row-major flatten of the public pair_matrix: for tangents of the
    # representatives (⟂ h_i), Φ η is the JVP of pair_matrix(H).reshape(-1) at H = rep.
    P = np.asarray(h)
    eta = eta.reshape(4, 9) - np.sum(eta.reshape(4, 9) * P, 1, keepdims=True) * P
    _, jvp = jax.jvp(lambda H: rank4.pair_matrix(H).reshape(-1), (h.reshape(4, 3, 3),), (jnp.asarray(eta.reshape(4, 3, 3)),))
    np.testing.assert_allclose(jvp, Jd @ eta.reshape(-1), atol=1e-13)


def test_pair_covariance_dense_formula_operator_and_second_order():
    rng = np.random.default_rng(5)
    m = 3
    Hs = jnp.asarray(rng.normal(size=(m, 3, 3)))
    A = rng.normal(size=(m, 9, 9))
    Cs = A @ A.transpose(0, 2, 1)
    Phi = np.asarray(rank4.pair_matrix_jacobian(Hs).as_matrix())
    dense = Phi @ scipy.linalg.block_diag(*Cs) @ Phi.T  # eq. 43
    cov = rank4.pair_matrix_covariance(Hs, Cs)
    np.testing.assert_allclose(cov.as_matrix(), dense, atol=1e-12 * np.abs(dense).max())
    v = rng.normal(size=dense.shape[0])
    np.testing.assert_allclose(cov.mv(v), dense @ v, atol=1e-12 * np.abs(dense).max() * 10)
    W = np.asarray(cov.factor())
    np.testing.assert_allclose(W @ W.T, dense, atol=1e-12 * np.abs(dense).max())
    # exact second-order term: η_i = L_i z_i, B(η_i, η_j) = Σ_ab z_ia z_jb B(L_i e_a, L_j e_b)
    # with uncorrelated unit products z_ia z_jb, so its covariance is Σ_ab vec B vec Bᵀ.
    cov2 = rank4.pair_matrix_covariance(Hs, Cs, second_order=True)
    L = np.asarray(cov.plane_factors())
    i, j = rank4.pairs(m)
    D = np.zeros_like(dense)
    for p in range(len(i)):
        for a, b in itertools.product(range(9), range(9)):
            u = np.asarray(_pair_matrix.pair_blocks(jnp.stack([L[i[p]][:, a], L[j[p]][:, b]]))[0])[0]
            D[18 * p:18 * p + 18, 18 * p:18 * p + 18] += np.outer(u, u)
    np.testing.assert_allclose(cov2.as_matrix(), dense + D, atol=1e-11 * np.abs(dense + D).max())
    # the covariance of vec(M N) for a kernel N (what the weighted route uses)
    N = rng.normal(size=(6, 3))
    AN = np.kron(np.eye(3 * len(i)), N.T)
    np.testing.assert_allclose(cov2.kernel_covariance(jnp.asarray(N)), AN @ (dense + D) @ AN.T,
                               atol=1e-11 * np.abs(dense + D).max())
    assert np.linalg.matrix_rank(dense) <= 8 * m + 3  # eq. 43 is singular (≤ 9m), 54 × 54 here
    with pytest.raises(ValueError, match="max_entries"):
        cov.as_matrix(max_entries=100)


# ------------------------------------------------------------------------------ noisy: weighting


@pytest.fixture(scope="module")
def noisy_sets():
    """6 scenes of the SPEC §5 protocol (4 planes), σ = 0.5 px; per-plane normalised DLT and its
    first-order covariance in the jointly scaled frame x/S."""
    cfg = synthetic.SceneConfig.szpak(n_planes=4)
    scenes = jax.vmap(lambda k: synthetic.random_scene(k, cfg))(jax.random.split(jax.random.PRNGKey(7), 6))
    sigma = 0.5
    keys = jax.random.split(jax.random.PRNGKey(8), 6)
    x, xp = jax.vmap(lambda sc, k: jax.tree_util.tree_map(lambda a: a, sc).noisy(k, sigma=sigma))(scenes, keys)
    fit = jax.jit(jax.vmap(jax.vmap(lambda a, b: (
        hh.normalized_dlt(a / S, b / S),
        hh.homography_covariance(hh.normalized_dlt_noise_jacobian(a / S, b / S), sigma=sigma / S)))))
    Hs, Cs = fit(x, xp)
    e = np.einsum("sij,sj->si", np.asarray(scenes.Kp), np.asarray(scenes.t)) * [1 / S, 1 / S, 1]
    return Hs, Cs, e


def test_weighting_is_essential_for_t(noisy_sets):
    """SPEC §5: the plain t is very noise-sensitive; the weighted route (eq. 43 + its exact
    second-order term) is far better, and its t minimises the weighted cost (≤ the cost at the
    true t). Measured on these 6 scenes: median 3.5° plain vs 1.2° weighted (elsewhere, 8 scenes:
    4.5° vs 0.27° at σ = 0.3 px, 24.6° vs 0.86° at σ = 1 px); the bound asks for a factor 2."""
    Hs, Cs, e = noisy_sets
    plain, weighted = [], []
    for k in range(Hs.shape[0]):
        tp = rank4.translation_direction(Hs[k])
        tw, info = rank4.translation_direction(Hs[k], Cs=Cs[k], return_info=True)
        assert int(info.status) == Status.OK
        plain.append(_angle(tp, e[k]))
        weighted.append(_angle(tw, e[k]))
        cov = rank4.pair_matrix_covariance(Hs[k], Cs[k], second_order=True)
        M = rank4.pair_matrix(Hs[k])
        t_true = jnp.asarray(e[k])
        c_true = wlra._cost(jnp.zeros(0), (M, cov, lambda _, t=t_true: rank4.translation_kernel(t)))
        assert float(info.cost) <= float(c_true) * (1 + 1e-9)
    assert np.median(weighted) < 0.5 * np.median(plain), (plain, weighted)


def test_translation_invariances_and_derivative(noisy_sets):
    Hs, Cs, _ = noisy_sets
    Hs, Cs = Hs[0], Cs[0]
    t = rank4.translation_direction(Hs, Cs=Cs)
    perm = np.array([2, 0, 3, 1])
    lam = np.array([-3.0, 0.2, 1.0, -1.0])
    # to the solver tolerance (BFGS, rtol 1e-9 on the chart coordinates)
    np.testing.assert_allclose(rank4.translation_direction(Hs[perm] * lam[:, None, None], Cs=Cs[perm]), t, atol=1e-6)
    tp = rank4.translation_direction(Hs)
    np.testing.assert_allclose(rank4.translation_direction(Hs[perm] * lam[:, None, None]), tp, atol=1e-12)
    # derivative of the plain route (custom projector JVP) vs FD; the weighted route's implicit
    # derivative is tested in test_wlra (compiling jacfwd through its 7 starts costs minutes)
    for f in (jax.jit(lambda H: rank4.translation_direction(H)),):
        J = np.asarray(jax.jacfwd(f)(Hs)).reshape(3, -1)
        d = np.random.default_rng(9).normal(size=Hs.shape) * 1e-3 * np.asarray(Hs)
        eps = 1e-4
        fd = (np.asarray(f(Hs + eps * d)) - np.asarray(f(Hs - eps * d))) / (2 * eps)
        np.testing.assert_allclose(J @ d.reshape(-1), fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_weighted_translation_in_pixel_frame_matches_joint_frame():
    """Issue 25 item 4: the weighted route on pixel-frame inputs (the docstring allows them) solves
    in a balanced frame. Same 6 SPEC §5 scenes, σ = 0.5 px, DLT and covariance computed from the
    pixels directly. Before: DEGENERATE (NaN) on 5 of 6, status OK 38° off on one. After: OK on
    all, and pixel-frame and joint-frame t agree far within their error: the frames differ only
    at O(σ²) (the representative normalisation is nonlinear), measured angle between them
    0.002°–0.45° against errors of 0.2°–3.0° (ratio ≤ 0.19; bound 0.5)."""
    cfg = synthetic.SceneConfig.szpak(n_planes=4)
    scenes = jax.vmap(lambda k: synthetic.random_scene(k, cfg))(jax.random.split(jax.random.PRNGKey(7), 6))
    sigma = 0.5
    x, xp = jax.vmap(lambda sc, k: sc.noisy(k, sigma=sigma))(scenes, jax.random.split(jax.random.PRNGKey(8), 6))
    fit = jax.jit(jax.vmap(jax.vmap(lambda a, b, s: (
        hh.normalized_dlt(a / s, b / s),
        hh.homography_covariance(hh.normalized_dlt_noise_jacobian(a / s, b / s), sigma=sigma / s)),
        in_axes=(0, 0, None)), in_axes=(0, 0, None)))
    (H1, C1), (HS, CS) = fit(x, xp, 1.0), fit(x, xp, S)
    e = np.einsum("sij,sj->si", np.asarray(scenes.Kp), np.asarray(scenes.t)) * [1 / S, 1 / S, 1]
    f = jax.jit(lambda H, C: rank4.translation_direction(H, Cs=C, return_info=True))
    for k in range(6):
        tp, info = f(H1[k], C1[k])
        assert int(info.status) == Status.OK, k
        tj = rank4.translation_direction(HS[k], Cs=CS[k])
        between = _angle(np.asarray(tp) * [1 / S, 1 / S, 1], tj)
        assert between <= 0.5 * _angle(tj, e[k]), (k, between, _angle(tj, e[k]))
    np.testing.assert_allclose(rank4.translation_direction(H1[0], Cs=C1[0]), f(H1[0], C1[0])[0], atol=1e-9)
    # a covariance that cannot weight M: the message no longer recommends the kernel in use
    with pytest.raises(ValueError, match="structured kernel given") as err:
        rank4.translation_direction(HS[0], Cs=np.zeros((4, 9, 9)))
    assert "or a structured kernel" not in str(err.value)


# ------------------------------------------------------------------------------ subspaces


def test_subspace_from_translation_and_fundamental(scene):
    Hm = rank4.homography_matrix(scene.Hs)
    e = _epipole(scene)
    U = rank4.subspace_from_translation(scene.Hs[:1], -3.0 * e)
    np.testing.assert_allclose(U.T @ U, np.eye(4), atol=1e-13)
    np.testing.assert_allclose(Hm - U @ (U.T @ Hm), 0, atol=1e-12)  # one plane + t give all six
    H0 = np.asarray(scene.Hs[0])
    F = np.stack([np.cross(e, H0[:, k]) for k in range(3)], 1)  # F = [e']_× H
    Uf = rank4.subspace_from_fundamental(7.0 * F, scene.Hs[3])
    np.testing.assert_allclose(Hm - Uf @ (Uf.T @ Hm), 0, atol=1e-12)
    _, info = rank4.subspace_from_translation(scene.Hs, e, return_info=True)
    assert info.singular_values[1] < 1e-12 * info.singular_values[0]  # consistent: one direction left


# ------------------------------------------------------------------------------ degenerate inputs


def _parallel_planes(sc, m=3):
    n = np.asarray(sc.normals[0])
    Kp, K, R, t = (np.asarray(a) for a in (sc.Kp, sc.K, sc.R, sc.t))
    return np.stack([Kp @ (R + np.outer(t, n) / d) @ np.linalg.inv(K) for d in (700.0, 900.0, 1200.0)[:m]])


def test_degenerate_inputs_raise_eagerly_and_give_nan_under_jit(scene):
    Hs = np.asarray(scene.Hs)
    with pytest.raises(ValueError, match="planes 0 and 2 have the same homography"):
        rank4.translation_direction(np.stack([Hs[0], Hs[1], -2 * Hs[0]]))
    with pytest.raises(ValueError, match="zero baseline"):
        rank4.pair_matrix(np.stack([Hs[0], 3 * Hs[0], -Hs[0]]))
    par = _parallel_planes(scene)
    assert np.linalg.svd(rank4.pair_matrix(par), compute_uv=False)[2] < 1e-12  # rank(M) = 2
    with pytest.raises(ValueError, match="parallel"):
        rank4.translation_direction(par)
    with pytest.raises(ValueError, match="at least 2"):
        rank4.translation_direction(Hs[:1])
    with pytest.raises(ValueError, match=r"at least 3.*'wlra'"):
        rank4.translation_direction(Hs[:2], Cs=np.zeros((2, 9, 9)))
    with pytest.raises(ValueError, match="rank < 4"):
        rank4.subspace_svd(np.concatenate([par, par[:1] * 0 + par[1:2] + par[2:3]]))
    f = jax.jit(lambda H: rank4.translation_direction(H, return_info=True))
    t, info = f(jnp.asarray(par))
    assert np.isnan(t).all() and int(info.status) == Status.DEGENERATE
    t, info = f(jnp.asarray(Hs[:3]).at[0, 0, 0].set(jnp.nan))
    assert np.isnan(t).all() and int(info.status) == Status.NONFINITE_INPUT
    t, info = f(jnp.asarray(Hs[:3]))
    assert int(info.status) == Status.OK and _angle(t, _epipole(scene)) < 1e-7
