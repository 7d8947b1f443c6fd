"""`hh.fit` / `Fit`, `to_h33` / `from_h33`, masks, λH invariance of every function that takes H,
and translation invariance of σ̂ and of the transfer covariance through Ξ (issue 8)."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import apply_h, near_collinear, rel, scene

import hetero_h as hh
from hetero_h import Status
from hetero_h.covariance import radial_correction

LAMBDAS = ("-1", "1/H33", "1e3")


def lam_of(H, which):
    return {"-1": -1.0, "1/H33": 1.0 / float(H[2, 2]), "1e3": 1e3}[which]


@pytest.fixture(scope="module")
def data():
    H0, x, xp = scene(np.random.default_rng(8), 30, sigma=1.0, perspective=True)
    f = hh.fit(x, xp)
    xq = np.random.default_rng(9).uniform(0, 640, size=(7, 2))
    return H0, x, xp, f, xq


# ------------------------------------------------------------------ fit equals the separate calls


def test_fit_equals_separate_calls(data):
    _, x, xp, f, xq = data
    H = hh.normalized_dlt(x, xp)
    Xi = hh.normalized_dlt_noise_jacobian(x, xp)
    nl = hh.estimate_noise_level(x, xp)
    np.testing.assert_allclose(f.H, H, rtol=0, atol=1e-14)
    np.testing.assert_allclose(f.Xi, Xi, rtol=1e-12, atol=1e-14 * np.abs(Xi).max())
    np.testing.assert_allclose(float(f.noise_level.sigma), float(nl.sigma), rtol=1e-12)
    C = hh.homography_covariance(Xi, sigma=nl.sigma)
    np.testing.assert_allclose(f.cov, C, rtol=1e-10, atol=1e-12 * np.abs(C).max())
    np.testing.assert_allclose(f.sigma, [nl.sigma, nl.sigma], rtol=1e-12)
    # given sigma: cov scaled by it, sigma field reports it
    g = hh.fit(x, xp, sigma=0.5)
    np.testing.assert_allclose(g.cov, hh.homography_covariance(Xi, sigma=0.5), rtol=1e-10, atol=1e-20)
    np.testing.assert_allclose(g.sigma, [0.5, 0.5])
    # sigma given as a NoiseLevel
    np.testing.assert_allclose(hh.fit(x, xp, sigma=nl).cov, f.cov, rtol=1e-12, atol=1e-20)
    # transfer and transfer covariance against the separate routes
    np.testing.assert_allclose(f.transfer(xq), hh.transfer(H, xq), rtol=1e-12)
    np.testing.assert_allclose(
        f.transfer_covariance(xq, point_noise=False), hh.transfer_covariance(H, C, xq), rtol=1e-9
    )


def test_fit_dlt_method_and_unknown_method(data):
    _, x, xp, _, _ = data
    g = hh.fit(x, xp, method="dlt")
    np.testing.assert_allclose(g.H, hh.dlt(x, xp), atol=1e-14)
    np.testing.assert_allclose(g.Xi, hh.dlt_noise_jacobian(x, xp), rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="method must be one of"):
        hh.fit(x, xp, method="ransac")


def test_transfer_covariance_against_jacfwd_both_directions(data):
    """J Σ Jᵀ with J = jax.jacfwd of the transfer w.r.t. (h, x) — an independent route for the
    forward and the inverse (view 2 → 1) transfer covariance, point noise included."""
    _, x, xp, f, xq = data
    Pi = np.asarray(f.point_cov)
    n = x.shape[0]
    Ch = np.asarray(f.Xi) @ np.kron(np.eye(n), Pi[0]) @ np.asarray(f.Xi).T
    s1, s2 = np.asarray(f.sigma)
    for inverse in (False, True):
        def tr(h, q, inverse=inverse):
            Hm = h.reshape(3, 3)
            Hm = jnp.linalg.inv(Hm) if inverse else Hm
            y = jnp.concatenate([q, jnp.ones((1,))]) @ Hm.T
            return y[:2] / y[2]
        h = jnp.asarray(f.H).reshape(9)
        pts = np.asarray(f.transfer(xq)) if inverse else xq  # points of the input view
        got = np.asarray(f.transfer_covariance(pts, inverse=inverse))
        s = s2 if inverse else s1
        # one compiled jacfwd for all the points (eager: re-traced per point)
        JH, JX = (np.asarray(a) for a in jax.jit(jax.vmap(jax.jacfwd(tr, argnums=(0, 1)), (None, 0)))(h, jnp.asarray(pts)))
        for i in range(len(pts)):
            Jh, Jx = JH[i], JX[i]
            want = Jh @ Ch @ Jh.T + s**2 * Jx @ Jx.T
            np.testing.assert_allclose(got[i], want, rtol=1e-9)


def test_fit_under_jit_and_vmap_with_masks():
    """Three point sets of different lengths padded to 40 (NaN padding in one): the batched
    `jit(vmap(fit))` equals the eager fit of each set. Lengths 30 and 40 are the ones of the
    other tests of this module (each eager shape compiles once)."""
    rng = np.random.default_rng(10)
    sets = [scene(rng, k, sigma=0.5) for k in (30, 40, 30)]
    nmax = 40
    X = np.zeros((3, nmax, 2))
    XP = np.zeros((3, nmax, 2))
    M = np.zeros((3, nmax), bool)
    for i, (_, a, b) in enumerate(sets):
        X[i, : len(a)], XP[i, : len(a)], M[i, : len(a)] = a, b, True
    X[0, 35:] = np.nan  # padding may hold anything
    batched = jax.jit(jax.vmap(lambda a, b, m: hh.fit(a, b, mask=m)))(X, XP, M)
    for i, (_, a, b) in enumerate(sets):
        one = hh.fit(a, b)
        np.testing.assert_allclose(batched.H[i], one.H, atol=1e-13)
        np.testing.assert_allclose(batched.cov[i], one.cov, rtol=1e-9, atol=1e-12 * np.abs(one.cov).max())
        np.testing.assert_allclose(batched.noise_level.sigma[i], one.noise_level.sigma, rtol=1e-10)
        assert np.all(np.asarray(batched.Xi[i]).reshape(9, nmax, 4)[:, len(a):] == 0)


# ------------------------------------------------------------------------------------ masks


@pytest.mark.parametrize("fn", ["dlt", "normalized_dlt", "dlt_noise_jacobian", "normalized_dlt_noise_jacobian", "estimate_noise_level"])
def test_mask_equals_kept_points(fn):
    """The masked call equals the call on the kept points only; masked columns of Ξ are 0.
    40 points, 10 masked: the kept call has the 30 points of the `data` tests (one eager shape)."""
    _, x, xp = scene(np.random.default_rng(11), 40, sigma=1.0)
    m = np.ones(40, bool)
    m[[1, 4, 9, 16, 20, 23, 27, 31, 36, 39]] = False
    x_pad = x.copy()
    x_pad[~m] = 1e9  # a far-away padding value must not matter
    f = getattr(hh, fn)
    got, want = f(x_pad, xp, mask=m), f(x[m], xp[m])
    if fn == "estimate_noise_level":
        np.testing.assert_allclose(got.sigma, want.sigma, rtol=1e-12)
        assert int(got.dof) == int(want.dof) == 2 * 30 - 8
    elif fn.endswith("jacobian"):
        G = np.asarray(got).reshape(9, 40, 4)
        assert np.all(G[:, ~m] == 0)
        np.testing.assert_allclose(G[:, m].reshape(9, -1), want, rtol=1e-9, atol=1e-11 * np.abs(want).max())
    else:
        np.testing.assert_allclose(got, want, atol=1e-13)


def test_mask_errors(data):
    _, x, xp, _, _ = data  # 30 points: the module's eager shape
    with pytest.raises(TypeError, match="mask must be a bool array"):
        hh.normalized_dlt(x, xp, mask=np.ones(30))
    with pytest.raises(ValueError, match=r"mask must have shape \(30,\)"):
        hh.normalized_dlt(x, xp, mask=np.ones(29, bool))
    m = np.zeros(30, bool)
    m[:3] = True
    with pytest.raises(ValueError, match="mask keeps 3 points; at least 4"):
        hh.normalized_dlt(x, xp, mask=m)
    H, info = jax.jit(lambda a, b, k: hh.normalized_dlt(a, b, mask=k, return_info=True))(x, xp, m)
    assert np.all(np.isnan(H)) and int(info.status) == Status.DEGENERATE


# ------------------------------------------------------------------------- λH invariance


@pytest.mark.parametrize("which", LAMBDAS)
def test_lambda_h_invariance_of_every_function_taking_h(data, which):
    _, x, xp, f, xq = data
    H = np.asarray(f.H)
    lam = lam_of(H, which)
    C = np.asarray(f.cov)
    Xi = np.asarray(f.Xi)

    def same(a, b, tol=1e-10):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=tol, atol=tol * np.abs(np.asarray(b)).max())

    same(hh.estimate_noise_level(x, xp, lam * H).sigma, hh.estimate_noise_level(x, xp, H).sigma)
    same(hh.estimate_noise_level(x, xp, lam * H, noise_jacobian=Xi).sigma, hh.estimate_noise_level(x, xp, H, noise_jacobian=Xi).sigma)
    same(hh.transfer_covariance(lam * H, C, xq), hh.transfer_covariance(H, C, xq))
    same(hh.transfer_covariance(lam * H, x=xq, Xi=Xi, sigma=1.0), hh.transfer_covariance(H, x=xq, Xi=Xi, sigma=1.0))
    for a, b in zip(hh.transfer_jacobians(lam * H, xq), hh.transfer_jacobians(H, xq), strict=True):
        same(a, b)
    for fn in (hh.transfer_error, hh.symmetric_transfer_error, hh.sampson_error):
        same(fn(lam * H, x, xp), fn(H, x, xp))
    same(hh.transfer(lam * H, xq), hh.transfer(H, xq))
    same(radial_correction(C, lam * H.reshape(9)).var_c, radial_correction(C, H.reshape(9)).var_c)
    for a, b in zip(hh.to_h33(lam * H, C), hh.to_h33(H, C), strict=True):
        same(a, b)


def test_radial_correction_projects_cross_terms_under_jit(data):
    """Under jit (no eager check) the part ⟂ h is `P C P`: var_c = ½‖P C P‖²_F even for a C
    computed at another h (the report's 8 directions only)."""
    _, x, xp, f, _ = data
    C = np.asarray(f.cov)
    h2 = np.asarray(f.H).reshape(9) + 0.05 * np.random.default_rng(3).normal(size=9)
    h2 /= np.linalg.norm(h2)
    P = np.eye(9) - np.outer(h2, h2)
    rc = jax.jit(radial_correction)(C, h2)
    np.testing.assert_allclose(float(rc.var_c), 0.5 * np.sum((P @ C @ P) ** 2), rtol=1e-12)
    with pytest.raises(ValueError, match="is not a covariance of h's representative"):
        radial_correction(C, h2)


def test_covariance_of_another_parameterisation_is_refused(data):
    """The case that gave 0.039 px instead of 0.638 px: C from H/H33 given as a covariance of h."""
    _, x, xp, f, xq = data
    H33, C33 = f.to_h33()
    with pytest.raises(ValueError, match=r"H33 = 1 parameterisation: convert it with hetero_h.from_h33"):
        hh.transfer_covariance(H33, C33, xq)
    H, C = hh.from_h33(H33, C33)
    np.testing.assert_allclose(hh.transfer_covariance(H33, C, xq), hh.transfer_covariance(f.H, f.cov, xq), rtol=1e-9)
    with pytest.raises(ValueError, match="is not a noise Jacobian of H's representative"):
        hh.estimate_noise_level(x, xp, f.H, noise_jacobian=np.asarray(f.Xi) + 1e-3 * np.asarray(f.H).reshape(9, 1))


# --------------------------------------------------------------------------- to_h33 / from_h33


def test_to_h33_against_jacfwd_and_round_trip(data):
    _, x, xp, f, _ = data
    H33, C33 = f.to_h33()
    h = jnp.asarray(f.H).reshape(9)
    J = np.asarray(jax.jacfwd(lambda v: v / v[8])(h))
    np.testing.assert_allclose(C33, J @ np.asarray(f.cov) @ J.T, rtol=1e-10, atol=1e-14 * np.abs(C33).max())
    assert float(H33[2, 2]) == 1.0
    assert np.abs(np.asarray(C33)[8]).max() <= 1e-12 * np.abs(C33).max()
    H, C = hh.from_h33(H33, C33)
    np.testing.assert_allclose(H, f.H, atol=1e-15)
    np.testing.assert_allclose(C, f.cov, rtol=1e-9, atol=1e-12 * np.abs(f.cov).max())
    with pytest.raises(ValueError, match="not a covariance in the H33 = 1 parameterisation"):
        hh.from_h33(H33, f.cov)


def test_to_h33_monte_carlo():
    """C₃₃ against the spread of H/H₃₃ over 4000 noisy refits: each whitened variance within
    k = 4 standard errors (s.e. of a variance of N Gaussian draws: √(2/N) ≈ 2.2%), plus the
    first-order model error (measured < 1% at σ = 0.3 px)."""
    H0, x0, xp0 = scene(np.random.default_rng(13), 40)
    sigma, N = 0.3, 4000
    f = hh.fit(x0, xp0 + 1e-9, sigma=sigma)  # the covariance at the (noise-free) truth
    _, C33 = f.to_h33()
    est = jax.jit(jax.vmap(lambda e: hh.to_h33(hh.normalized_dlt(x0 + e[:, :2], xp0 + e[:, 2:])).reshape(9)))
    hs = np.asarray(est(sigma * jax.random.normal(jax.random.key(5), (N, 40, 4))))
    w, V = np.linalg.eigh(np.asarray(C33)[:8, :8])
    z = (hs[:, :8] - hs[:, :8].mean(0)) @ V / np.sqrt(w)
    var = z.var(axis=0)
    assert np.all(np.abs(var - 1) < 4 * np.sqrt(2 / N) + 0.01), var


def test_to_h33_refuses_tiny_h33():
    H = np.array([[1.0, 0.2, 3.0], [0.1, 1.0, 2.0], [1e-3, 2e-3, 0.0]])
    with pytest.raises(ValueError, match="too small for the H33 = 1 parameterisation"):
        hh.to_h33(H)
    assert np.all(np.isnan(jax.jit(hh.to_h33)(H)))


# ------------------------------------------------------------------ translation invariance


@pytest.mark.parametrize("offset", [0.0, 1e3, 1e4, 1e5])
def test_translation_invariance_float64(offset):
    """Translating both views changes nothing: σ̂ (eq. 40, default Ξ and a given pixel Ξ) and the
    transfer covariance through Ξ, to ≤ 1e-6 relative at 1e5 px (the issue's bound)."""
    _, x, xp = scene(np.random.default_rng(14), 40, kind="patch", sigma=1.0, perspective=True)
    x = x * 300 / 80  # a 300-px region
    xp = apply_h(np.eye(3), xp) * 300 / 80
    o = np.array([offset, -0.6 * offset])
    ref = hh.fit(x, xp)
    g = hh.fit(x + o, xp + o)
    xq = x[:5]
    assert rel(g.noise_level.sigma, ref.noise_level.sigma) <= 1e-6
    assert rel(g.transfer_covariance(xq + o), ref.transfer_covariance(xq)) <= 1e-6
    s_pix = hh.estimate_noise_level(x + o, xp + o, g.H, noise_jacobian=g.Xi).sigma
    assert rel(s_pix, ref.noise_level.sigma) <= 1e-6
    tc = hh.transfer_covariance(g.H, x=xq + o, Xi=g.Xi, sigma=1.0)
    assert rel(tc, hh.transfer_covariance(ref.H, x=xq, Xi=ref.Xi, sigma=1.0)) <= 1e-6


@pytest.mark.parametrize("offset", [0.0, 1e3, 1e4])
def test_translation_invariance_float32(offset):
    """float32, 40 points in a 300-px region: σ̂ and the Fit's transfer covariance within 1e-2
    of the float64 values at offsets up to 1e4 px (was: σ̂ 0.379 for 0.993 and negative
    variances)."""
    _, x, xp = scene(np.random.default_rng(15), 40, kind="patch", sigma=1.0)
    x, xp = x * 300 / 80, xp * 300 / 80
    o = np.array([offset, 0.8 * offset])
    ref = hh.fit(x, xp)
    g = hh.fit(jnp.asarray(x + o, jnp.float32), jnp.asarray(xp + o, jnp.float32))
    assert rel(g.noise_level.sigma, ref.noise_level.sigma) <= 1e-2
    tc = np.asarray(g.transfer_covariance(jnp.asarray(x[:5] + o, jnp.float32)), np.float64)
    assert rel(tc, ref.transfer_covariance(x[:5])) <= 1e-2
    assert np.all(np.linalg.eigvalsh(tc) > 0)


def test_noise_level_reports_near_collinear_data():
    """Near-collinear points: σ̂ is unreliable and NoiseLevel says so through sv_ratio → 1
    (well-spread data: ≈ 0.02)."""
    rng = np.random.default_rng(16)
    x = near_collinear(rng, 30, 1.0)
    H = np.array([[1.0, 0.1, 5.0], [0.05, 0.9, -3.0], [1e-4, 2e-4, 1.0]])
    xp = apply_h(H, x) + 0.5 * rng.normal(size=(30, 2))
    nl = hh.estimate_noise_level(x + 0.5 * rng.normal(size=(30, 2)), xp)
    _, xs, xps = scene(rng, 30, sigma=0.5)
    good = hh.estimate_noise_level(xs, xps)
    assert float(nl.sv_ratio) > 0.5 > 0.1 > float(good.sv_ratio)
    assert int(nl.status) == Status.OK
    assert "sv_ratio=" in repr(nl) and "status=OK" in repr(nl) and "dof=52" in repr(nl)


def test_noise_jacobians_refuse_degenerate_configurations():
    """3 of 4 points collinear: the estimator raises, and so do its noise Jacobians (eager);
    under jit they are NaN, not a number of 1e11."""
    x = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [50.0, 80.0]])
    xp = x @ np.array([[1.1, 0.1], [-0.1, 0.9]]) + 3.0
    for fn in (hh.normalized_dlt, hh.normalized_dlt_noise_jacobian, hh.dlt_noise_jacobian):
        with pytest.raises(ValueError, match="degenerate configuration"):
            fn(x, xp)
    for fn in (hh.normalized_dlt_noise_jacobian, hh.dlt_noise_jacobian):
        assert np.all(np.isnan(jax.jit(fn)(x, xp)))


