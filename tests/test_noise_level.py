"""Noise-level estimate of §5.3 (eq. 36–40)."""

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


def _mean_estimate(n, sigmas, lam, trials, seed):
    rng = np.random.default_rng(seed)
    x, xp, _ = scene(rng, n)
    est = jax.jit(jax.vmap(lambda e: hh.estimate_noise_level(
        x + sigmas[0] * e[:, :2], xp + sigmas[1] * e[:, 2:], view_ratio=lam)))
    out = est(jax.random.normal(jax.random.PRNGKey(seed), (trials, n, 4)))
    return np.asarray(out.sigma1), np.asarray(out.sigma2)


@pytest.mark.parametrize("sigma", [0.3, 1.0, 3.0])
@pytest.mark.parametrize("n", [50, 120])
def test_unbiased_within_2_percent(sigma, n):
    """Mean of σ̂ over 400 trials within 2% of σ (Monte Carlo standard error ≈ 0.4%)."""
    s1, _ = _mean_estimate(n, (sigma, sigma), 1.0, 400, seed=n)
    assert abs(s1.mean() / sigma - 1) < 0.02


def test_view_ratio_recovers_both_levels():
    s1, s2 = _mean_estimate(60, (2.0, 0.8), 2.5, 400, seed=3)
    assert abs(s1.mean() / 2.0 - 1) < 0.02
    assert abs(s2.mean() / 0.8 - 1) < 0.02
    # the wrong ratio (equal noise assumed) gets neither right
    w1, _ = _mean_estimate(60, (2.0, 0.8), 1.0, 200, seed=3)
    assert abs(w1.mean() / 2.0 - 1) > 0.1 and abs(w1.mean() / 0.8 - 1) > 0.1


def test_gross_outlier_inflates_noise_estimate():
    """The DLT is not robust: one 50-px outlier among 50 points dominates σ̂ (documented)."""
    rng = np.random.default_rng(5)
    x, xp, _ = scene(rng, 50)
    x, xp = x + 0.5 * rng.normal(size=x.shape), xp + 0.5 * rng.normal(size=x.shape)
    clean = float(hh.estimate_noise_level(x, xp).sigma)
    xp_bad = xp.copy()
    xp_bad[7] += 50.0
    dirty = float(hh.estimate_noise_level(x, xp_bad).sigma)
    assert 0.4 < clean < 0.6 and dirty > 4 * clean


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
