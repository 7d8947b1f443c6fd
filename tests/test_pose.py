"""decompose_homography: noise-free recovery, cheirality, λH invariance, OpenCV, covariance.

Scenes are built here with seeded NumPy (convention of hetero_h.pose: X₂ = R X₁ + t, plane
nᵀX₁ = d, H = K₂(R + t nᵀ/d)K₁⁻¹), with points in front of both cameras. One jitted program
per call pattern, reused across scenes.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h.pose import decompose_homography, rotation_vector
from hetero_h.status import Status

N_PTS = 40


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * A + (1 - np.cos(angle)) * A @ A


def _K(rng):
    f = rng.uniform(500, 700)
    return np.array([[f, 0, 320 + rng.uniform(-10, 10)], [0, f * rng.uniform(0.98, 1.02), 240], [0, 0, 1.0]])


def _scene(rng, n_pts=N_PTS, same_k=False):
    """R, t, n, d, K1, K2, H and n_pts points of the plane seen in front of both cameras."""
    while True:
        K1 = _K(rng)
        K2 = K1 if same_k else _K(rng)
        R = _rot(rng.normal(size=3), np.deg2rad(rng.uniform(2, 20)))
        tilt_axis = np.array([*rng.normal(size=2), 0.0])
        n = _rot(tilt_axis, np.deg2rad(rng.uniform(0, 50))) @ np.array([0, 0, 1.0])
        d = rng.uniform(3, 8)
        t = rng.normal(size=3)
        t *= rng.uniform(0.5, 2.0) / np.linalg.norm(t)
        px = np.column_stack([rng.uniform(0, 640, 400), rng.uniform(0, 480, 400), np.ones(400)])
        m1 = px @ np.linalg.inv(K1).T
        z1 = d / (m1 @ n)
        X2 = (z1[:, None] * m1) @ R.T + t
        ok = (z1 > 0) & (X2[:, 2] > 0)
        if ok.sum() < n_pts or np.linalg.det(R + np.outer(t, n) / d) <= 0:
            continue
        idx = np.flatnonzero(ok)[:n_pts]
        xp = X2[idx] @ K2.T
        H = K2 @ (R + np.outer(t, n) / d) @ np.linalg.inv(K1)
        return dict(R=R, t=t / d, n=n, K1=K1, K2=K2, H=H, x=px[idx, :2], xp=xp[:, :2] / xp[:, 2:])


def _errors(Rs, ts, ns, s):
    """(4, 3): per solution the rotation angle of Rᵀ R_true, ‖t − t_true‖, the angle of n."""
    Rs, ts, ns = map(np.asarray, (Rs, ts, ns))
    c = (np.einsum("kij,ij->k", Rs, s["R"]) - 1) / 2
    w = np.einsum("kji,jl->kil", Rs, s["R"])
    sin = np.linalg.norm(np.stack([w[:, 2, 1] - w[:, 1, 2], w[:, 0, 2] - w[:, 2, 0], w[:, 1, 0] - w[:, 0, 1]], 1), axis=1) / 2
    ang = np.arctan2(sin, c)
    nc = np.cross(ns, s["n"])
    nang = np.arctan2(np.linalg.norm(nc, axis=1), ns @ s["n"])
    return np.stack([ang, np.linalg.norm(ts - s["t"], axis=1), nang], 1)


_with_points = jax.jit(lambda H, K1, K2, x, xp: decompose_homography(H, K1, K2, x=x, xp=xp))
_plain = jax.jit(lambda H, K1, K2: decompose_homography(H, K1, K2))
_with_cov = jax.jit(lambda H, K1, K2, C: decompose_homography(H, K1, K2, cov=C))


def _pose_of(H, K1, K2):
    """(4, 9) `(rotvec, t/d, n)` of every solution, jitted (the FD reference and Monte Carlo)."""
    Rs, ts, ns, _ = decompose_homography(H, K1, K2)
    return jnp.concatenate([jax.vmap(rotation_vector)(Rs), ts, ns], axis=1)


_pose_jit = jax.jit(_pose_of)
_pose_batch = jax.jit(jax.vmap(_pose_of, in_axes=(0, None, None)))


@pytest.fixture(scope="module")
def scenes():
    rng = np.random.default_rng(27)
    return [_scene(rng) for _ in range(150)]


def test_true_solution_among_returned(scenes):
    worst = np.zeros(3)
    for s in scenes:
        Rs, ts, ns, info = _with_points(s["H"], s["K1"], s["K2"], s["x"], s["xp"])
        assert int(info.status) == Status.OK
        e = _errors(Rs, ts, ns, s)
        k = np.argmin(e.sum(1))
        worst = np.maximum(worst, e[k])
        R = np.asarray(Rs)
        assert np.abs(np.einsum("kji,kjl->kil", R, R) - np.eye(3)).max() < 1e-12
        assert np.allclose(np.linalg.det(R), 1.0, atol=1e-12)
        assert np.allclose(np.linalg.norm(np.asarray(ns), axis=1), 1.0, atol=1e-12)
        assert np.all(np.asarray(ns)[:2, 2] > 0)
        np.testing.assert_allclose(np.asarray(ns)[2:], -np.asarray(ns)[:2], atol=0)
    assert np.all(worst <= 1e-9), worst  # rad, t/d units, rad


def test_cheirality_selects_the_true_solution(scenes):
    true_passes = correct = unambiguous = n_pass2 = 0
    for s in scenes:
        Rs, ts, ns, info = _with_points(s["H"], s["K1"], s["K2"], s["x"], s["xp"])
        k = int(np.argmin(_errors(Rs, ts, ns, s).sum(1)))
        passes = np.asarray(info.passes)
        true_passes += bool(passes[k])
        n_pass2 += int(passes.sum()) <= 2
        if not bool(info.ambiguous):
            unambiguous += 1
            correct += int(info.selected) == k
        else:
            assert passes[k] and passes.sum() == 2
    n = len(scenes)
    assert true_passes == n  # the true solution always passes
    assert n_pass2 == n  # visibility keeps at most one of each ±n pair
    assert correct >= 0.99 * unambiguous  # unambiguous scenes: cheirality picks the true one
    assert unambiguous >= 0.2 * n, (unambiguous, n)


def test_scale_and_sign_invariance(scenes):
    s = scenes[0]
    ref = _plain(s["H"], s["K1"], s["K2"])
    for lam in (-1.0, 1e-4, -3.7e5, 1.0 / s["H"][2, 2]):
        out = _plain(lam * s["H"], s["K1"], s["K2"])
        for a, b in zip(ref[:3], out[:3], strict=True):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12)
    out = _plain(s["H"], -2.0 * s["K1"], 5.0 * s["K2"])  # intrinsics at any scale
    for a, b in zip(ref[:3], out[:3], strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12)


def test_matches_opencv_up_to_order():
    cv2 = pytest.importorskip("cv2", reason="OpenCV (cv2) is not installed")
    rng = np.random.default_rng(5)
    worst = 0.0
    for _ in range(20):
        s = _scene(rng, same_k=True)
        Rs, ts, ns, _ = _plain(s["H"], s["K1"], s["K1"])
        _, Rc, tc, nc = cv2.decomposeHomographyMat(s["H"], s["K1"])
        ours = np.concatenate([np.asarray(Rs).reshape(4, 9), np.asarray(ts), np.asarray(ns)], 1)
        theirs = np.concatenate([np.reshape(Rc, (-1, 9)), np.reshape(tc, (-1, 3)), np.reshape(nc, (-1, 3))], 1)
        assert theirs.shape == (4, 15)
        dist = np.abs(ours[:, None] - theirs[None]).max(-1)  # (ours, cv2)
        assert sorted(np.argmin(dist, 1).tolist()) == [0, 1, 2, 3]  # a one-to-one match
        worst = max(worst, dist.min(1).max())
    assert worst < 1e-9, worst


def test_cheirality_matches_opencv_filter():
    """Our `passes` equals `cv2.filterHomographyDecompByVisibleRefpoints` on rectified points
    (`K⁻¹(x, 1)` dehomogenised; OpenCV tests `nᵀm₁ > 0` and `(Rn)ᵀm₂ > 0`)."""
    cv2 = pytest.importorskip("cv2", reason="OpenCV (cv2) is not installed")
    rng = np.random.default_rng(8)
    sizes = []
    for _ in range(20):
        s = _scene(rng, same_k=True)
        Rs, ts, ns, info = _with_points(s["H"], s["K1"], s["K1"], s["x"], s["xp"])
        _, Rc, tc, nc = cv2.decomposeHomographyMat(s["H"], s["K1"])
        Ki = np.linalg.inv(s["K1"])
        rect = [(np.column_stack([p, np.ones(len(p))]) @ Ki.T)[:, None, :2].astype(np.float32) for p in (s["x"], s["xp"])]
        keep = cv2.filterHomographyDecompByVisibleRefpoints(Rc, nc, rect[0], rect[1])
        keep = set() if keep is None else set(np.ravel(keep).tolist())
        dist = np.abs(np.asarray(ns)[:, None] - np.reshape(nc, (-1, 3))[None]).max(-1)
        ours = {int(np.argmin(dist[k])) for k in np.flatnonzero(np.asarray(info.passes))}
        assert ours == keep, (ours, keep)
        sizes.append(len(keep))
    assert 1 in sizes and 2 in sizes, sizes  # both outcomes occur: the comparison discriminates


def test_pure_rotation_is_degenerate_with_valid_rotation():
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R = _rot([0.3, -1.0, 0.2], 0.25)
    Rs, ts, ns, info = _plain(K @ R @ np.linalg.inv(K), K, K)
    assert int(info.status) == Status.DEGENERATE
    assert np.abs(np.asarray(Rs) - R).max() < 1e-12
    assert np.all(np.asarray(ts) == 0) and np.all(np.isnan(np.asarray(ns)))
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 480, (N_PTS, 2))
    *_, info = _with_points(K @ R @ np.linalg.inv(K), K, K, x, x)
    assert int(info.selected) == 0 and not bool(info.ambiguous) and not np.asarray(info.passes).any()


@pytest.mark.parametrize("a", [0.3, -0.3])
def test_motion_along_the_normal(a):
    """Rᵀt ∥ n: a repeated singular value (s₂ = s₃ for a > 0, s₁ = s₂ for a < 0); the pairs
    coincide, the values hold to ~sqrt(eps), the covariance is NaN."""
    K = np.array([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    R = _rot([0.3, -1.0, 0.2], 0.25)
    n = _rot([1, 0.5, 0], 0.4) @ np.array([0, 0, 1.0])
    t = a * R @ n
    H = K @ (R + np.outer(t, n)) @ np.linalg.inv(K)
    C = 1e-8 * (np.eye(9) - np.outer(H.ravel(), H.ravel()) / np.sum(H**2))
    Rs, ts, ns, info = _with_cov(H, K, K, C)
    e = _errors(Rs, ts, ns, dict(R=R, t=t, n=n))
    assert int(info.status) == Status.OK
    assert e[:2].max() < 1e-7  # both of the n₃ > 0 pair are the true solution
    assert np.all(np.isnan(np.asarray(info.cov)))


def test_vmap_takes_no_lapack_and_equals_single(scenes):
    args = (np.stack([s["H"] for s in scenes[:3]]), scenes[0]["K1"], scenes[0]["K2"])
    assert "lapack" in _pose_jit.lower(args[0][0], *args[1:]).as_text().lower()  # the check sees it
    assert "lapack" not in _pose_batch.lower(*args).as_text().lower()
    P = np.asarray(_pose_batch(*args))
    for i in range(3):
        np.testing.assert_allclose(P[i], np.asarray(_pose_jit(args[0][i], *args[1:])), rtol=0, atol=1e-11)


def test_bad_input_eager_raises_and_jit_reports():
    K = np.eye(3)
    H = np.eye(3) + 0.1
    with pytest.raises(ValueError, match="H must have shape"):
        decompose_homography(np.eye(4), K, K)
    with pytest.raises(ValueError, match="K2 must have shape"):
        decompose_homography(H, K, np.eye(2))
    with pytest.raises(ValueError, match="H contains NaN"):
        decompose_homography(np.where(np.eye(3) > 0, np.nan, H), K, K)
    with pytest.raises(ValueError, match="K1"):
        decompose_homography(H, np.zeros((3, 3)), K)
    with pytest.raises(ValueError, match="x must have shape"):
        decompose_homography(H, K, K, x=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="cov must have shape"):
        decompose_homography(H, K, K, cov=np.eye(8))
    *_, info = _plain(np.full((3, 3), np.nan), K, K)
    assert int(info.status) == Status.NONFINITE_INPUT


@pytest.fixture(scope="module")
def noisy_fit():
    """A well-conditioned scene and the first-order covariance of its normalised DLT at
    σ = 0.5 px on 40 points (hetero_h.fit on the noise-free points with sigma given)."""
    s = _scene(np.random.default_rng(11))
    f = hh.fit(s["x"], s["xp"], sigma=0.5)
    return s, np.asarray(f.H), np.asarray(f.cov)


def test_covariance_matches_finite_differences(noisy_fit):
    s, H, C = noisy_fit
    *_, info = _with_cov(H, s["K1"], s["K2"], C)
    # central differences along the columns of a square root L of C (L Lᵀ = C): the entries of
    # h differ by 1e6 in size (pixels), so coordinate steps would be badly scaled
    w, V = np.linalg.eigh(C)
    L = V * np.sqrt(np.clip(w, 0, None))
    h, eps = H.reshape(9), 1e-3
    D = np.stack([(np.asarray(_pose_jit((h + eps * l).reshape(3, 3), s["K1"], s["K2"]))
                   - np.asarray(_pose_jit((h - eps * l).reshape(3, 3), s["K1"], s["K2"]))) / (2 * eps)
                  for l in L.T], axis=-1)  # (4, 9, 9): J L
    ref = np.einsum("kij,kmj->kim", D, D)
    cov = np.asarray(info.cov)
    rel = np.linalg.norm(cov - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))
    assert rel.max() < 1e-5, rel


def test_covariance_vs_monte_carlo_nees(noisy_fit):
    """NEES of (rotvec, t/d, n) of the true solution over Monte Carlo draws of h ~ N(h, C).
    Dimension 8 = 9 − 1 gauge (n is a unit vector: no variance along n; equally, H has 8
    degrees of freedom). Mean NEES of N draws: 8 ± sqrt(2·8/N); the bound is 10 % of 8."""
    s, H, C = noisy_fit
    _, _, _, info = _with_cov(H, s["K1"], s["K2"], C)
    p0 = np.asarray(_pose_jit(H, s["K1"], s["K2"]))
    e0 = _errors(*_plain(H, s["K1"], s["K2"])[:3], s)
    k = int(np.argmin(e0.sum(1)))
    w, V = np.linalg.eigh(C)
    L = V * np.sqrt(np.clip(w, 0, None))
    N = 2000
    z = np.random.default_rng(3).standard_normal((N, 9))
    hs = H.reshape(9) + z @ L.T
    P = np.asarray(_pose_batch(hs.reshape(N, 3, 3), s["K1"], s["K2"]))[:, k]
    Ck = np.asarray(info.cov)[k]
    assert np.linalg.matrix_rank(Ck, tol=1e-9 * np.abs(Ck).max()) == 8
    e = P - p0[k]
    nees = np.einsum("ni,ij,nj->n", e, np.linalg.pinv(Ck, rcond=1e-9, hermitian=True), e)
    se = np.sqrt(2 * 8 / N)  # 0.089: the 10 % bound (0.8) is 9 standard errors
    assert abs(nees.mean() - 8) <= 0.8, (nees.mean(), se)
    # and the vmapped (Jacobi SVD) route equals the single-instance (LAPACK) one
    np.testing.assert_allclose(P[0], np.asarray(_pose_jit(hs[0].reshape(3, 3), s["K1"], s["K2"]))[k], atol=1e-10)
