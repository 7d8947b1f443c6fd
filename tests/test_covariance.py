"""The analytic first-order covariance (eq. 14–35) against independent routes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h as hh
from hetero_h import covariance as cv
from hetero_h.dlt import design_matrix

SIGMA_NOISY = 0.7


def random_homography(rng):
    """A random pixel homography K'(R − t vᵀ)K⁻¹ for a 640×480 camera pair."""
    f = rng.uniform(500, 900)
    K = np.array([[f, 0, 320], [0, f, 240], [0, 0, 1.0]])
    w = rng.normal(size=3) * np.deg2rad(8)
    th = np.linalg.norm(w)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    t = rng.normal(size=3) * 0.2
    nrm = np.array([0, 0, -1.0]) + rng.normal(size=3) * 0.2
    v = nrm / np.linalg.norm(nrm) / rng.uniform(2, 6)
    return K @ (R - np.outer(t, v)) @ np.linalg.inv(K)


def scene(rng, n, width=640.0, origin=(0.0, 0.0)):
    """Noise-free matches: n points uniform in a `width` square at `origin`, and x' = H x."""
    H = random_homography(rng)
    x = np.asarray(origin) + rng.uniform(0, width, (n, 2))
    y = np.c_[x, np.ones(n)] @ H.T
    return x, y[:, :2] / y[:, 2:], H


def rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def ratio(a, b):
    return float(np.linalg.norm(np.asarray(a)) / np.linalg.norm(np.asarray(b)))


ESTIMATORS = {
    "dlt": (hh.dlt, cv.dlt_noise_jacobian),
    "normalized_dlt": (hh.normalized_dlt, cv.normalized_dlt_noise_jacobian),
}


@functools.cache
def autodiff(name, rows):
    """`jax.jit` of `autodiff_noise_jacobian` per (estimator, rows), shared by the tests below so
    that each shape compiles once per module (compiling `jacfwd` of the moments route is ~20 s)."""
    est = ESTIMATORS[name][0]
    return jax.jit(lambda a, b: cv.autodiff_noise_jacobian(functools.partial(est, rows=rows), a, b))


@functools.cache
def analytic(name, rows, exact):
    """`jax.jit` of the analytic noise Jacobian per (estimator, rows, exact), shared as above."""
    return jax.jit(functools.partial(ESTIMATORS[name][1], rows=rows, exact=exact))


# (n, scenes): the minimal 4-point set (fewer rows than columns for two rows: the SVD is
# padded), a moderate set, and a tall one: for rows = 3, 3n > 1024 rows takes the blocked
# factorisation of `_nullspace._svd` (two blocks, as 500 points did); for rows = 2 no path
# changes above 30 points, and 120 points already cost 10× the 30-point Jacobian (jacfwd is O(n²)).
# 52 scenes per (estimator, rows). Compiles dominate, so few shapes with many scenes each
# (n = 7 was dropped: n = 7 and n = 30 take exactly the same code path of every route).
# The first 13 scenes of each size are those of the four-size version (same seeds).
EXACT_SIZES = {2: ((4, 13), (30, 26), (120, 13)), 3: ((4, 13), (30, 26), (350, 13))}