def test_too_few_points_message_names_five(data):
    """Issue 25 item 9: `fit` needs 5 points (σ̂ of eq. 40 needs 2n − 8 > 0); the message says
    so for 1 and for 4 points, and for a mask keeping 4."""
    _, x, xp, _, _ = data
    for n in (1, 4):
        with pytest.raises(ValueError, match=f"x has {n} points; at least 5 are needed"):
            hh.fit(x[:n], xp[:n])
    m = np.zeros(30, bool)
    m[:4] = True
    with pytest.raises(ValueError, match="mask keeps 4 points; at least 5 are needed"):
        hh.fit(x, xp, mask=m)


def test_fewer_than_five_distinct_matches_is_degenerate(data):
    """Issue 25 item 2: five matches of which two are the same are 4 distinct: no residual, so
    no σ̂: eagerly a ValueError naming the duplicate, under jit DEGENERATE with NaN (not σ̂ =
    5e-13 and status OK). The noise level's dof counts distinct matches."""
    _, x, xp, _, _ = data
    x5, xp5 = np.r_[x[:4], x[2:3]], np.r_[xp[:4], xp[2:3]]
    with pytest.raises(ValueError, match=r"4 distinct matches.*index 4.*copy of 2"):
        hh.fit(x5, xp5)
    f = jax.jit(hh.fit)(x5, xp5)
    assert int(f.info.status) == Status.DEGENERATE and int(f.noise_level.status) == Status.DEGENERATE
    assert np.all(np.isnan(f.H)) and np.isnan(float(f.noise_level.sigma))
    assert int(f.noise_level.dof) == 0 and int(f.n_duplicates) == 1
    # a mask that hides the copy: 4 kept, the count message
    m = np.ones(5, bool)
    m[4] = False
    fm = jax.jit(hh.fit)(x5, xp5, mask=m)
    assert int(fm.info.status) == Status.DEGENERATE and int(fm.n_duplicates) == 0


