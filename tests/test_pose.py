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


def _import_without_crash_handlers(name):
    """Import a peer (skip when absent) and put back the default handling of crash signals:
    pycolmap installs glog's failure handler for SIGSEGV, SIGABRT, SIGBUS, SIGFPE, SIGILL and
    SIGTERM at import, and that handler (it calls `backtrace()` inside the signal) deadlocked a
    suite worker that crashed later in the same process, where it should have ended it.
    Python's fault handler (pytest's) is installed again on top."""
    import faulthandler
    import signal
    import sys

    mod = pytest.importorskip(name, reason=f"{name} is not installed")
    for sig in (signal.SIGSEGV, signal.SIGABRT, signal.SIGBUS, signal.SIGFPE, signal.SIGILL, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    faulthandler.enable(file=sys.__stderr__, all_threads=True)
    return mod


def test_matches_pycolmap_up_to_its_normal_sign():
    """`pycolmap.pose_from_homography_matrix` (COLMAP's decomposition and cheirality pick, its
    `[R | t]` with `t = t/d`, its normal `−n`: COLMAP's plane `nᵀX + d = 0`) returns one of our
    solutions to 1e-9, and one that passes our cheirality test; where only one passes
    (not `ambiguous`), it is our selected solution. 40 random scenes (two intrinsics)."""
    pycolmap = _import_without_crash_handlers("pycolmap")
    rng = np.random.default_rng(11)
    worst, unique = 0.0, 0
    for _ in range(40):
        s = _scene(rng)
        Rs, ts, ns, info = _with_points(s["H"], s["K1"], s["K2"], s["x"], s["xp"])
        rays = [np.column_stack([p, np.ones(len(p))]) @ np.linalg.inv(K).T for p, K in ((s["x"], s["K1"]), (s["xp"], s["K2"]))]
        out = pycolmap.pose_from_homography_matrix(s["H"], s["K1"], s["K2"], rays[0], rays[1])
        P = np.asarray(out["cam2_from_cam1"].matrix())
        theirs = np.concatenate([P[:, :3].ravel(), P[:, 3], -np.asarray(out["normal"])])
        ours = np.concatenate([np.asarray(Rs).reshape(4, 9), np.asarray(ts), np.asarray(ns)], 1)
        dist = np.abs(ours - theirs).max(1)
        k = int(np.argmin(dist))
        worst = max(worst, dist[k])
        assert bool(np.asarray(info.passes)[k])
        if not bool(info.ambiguous):
            unique += 1
            assert k == int(info.selected)
    assert worst < 1e-9, worst
    assert unique >= 5, unique  # the selection is compared on enough scenes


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


# --------------------------------------------------------------------------------------------
# joint_pose: one motion from several planes (issue 27 item 2)
#
# Scenes from hetero_h.synthetic (the SPEC §5 protocol, calibrated cameras K, Kp known, the
# convention of hetero_h.pose). One shape for every call (3 planes × 20 points, padded form),
# so each method compiles once: the shape of tests/test_joint.py, whose joint weighted fit
# (the start of joint_pose) is then one shared compiled program.

from hetero_h import montecarlo as mc  # noqa: E402
from hetero_h import synthetic as syn  # noqa: E402
from hetero_h.pose import joint_pose  # noqa: E402

JM, JN = 3, 20
J_SIGMA = 0.5


def _jscene(seed):
    sc = syn.random_scene(jax.random.key(seed), syn.SceneConfig.szpak(n_planes=JM, points_per_plane=JN))
    assert bool(np.all(sc.visible))
    return sc


def _jtruth(sc):
    """`(R, t/‖t‖, N (m, 3))` with `N_i = n_i ‖t‖ / d_i`, and θ = (rotvec, t, N) (6 + 3m,)."""
    tn = float(np.linalg.norm(sc.t))
    N = np.asarray(sc.normals) * tn / np.asarray(sc.distances)[:, None]
    R, t = np.asarray(sc.R), np.asarray(sc.t) / tn
    return R, t, N, np.concatenate([np.asarray(rotation_vector(jnp.asarray(R))), t, N.reshape(-1)])


def _jpad(x, xp):
    return (jnp.asarray(x), jnp.asarray(xp), jnp.ones((JM, JN), bool))


def _angle(Ra, Rb):
    """The angle of `Raᵀ Rb` (from the rotation vector: accurate near 0, unlike `arccos`)."""
    return float(np.linalg.norm(np.asarray(rotation_vector(jnp.asarray(np.asarray(Ra).T @ np.asarray(Rb))))))


def _theta(R, t, N):
    return np.concatenate([np.asarray(rotation_vector(jnp.asarray(R))), np.asarray(t), np.asarray(N).reshape(-1)])


@pytest.fixture(scope="module")
def jscenes():
    return [_jscene(s) for s in (3, 4, 5)]


@pytest.mark.parametrize("method", ["weighted", "ml"])
def test_joint_pose_noise_free_recovery(jscenes, method):
    """Noise-free matches: the shared motion and every N_i to 1e-9, the implied homographies
    equal the true ones, every point in front, χ² ≈ 0, and the covariance has rank 5 + 3m
    with `t` its null direction (‖t‖ = 1)."""
    for sc in jscenes:
        R, t, N, info = joint_pose(_jpad(sc.x, sc.xp), sc.K, sc.Kp, method=method, sigma=J_SIGMA)
        Rt, tt, Nt, _ = _jtruth(sc)
        assert int(info.status) == Status.OK
        assert _angle(R, Rt) < 1e-9
        assert np.abs(np.asarray(t) - tt).max() < 1e-9 and abs(np.linalg.norm(t) - 1) < 1e-12
        assert np.abs(np.asarray(N) - Nt).max() < 1e-9 * np.abs(Nt).max()
        assert np.abs(np.asarray(info.Hs) - np.asarray(sc.Hs)).max() < 1e-9
        assert np.all(np.asarray(info.n_in_front) == JN)
        assert float(info.chi2_per_dof) < 1e-12
        assert float(info.alt_chi2) > 9 and not bool(info.ambiguous)  # no other motion fits exact data
        C = np.asarray(info.cov)
        assert C.shape == (6 + 3 * JM,) * 2
        ev = np.linalg.eigvalsh(C)
        assert ev[0] > -1e-12 * ev[-1] and ev[1] > 1e-10 * ev[-1]  # rank 5 + 3m exactly
        g = np.zeros(6 + 3 * JM)
        g[3:6] = tt
        assert np.linalg.norm(C @ g) < 1e-9 * np.linalg.norm(C)


def test_joint_pose_two_planes_the_twin_start_loses_on_cost():
    """Two planes (20 points each, σ = 1 px; scene seed 4, noise draw 3, found by search): the
    candidate motion the planes' decompositions agree on best is a twin, and a fit from it
    alone converges 21° from the truth (χ²/dof 55). With the second start the kept motion is
    the true one (1.0°, well inside its own 99.99 % ellipse of χ²₃ = 21.1), the other fits
    worse by `alt_chi2` ≈ 267 (not ambiguous). Catches a single start, or keeping the fit of
    larger cost."""
    m, n, sigma = 2, 20, 1.0
    sc = syn.random_scene(jax.random.key(4), syn.SceneConfig.szpak(n_planes=m, points_per_plane=n))
    z = sigma * jax.random.normal(jax.random.key(4003), (2,) + sc.x.shape)
    R, _, _, info = joint_pose((sc.x + z[0], sc.xp + z[1], jnp.ones((m, n), bool)), sc.K, sc.Kp, sigma=sigma)
    e = np.asarray(rotation_vector(R)) - np.asarray(rotation_vector(sc.R))
    assert np.rad2deg(_angle(R, sc.R)) < 2.0
    assert e @ np.linalg.solve(np.asarray(info.cov)[:3, :3], e) < 21.1
    assert 100 < float(info.alt_chi2) < np.inf and not bool(info.ambiguous)
    assert float(info.chi2_per_dof) < 3


def test_joint_pose_keeps_the_motion_with_the_points_in_front():
    """Two planes of 20 points, σ = 1 px (scene seed 44, noise draw 5 of the key 44007, found
    by search): a twin motion fits the matches better but puts every point of one plane
    behind a camera; keeping the cheapest fit of two starts returned it (10.9° off). Of the
    fits from the four starts, those with the most points in front compete on cost.

    Draws 4, 10 and 12 of this scene: every start is 5–13° off (its planes' decompositions
    all are) and every fit ends 10–11° off with no point of one plane in front (a fit started
    at the truth ends 0.6–1.4° off, all points in front): returned as `DEGENERATE` with NaN,
    eagerly a `RuntimeError` naming the plane, never as OK. Catches a cheirality check that
    is dropped, or that counts all planes together (20 of 40 points are in front there)."""
    m, n, sigma = 2, 20, 1.0
    sc = syn.random_scene(jax.random.key(44), syn.SceneConfig.szpak(n_planes=m, points_per_plane=n))
    z = sigma * jax.random.normal(jax.random.key(44007), (2, 20) + sc.x.shape)
    mask = jnp.ones((m, n), bool)
    R, _, _, info = joint_pose((sc.x + z[0, 5], sc.xp + z[1, 5], mask), sc.K, sc.Kp, sigma=sigma)
    e = np.asarray(rotation_vector(R)) - np.asarray(rotation_vector(sc.R))
    assert e @ np.linalg.solve(np.asarray(info.cov)[:3, :3], e) < 21.1  # χ²₃ 99.99 %: the true basin (4.1°)
    assert np.all(np.asarray(info.n_in_front) >= n - 1)
    for d in (4, 10, 12):
        R, t, N, info = joint_pose((sc.x + z[0, d], sc.xp + z[1, d], mask), sc.K, sc.Kp, sigma=sigma,
                                   throw=False)
        assert int(info.status) == Status.DEGENERATE, d
        assert np.all(np.isnan(np.asarray(R))) and np.all(np.isnan(np.asarray(N))), d
        assert np.all(np.isnan(np.asarray(info.cov))) and np.all(np.isnan(np.asarray(info.Hs))), d
        assert sorted(np.asarray(info.n_in_front).tolist()) == [0, n], d  # the fit, reported
    with pytest.raises(RuntimeError, match="plane 0's points behind a camera \\(0 of 20"):
        joint_pose((sc.x + z[0, 4], sc.xp + z[1, 4], mask), sc.K, sc.Kp, sigma=sigma)


def test_joint_pose_sign_of_t_by_cheirality():
    """`(t, N_i)` and `(−t, −N_i)` give the same homographies, so the second start of the
    calibrated fit can reach the mirrored solution at the same cost; the sign with the points
    in front is kept. Scene seed 11 (3 planes × 20 points, σ = 0.5 px), noise draws 0–3 of the
    key 11000, found by search: without the sign check `t` came out reversed (`t·t_true < 0`)
    in 20 of 40 draws there."""
    sc = syn.random_scene(jax.random.key(11), syn.SceneConfig.szpak(n_planes=JM, points_per_plane=JN))
    z = J_SIGMA * jax.random.normal(jax.random.key(11000), (2, 4) + sc.x.shape)
    Rt, tt, Nt, _ = _jtruth(sc)
    for d in range(4):
        R, t, N, info = joint_pose(_jpad(sc.x + z[0, d], sc.xp + z[1, d]), sc.K, sc.Kp, sigma=J_SIGMA)
        assert float(np.asarray(t) @ tt) > np.cos(np.deg2rad(10.0)), d
        assert np.abs(np.asarray(N) - Nt).max() < 0.2 * np.abs(Nt).max(), d
        assert np.all(np.asarray(info.n_in_front) == JN), d


def test_joint_pose_equals_decomposition_noise_free(jscenes):
    """At noise-free data each plane's own decomposition (`decompose_homography` of its true
    H with its points) has a passing solution equal to the joint one: the same R, `t/d`
    along `t` with `N_i = n_i ‖t/d‖`; where cheirality is unambiguous it is `selected`."""
    for sc in jscenes:
        R, t, N, _ = joint_pose(_jpad(sc.x, sc.xp), sc.K, sc.Kp)
        for i in range(JM):
            Rs, ts, ns, info = _with_points(sc.Hs[i] * (-1.0) ** i * 10.0**i, sc.K, sc.Kp, sc.x[i], sc.xp[i])
            ts, ns = np.asarray(ts), np.asarray(ns)
            s = np.linalg.norm(ts, axis=1)
            err = [max(np.abs(np.asarray(Rs[k]) - np.asarray(R)).max(), np.abs(ts[k] / s[k] - np.asarray(t)).max(),
                       np.abs(ns[k] * s[k] - np.asarray(N[i])).max()) for k in range(4)]
            k = int(np.argmin(err))
            assert err[k] < 1e-9 and bool(np.asarray(info.passes)[k])
            if not bool(info.ambiguous):
                assert int(info.selected) == k


@pytest.fixture(scope="module")
def jnoisy(jscenes):
    sc = jscenes[0]
    x, xp = sc.noisy(jax.random.key(11), sigma=1.0)
    return sc, np.asarray(x), np.asarray(xp)


def test_joint_pose_invariances(jnoisy):
    """Noisy data (σ = 1 px): reordering the planes permutes N and keeps (R, t); intrinsics at
    any scale change nothing; the implied homographies are an exactly calibrated family:
    each one, at any scale λ_i and sign, decomposes into the shared (R, t) with its N_i."""
    sc, x, xp = jnoisy
    R, t, N, info = joint_pose(_jpad(x, xp), sc.K, sc.Kp, throw=False)
    assert int(info.status) == Status.OK
    perm = [2, 0, 1]
    R2, t2, N2, _ = joint_pose(_jpad(x[perm], xp[perm]), -3.0 * np.asarray(sc.K), 0.01 * np.asarray(sc.Kp))
    np.testing.assert_allclose(np.asarray(R2), np.asarray(R), atol=1e-8)
    np.testing.assert_allclose(np.asarray(t2), np.asarray(t), atol=1e-8)
    np.testing.assert_allclose(np.asarray(N2), np.asarray(N)[perm], atol=1e-8 * np.abs(np.asarray(N)).max())
    for i, lam in enumerate((-2.0, 1e-3, 7.5e4)):
        Rs, ts, ns, _ = _plain(lam * np.asarray(info.Hs[i]), sc.K, sc.Kp)
        s = np.linalg.norm(np.asarray(ts), axis=1)
        err = [max(np.abs(np.asarray(Rs[k]) - np.asarray(R)).max(), np.abs(np.asarray(ts[k]) / s[k] - np.asarray(t)).max(),
                   np.abs(np.asarray(ns[k]) * s[k] - np.asarray(N[i])).max()) for k in range(4)]
        assert min(err) < 1e-10, err
    # and the noisy joint pose is closer to the truth than the worst single plane's rotation
    Rt = _jtruth(sc)[0]
    assert _angle(R, Rt) < np.deg2rad(2.0)


@pytest.mark.parametrize("method", ["weighted", "ml"])
def test_joint_pose_cov_matches_finite_differences(jscenes, method):
    """The first-order covariance at noise-free data equals `σ² J Jᵀ` with `J` the central
    finite-difference Jacobian of θ through the whole call with respect to the 4·m·n point
    coordinates (an independent route: the DLT, the per-plane covariances of eq. 23 and the
    solver's derivative are all bypassed)."""
    sc = jscenes[0]
    x0, xp0 = np.asarray(sc.x), np.asarray(sc.xp)
    _, _, _, info = joint_pose(_jpad(x0, xp0), sc.K, sc.Kp, method=method, sigma=J_SIGMA)
    eps = 1e-3
    cols = []
    for view in range(2):
        for idx in np.ndindex(JM, JN, 2):
            out = []
            for s in (eps, -eps):
                a, b = x0.copy(), xp0.copy()
                (a if view == 0 else b)[idx] += s
                R, t, N, _ = joint_pose(_jpad(a, b), sc.K, sc.Kp, method=method, sigma=J_SIGMA, return_cov=False)
                out.append(_theta(R, t, N))
            cols.append((out[0] - out[1]) / (2 * eps))
    J = np.stack(cols, axis=1)
    ref = J_SIGMA**2 * J @ J.T
    C = np.asarray(info.cov)
    # measured 5e-10 ("weighted") and 9e-8 ("ml": its solution is resolved to ~1e-10 px)
    tol = 1e-8 if method == "weighted" else 1e-6
    assert np.linalg.norm(C - ref) < tol * np.linalg.norm(ref), np.linalg.norm(C - ref) / np.linalg.norm(ref)


J_MC_TRIALS = 300


@pytest.fixture(scope="module")
def jmc(jscenes):
    """Monte Carlo at σ = 0.5 px about scene 0 (`mc.run`: one vmapped program, i.i.d. noise on
    all four coordinates): per trial θ (6 + 3m) and the status."""
    sc = jscenes[0]
    mask = jnp.ones((JM, JN), bool)

    def est(xf, xpf):
        R, t, N, info = joint_pose((xf.reshape(JM, JN, 2), xpf.reshape(JM, JN, 2), mask), sc.K, sc.Kp,
                                   sigma=J_SIGMA, return_cov=False, throw=False)
        return jnp.concatenate([rotation_vector(R), t, N.reshape(-1), info.status[None].astype(R.dtype)])

    res = mc.run(est, sc.x.reshape(-1, 2), sc.xp.reshape(-1, 2), mc.iid(J_SIGMA), trials=J_MC_TRIALS,
                 key=jax.random.key(5), chunk_size=J_MC_TRIALS, progress=False, store_samples=True)
    assert res.n_failed == 0
    return sc, np.asarray(res.samples)


def test_joint_pose_cov_vs_monte_carlo_nees(jmc):
    """NEES `eᵀ C⁺ e` of θ over the Monte Carlo trials, C the first-order covariance at the
    truth (rank 5 + 3m = 14: pseudo-inverse): mean within k = 4 standard errors (the sample
    s.e. of the mean NEES, about 0.3 for 300 trials) of 14 (measured 14.00 ± 0.29)."""
    sc, Y = jmc
    assert np.all(Y[:, -1] == Status.OK)
    *_, th0 = _jtruth(sc)
    _, _, _, info = joint_pose(_jpad(sc.x, sc.xp), sc.K, sc.Kp, sigma=J_SIGMA)
    C = np.asarray(info.cov)
    e = Y[:, :-1] - th0
    nees = np.einsum("ni,ij,nj->n", e, np.linalg.pinv(C, rcond=1e-10, hermitian=True), e)
    dim = 5 + 3 * JM
    se = nees.std() / np.sqrt(len(nees))
    assert abs(nees.mean() - dim) < 4 * se, (nees.mean(), se)  # k = 4


def test_joint_pose_vmap_equals_single(jmc):
    """Under `vmap` (the Monte Carlo program): each trial equals the eager call on its points."""
    sc, Y = jmc
    keys = jax.random.split(jax.random.key(5), J_MC_TRIALS)
    noise = mc.iid(J_SIGMA)
    for trial in (0, 1):
        xn, xpn = noise(keys[trial], sc.x.reshape(-1, 2), sc.xp.reshape(-1, 2))
        R, t, N, _ = joint_pose(_jpad(np.asarray(xn).reshape(JM, JN, 2), np.asarray(xpn).reshape(JM, JN, 2)),
                                sc.K, sc.Kp, sigma=J_SIGMA, return_cov=False)
        np.testing.assert_allclose(Y[trial, :-1], _theta(R, t, N), atol=1e-9)


def test_joint_pose_bad_input(jscenes):
    sc = jscenes[0]
    pad = _jpad(sc.x, sc.xp)
    with pytest.raises(ValueError, match="method"):
        joint_pose(pad, sc.K, sc.Kp, method="svd")
    with pytest.raises(ValueError, match="return_cov"):
        joint_pose(pad, sc.K, sc.Kp, return_cov="full")
    with pytest.raises(ValueError, match="K1 must have shape"):
        joint_pose(pad, np.eye(2), sc.Kp)
    with pytest.raises(ValueError, match="K2"):
        joint_pose(pad, sc.K, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="at least 2"):
        joint_pose([(sc.x[0], sc.xp[0])], sc.K, sc.Kp)
    with pytest.raises(ValueError, match="give at most one"):
        joint_pose(pad, sc.K, sc.Kp, sigma=1.0, sigmas=(1.0, 1.0))
    with pytest.raises(ValueError, match="sigma"):
        joint_pose(pad, sc.K, sc.Kp, sigma=-1.0)
    with pytest.raises(TypeError, match="throw"):
        joint_pose(pad, sc.K, sc.Kp, throw="yes")


def test_joint_pose_unequal_planes_and_mask(jnoisy):
    """Planes of different sizes (a list of pairs, padded to the same shape with a mask) give
    the same answer as the padded form with that mask; masked points count nowhere (NaN
    padding included)."""
    sc, x, xp = jnoisy
    planes = [(x[0], xp[0]), (x[1][:14], xp[1][:14]), (x[2], xp[2])]
    R, t, N, info = joint_pose(planes, sc.K, sc.Kp, sigma=1.0)
    mask = np.ones((JM, JN), bool)
    mask[1, 14:] = False
    xn, xpn = x.copy(), xp.copy()
    xn[1, 14:], xpn[1, 14:] = np.nan, np.nan
    R2, t2, N2, info2 = joint_pose((jnp.asarray(xn), jnp.asarray(xpn), jnp.asarray(mask)), sc.K, sc.Kp, sigma=1.0)
    assert np.asarray(info.n_in_front).tolist() == [JN, 14, JN] == np.asarray(info2.n_in_front).tolist()
    np.testing.assert_allclose(_theta(R2, t2, N2), _theta(R, t, N), atol=1e-12)
    np.testing.assert_allclose(np.asarray(info2.cov), np.asarray(info.cov), rtol=1e-9, atol=1e-16)
    # 10 dof: χ²₁₀/10 lies in (0.2, 3.0) with probability 0.998 (a wrong cost scale fails it)
    assert int(info.dof) == 5 * JM - 5 and 0.2 < float(info.chi2_per_dof) < 3.0


def test_joint_pose_cov_vs_kcr_bound(jscenes):
    """At noise-free data the "ml" covariance (Schur complement of the calibrated bundle
    adjustment) is the calibrated KCR bound of `kcr_bound_joint` (an independent route: the
    per-plane information matrices of the bound, no solver), and the "weighted" one is at
    least the bound (PSD difference, to rounding) and within 1 % of it (measured 0.02–0.16 %)."""
    sc = jscenes[0]
    pad = _jpad(sc.x, sc.xp)
    B = np.asarray(hh.kcr_bound_joint(sc.Hs, pad, sigma=J_SIGMA, K1=sc.K, K2=sc.Kp).pose)
    Cm = np.asarray(joint_pose(pad, sc.K, sc.Kp, method="ml", sigma=J_SIGMA)[3].cov)
    Cw = np.asarray(joint_pose(pad, sc.K, sc.Kp, method="weighted", sigma=J_SIGMA)[3].cov)
    assert np.linalg.norm(Cm - B) < 1e-9 * np.linalg.norm(B)
    assert np.linalg.eigvalsh(Cw - B)[0] > -1e-9 * np.linalg.norm(B)
    assert np.trace(B) < np.trace(Cw) < 1.01 * np.trace(B)