@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("rows", [2, 3])
@pytest.mark.parametrize("size", [0, 1, 2])
def test_exact_jacobian_equals_jacfwd_at_noisy_data(name, rows, size):
    """`exact=True` equals `jax.jacfwd` of the estimator (T recomputed from the perturbed
    points) to 1e-8 relative, at the sizes of `EXACT_SIZES`: 52 random noisy scenes per
    (estimator, rows), one compiled program per shape, called per scene.

    The two routes round differently, and each is accurate to its estimator's conditioning: the
    SVD routes (`dlt`, `rows=3`) to ~eps·s1/s8 of the design matrix, the default moments route
    of `normalized_dlt` to ~eps·(s1/s8)² (it works with the normal matrix `ÃᵀÃ`, whose
    condition number on v9⊥ is (s1/s8)²: forming it already perturbs v9 and its derivative by
    that much). Measured: ≤ 3e-14 for n ≥ 7 (s1/s8 ≈ 3–10 in normalised coordinates), up to
    6e-10 for a 4-point scene with s1/s8 = 2.1e3 (the SVD route: 3e-15); so the moments route
    is held to `1e-13 + 4 eps (s1/s8)²` per scene as well."""
    n, count = EXACT_SIZES[rows][size]
    rng = np.random.default_rng(100 + n)
    data = [scene(rng, n) for _ in range(count)]
    x = np.stack([d[0] for d in data]) + SIGMA_NOISY * rng.normal(size=(count, n, 2))
    xp = np.stack([d[1] for d in data]) + SIGMA_NOISY * rng.normal(size=(count, n, 2))
    ad, an = autodiff(name, rows), analytic(name, rows, True)
    errs = [rel(an(x[k], xp[k]), ad(x[k], xp[k])) for k in range(count)]
    assert max(errs) <= 1e-8, errs
    if name == "normalized_dlt" and rows == 2:  # the moments route: the bound above, per scene
        est = ESTIMATORS[name][0]
        sv = jax.jit(jax.vmap(lambda a, b: est(a, b, solver="svd", return_info=True)[1].singular_values))(x, xp)
        bound = 1e-13 + 4 * np.finfo(np.float64).eps * (np.asarray(sv[:, 0]) / np.asarray(sv[:, 7])) ** 2
        assert np.all(np.asarray(errs) <= bound), (errs, bound)


@pytest.mark.parametrize("name", ESTIMATORS)
@pytest.mark.parametrize("rows", [2, 3])
def test_eq16_equals_jacfwd_at_zero_residual(name, rows):
    """`exact=False` (eq. 16) is the derivative at zero residual: noise-free data and 4 points
    (the analytic side eager; n = 4 and 30 reuse the compiled `jacfwd` of the test above)."""
    jac = ESTIMATORS[name][1]
    rng = np.random.default_rng(7)
    for n in (4, 30):
        x, xp, _ = scene(rng, n)
        if n == 4:  # four noisy points still have zero residual
            x, xp = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
        assert rel(jac(x, xp, rows=rows), autodiff(name, rows)(x, xp)) <= 1e-8


def dense_eq16(x, xp, rows):
    """Unstructured eq. 15–21 for the plain DLT: every E^j as a dense (rows·n, 9) matrix,
    C^j = Uᵀ E^j V with the full U, ξ_j = −Σ_{i<9} c^j_{i,9} v_i / s_i, then eq. 25 and the sign."""
    x, xp = np.asarray(x), np.asarray(xp)
    A = np.asarray(design_matrix(x, xp, rows))
    U, s, Vt = np.linalg.svd(A, full_matrices=True)
    V = Vt.T
    e0 = np.concatenate([x, xp], axis=1)  # (n, 4)
    cols = []
    for j in range(e0.size):
        e = e0.copy().reshape(-1)
        e[j] += 1.0  # A is affine in each single coordinate, so this difference is exact
        e = e.reshape(-1, 4)
        E = np.asarray(design_matrix(e[:, :2], e[:, 2:], rows)) - A
        C = U.T @ E @ V
        cols.append(-sum(C[i, 8] * V[:, i] / s[i] for i in range(8)))
    Xi = np.stack(cols, axis=1)
    h = V[:, 8]
    sign = np.sign(np.linalg.det(h.reshape(3, 3)))
    return sign * (Xi - np.outer(h, h @ Xi))


@pytest.mark.parametrize("rows", [2, 3])
def test_structured_eq16_equals_dense_evaluation(rows):
    rng = np.random.default_rng(11)
    for n in (5, 12, 30):  # (30 rather than 40: the eager shape of the other tests)
        x, xp, _ = scene(rng, n)
        x, xp = x + SIGMA_NOISY * rng.normal(size=x.shape), xp + SIGMA_NOISY * rng.normal(size=x.shape)
        assert rel(cv.dlt_noise_jacobian(x, xp, rows=rows), dense_eq16(x, xp, rows)) <= 1e-10


