"""Noise-level estimate of §5.3 (eq. 36–40)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_covariance import scene

import hetero_h as hh
from hetero_h import covariance as cv
from hetero_h.geometry import transfer


def test_q_norm_equals_dense_jacobian_of_residuals():
    """‖Q W‖_F² (computed in O(n)) equals the Frobenius norm of the dense Jacobian of the
    transfer residuals with respect to all 4n coordinates (autodiff through the estimator)."""
    rng = np.random.default_rng(0)
    n = 30
    x, xp, _ = scene(rng, n)
    x, xp = x + rng.normal(size=x.shape), xp + rng.normal(size=x.shape)

    def residuals(a, b):
        return (transfer(hh.normalized_dlt(a, b), a) - b).reshape(-1)

    Ja, Jb = jax.jacfwd(residuals, argnums=(0, 1))(x, xp)
    Q = jnp.concatenate([Ja.reshape(2 * n, n, 2), Jb.reshape(2 * n, n, 2)], axis=2)
    Xi = cv.normalized_dlt_noise_jacobian(x, xp, exact=True)
    for lam in (1.0, 0.4, 2.5):
        nl = hh.estimate_noise_level(x, xp, view_ratio=lam, noise_jacobian=Xi)
        W = jnp.array([lam, lam, 1.0, 1.0])
        np.testing.assert_allclose(nl.q_norm2, jnp.sum((Q * W) ** 2), rtol=1e-10)
        rss = jnp.sum(residuals(x, xp) ** 2)
        np.testing.assert_allclose(nl.sigma2, jnp.sqrt(rss / jnp.sum((Q * W) ** 2)), rtol=1e-10)
        np.testing.assert_allclose(nl.sigma1, lam * nl.sigma2, rtol=1e-12)


@functools.cache
def _monte_carlo_setup(n, trials=400):
    """A noise-free scene, its first-order residual map `Q0` (2n, 4n) (eq. 39, dense, from the
    library's per-point blocks), unit normal draws `e` (trials, n, 4) and one compiled σ̂."""
    rng = np.random.default_rng(n)
    x, xp, _ = scene(rng, n)
    H = hh.normalized_dlt(x, xp)
    G, D = (np.asarray(a) for a in cv.transfer_jacobians(H, x))
    Q0 = G.reshape(2 * n, 9) @ np.asarray(cv.normalized_dlt_noise_jacobian(x, xp))
    for i in range(n):
        Q0[2 * i : 2 * i + 2, 4 * i : 4 * i + 2] += D[i]
        Q0[2 * i : 2 * i + 2, 4 * i + 2 : 4 * i + 4] -= np.eye(2)
    e = np.asarray(jax.random.normal(jax.random.PRNGKey(n), (trials, n, 4)))
    est = jax.jit(jax.vmap(lambda e, s1, s2, lam: hh.estimate_noise_level(
        x + s1 * e[:, :2], xp + s2 * e[:, 2:], view_ratio=lam), in_axes=(0, None, None, None)))
    return Q0, e, est


def _bias_and_se(r, Q0, e, w=(1.0, 1.0, 1.0, 1.0)):
    """`E[r] − 1` and its standard error for `r = σ̂2² / σ2²`, with the control variate
    `‖Q0 W e‖² / ‖Q0 W‖²` (mean exactly 1 for any fixed `Q0`, and equal to `r` to first order),
    which cuts the standard error ≈ 300-fold (e.g. 0.29% → 1e-5 at n = 120, σ = 1)."""
    QW = Q0 * np.tile(np.asarray(w), Q0.shape[1] // 4)
    cvar = np.sum((e.reshape(len(e), -1) @ QW.T) ** 2, axis=1) / np.sum(QW**2)
    d = r - cvar
    return d.mean(), d.std() / np.sqrt(len(d))


def test_sigma2_unbiased_to_4_standard_errors():
    """`E[σ̂²] = σ²` to first order (eq. 40: `E‖ς‖² = σ² ‖Q‖_F²`), at σ = 0.3, 1, 3 px, n = 50
    (the scene and compiled σ̂ of `test_view_ratio_recovers_both_levels`; n = 120, also run
    before, takes the same code path and cost one more compile of the vmapped estimator).

    σ̂² rather than σ̂: `E[σ̂] = σ (1 − Var(σ̂²/σ²)/8 + …)` (Jensen, ≈ −0.13% at n = 50: the −0.05% measured at n = 120 scaled by 1/(2n − 8)), which
    would hide a degrees-of-freedom error. k = 4 standard errors of the control-variate
    estimate (asserted < 1e-4); a dof error 2n − 8 → 2n − 9 shifts σ̂² by 1/(2n − 8) = 1.1% at
    n = 50, > 100 s.e."""
    Q0, e, est = _monte_carlo_setup(50)
    for sigma in (0.3, 1.0, 3.0):
        out = est(e, sigma, sigma, 1.0)
        bias, se = _bias_and_se((np.asarray(out.sigma2) / sigma) ** 2, Q0, e)
        assert abs(bias) < 4 * se, (sigma, bias, se)
        assert se < 1e-4  # the bound is tight enough to see a dof error
        np.testing.assert_array_equal(out.sigma1, out.sigma2)


def test_view_ratio_recovers_both_levels():
    """σ1 = λ σ2 with λ known: `E[σ̂2²] = σ2²` (k = 4 s.e., as above), `σ̂1 = λ σ̂2`. With the
    wrong ratio (equal noise assumed) σ̂² converges to `σ2² ‖Q W‖² / ‖Q‖²` instead, which is
    neither level."""
    Q0, e, est = _monte_carlo_setup(50)
    s1, s2, lam = 2.0, 0.8, 2.5
    out = est(e, s1, s2, lam)
    bias, se = _bias_and_se((np.asarray(out.sigma2) / s2) ** 2, Q0, e, (lam, lam, 1.0, 1.0))
    assert abs(bias) < 4 * se, (bias, se)
    np.testing.assert_allclose(out.sigma1, lam * np.asarray(out.sigma2), rtol=1e-14)
    wrong = est(e, s1, s2, 1.0)
    W = np.tile([lam, lam, 1.0, 1.0], 50)
    limit = s2**2 * np.sum((Q0 * W) ** 2) / np.sum(Q0**2)  # 3.08 px², σ̂ → 1.75 px
    bias, se = _bias_and_se(np.asarray(wrong.sigma2) ** 2 / limit, Q0 * W, e)
    assert abs(bias) < 4 * se, (bias, se)
    assert abs(np.sqrt(limit) / s1 - 1) > 0.1 and abs(np.sqrt(limit) / s2 - 1) > 0.1


def test_gross_outlier_inflates_noise_estimate():
    """The DLT is not robust: one 50-px outlier among 50 points dominates σ̂ (documented)."""
    rng = np.random.default_rng(5)
    x, xp, _ = scene(rng, 50)
    x, xp = x + 0.5 * rng.normal(size=x.shape), xp + 0.5 * rng.normal(size=x.shape)
    clean = float(hh.estimate_noise_level(x, xp).sigma)
    xp_bad = xp.copy()
    xp_bad[7] += 50.0
    dirty = float(hh.estimate_noise_level(x, xp_bad).sigma)
    # one estimate: sd(σ̂/σ) ≈ 1/sqrt(2(2n − 8)) = 7.4% for n = 50; k = 4 of them
    assert abs(clean / 0.5 - 1) < 4 / np.sqrt(2 * (2 * 50 - 8))
    assert dirty > 4 * clean


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(view_ratio=-1.0), ValueError, "view_ratio must be finite and > 0"),
        (dict(view_ratio=0.0), ValueError, "view_ratio must be finite and > 0"),
        (dict(noise_jacobian=np.zeros((9, 8))), ValueError, r"noise_jacobian must have shape \(9, 40\)"),
        (dict(H=np.eye(2)), ValueError, r"H must have shape \(3, 3\)"),
        (dict(rows=4), ValueError, "rows must be 2 or 3"),
    ],
)
def test_bad_arguments(kwargs, exc, match):
    rng = np.random.default_rng(1)
    x, xp, _ = scene(rng, 10)
    with pytest.raises(exc, match=match):
        hh.estimate_noise_level(x, xp, **kwargs)


def test_needs_five_points():
    rng = np.random.default_rng(1)
    x, xp, _ = scene(rng, 4)
    with pytest.raises(ValueError, match="at least 5 are needed"):
        hh.estimate_noise_level(x, xp)
