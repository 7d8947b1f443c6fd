"""Joint estimation of several plane homographies (`hetero_h.joint`, issue 9).

Independent routes for every claim: the true homographies of noise-free scenes, `jax.jacfwd`
through the optimistix solution for the first-order covariance, Monte Carlo
(`hetero_h.montecarlo`) for the covariance at finite noise, the pooled eq. 40 by hand, and
invariances (plane order, translating both views, the two input forms).

Sizes are chosen for compile time: every call uses one of two shapes (3 planes × 20 points,
or the 2-plane / parallel / duplicate variants), so each route compiles once or twice.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import _joint_frame, _joint_weighted, joint, rank4
from hetero_h import montecarlo as mc
from hetero_h import synthetic as syn
from hetero_h._linalg import householder_basis

M, N = 3, 20
ROUTES = ("independent", "weighted", "ml")


def _rep(H):
    H = np.asarray(H, np.float64)
    H = H / np.linalg.norm(H)
    return -H if np.linalg.det(H) < 0 else H


def _scene(seed, **changes):
    cfg = syn.SceneConfig.szpak(n_planes=M, points_per_plane=N).replace(**changes)
    sc = syn.random_scene(jax.random.key(seed), cfg)
    assert bool(np.all(sc.visible))
    return sc


@pytest.fixture(scope="module")
def scene():
    return _scene(3)


@pytest.fixture(scope="module")
def noisy(scene):
    x, xp = scene.noisy(jax.random.key(11), sigma=0.7)
    return x, xp


def _padded(x, xp):
    return (x, xp, jnp.ones(x.shape[:2], bool))


_jit_weighted = jax.jit(lambda x, xp, mask: joint.joint_homographies((x, xp, mask), return_info=True, throw=False))
"""The "weighted" route under an outer `jit`, mask as data (compiled once for the module)."""


def _err(Hs, Hs_true):
    return max(np.abs(_rep(a) - _rep(b)).max() for a, b in zip(np.asarray(Hs), np.asarray(Hs_true), strict=True))


# --------------------------------------------------------------------------------------------
# noise-free data: every route is exact


@pytest.mark.parametrize("method", ROUTES)
def test_noise_free_exact(scene, method):
    Hs, info = joint.joint_homographies(_padded(scene.x, scene.xp), method=method, return_info=True)
    assert int(info.status) == hh.Status.OK
    assert _err(Hs, scene.Hs) < 1e-9
    for H in np.asarray(Hs):  # the SPEC §1 representative
        assert abs(np.linalg.norm(H) - 1) < 1e-12 and np.linalg.det(H) > 0


def test_parallel_planes_not_fatal_for_weighted():
    """All normals equal (tilt 0): the homography matrix has rank 2, yet (A, b, w_i) is
    determined; "weighted" and "ml" recover the truth."""
    sc = _scene(5, tilt_range_deg=(0.0, 0.0))
    for method in ("weighted", "ml"):
        Hs = joint.joint_homographies(_padded(sc.x, sc.xp), method=method)
        assert _err(Hs, sc.Hs) < 1e-8, method


def test_duplicate_plane_weighted(scene):
    """A plane given twice is two point sets on one plane: valid for "weighted"."""
    x = scene.x.at[2].set(scene.x[0])
    xp = scene.xp.at[2].set(scene.xp[0])
    Hs = joint.joint_homographies(_padded(x, xp))
    assert _err(Hs, jnp.stack([scene.Hs[0], scene.Hs[1], scene.Hs[0]])) < 1e-9


# --------------------------------------------------------------------------------------------
# constrained DLT (§4.2)


def test_constrained_dlt(scene, noisy):
    # the true subspace: span{vec(K' R K⁻¹), vec(K' t e_kᵀ K⁻¹)}; any basis of it
    Ki = np.linalg.inv(np.asarray(scene.K))
    Kp, R, t = (np.asarray(a) for a in (scene.Kp, scene.R, scene.t))
    U = np.stack([(Kp @ R @ Ki).ravel()] + [(Kp @ np.outer(t, e) @ Ki).ravel() for e in np.eye(3)], 1)
    U = U @ np.random.default_rng(0).normal(size=(4, 4))  # column space is what counts
    for i in range(M):
        H = hh.constrained_dlt(scene.x[i], scene.xp[i], U)
        assert np.abs(_rep(H) - _rep(scene.Hs[i])).max() < 1e-10
    # the whole space: the plain DLT
    x, xp = noisy
    Hf = hh.constrained_dlt(x[0], xp[0], np.eye(9))
    np.testing.assert_allclose(Hf, hh.dlt(x[0], xp[0]), atol=1e-10)
    # mask: the same as the unmasked subset; and a fixed 4-d subspace gives a member of it
    mask = np.arange(N) % 3 != 0
    Hm = hh.constrained_dlt(x[0], xp[0], U, mask=mask)
    Hs = hh.constrained_dlt(x[0][mask], xp[0][mask], U)
    np.testing.assert_allclose(Hm, Hs, atol=1e-12)
    Q = np.linalg.qr(U)[0]
    h = np.asarray(Hm).ravel()
    assert np.linalg.norm(h - Q @ (Q.T @ h)) < 1e-12
    with pytest.raises(ValueError, match="U must have shape"):
        hh.constrained_dlt(x[0], xp[0], np.eye(8))
    with pytest.raises(ValueError, match="full column rank"):
        hh.constrained_dlt(x[0], xp[0], np.ones((9, 2)))


# --------------------------------------------------------------------------------------------
# invariances and input forms


def test_forms_order_and_translation(noisy):
    x, xp = noisy
    base = np.asarray(joint.joint_homographies(_padded(x, xp)))
    # plane order
    perm = np.array([2, 0, 1])
    Hp = joint.joint_homographies(_padded(x[perm], xp[perm]))
    np.testing.assert_allclose(Hp, base[perm], atol=1e-9)
    # translating both views: H' = S' H S⁻¹
    d, dp = np.array([37.0, -12.5]), np.array([-8.0, 21.0])
    Ht = np.asarray(joint.joint_homographies(_padded(x + d, xp + dp)))
    S, Sp = np.eye(3), np.eye(3)
    S[:2, 2], Sp[:2, 2] = -d, dp  # S⁻¹ maps the moved view-1 points back
    for i in range(M):
        np.testing.assert_allclose(_rep(Ht[i]), _rep(Sp @ base[i] @ S), atol=1e-9)
    # the list form with different n_i equals the padded form with a mask
    keep = [N, N - 5, N - 2]
    pairs = [(x[i, :k], xp[i, :k]) for i, k in enumerate(keep)]
    mask = np.arange(N)[None, :] < np.array(keep)[:, None]
    H_list = joint.joint_homographies(pairs)
    H_pad = joint.joint_homographies((x, xp, jnp.asarray(mask)))
    np.testing.assert_allclose(H_list, H_pad, atol=1e-12)
    # ... whatever the padding holds (a masked point must count for nothing: a route that read
    # it would move by far more than 1e-9), for the per-plane and joint fits. Every route runs
    # in its own jitted program that takes the mask as data, so the eager padded call checks the
    # compiled code; "weighted" also under an outer jit (the program `_jit_weighted` shared with
    # the status test: one compilation, not one per route)
    far = 5e3 + np.arange(2 * N * M, dtype=float).reshape(M, N, 2)
    xg, xpg = np.where(mask[..., None], x, far), np.where(mask[..., None], xp, -far)
    for method in ("independent", "weighted", "ml"):
        np.testing.assert_allclose(joint.joint_homographies((xg, xpg, jnp.asarray(mask)), method=method, throw=False),
                                   joint.joint_homographies(pairs, method=method), atol=1e-9)
    np.testing.assert_allclose(_jit_weighted(xg, xpg, jnp.asarray(mask))[0], H_list, atol=1e-9)
    H_ind = joint.joint_homographies(pairs, method="independent")
    for i, (a, b) in enumerate(pairs):
        np.testing.assert_allclose(H_ind[i], hh.normalized_dlt(a, b), atol=1e-12)


# --------------------------------------------------------------------------------------------
# covariances


def test_weighted_cov_equals_jacfwd(scene):
    """At noise-free data the first-order covariance of "weighted" equals Ξ Ξᵀ σ² with Ξ the
    `jax.jacfwd` of the whole estimator (through the optimistix solution) w.r.t. the points."""
    sigma = 0.8
    _, C = joint.joint_homographies(_padded(scene.x, scene.xp), return_cov="full", sigma=sigma)
    mask = jnp.ones((M, N), bool)

    def est(x, xp):
        return joint.joint_homographies((x, xp, mask), sigma=sigma, throw=False).reshape(-1)

    Jx, Jxp = jax.jacfwd(est, argnums=(0, 1))(scene.x, scene.xp)
    J = jnp.concatenate([Jx.reshape(9 * M, -1), Jxp.reshape(9 * M, -1)], axis=1)
    C_ad = sigma**2 * J @ J.T
    assert np.abs(C - C_ad).max() < 1e-7 * np.abs(C_ad).max()
    # blocks of the full matrix are what return_cov=True gives
    _, Cb = joint.joint_homographies(_padded(scene.x, scene.xp), return_cov=True, sigma=sigma)
    np.testing.assert_allclose(Cb[1], C[9:18, 9:18], atol=1e-14)


MC_SIGMA = 0.5
MC_TRIALS = {"weighted": 400, "ml": 200}


@functools.cache
def _mc(method):
    """One Monte Carlo run per route at σ = 0.5 px about the noise-free scene (`mc.run`, i.i.d.
    noise on all four coordinates), shared by the covariance and the χ² checks (one compiled
    `vmap` per route): each trial's output is the 27 entries of the three homographies, then
    `info.chi2_per_dof` (σ given)."""
    sc = _scene(3)
    mask = jnp.ones((M, N), bool)

    def est(xf, xpf):
        Hs, info = joint.joint_homographies((xf.reshape(M, N, 2), xpf.reshape(M, N, 2), mask), method=method,
                                            sigma=MC_SIGMA, return_info=True, throw=False)
        return jnp.concatenate([Hs.reshape(-1), info.chi2_per_dof[None]])

    res = mc.run(est, sc.x.reshape(-1, 2), sc.xp.reshape(-1, 2), mc.iid(MC_SIGMA), trials=MC_TRIALS[method],
                 key=jax.random.key(7), chunk_size=200, progress=False, store_samples=True)
    assert res.n_failed == 0
    return res.samples


@pytest.mark.parametrize("method", ["weighted", "ml"])
def test_cov_vs_monte_carlo(scene, method):
    """First-order covariance at the truth vs Monte Carlo at σ = 0.5 px: total trace within
    k = 4 standard errors, and the estimate is unbiased to first order (mean within k = 4 s.e.
    per plane-trace); the covariance is smaller than the independent one (consistency gains).
    Trials: 400 for "weighted", 200 for "ml" (a vmapped bundle adjustment per trial); the
    trace's relative s.e. is then about 3% / 4%, so k = 4 still separates a wrong covariance by
    ≥ 16%. The moments are those of `MCResult` (`trace`, `se_trace`, `mse_trace`,
    `se_mse_trace`: `sqrt(Var(‖d‖²)/n)`), taken over the 27 homography entries of the stored
    samples (the run also carries χ²/dof, `_mc`)."""
    sigma = MC_SIGMA
    pad = _padded(scene.x, scene.xp)
    _, C = joint.joint_homographies(pad, method=method, return_cov="full", sigma=sigma)
    _, Ci = joint.joint_homographies(pad, method="independent", return_cov="full", sigma=sigma)
    Y = _mc(method)[:, :9 * M]
    n = Y.shape[0]
    d = Y - Y.mean(0)
    q = np.sum(d**2, axis=1)  # ‖d‖² per trial
    tr, tr_mc, se_tr = float(np.trace(C)), q.sum() / (n - 1), q.std() / np.sqrt(n)
    e2 = np.sum((Y - np.asarray(scene.Hs).reshape(-1)) ** 2, axis=1)  # ‖y − r‖² per trial
    mse, se_mse = e2.mean(), e2.std() / np.sqrt(n)
    assert abs(tr_mc - tr) < 4 * se_tr, (tr, tr_mc, se_tr)  # k = 4
    assert abs(mse - tr) < 4 * se_mse  # bias is second order; k = 4
    assert np.trace(C) < 0.95 * np.trace(Ci)


def test_pooled_sigma(noisy):
    """No noise level given: covariances are scaled by σ̂² of eq. 40 pooled over the per-plane
    fits, `Σ ‖ς_i‖² / Σ ‖Q_i‖²`; a given `sigma` does not change the weighted estimate."""
    x, xp = noisy
    pad = _padded(x, xp)
    H0, C0, info = joint.joint_homographies(pad, return_cov=True, return_info=True)
    H1, C1 = joint.joint_homographies(pad, return_cov=True, sigma=1.0)
    nls = [hh.estimate_noise_level(x[i], xp[i]) for i in range(M)]
    s2 = sum(float(n.rss) for n in nls) / sum(float(n.q_norm2) for n in nls)
    assert abs(float(info.sigma) ** 2 - s2) < 1e-12 * s2
    assert 0.5 < s2 / 0.7**2 < 1.6  # 2N - 8m = 96 degrees of freedom
    np.testing.assert_allclose(H0, H1, atol=1e-12)
    np.testing.assert_allclose(C0, s2 * C1, rtol=1e-10, atol=1e-16)


# --------------------------------------------------------------------------------------------
# errors, status, solver bounds


def test_errors(scene, noisy):
    x, xp = noisy
    with pytest.raises(ValueError, match="ml"):
        joint.joint_homographies([(x[0], xp[0])], method="ml")
    with pytest.raises(ValueError, match="svd"):
        joint.joint_homographies(_padded(x, xp), method="svd")  # needs 4 planes
    with pytest.raises(ValueError, match=r"planes\[1\].*weighted"):
        joint.joint_homographies([(x[0], xp[0]), (x[1, :3], xp[1, :3]), (x[2], xp[2])])
    with pytest.raises(ValueError, match="method must be"):
        joint.joint_homographies(_padded(x, xp), method="bogus")
    # zero baseline: every plane related by one homography
    H0 = np.asarray(scene.Hs[0])
    xp0 = jnp.stack([hh.transfer(H0, scene.x[i]) for i in range(M)])
    with pytest.raises(ValueError, match="zero baseline"):
        joint.joint_homographies(_padded(scene.x, xp0))
    np.testing.assert_allclose(  # the independent route is fine there
        joint.joint_homographies(_padded(scene.x, xp0), method="independent")[1], _rep(H0), atol=1e-10)


def test_status_under_jit_and_bounds(noisy):
    x, xp = noisy
    mask = jnp.ones((M, N), bool)
    f = lambda x, xp: _jit_weighted(x, xp, mask)  # noqa: E731
    Hs, info = f(x, xp.at[1, 4, 0].set(jnp.nan))
    assert np.isnan(np.asarray(Hs)).all()
    assert int(info.status) == hh.Status.NONFINITE_INPUT
    assert int(info.plane_status[1]) == hh.Status.NONFINITE_INPUT
    Hs, info = f(x, xp)
    assert int(info.status) == hh.Status.OK and np.isfinite(np.asarray(Hs)).all()
    # a plane whose points are collinear (the per-plane eigh route of `_plane_estimate`): DEGENERATE
    # for it and the joint fit, NaN homographies under jit; eager: the input check names the plane
    t = jnp.linspace(-1.0, 1.0, N)[:, None]
    line = jnp.concatenate([300.0 + 100.0 * t, 200.0 + 50.0 * t], axis=1)
    xd, xpd = x.at[2].set(line), xp.at[2].set(line * 1.1 + 5.0)
    Hs, info = f(xd, xpd)
    assert int(info.plane_status[2]) == hh.Status.DEGENERATE and int(info.status) == hh.Status.DEGENERATE
    assert [int(s) for s in info.plane_status[:2]] == [hh.Status.OK] * 2 and np.isnan(np.asarray(Hs)).all()
    with pytest.raises(ValueError, match=r"planes\[2\] x: all points are collinear"):
        joint.joint_homographies(_padded(xd, xpd))
    # tolerances that cannot be met: MAX_STEPS, honestly, with the last iterate
    Hs, info = joint.joint_homographies(_padded(x, xp), rtol=0.0, atol=0.0, return_info=True, throw=False)
    assert int(info.status) == hh.Status.MAX_STEPS and np.isfinite(np.asarray(Hs)).all()
    with pytest.raises(RuntimeError, match="MAX_STEPS"):
        joint.joint_homographies(_padded(x, xp), rtol=0.0, atol=0.0)


# --------------------------------------------------------------------------------------------
# the range-constrained vec(M) formulation and the η formulation agree to first order


def _range_constrained_t(Ht, Ct, t0, rank):
    """Linearised range-constrained weighted rank-3 approximation of the pair matrix (App. A,
    SPEC §6), in numpy: for a direction t, the least `δηᵀ C⁺ δη` with `(M − Φ δη) N(t) = 0`
    is `rᵀ (A C Aᵀ)⁺ r` (`r = vec(M N)`, `A δη = vec(Φ δη N)`), with the pseudo-inverse kept to
    `rank` eigenvalues; minimised over t (Nelder–Mead on the tangent plane of `t0`)."""
    from scipy.optimize import minimize

    M_ = np.asarray(rank4.pair_matrix(Ht))
    Phi = np.asarray(rank4.pair_matrix_jacobian(Ht).as_matrix())
    C = np.zeros((Phi.shape[1],) * 2)
    for i, Ci in enumerate(np.asarray(Ct)):
        C[9 * i:9 * i + 9, 9 * i:9 * i + 9] = Ci
    B = np.linalg.svd(np.eye(3) - np.outer(t0, t0))[0][:, :2]

    def cost(u):
        t = t0 + B @ u
        Nk = np.asarray(_translation_kernel(jnp.asarray(t / np.linalg.norm(t))))
        r = (M_ @ Nk).ravel()
        A = np.einsum("pak,ab->pbk", Phi.reshape(M_.shape[0], 6, -1), Nk).reshape(-1, Phi.shape[1])
        w, V = np.linalg.eigh(A @ C @ A.T)
        w, V = w[-rank:], V[:, -rank:]
        return float(np.sum((V.T @ r) ** 2 / w))

    simplex = np.array([[0.0, 0.0], [1e-3, 0.0], [0.0, 1e-3]])
    u = minimize(cost, np.zeros(2), method="Nelder-Mead",
                 options=dict(xatol=1e-14, fatol=1e-16, maxiter=4000, initial_simplex=simplex)).x
    t = t0 + B @ u
    return t / np.linalg.norm(t)


_translation_kernel = jax.jit(rank4.translation_kernel)
"""Compiled once: the Nelder–Mead loop above calls it thousands of times (eager: op by op)."""


def _angle(a, b):
    return np.arccos(min(1.0, abs(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b))))


def test_range_constrained_agrees_with_eta_to_first_order(scene):
    """The two weighted formulations of the issue agree to first order in σ.

    Both minimise the same Mahalanobis distance `Σ δη_iᵀ C̃_i⁺ δη_i` from the per-plane
    estimates to the consistent set: the η fit over an explicit parameterisation `(A, b, w_i)`,
    the vec(M) formulation over corrections with `M(h − δη)` of rank 3, kernel `N(t)`. The
    latter, linearised (`M − Φ δη`), differs from the exact constraint by `M(δη)` = O(σ²), a
    relative O(σ) change of its cost near the minimum, so its minimiser `t` moves by O(σ²):
    `angle(t_η, t_rc) = O(σ²)` while each is O(σ) off the truth. One fixed noise draw `ε` scaled
    by σ (data `x + σ ε`) makes both error terms exact powers of σ at small σ, so dividing σ by
    4 divides the difference by ≈ 16 (asserted: by more than 8; a first-order disagreement
    would divide it by ≈ 4).

    How to build the check (and how it goes wrong): the linearised constraint matrix
    `A = Φ(h)·N(t)` (27 rows for 3 planes) has rank 5m − 5 = 10 on the consistent set (the
    codimension of "consistent with epipole t" in the 8m-dimensional space of the h_i), but at
    the *noisy* h its other singular values are O(σ), not 0. A plain pseudo-inverse of
    `A C Aᵀ` inverts those too and enforces O(σ)-sized spurious constraints: then the
    difference shrinks only like σ (what an earlier version of this check measured). The
    pseudo-inverse must keep the 5m − 5 eigenvalues that exist on the consistent set.
    """
    eps = jax.random.normal(jax.random.key(11), (2, M, N, 2))
    diff, err = [], []
    for sigma in (0.2, 0.05):
        x, xp = scene.x + sigma * eps[0], scene.xp + sigma * eps[1]
        pad = _padded(x, xp)
        T, Tp = joint.joint_normalization(pad)
        Ti = jnp.linalg.inv(T)
        to = lambda h, Tp=Tp, Ti=Ti: hh.representative(Tp @ h.reshape(3, 3) @ Ti).reshape(9)  # noqa: E731
        H, C = joint.joint_homographies(pad, method="independent", return_cov=True, sigma=sigma)
        J = jax.vmap(jax.jacfwd(to))(H.reshape(-1, 9))
        Ht = jax.vmap(to)(H.reshape(-1, 9)).reshape(-1, 3, 3)
        Ct = jnp.einsum("mij,mjk,mlk->mil", J, C, J)
        Hw = joint.joint_homographies(pad, sigma=sigma, rtol=1e-12, atol=1e-12, throw=False)
        t_eta = np.asarray(rank4.translation_direction(jnp.einsum("ab,mbc,cd->mad", Tp, Hw, Ti)))
        t_rc = _range_constrained_t(Ht, Ct, t_eta, rank=5 * M - 5)
        diff.append(_angle(t_eta, t_rc))
        err.append(_angle(t_eta, np.asarray(Tp @ scene.Kp @ scene.t)))
    assert 2.5 < err[0] / err[1] < 6.5  # first order: ≈ 4
    assert diff[0] / diff[1] > 8.0, (diff, err)  # second order: ≈ 16 (first order would give ≈ 4)
    assert diff[1] < 0.1 * err[1]


def test_chi2_per_dof_calibrated_and_flags_inconsistent_planes(scene):
    """`info.chi2_per_dof` is a χ²/dof of the fit: over the K Monte Carlo draws of `_mc` (σ =
    0.5 px given; K = 400 for "weighted", 200 for "ml") its mean is 1 within 4 standard errors
    of the mean (s.e. sqrt(2/dof)/sqrt(K): dof 8 for "weighted", 2N − 3m − 7 = 104 for "ml");
    with one plane's second view rotated by 10° about its centroid (no longer the same camera
    motion) it is far above 1, for both; finite for the closed-form routes too."""
    sigma = MC_SIGMA
    mask = jnp.ones((M, N), bool)
    c, s = np.cos(np.deg2rad(10.0)), np.sin(np.deg2rad(10.0))
    R = np.array([[c, -s], [s, c]])
    x0, xp0 = scene.noisy(jax.random.key(5), sigma=sigma)
    ctr = np.asarray(xp0[0]).mean(0)
    xp_bad = np.asarray(xp0).copy()
    xp_bad[0] = (xp_bad[0] - ctr) @ R.T + ctr
    for method, dof in (("weighted", 5 * M - 7), ("ml", 2 * M * N - 3 * M - 7)):
        r = _mc(method)[:, -1]
        K = r.shape[0]
        assert abs(r.mean() - 1.0) < 4 * np.sqrt(2 / dof) / np.sqrt(K), (method, r.mean())
        bad = float(joint.joint_homographies((x0, jnp.asarray(xp_bad), mask), method=method, sigma=sigma,
                                             return_info=True, throw=False)[1].chi2_per_dof)
        assert bad > 1 + 6 * np.sqrt(2 / dof) and bad > 3 * r.max(), (method, bad, r.max())
    _, info = joint.joint_homographies((x0, xp0, mask), method="svd" if M >= 4 else "translation", return_info=True)
    assert np.isfinite(float(info.chi2_per_dof))  # every route has one (`test_chi2_every_route_*`)


CHI2_SIGMA, CHI2_K, M5 = 0.1, 30, 5


@functools.cache
def _chi2_draws(method, m):
    """`JointInfo` of `method` (σ = 0.1 px given) on CHI2_K seeded draws about the noise-free
    scene: `scene` (3 × 20) for m = 3, its 5-plane variant for m = 5 (for "svd", which needs
    m ≥ 4 and is no constraint at m = 4). One `jit` per route and shape, called per draw (a
    Python loop: the rank-4 routes are not vmapped here, issue 25 item 8)."""
    sc = _scene(3) if m == M else _scene(3, n_planes=m)
    mask = jnp.ones((m, N), bool)
    rng = np.random.default_rng(2025)
    X = np.asarray(sc.x)[None] + CHI2_SIGMA * rng.standard_normal((CHI2_K, m, N, 2))
    XP = np.asarray(sc.xp)[None] + CHI2_SIGMA * rng.standard_normal((CHI2_K, m, N, 2))
    f = jax.jit(lambda a, b: joint.joint_homographies((a, b, mask), method=method, sigma=CHI2_SIGMA,
                                                      return_info=True, throw=False)[1])
    infos = [f(a, b) for a, b in zip(X, XP, strict=True)]
    return jax.tree.map(lambda *z: np.stack(z), *infos)


@pytest.mark.parametrize(("method", "m", "n_params"), [
    ("independent", M, 8 * M), ("independent", M5, 8 * M5), ("translation", M, 3 * M + 7),
    ("wlra", M, 3 * M + 7), ("svd", M5, 3 * M5 + 20)])
def test_chi2_every_route_on_consistent_scenes(method, m, n_params):
    """The Sampson χ²/dof of the closed-form routes on consistent SPEC §5-protocol scenes (σ =
    0.1 px given, K = 30 seeded draws, dof = 2N − p with the route's p, `joint._dof`):

    - "independent" (efficient to first order): the mean is 1 within k = 4 standard errors
      of the mean, `4·sqrt(2/(dof·K))` (measured 1.025 at m = 3, dof 96, bound 0.105;
      1.018 at m = 5, dof 160, bound 0.082);
    - the rank-4 routes are biased: the unweighted "translation" (measured 3.37 at m = 3),
      "wlra" (6.05; its 4th subspace direction is unweighted, SPEC §5) and "svd" at m = 5
      (2.40) fit the matches worse than the noise level allows, so the mean is above 1 by more
      than 4 standard errors of the draws (the measured bias direction; SPEC §5 says these
      routes lose to independent DLT)."""
    info = _chi2_draws(method, m)
    assert np.all(info.dof == 2 * m * N - n_params)
    r = info.chi2_per_dof[np.isfinite(info.chi2_per_dof)]
    assert r.size >= CHI2_K - 3
    dof = 2 * m * N - n_params
    if method == "independent":
        assert np.all(info.status == hh.Status.OK)
        assert abs(r.mean() - 1.0) < 4 * np.sqrt(2 / (dof * CHI2_K)), r.mean()  # k = 4
    else:
        assert r.mean() > 1.0 + 4 * r.std() / np.sqrt(r.size), (method, r.mean())


def test_chi2_sampson_statistic_values(scene):
    """The Sampson χ² (`joint._sampson_cost`) itself: on the "ml" output it equals the bundle
    adjustment's own cost to O(σ²) (σ = 0.1 px; measured relative difference 2.6e-6, bound
    1e-3), it is `Σ sampson_error²/σ²` for i.i.d. noise, and masked points (NaN padding) are
    ignored (also under `vmap`). `dof` of "weighted"/"ml" is 5m − 7 and 2N − 3m − 7."""
    mask = jnp.ones((M, N), bool)
    x, xp = scene.noisy(jax.random.key(23), sigma=CHI2_SIGMA)
    Hs, info = joint.joint_homographies((x, xp, mask), method="ml", sigma=CHI2_SIGMA, return_info=True)
    L = jnp.broadcast_to(CHI2_SIGMA * jnp.eye(4), (M, N, 4, 4))
    c = float(joint._sampson_cost(Hs, x, xp, mask, L))
    assert abs(c / float(info.cost) - 1) < 1e-3, (c, float(info.cost))
    assert int(info.dof) == 2 * M * N - 3 * M - 7
    ref = sum(float(np.sum(np.asarray(hh.sampson_error(Hs[i], x[i], xp[i])) ** 2)) for i in range(M))
    np.testing.assert_allclose(c, ref / CHI2_SIGMA**2, rtol=1e-9)
    mk = mask.at[1, 12:].set(False)
    xn = jnp.where(mk[..., None], x, jnp.nan)
    keep = sum(float(np.sum(np.asarray(hh.sampson_error(Hs[i], x[i][mk[i]], xp[i][mk[i]])) ** 2))
               for i in range(M))
    np.testing.assert_allclose(float(joint._sampson_cost(Hs, xn, xp, mk, L)), keep / CHI2_SIGMA**2, rtol=1e-9)
    batch = jax.vmap(joint._sampson_cost, in_axes=(None, 0, None, 0, None))(
        Hs, jnp.stack([x, xn]), xp, jnp.stack([mask, mk]), L)  # under vmap, the mask as data
    np.testing.assert_allclose(np.asarray(batch), [c, keep / CHI2_SIGMA**2], rtol=1e-9)
    _, iw = joint.joint_homographies((x, xp, mask), method="weighted", sigma=CHI2_SIGMA, return_info=True)
    assert int(iw.dof) == 5 * M - 7


def test_chi2_every_route_flags_an_inconsistent_plane(scene):
    """Half of plane 0's view-2 points moved by a wrong homography (a 10° rotation about their
    centroid; σ = 0.1 px given): no single homography fits that plane, nor one camera motion
    the planes, so χ²/dof > 5 for every route ("svd" on the 5-plane variant; measured: independent 513,
    translation 888, wlra 1376, weighted 638, ml 521, svd 300)."""
    c, s = np.cos(np.deg2rad(10.0)), np.sin(np.deg2rad(10.0))
    R = np.array([[c, -s], [s, c]])
    for method, sc in [(k, scene) for k in ("independent", "translation", "wlra", "weighted", "ml")] + [
            ("svd", _scene(3, n_planes=M5))]:
        m = sc.x.shape[0]
        x, xp = sc.noisy(jax.random.key(29), sigma=CHI2_SIGMA)
        xp = np.asarray(xp).copy()
        ctr = xp[0, N // 2:].mean(0)
        xp[0, N // 2:] = (xp[0, N // 2:] - ctr) @ R.T + ctr
        _, info = joint.joint_homographies((x, jnp.asarray(xp), jnp.ones((m, N), bool)), method=method,
                                           sigma=CHI2_SIGMA, return_info=True, throw=False)
        assert float(info.chi2_per_dof) > 5, (method, float(info.chi2_per_dof))


# --------------------------------------------------------------------------------------------
# the pieces of the weighted fit, each against the route it replaces


def test_plane_estimate_equals_the_public_functions(noisy):
    """One normalised-frame analysis per plane = `normalized_dlt`, `normalized_dlt_noise_jacobian`
    and `estimate_noise_level` called one by one (padding included)."""
    x, xp = noisy
    mask = jnp.ones((M, N), bool).at[2, 15:].set(False)
    L = jnp.broadcast_to(jnp.diag(jnp.array([1.0, 2.0, 0.5, 1.5])), (M, N, 4, 4))
    H, G, st, rss, q2 = _joint_frame._plane_estimates(x, xp, L, mask)
    for i in range(M):
        k = int(mask[i].sum())
        a, b = x[i, :k], xp[i, :k]
        np.testing.assert_allclose(H[i], hh.normalized_dlt(a, b), atol=1e-13)
        Xi = hh.normalized_dlt_noise_jacobian(a, b)
        Gi = np.einsum("kpa,pab->kpb", np.asarray(Xi).reshape(9, k, 4), np.asarray(L[i, :k])).reshape(9, -1)
        np.testing.assert_allclose(G[i, :, :4 * k], Gi, atol=1e-12 * np.abs(Gi).max())
        assert np.all(np.asarray(G[i, :, 4 * k:]) == 0.0)
        nl = hh.estimate_noise_level(a, b)
        np.testing.assert_allclose([rss[i], q2[i]], [nl.rss, nl.q_norm2], rtol=1e-11)
        assert int(st[i]) == hh.Status.OK


def test_whitening_is_a_pseudo_inverse_factor():
    """`Wᵀ W = C⁺`, `V Vᵀ = C`, `W h = 0` for `C = G Gᵀ` of rank 8 with null vector `h`."""
    rng = np.random.default_rng(4)
    h = rng.normal(size=9)
    h /= np.linalg.norm(h)
    G = (np.eye(9) - np.outer(h, h)) @ rng.normal(size=(9, 40)) * 3e-3
    W, V = (np.asarray(a) for a in _joint_frame._whitening(jnp.asarray(G), jnp.asarray(-2.0 * h)))
    C = G @ G.T
    np.testing.assert_allclose(W.T @ W, np.linalg.pinv(C, rcond=1e-10, hermitian=True), rtol=1e-9,
                               atol=1e-9 * np.abs(np.linalg.pinv(C)).max())
    np.testing.assert_allclose(V @ V.T, C, atol=1e-12 * np.abs(C).max())
    assert np.abs(W @ h).max() < 1e-9 * np.abs(W).max()


def test_grid_residual_equals_the_rank1_fit(noisy):
    """The start grid's `tr S − λ_max(S)` from `R = Σ h̃ h̃ᵀ` equals the rank-1 residual of the
    projected homographies `N_bᵀ H̃_i` formed plane by plane (and the best direction is found:
    the grid's residual at its pick is the least over the grid). Real joint-frame estimates:
    their projections are close to rank 1, where 8 power iterations converge."""
    x, xp = noisy
    mask = jnp.ones((M, N), bool)
    ht = _joint_frame._prepare(x, xp, mask, jnp.broadcast_to(jnp.eye(4), (M, N, 4, 4))).ht
    B = np.asarray(_joint_weighted._hemisphere(256, ht.dtype))
    direct = []
    for b in B[::17]:
        Nb = np.asarray(householder_basis(jnp.asarray(b)))
        Q = np.einsum("ja,mjk->mak", Nb, np.asarray(ht).reshape(-1, 3, 3)).reshape(M, 6).T
        s = np.linalg.svd(Q, compute_uv=False)
        direct.append(np.sum(s[1:] ** 2))
    R = jnp.einsum("mi,mj->ij", ht, ht).reshape(3, 3, 3, 3)

    def res(b):
        Nb = householder_basis(b)
        return _joint_weighted._top_eigen(jnp.einsum("aA,cB,akcl->AkBl", Nb, Nb, R).reshape(6, 6))[0]

    grid = np.asarray(jax.vmap(res)(jnp.asarray(B)))
    np.testing.assert_allclose(grid[::17], direct, rtol=1e-6, atol=1e-12)
    pick = np.asarray(_joint_weighted._grid_starts(ht, 256, 1))[0]
    assert grid[np.argmin(np.abs(B @ pick - 1.0))] == grid.min()


def test_ml_stops_when_the_cost_cannot_resolve_the_step(scene):
    """"ml"'s Levenberg–Marquardt stops at the minimum the cost resolves: a step below the
    parameter tolerance whose predicted and actual cost changes are rounding
    (`_joint_weighted._COST_ROUNDING`) ends the solve, where the trust region used to shrink on
    that noise until the step's change of residual passed the test too. Measured on these 10
    draws: 7–11 "ml" steps after the weighted fit's with the rule, 7–38 (five above 12)
    without it; the fits are OK and agree with "weighted" to first order."""
    extra = []
    for s in range(10):
        data = _padded(*scene.noisy(jax.random.key(50 + s), sigma=0.7))
        Hw, iw = joint.joint_homographies(data, method="weighted", return_info=True)
        Hm, im = joint.joint_homographies(data, method="ml", return_info=True)
        assert int(im.status) == hh.Status.OK
        assert _err(Hm, Hw) < 1e-2  # σ = 0.7 px: the two differ by O(σ²)
        extra.append(int(im.steps) - int(iw.steps))
    assert max(extra) <= 12, extra


def test_gauss_newton_falls_back_to_levenberg_marquardt():
    """`log y = 1` from y = 10: the undamped Gauss–Newton step overshoots to y < 0 (NaN), so
    Levenberg–Marquardt from the start is used; a benign problem keeps the Gauss–Newton result."""
    f = lambda y, _: jnp.log(y) - 1.0  # noqa: E731
    y, st, k, cost = _joint_weighted._gauss_newton_or_lm(f, jnp.array([10.0]), None, 100, 1e-10, 1e-10)
    assert int(st) == hh.Status.OK and abs(float(y[0]) - np.e) < 1e-9 and int(k) > 1 and float(cost) < 1e-20
    g = lambda y, _: jnp.stack([y[0] - 2.0, 3.0 * (y[1] + 1.0)])  # noqa: E731
    y, st, k, cost = _joint_weighted._gauss_newton_or_lm(g, jnp.zeros(2), None, 100, 1e-10, 1e-10)
    import lineax as lx
    import optimistix as optx

    gn = optx.least_squares(g, optx.GaussNewton(1e-10, 1e-10, linear_solver=lx.Normal(lx.Cholesky())),
                            jnp.zeros(2), max_steps=100, throw=False)
    assert int(st) == hh.Status.OK and int(k) == int(gn.stats["num_steps"])  # no LM steps added
    np.testing.assert_allclose(y, [2.0, -1.0], atol=1e-12)
    y, st, k, _ = _joint_weighted._gauss_newton_or_lm(f, jnp.array([10.0]), None, 2, 1e-10, 1e-10)
    assert int(st) == hh.Status.MAX_STEPS and int(k) == 2 + 2


def test_constrained_dlt_mask_ignores_nan_padding(noisy):
    """Issue 25 item 6: masked rows are ignored, NaN padding included (eagerly no error; under
    `jit` finite and equal to the unpadded call)."""
    x, xp = (np.asarray(a[0]) for a in noisy)
    U = np.linalg.qr(np.random.default_rng(1).normal(size=(9, 6)))[0]
    mask = np.arange(N) % 4 != 1
    xn, xpn = x.copy(), xp.copy()
    xn[~mask] = np.nan
    xpn[~mask, 1] = np.inf
    ref = np.asarray(hh.constrained_dlt(x[mask], xp[mask], U))
    np.testing.assert_allclose(hh.constrained_dlt(xn, xpn, U, mask=mask), ref, rtol=0, atol=1e-12)
    Hj = jax.jit(lambda a, b, m: hh.constrained_dlt(a, b, U, mask=m))(xn, xpn, mask)
    assert np.all(np.isfinite(Hj))
    np.testing.assert_allclose(Hj, ref, rtol=0, atol=1e-12)


def test_nan_point_cov_at_masked_slots_is_ignored(noisy):
    """Issue 25 item 7: NaN in the padded `point_cov` at masked slots raises nothing eagerly
    ("weighted", "ml"), and the answer equals the call with finite blocks there."""
    x, xp = (np.asarray(a) for a in noisy)
    rng = np.random.default_rng(7)
    mask = np.arange(N)[None, :] < np.array([N, N - 3, N - 5])[:, None]
    G = rng.normal(size=(M, N, 4, 4))
    P = 0.5 * (G @ np.swapaxes(G, -1, -2) / 4 + 0.1 * np.eye(4))
    bad = P.copy()
    bad[~mask] = np.nan
    for method in ("weighted", "ml"):
        Hs = joint.joint_homographies((x, xp, jnp.asarray(mask)), method=method, point_cov=bad)
        Hf = joint.joint_homographies((x, xp, jnp.asarray(mask)), method=method, point_cov=P)
        np.testing.assert_allclose(Hs, Hf, rtol=0, atol=1e-12, err_msg=method)


def test_throw_true_raises_under_jit_and_passes_ok_fits(noisy):
    """`throw=True` (issue 23 step 4): under `jit` a non-OK status raises through
    `equinox.error_if` (here NONFINITE_INPUT from one NaN point), an OK fit passes unchanged;
    the default (`None`) never raises under `jit`; a non-bool `throw` is a TypeError."""
    x, xp = noisy
    mask = jnp.ones(x.shape[:2], bool)
    f = jax.jit(lambda a, b, k: joint.joint_homographies((a, b, k), throw=True))
    bad = x.at[1, 2, 0].set(jnp.nan)
    with pytest.raises(Exception, match="status is not OK"):
        jax.block_until_ready(f(bad, xp, mask))
    Hs, info = _jit_weighted(x, xp, mask)
    assert int(info.status) == hh.Status.OK
    np.testing.assert_array_equal(np.asarray(f(x, xp, mask)), np.asarray(Hs))
    _, info_bad = _jit_weighted(bad, xp, mask)
    assert int(info_bad.status) == hh.Status.NONFINITE_INPUT
    with pytest.raises(TypeError, match="throw must be"):
        joint.joint_homographies(_padded(x, xp), throw="yes")
