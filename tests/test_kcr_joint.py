"""KCR bound of the consistent multi-plane model (`hetero_h.kcr.kcr_bound_joint`, issue 27 item 3).

Independent routes: the single-plane bound (m = 1), a dense Fisher information written here
from scratch (parameters and every true point, observations `(x̂, π(H_i(θ) x̂))`, `jax.jacfwd`,
the Schur complement over the points) in other charts than the library's, for the homographies
and for the pose; invariances (scale and sign of each `H_i`, the order of points and planes, a
translation of the pixels of each view, the noise forms); the joint bound below the per-plane
one; the ranks.

Shapes for compile time: 3 planes × 8 points with intrinsics (most tests), 2 × 6 with
intrinsics, 1 × 8 without.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import synthetic as syn

M, N = 3, 8
SCALE = 1 / 250.0  # the dense reference works in pixels / 250 (SPEC §4: a conditioned frame)


def _scene(seed, m=M, n=N):
    sc = syn.random_scene(jax.random.key(seed), syn.SceneConfig.szpak(n_planes=m, points_per_plane=n))
    assert bool(np.all(sc.visible))
    return sc


def _padded(sc):
    return (sc.x, sc.xp, jnp.ones(sc.x.shape[:2], bool))


def _point_cov(seed, m, n):
    G = np.random.default_rng(seed).normal(size=(m, n, 4, 4)) * 0.7
    return G @ np.swapaxes(G, -1, -2) + 0.2 * np.eye(4)


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _rep(H):
    H = np.asarray(H, np.float64)
    H = H / np.linalg.norm(H)
    return -H if np.linalg.det(H) < 0 else H


@pytest.fixture(scope="module")
def scene():
    return _scene(1)


@pytest.fixture(scope="module")
def cov():
    return _point_cov(0, M, N)


@pytest.fixture(scope="module")
def bound(scene, cov):
    return hh.kcr_bound_joint(scene.Hs, _padded(scene), point_cov=cov, K1=scene.K, K2=scene.Kp)


# --------------------------------------------------------------------------------------------
# the independent dense computation


def _skew(r):
    return jnp.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def _rodrigues(r):
    a = jnp.linalg.norm(r)
    K = _skew(r / a)
    return jnp.eye(3) + jnp.sin(a) * K + (1 - jnp.cos(a)) * K @ K


def _log_rotation(R):
    a = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2
    return a * w / np.linalg.norm(w)


def _dense_theta_bound(model, theta0, sc, Sigma):
    """Inverse Schur complement on θ of the Fisher information of all parameters `(θ, x̂)`
    (pixels / 250): observations `(x̂, π(H_i(θ) x̂))` per match, covariance `Sigma` (m, n, 4, 4)."""
    X0 = np.asarray(sc.x) * SCALE
    m, n = X0.shape[:2]

    def obs(theta, X):
        Hs = model(theta)
        y = jnp.einsum("mab,mnb->mna", Hs, jnp.concatenate([X, jnp.ones((m, n, 1))], -1))
        return jnp.concatenate([X, y[..., :2] / y[..., 2:]], -1).reshape(-1)

    Jt, JX = jax.jacfwd(obs, argnums=(0, 1))(jnp.asarray(theta0), jnp.asarray(X0))
    J = np.concatenate([np.asarray(Jt), np.asarray(JX).reshape(4 * m * n, -1)], axis=1)
    assert np.abs(np.asarray(obs(theta0, X0)).reshape(m, n, 4)[..., 2:] - np.asarray(sc.xp) * SCALE).max() < 1e-12
    Wi = np.zeros((4 * m * n, 4 * m * n))
    for k, S in enumerate(np.asarray(Sigma).reshape(-1, 4, 4) * SCALE**2):
        Wi[4 * k:4 * k + 4, 4 * k:4 * k + 4] = np.linalg.inv(S)
    F = J.T @ Wi @ J
    p = len(theta0)
    Fs = F[:p, :p] - F[:p, p:] @ np.linalg.solve(F[p:, p:], F[p:, :p])
    return np.linalg.inv(Fs)


def _homography_chart(sc):
    """θ = (A without its largest entry, b without its largest entry, w_2 … w_m), w_1 = 0, in
    pixels / 250; returns `(model, θ0, pixel representatives of θ)`."""
    S = np.diag([SCALE, SCALE, 1.0])
    Si = np.linalg.inv(S)
    K, Kp, R, t = (np.asarray(a, np.float64) for a in (sc.K, sc.Kp, sc.R, sc.t))
    v = np.asarray(sc.normals) / np.asarray(sc.distances)[:, None] @ np.linalg.inv(K) @ Si  # rows
    A = S @ Kp @ R @ np.linalg.inv(K) @ Si + np.outer(S @ Kp @ t, v[0])
    b = S @ Kp @ t
    w = v[1:] - v[0]
    ia, ib = int(np.argmax(np.abs(A))), int(np.argmax(np.abs(b)))
    fa, fb = np.delete(np.arange(9), ia), np.delete(np.arange(3), ib)
    m = len(v)

    def model(theta):
        Af = jnp.asarray(A.reshape(9)).at[fa].set(theta[:8]).reshape(3, 3)
        if m == 1:
            return Af[None]
        bf = jnp.asarray(b).at[fb].set(theta[8:10])
        W = jnp.concatenate([jnp.zeros((1, 3)), theta[10:].reshape(m - 1, 3)])
        return Af[None] + bf[None, :, None] * W[:, None, :]

    theta0 = np.concatenate([A.reshape(9)[fa]] + ([] if m == 1 else [b[fb], w.reshape(-1)]))
    signs = np.sign(np.linalg.det(np.asarray(model(theta0))))

    def pixel(theta):
        Hp = jnp.einsum("ab,mbc,cd->mad", Si, model(theta), S)
        return (Hp / jnp.linalg.norm(Hp, axis=(1, 2), keepdims=True) * signs[:, None, None]).reshape(-1)

    return model, theta0, pixel


def _pose_chart(sc):
    """θ = (rotation vector r, the angles of t, N_1 … N_m), R = exp([r]×),
    t = (cos β cos α, cos β sin α, sin β), `H_i = K' (R + t N_iᵀ) K⁻¹` in pixels / 250;
    returns `(model, θ0, φ(θ))` with φ = (r, t, N) (the library's pose vector)."""
    S = np.diag([SCALE, SCALE, 1.0])
    K, Kp, R, t = (np.asarray(a, np.float64) for a in (sc.K, sc.Kp, sc.R, sc.t))
    Nv = np.asarray(sc.normals) * np.linalg.norm(t) / np.asarray(sc.distances)[:, None]
    t = t / np.linalg.norm(t)
    L, Ri = jnp.asarray(S @ Kp), jnp.asarray(np.linalg.inv(K) @ np.linalg.inv(S))
    theta0 = np.concatenate([_log_rotation(R), [np.arctan2(t[1], t[0]), np.arcsin(t[2])], Nv.reshape(-1)])
    m = len(Nv)

    def parts(theta):
        a, e = theta[3], theta[4]
        tt = jnp.stack([jnp.cos(e) * jnp.cos(a), jnp.cos(e) * jnp.sin(a), jnp.sin(e)])
        return _rodrigues(theta[:3]), tt, theta[5:].reshape(m, 3)

    def model(theta):
        R_, t_, N_ = parts(theta)
        return jnp.einsum("ab,mbc,cd->mad", L, R_[None] + t_[None, :, None] * N_[:, None, :], Ri)

    def phi(theta):
        _, t_, N_ = parts(theta)
        return jnp.concatenate([theta[:3], t_, N_.reshape(-1)])

    return model, theta0, phi


def _dense(sc, Sigma):
    """`(bound on the pixel representatives (9m, 9m), bound on the pose vector)`, dense."""
    model, theta0, pixel = _homography_chart(sc)
    V = _dense_theta_bound(model, theta0, sc, Sigma)
    D = np.asarray(jax.jacfwd(pixel)(jnp.asarray(theta0)))
    model, theta0, phi = _pose_chart(sc)
    Vp = _dense_theta_bound(model, theta0, sc, Sigma)
    E = np.asarray(jax.jacfwd(phi)(jnp.asarray(theta0)))
    return D @ V @ D.T, E @ Vp @ E.T


# --------------------------------------------------------------------------------------------
# tests


def test_one_plane_is_kcr_bound(scene, cov):
    x, xp = scene.x[0], scene.xp[0]
    B = hh.kcr_bound_joint(scene.Hs[:1], [(x, xp)], point_cov=[cov[0]])
    V = hh.kcr_bound(scene.Hs[0], x, xp, point_cov=cov[0])
    assert B.H.shape == (9, 9) and B.per_plane.shape == (1, 9, 9) and B.pose is None
    assert _rel(B.H, V) < 1e-10
    assert _rel(B.per_plane[0], V) < 1e-10


def test_equals_dense_fisher_three_planes(scene, cov, bound):
    V, Vp = _dense(scene, cov)
    assert _rel(bound.H, V) < 1e-8
    assert _rel(bound.pose, Vp) < 1e-8
    np.testing.assert_allclose(bound.per_plane, np.stack([V[9 * i:9 * i + 9, 9 * i:9 * i + 9] for i in range(M)]),
                               rtol=0, atol=1e-8 * np.abs(V).max())


def test_equals_dense_fisher_two_planes():
    sc = _scene(4, m=2, n=6)
    Sigma = _point_cov(2, 2, 6)
    B = hh.kcr_bound_joint(sc.Hs, _padded(sc), point_cov=Sigma, K1=sc.K, K2=sc.Kp)
    V, Vp = _dense(sc, Sigma)
    assert _rel(B.H, V) < 1e-8
    assert _rel(B.pose, Vp) < 1e-8


def test_parallel_planes_equal_dense_fisher(cov):
    """All normals equal: the pair matrix has rank 2, yet the model is determined (b from the
    homology of two planes)."""
    sc = syn.random_scene(jax.random.key(5), syn.SceneConfig.szpak(n_planes=M, points_per_plane=N).replace(
        tilt_range_deg=(0.0, 0.0)))
    assert bool(np.all(sc.visible))
    B = hh.kcr_bound_joint(sc.Hs, _padded(sc), point_cov=cov, K1=sc.K, K2=sc.Kp)
    V, Vp = _dense(sc, cov)
    assert _rel(B.H, V) < 1e-8
    assert _rel(B.pose, Vp) < 1e-8


def test_ranks_and_null_spaces(scene, bound):
    r = 3 * M + 7  # the rank in the jointly normalised frame (in pixels the spread is ~1e10)
    w = np.linalg.eigvalsh(np.asarray(bound.H_normalized))
    assert w[0] > -1e-12 * w[-1] and w[-r] > 1e-6 * w[-1] and w[-r - 1] < 1e-12 * w[-1]
    w = np.linalg.eigvalsh(np.asarray(bound.H))
    assert w[0] > -1e-14 * w[-1] and w[-r] > 1e-12 * w[-1] and w[-r - 1] < 1e-14 * w[-1]
    for i in range(M):  # V_i h_i = 0 for the pixel representative
        h = _rep(scene.Hs[i]).reshape(9)
        assert np.abs(np.asarray(bound.per_plane[i]) @ h).max() < 1e-10 * np.abs(bound.per_plane[i]).max()
    wp = np.linalg.eigvalsh(np.asarray(bound.pose))
    assert wp[0] > -1e-12 * wp[-1] and wp[1] > 1e-9 * wp[-1] and wp[0] < 1e-12 * wp[-1]  # rank 5 + 3m
    t = np.asarray(scene.t) / np.linalg.norm(scene.t)
    null = np.concatenate([np.zeros(3), t, np.zeros(3 * M)])
    assert np.abs(np.asarray(bound.pose) @ null).max() < 1e-10 * wp[-1]


def test_joint_below_single_plane_bound(scene, cov, bound):
    for i in range(M):
        V1 = np.asarray(hh.kcr_bound(scene.Hs[i], scene.x[i], scene.xp[i], point_cov=cov[i]))
        d = np.linalg.eigvalsh(V1 - np.asarray(bound.per_plane[i]))
        assert d[0] > -1e-10 * np.abs(V1).max(), i  # PSD difference
        assert np.trace(bound.per_plane[i]) < 0.9 * np.trace(V1), i  # and a real gain


def test_scale_sign_and_order_invariance(scene, cov, bound):
    lam = np.array([-2.0, 1e-3, 37.0])[:, None, None]
    B = hh.kcr_bound_joint(scene.Hs * lam, _padded(scene), point_cov=cov, K1=scene.K * 3.0, K2=scene.Kp)
    assert _rel(B.H, bound.H) < 1e-10 and _rel(B.pose, bound.pose) < 1e-10
    rng = np.random.default_rng(3)
    perm = np.stack([rng.permutation(N) for _ in range(M)])
    order = np.array([2, 0, 1])
    idx = (order[:, None], perm[order])
    x, xp = np.asarray(scene.x)[idx], np.asarray(scene.xp)[idx]
    B = hh.kcr_bound_joint(scene.Hs[order], (x, xp, np.ones((M, N), bool)), point_cov=cov[idx],
                           K1=scene.K, K2=scene.Kp)
    blocks = np.concatenate([np.arange(9 * i, 9 * i + 9) for i in order])
    assert _rel(B.H, np.asarray(bound.H)[np.ix_(blocks, blocks)]) < 1e-10
    pblocks = np.concatenate([np.arange(6)] + [np.arange(6 + 3 * i, 9 + 3 * i) for i in order])
    assert _rel(B.pose, np.asarray(bound.pose)[np.ix_(pblocks, pblocks)]) < 1e-10


def test_translation_of_the_pixels(scene, cov, bound):
    """x → x + c, x' → x' + c': H → T' H T⁻¹, the bound through the Jacobian of that map of
    the representatives; the pose (K → T K) and the jointly normalised bound do not change."""
    c, cp = np.array([130.0, -75.0]), np.array([-40.0, 210.0])
    T, Tp = np.eye(3), np.eye(3)
    T[:2, 2], Tp[:2, 2] = c, cp
    Ti = np.linalg.inv(T)
    Hs = np.stack([Tp @ np.asarray(H) @ Ti for H in scene.Hs])
    B = hh.kcr_bound_joint(Hs, (scene.x + c, scene.xp + cp, np.ones((M, N), bool)), point_cov=cov,
                           K1=T @ np.asarray(scene.K), K2=Tp @ np.asarray(scene.Kp))

    def move(h):
        G = jnp.asarray(Tp) @ h.reshape(3, 3) @ jnp.asarray(Ti)
        return (G / jnp.linalg.norm(G)).reshape(9)

    J = np.zeros((9 * M, 9 * M))
    for i in range(M):
        h = _rep(scene.Hs[i]).reshape(9)
        s = np.sign(np.linalg.det(Tp @ h.reshape(3, 3) @ Ti))
        J[9 * i:9 * i + 9, 9 * i:9 * i + 9] = s * np.asarray(jax.jacfwd(move)(jnp.asarray(h)))
    assert _rel(B.H, J @ np.asarray(bound.H) @ J.T) < 1e-8
    assert _rel(B.H_normalized, bound.H_normalized) < 1e-8
    assert _rel(B.pose, bound.pose) < 1e-8


def test_noise_forms(scene, cov, bound):
    padded = _padded(scene)
    kw = dict(K1=scene.K, K2=scene.Kp)
    V = hh.kcr_bound_joint(scene.Hs, padded, sigma=1.5, **kw)
    iso = np.broadcast_to(2.25 * np.eye(4), (M, N, 4, 4))
    assert _rel(hh.kcr_bound_joint(scene.Hs, padded, point_cov=iso, **kw).H, V.H) < 1e-12
    assert _rel(hh.kcr_bound_joint(scene.Hs, padded, sigma=3.0, **kw).pose, 4.0 * V.pose) < 1e-12
    Vs = hh.kcr_bound_joint(scene.Hs, padded, sigmas=(0.3, 3.0), **kw)
    diag = np.broadcast_to(np.diag([0.09, 0.09, 9.0, 9.0]), (M, N, 4, 4))
    assert _rel(hh.kcr_bound_joint(scene.Hs, padded, point_cov=diag, **kw).H, Vs.H) < 1e-12
    assert _rel(Vs.H, V.H) > 0.1 and _rel(bound.H, V.H) > 0.1  # the noise model matters
    # a list of planes with unequal n_i and per-plane covariances = the padded form with a mask
    keep = [N, N - 2, N - 3]
    planes = [(scene.x[i, :k], scene.xp[i, :k]) for i, k in enumerate(keep)]
    B = hh.kcr_bound_joint(scene.Hs, planes, point_cov=[cov[i, :k] for i, k in enumerate(keep)], **kw)
    mask = np.arange(N)[None, :] < np.array(keep)[:, None]
    junk = np.where(mask[..., None], np.asarray(scene.x), 1e4)
    cj = np.where(mask[..., None, None], cov, np.nan)
    Bm = hh.kcr_bound_joint(scene.Hs, (junk, scene.xp, mask), point_cov=cj, **kw)
    assert _rel(Bm.H, B.H) < 1e-10 and _rel(Bm.pose, B.pose) < 1e-10
    assert np.trace(B.H) > np.trace(bound.H)  # fewer points: a larger bound


def test_bad_arguments(scene):
    padded = _padded(scene)
    with pytest.raises(ValueError, match="Hs"):
        hh.kcr_bound_joint(scene.Hs[:2], padded)
    with pytest.raises(ValueError, match="Hs"):
        hh.kcr_bound_joint(scene.Hs[:, :2], padded)
    bad = np.asarray(scene.Hs).copy()
    bad[1] = bad[1] + 0.05 * np.random.default_rng(0).normal(size=(3, 3))
    with pytest.raises(ValueError, match="Hs: not consistent"):
        hh.kcr_bound_joint(bad, padded, K1=scene.K, K2=scene.Kp)
    with pytest.raises(ValueError, match="at most one"):
        hh.kcr_bound_joint(scene.Hs, padded, sigma=1.0, point_cov=np.broadcast_to(np.eye(4), (M, N, 4, 4)))
    with pytest.raises(ValueError, match="point_cov"):
        hh.kcr_bound_joint(scene.Hs, padded, point_cov=np.broadcast_to(np.eye(4), (M, N - 1, 4, 4)))
    with pytest.raises(ValueError, match="sigma"):
        hh.kcr_bound_joint(scene.Hs, padded, sigma=-1.0)
    with pytest.raises(ValueError, match="K2"):
        hh.kcr_bound_joint(scene.Hs, padded, K1=scene.K)
    with pytest.raises(ValueError, match="K1"):
        hh.kcr_bound_joint(scene.Hs, padded, K1=np.eye(2), K2=scene.Kp)
    with pytest.raises(ValueError, match="K1, K2"):
        hh.kcr_bound_joint(scene.Hs[:1], [(scene.x[0], scene.xp[0])], K1=scene.K, K2=scene.Kp)
    K = np.asarray(scene.K).copy()
    K[0, 0] *= 1.3  # another focal length: the Hs are not calibrated by it
    with pytest.raises(ValueError, match="K1, K2"):
        hh.kcr_bound_joint(scene.Hs, padded, K1=K, K2=scene.Kp)
    with pytest.raises(ValueError, match="planes"):
        hh.kcr_bound_joint(scene.Hs, (scene.x[:, :3], scene.xp[:, :3], np.ones((M, 3), bool)))