def test_eq16_differs_from_exact_at_noisy_data():
    """SPEC §3: at noisy data eq. 16 is not the derivative; the gap is large in raw pixels
    and small after normalisation."""
    rng = np.random.default_rng(3)
    x, xp, _ = scene(rng, 30, width=80.0, origin=(280.0, 200.0))
    x, xp = x + SIGMA_NOISY * rng.normal(size=x.shape), xp + SIGMA_NOISY * rng.normal(size=x.shape)
    # the exact Jacobians from the programs compiled at n = 30 above (eager: ~20 s)
    gap_raw = rel(cv.dlt_noise_jacobian(x, xp), analytic("dlt", 2, True)(x, xp))
    gap_norm = rel(cv.normalized_dlt_noise_jacobian(x, xp), analytic("normalized_dlt", 2, True)(x, xp))
    assert gap_raw > 0.01
    assert 1e-4 < gap_norm < gap_raw


@pytest.mark.parametrize("jac", [cv.dlt_noise_jacobian, cv.normalized_dlt_noise_jacobian])
def test_covariance_rank_8_with_null_vector_h(jac):
    rng = np.random.default_rng(5)
    x, xp, _ = scene(rng, 30)
    x, xp = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    est = hh.dlt if jac is cv.dlt_noise_jacobian else hh.normalized_dlt
    h = np.asarray(est(x, xp)).reshape(9)
    Xi = np.asarray(jac(x, xp))
    C = np.asarray(cv.homography_covariance(Xi, sigma=1.0))
    # rank from the singular values of Xi (C = Xi Xiᵀ squares its condition number)
    U, sv, _ = np.linalg.svd(Xi, full_matrices=False)
    assert sv[8] <= 1e-12 * sv[0] and sv[7] >= 1e-8 * sv[0]
    assert abs(abs(U[:, 8] @ h) - 1) <= 1e-10
    assert np.linalg.norm(C @ h) <= 1e-12 * np.linalg.norm(C)


def test_T_terms_vanish_at_noise_free_data_only():
    """SPEC §3: the data dependence of T, T' has no first-order effect at noise-free data;
    with the exact inner derivative it is O(residual) at noisy data. With the report's eq. 16
    inner derivative and two rows the T-terms cancel identically (see `covariance.py`)."""
    rng = np.random.default_rng(9)
    x, xp, _ = scene(rng, 30)  # n = 30: the eager shapes of the tests around it
    _, _, t0 = cv.normalized_dlt_noise_jacobian(x, xp, exact=True, return_parts=True)
    Xi0 = cv.normalized_dlt_noise_jacobian(x, xp)
    assert ratio(t0, Xi0) <= 1e-13
    xn, xpn = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    Xi, _, _ = cv.normalized_dlt_noise_jacobian(xn, xpn, exact=True, return_parts=True)
    Xi16, _, t16 = cv.normalized_dlt_noise_jacobian(xn, xpn, exact=False, return_parts=True)
    assert ratio(t16, Xi) <= 1e-13
    # (their values at noisy data: test_T_terms_equal_an_independent_chain_rule)


def test_default_jacobian_equals_the_sum_of_its_parts():
    """The default route (which skips the T-terms where they vanish: rows = 2 with eq. 16)
    equals `Xi_direct + Xi_T` of `return_parts=True` for both row counts and both inner
    derivatives; skipping them elsewhere changes Xi by 1.6e-4 to 1e-3."""
    rng = np.random.default_rng(19)
    x, xp, _ = scene(rng, 30)
    x, xp = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)
    for rows in (2, 3):
        for exact in (False, True):
            Xi = cv.normalized_dlt_noise_jacobian(x, xp, rows=rows, exact=exact)
            total, direct, t = cv.normalized_dlt_noise_jacobian(x, xp, rows=rows, exact=exact, return_parts=True)
            assert rel(Xi, total) <= 1e-12, (rows, exact)
            assert rel(total, direct + t) <= 1e-15, (rows, exact)