def test_in_graph_duplicate_count_equals_the_host_search():
    """`Fit.n_duplicates` (a sort and a neighbour count in the program) against the host's
    lexicographic search: a triple counts 2, a copy with a signed zero counts, a masked-out copy
    does not, a row equal in view 1 only does not, and the order of the matches is irrelevant."""
    fit_mod = sys.modules["hetero_h.fit"]
    rng = np.random.default_rng(21)
    x, xp = rng.uniform(0, 640, (40, 2)), rng.uniform(0, 640, (40, 2))
    x[[5, 6]], xp[[5, 6]] = x[1], xp[1]  # a triple
    x[2, 0], xp[2] = 0.0, xp[30]
    x[30], x[30, 0] = x[2], -0.0  # a copy of row 2 up to the sign of zero
    x[11], xp[11] = x[12], xp[12] + 1.0  # equal in view 1 only
    count = jax.jit(fit_mod._duplicate_count)
    for mask in (None, np.arange(40) != 6):
        host = int(fit_mod._duplicates_host(x, xp, mask)[0].sum())
        assert host == (3 if mask is None else 2)
        assert int(count(x, xp, mask)) == host
        perm = rng.permutation(40)
        assert int(count(x[perm], xp[perm], None if mask is None else mask[perm])) == host


def test_duplicates_warn_dedupe_and_dof_counts_distinct(data):
    """Issue 25 item 3: duplicated matches warn eagerly (naming how many), `dedupe=True` drops
    them (the fit equals the one on the distinct matches, duplicates' columns of Ξ zero), the
    info reports their number, and σ̂'s dof counts distinct matches; a masked-out copy is no
    duplicate."""
    _, x, xp, f0, _ = data
    idx = np.r_[np.arange(30), [3, 7, 7, 21]]  # 4 duplicates (7 three times)
    xd, xpd = x[idx], xp[idx]
    with pytest.warns(UserWarning, match=r"4 of the 34 matches are exact duplicates"):
        fd = hh.fit(xd, xpd)
    assert int(fd.n_duplicates) == 4 and int(fd.noise_level.dof) == 2 * 30 - 8
    assert int(f0.n_duplicates) == 0 and int(f0.noise_level.dof) == 52
    fu = hh.fit(xd, xpd, dedupe=True)  # no warning (filterwarnings = error)
    assert int(fu.n_duplicates) == 4 and int(fu.noise_level.dof) == 52
    np.testing.assert_allclose(fu.H, f0.H, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fu.cov, f0.cov, rtol=1e-9, atol=0)
    np.testing.assert_allclose(float(fu.noise_level.sigma), float(f0.noise_level.sigma), rtol=1e-9)
    assert np.all(np.asarray(fu.Xi).reshape(9, 34, 4)[:, 30:] == 0)
    # the duplicates shrink the covariance (why they warn): without dedupe it is smaller
    assert np.trace(np.asarray(fd.cov)) < np.trace(np.asarray(f0.cov))
    # under jit: counted, no warning
    fj = jax.jit(hh.fit)(xd, xpd)
    assert int(fj.n_duplicates) == 4 and int(fj.noise_level.dof) == 52 and int(fj.info.status) == Status.OK
    # masked-out copies are not duplicates
    m = np.r_[np.ones(30, bool), np.zeros(4, bool)]
    fm = hh.fit(xd, xpd, mask=m)
    assert int(fm.n_duplicates) == 0
    np.testing.assert_allclose(fm.H, f0.H, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="dedupe=True"):
        jax.jit(lambda a, b: hh.fit(a, b, dedupe=True))(xd, xpd)