@pytest.mark.parametrize("rows, exact", [(2, True), (3, False), (3, True)])
def test_T_terms_equal_an_independent_chain_rule(rows, exact):
    """`Xi_T` = the tangent map of the representative applied to
    `∂/∂p [T'(p)⁻¹ (H̃ + ∂H̃/∂u · (u(p) − u)) T(p)] · ∂p/∂e`, with `p = (c, l, c', l')` and the
    inner derivative `∂H̃/∂u` from an independent route: `jax.jacfwd` of `dlt` (exact) or the
    dense eq. 16 evaluation above. (rows = 2 with eq. 16: they vanish, tested above.)"""
    from hetero_h.normalization import centroid_and_scale

    rng = np.random.default_rng(13)
    n = 30
    x, xp, _ = scene(rng, n)
    x, xp = x + 2 * rng.normal(size=x.shape), xp + 2 * rng.normal(size=x.shape)

    def params(a, b):
        (c, l), (cp, lp) = centroid_and_scale(a), centroid_and_scale(b)
        return jnp.concatenate([c, l[None], cp, lp[None]])

    p0 = params(x, xp)
    u, up = (x - p0[:2]) / p0[2], (xp - p0[3:5]) / p0[5]
    Ht = np.asarray(hh.dlt(u, up, rows=rows))
    if exact:
        Xu = autodiff("dlt", rows)(u, up)  # n = 30: compiled for the tests above
    else:
        Xu = dense_eq16(u, up, rows)

    def H_of(p):
        c, l, cp, lp = p[:2], p[2], p[3:5], p[5]
        du = jnp.concatenate([(x - c) / l - u, (xp - cp) / lp - up], axis=1).reshape(-1)
        Hp = Ht + (Xu @ du).reshape(3, 3)
        T = jnp.array([[1 / l, 0, -c[0] / l], [0, 1 / l, -c[1] / l], [0, 0, 1.0]])
        Tpi = jnp.array([[lp, 0, cp[0]], [0, lp, cp[1]], [0, 0, 1.0]])
        return (Tpi @ Hp @ T).reshape(9)

    H0 = np.asarray(H_of(p0))
    hn = H0 / np.linalg.norm(H0)
    tangent = np.sign(np.linalg.det(H0.reshape(3, 3))) / np.linalg.norm(H0) * (np.eye(9) - np.outer(hn, hn))
    Ja, Jb = jax.jacfwd(params, argnums=(0, 1))(x, xp)
    dp = np.concatenate([Ja, Jb], axis=2).reshape(6, -1)
    expected = tangent @ np.asarray(jax.jacfwd(H_of)(p0)) @ dp
    Xi, _, t = cv.normalized_dlt_noise_jacobian(x, xp, rows=rows, exact=exact, return_parts=True)
    assert 1e-5 < ratio(expected, Xi)  # a real test: the T-terms are not negligible here
    assert rel(t, expected) <= 1e-8


def eq26_measure(rng, exact, sigma=0.05, n=50, trials=40):
    x, xp, _ = scene(rng, n)
    h0 = np.asarray(hh.normalized_dlt(x, xp)).reshape(9)
    _, U0 = np.linalg.eigh(np.asarray(cv.homography_covariance(cv.normalized_dlt_noise_jacobian(x, xp))))
    noise = np.stack([sigma * rng.normal(size=(2,) + x.shape) for _ in range(trials)])  # (trials, 2, n, 2)

    @jax.jit
    @jax.vmap
    def trial(e):  # one compiled program for all trials (eager dispatch took a minute)
        xn, xpn = x + e[0], xp + e[1]
        return hh.normalized_dlt(xn, xpn).reshape(9), cv.homography_covariance(
            cv.normalized_dlt_noise_jacobian(xn, xpn, exact=exact))

    h1s, C1s = map(np.asarray, trial(noise))
    out = []
    for h1, C1 in zip(h1s, C1s, strict=True):
        _, U1 = np.linalg.eigh(C1)
        U1 = U1 * np.sign(np.sum(U1 * U0, axis=0))
        d = h1 - h0
        # eigh is ascending; the report's u_1..u_8 are the 8 largest, u_9 the null direction
        a, b = d @ U0[:, ::-1], d @ U1[:, ::-1]
        out.append(np.abs(a - b) / np.abs(a))
    return np.median(np.array(out), axis=0)


@pytest.mark.parametrize("exact", [False, True])
def test_eq26_below_001_at_small_noise(exact):
    """§5.1.2: the measure of eq. 26 is < 0.01 for i < 9 (median over trials, σ = 0.05 px,
    50 points over a 640-px image; SPEC §3 gives ≈ 0.0015 there)."""
    m = eq26_measure(np.random.default_rng(17), exact)
    assert np.all(m[:8] < 0.01), m


@jax.jit
@functools.partial(jax.vmap, in_axes=(None, None, 0))
def _perturbed_estimates(x, xp, e):
    return hh.normalized_dlt(x + e[:, :2], xp + e[:, 2:]).reshape(9)


def monte_carlo_estimates(x, xp, sigma, key, N, chunk=6000):
    """`normalized_dlt` at `N` draws of i.i.d. N(0, σ²) noise on all coordinates (N, 9), in
    chunks of one shape: one compiled program per n, shared by the Monte Carlo tests."""
    keys = jax.random.split(key, N // chunk)
    e = [sigma * jax.random.normal(k, (chunk,) + x.shape[:1] + (4,)) for k in keys]
    return np.concatenate([np.asarray(_perturbed_estimates(x, xp, ek)) for ek in e])


def test_monte_carlo_agreement_normalized_dlt():
    """First-order covariance of the normalised DLT vs 24000 Monte Carlo trials at σ = 0.5 px.

    Statistic: whiten the samples in the 8 directions ⟂ h with the predicted covariance,
    `z = Λ^{-1/2} Uᵀ (h − mean)`; under the first-order model `cov(z) = I₈`. With N samples the
    sampling standard error is `sqrt(2/N)` for a diagonal entry, `sqrt(1/N)` off the diagonal,
    and `sqrt(2/(8N))` for `tr/8`. Tolerance: 4 standard errors (Bonferroni over 36 entries:
    false-alarm probability < 0.3%), nothing tuned.
    """
    rng = np.random.default_rng(21)
    n, sigma, N = 30, 0.5, 24000
    x, xp, _ = scene(rng, n)
    hs = monte_carlo_estimates(x, xp, sigma, jax.random.PRNGKey(0), N)
    h0 = np.asarray(hh.normalized_dlt(x, xp)).reshape(9)
    hs = hs * np.sign(hs @ h0)[:, None]
    C = np.asarray(cv.homography_covariance(cv.normalized_dlt_noise_jacobian(x, xp), sigma=sigma))
    w, U = np.linalg.eigh(C)
    z = (hs - hs.mean(0)) @ U[:, 1:] / np.sqrt(w[1:])
    S = np.cov(z.T)
    se = np.where(np.eye(8, dtype=bool), np.sqrt(2 / N), np.sqrt(1 / N))
    assert np.all(np.abs(S - np.eye(8)) < 4 * se), (S - np.eye(8)) / se
    assert abs(np.trace(S) / 8 - 1) < 4 * np.sqrt(2 / (8 * N))


def test_covariance_forms_agree():
    rng = np.random.default_rng(23)
    n = 30  # the eager shape of the other tests (each new n recompiles every eager op)
    x, xp, _ = scene(rng, n)
    Xi = cv.normalized_dlt_noise_jacobian(x, xp)
    C1 = cv.homography_covariance(Xi, sigma=0.8)
    C2 = cv.homography_covariance(Xi, sigmas=(0.8, 0.8))
    C3 = cv.homography_covariance(Xi, point_cov=np.broadcast_to(0.64 * np.eye(4), (n, 4, 4)))
    np.testing.assert_allclose(C1, 0.64 * np.asarray(Xi) @ np.asarray(Xi).T, atol=1e-16, rtol=1e-12)
    np.testing.assert_allclose(C2, C1, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(C3, C1, rtol=1e-12, atol=1e-18)
    # per-view: Π = diag(σ1², σ1², σ2², σ2²) per point, eq. 23
    Pi = np.kron(np.eye(n), np.diag([0.25, 0.25, 4.0, 4.0]))
    np.testing.assert_allclose(
        cv.homography_covariance(Xi, sigmas=(0.5, 2.0)), np.asarray(Xi) @ Pi @ np.asarray(Xi).T, rtol=1e-12, atol=1e-18
    )


def test_radial_correction_matches_monte_carlo_along_h():
    """§5.1.2: the mean of the unit-norm estimate shrinks along h by E(c) = ½ tr C and its
    variance along h is var(c) = ½ ‖C‖_F² (eq. 27–29)."""
    rng = np.random.default_rng(29)
    x, xp, _ = scene(rng, 30)  # n = 30, chunks of 6000: the program of the test above
    sigma = 0.5
    h0 = np.asarray(hh.normalized_dlt(x, xp)).reshape(9)
    C = cv.homography_covariance(cv.normalized_dlt_noise_jacobian(x, xp), sigma=sigma)
    rc = cv.radial_correction(C, h0)
    hs = monte_carlo_estimates(x, xp, sigma, jax.random.PRNGKey(1), 42000)
    hs = hs * np.sign(hs @ h0)[:, None]
    c = 1 - hs @ h0  # = ½‖h − h0‖² for unit vectors, eq. 29's c
    N = len(c)
    # k = 4 Monte Carlo standard errors from the samples (≈ 0.7% for the mean, ≈ 2.0% for the
    # variance, N = 42000). Measured gaps: −0.05% and −2.4% at σ = 0.5, +0.07% and −1.6% at
    # σ = 0.25 with the same draws, i.e. within 1.3 s.e.: the second-order gap is below the
    # Monte Carlo error. (n = 30, as the test above, so that both share one compiled program;
    # it was n = 20 with 40000 draws: s.e. 0.7% and 1.9%, gaps within 1.4 s.e.)
    se_mean = c.std() / np.sqrt(N)
    assert abs((1 - float(rc.scale)) - c.mean()) < 4 * se_mean
    se_var = np.sqrt(np.mean((c - c.mean()) ** 4) - c.var() ** 2) / np.sqrt(N)
    assert abs(float(rc.var_c) - c.var()) < 4 * se_var
    np.testing.assert_allclose(float(h0 @ rc.cov @ h0), float(rc.var_c), rtol=1e-12)


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(sigma=-1.0), ValueError, "sigma must be finite and > 0"),
        (dict(sigma=0.0), ValueError, "sigma must be finite and > 0"),
        (dict(sigma="1"), TypeError, "sigma must be a real number"),
        (dict(sigmas=(1.0, -2.0)), ValueError, "sigmas must be finite and > 0"),
        (dict(sigmas=(1.0, 2.0, 3.0)), ValueError, r"sigmas must have shape \(2,\)"),
        (dict(point_cov=np.zeros((3, 4, 4))), ValueError, r"point_cov must have shape \(5, 4, 4\)"),
        (dict(point_cov=np.broadcast_to(-np.eye(4), (5, 4, 4))), ValueError, "positive semi-definite"),
        (dict(point_cov=np.broadcast_to(np.triu(np.ones((4, 4))), (5, 4, 4))), ValueError, "symmetric"),
        (dict(sigma=1.0, sigmas=(1.0, 1.0)), ValueError, "at most one of"),
    ],
)
def test_covariance_bad_arguments(kwargs, exc, match):
    Xi = np.zeros((9, 20))
    with pytest.raises(exc, match=match):
        cv.homography_covariance(Xi, **kwargs)


def test_covariance_bad_jacobian_shape():
    with pytest.raises(ValueError, match=r"Xi must have shape \(9, 4n\)"):
        cv.homography_covariance(np.zeros((8, 20)))
    with pytest.raises(TypeError, match="Xi must have a floating-point dtype"):
        cv.homography_covariance(np.zeros((9, 20), int))


def test_jacobians_jit_and_vmap():
    rng = np.random.default_rng(31)
    data = [scene(rng, 30) for _ in range(3)]  # n = 30: the eager shape of the other tests
    x = np.stack([d[0] for d in data]) + rng.normal(size=(3, 30, 2))
    xp = np.stack([d[1] for d in data]) + rng.normal(size=(3, 30, 2))
    batched = jax.jit(jax.vmap(lambda a, b: cv.normalized_dlt_noise_jacobian(a, b, exact=True)))(x, xp)
    for k in range(3):
        np.testing.assert_allclose(batched[k], cv.normalized_dlt_noise_jacobian(x[k], xp[k], exact=True), rtol=1e-10, atol=1e-14)


def test_raw_dlt_covariance_warns_and_refuses_in_float32():
    """Raw pixels in float32: the warning, then the estimator's own refusal (dlt raises there
    too, issue 8: the noise Jacobians no longer skip the degeneracy check); NaN under jit."""
    rng = np.random.default_rng(37)
    x, xp, _ = scene(rng, 20)
    x32, xp32 = jnp.asarray(x, jnp.float32), jnp.asarray(xp, jnp.float32)
    with pytest.warns(cv.PrecisionWarning, match="not trustworthy in float32"):
        with pytest.raises(ValueError, match="too ill-conditioned for float32"):
            cv.dlt_noise_jacobian(x32, xp32)
    with pytest.warns(cv.PrecisionWarning):
        assert np.all(np.isnan(jax.jit(cv.dlt_noise_jacobian)(x32, xp32)))


def test_radial_correction_accepts_rounding_asymmetry():
    """A covariance computed as a product (G C Gᵀ) is symmetric only to rounding: accepted."""
    rng = np.random.default_rng(41)
    x, xp, _ = scene(rng, 30)
    C = np.asarray(cv.homography_covariance(cv.normalized_dlt_noise_jacobian(x, xp), sigma=1.0))
    G = np.diag(np.logspace(0, 6, 9)) @ np.linalg.qr(rng.normal(size=(9, 9)))[0]
    h = np.asarray(hh.normalized_dlt(x, xp)).reshape(9)
    Cg = G @ C @ G.T  # the covariance of G h in a reparameterisation; its null vector is G⁻ᵀ h
    hg = np.linalg.solve(G.T, h)
    hg = hg / np.linalg.norm(hg)
    Cg[0, 1] *= 1 + 1e-11  # rounding-sized asymmetry
    rc = cv.radial_correction(Cg, hg)
    np.testing.assert_allclose(rc.cov, np.asarray(rc.cov).T, rtol=0, atol=0)
    # the values of eq. 27–29 for the symmetric part (C hg = 0 to rounding)
    Cs = 0.5 * (Cg + Cg.T)
    P = np.eye(9) - np.outer(hg, hg)
    var_c = 0.5 * np.sum((P @ Cs @ P) ** 2)
    np.testing.assert_allclose(float(rc.var_c), var_c, rtol=1e-9)
    np.testing.assert_allclose(float(rc.scale), 1 - 0.5 * np.trace(P @ Cs @ P), rtol=1e-9)
    assert rel(rc.cov, P @ Cs @ P + var_c * np.outer(hg, hg)) <= 1e-9


def test_transfer_covariance_equals_jacfwd_propagation():
    """`G C Gᵀ + D Σ Dᵀ` equals `J blockdiag(C, Σ) Jᵀ` with `J` the `jax.jacfwd` of the transfer
    `π(H x)` with respect to `h` and to the held-out points `x` (a random anisotropic Σ per
    point, so that `D Σ D` or `Dᵀ Σ D` would differ)."""
    from hetero_h.geometry import transfer

    rng = np.random.default_rng(43)
    x, xp, _ = scene(rng, 30)
    x, xp = x + SIGMA_NOISY * rng.normal(size=x.shape), xp + SIGMA_NOISY * rng.normal(size=x.shape)
    H = np.asarray(hh.normalized_dlt(x, xp))  # the representative
    C = np.asarray(cv.homography_covariance(cv.normalized_dlt_noise_jacobian(x, xp), sigma=SIGMA_NOISY))
    m = 6
    xq = rng.uniform(0, 640, (m, 2))
    A = rng.normal(size=(m, 2, 2))
    S = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(2)
    Jh, Jx = jax.jacfwd(lambda h, q: transfer(h.reshape(3, 3), q).reshape(-1), argnums=(0, 1))(H.reshape(9), xq)
    Jh, Jx = np.asarray(Jh), np.asarray(Jx).reshape(2 * m, 2 * m)
    Sx = np.zeros((2 * m, 2 * m))
    for i in range(m):
        Sx[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = S[i]
    via_h = (Jh @ C @ Jh.T).reshape(m, 2, m, 2)[np.arange(m), :, np.arange(m), :]
    via_x = (Jx @ Sx @ Jx.T).reshape(m, 2, m, 2)[np.arange(m), :, np.arange(m), :]
    assert rel(via_x, via_h) > 0.1  # both terms matter
    np.testing.assert_allclose(cv.transfer_covariance(H, C, xq), via_h, rtol=1e-12, atol=0)
    assert rel(cv.transfer_covariance(H, C, xq, point_cov=S), via_h + via_x) <= 1e-12
