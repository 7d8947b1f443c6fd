"""KCR bound (SPEC §4): independent closed form, 2- vs 3-row forms, invariances, noise models, mask."""

import jax.numpy as jnp
import numpy as np
import pytest

import hetero_h.kcr as kcr
from tests import _scenes as S


def _scene(seed=0, n=30, scale=1.0):
    rng = np.random.default_rng(seed)
    H = S.general_homography(rng)
    x = S.points(rng, n)
    return H, x, S.apply_h(H, x)


def _rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def _direct_kcr(H, x, xp, Pi):
    """numpy, in the coordinates given: (Σ A_αᵀ (J_α Σ_α J_αᵀ)⁻¹ A_α)⁺₈ for the unit-norm h,
    with A_α and J_α written out from eq. 10 (no library code)."""
    h = S.rep(H).reshape(9)
    M = np.zeros((9, 9))
    for (x1, x2), (u, v), P in zip(x, xp, Pi, strict=True):
        xh = np.array([x1, x2, 1.0])
        A = np.array([np.r_[np.zeros(3), -xh, v * xh], np.r_[xh, np.zeros(3), -u * xh]])
        J = np.zeros((2, 4))
        eps = 1e-6  # A is affine in each coordinate: central differences are exact to rounding
        for j in range(4):
            d = np.zeros(4)
            d[j] = eps
            p1 = np.array([x1, x2, u, v]) + d
            p0 = np.array([x1, x2, u, v]) - d
            for k, p in ((1, p1), (-1, p0)):
                xh_ = np.array([p[0], p[1], 1.0])
                A_ = np.array([np.r_[np.zeros(3), -xh_, p[3] * xh_], np.r_[xh_, np.zeros(3), -p[2] * xh_]])
                J[:, j] += k * (A_ @ h) / (2 * eps)
        M += A.T @ np.linalg.inv(J @ P @ J.T) @ A
    w, V = np.linalg.eigh(M)
    return (V[:, 1:] / w[1:]) @ V[:, 1:].T, h


def test_against_direct_formula_unit_scale_scene():
    # points in units of the image size: the direct pixel-coordinate formula is well conditioned
    H, x, xp = _scene(1, n=25)
    D = np.diag([1 / 640, 1 / 640, 1.0])
    Hs = D @ H @ np.linalg.inv(D)
    xs, xps = x / 640, xp / 640
    rng = np.random.default_rng(5)
    G = rng.normal(size=(25, 4, 4)) * 1e-3
    Pi = G @ np.swapaxes(G, 1, 2) + 1e-6 * np.eye(4)
    V_ref, h = _direct_kcr(Hs, xs, xps, Pi)
    V = kcr.kcr_bound(jnp.asarray(Hs), jnp.asarray(xs), jnp.asarray(xps), point_cov=jnp.asarray(Pi))
    assert _rel(V, V_ref) < 1e-8
    assert np.abs(np.asarray(V) @ h).max() < 1e-12 * np.abs(np.asarray(V)).max()
    w = np.linalg.eigvalsh(np.asarray(V))
    assert w[0] > -1e-12 * w[-1] and w[1] > 1e-8 * w[-1]  # rank 8, PSD


def test_two_and_three_row_forms_agree():
    H, x, xp = _scene(2)
    for kw in (dict(sigma=1.0), dict(sigmas=(0.5, 2.0))):
        V2 = kcr.kcr_bound(H, x, xp, rows=2, **kw)
        V3 = kcr.kcr_bound(H, x, xp, rows=3, **kw)
        assert _rel(V3, V2) < 1e-10


def test_h_scale_sign_invariance_and_noise_scaling():
    H, x, xp = _scene(3)
    V = kcr.kcr_bound(H, x, xp, sigma=1.0)
    for lam in (-1.0, 1 / H[2, 2], -37.5):
        assert _rel(kcr.kcr_bound(lam * H, x, xp, sigma=1.0), V) < 1e-12
    assert _rel(kcr.kcr_bound(H, x, xp, sigma=2.0), 4.0 * V) < 1e-12
    assert _rel(kcr.kcr_bound(H, x, xp), V) < 1e-12  # default: unit noise
    Vv = kcr.kcr_bound(H, x, xp, sigmas=(0.7, 1.9))
    Pi = np.broadcast_to(np.diag([0.49, 0.49, 3.61, 3.61]), (x.shape[0], 4, 4))
    assert _rel(kcr.kcr_bound(H, x, xp, point_cov=Pi), Vv) < 1e-12
    assert _rel(Vv, V) > 0.1  # and it is not the i.i.d. bound


def test_reordering_points_and_mask_equals_kept_points():
    H, x, xp = _scene(4, n=40)
    rng = np.random.default_rng(0)
    G = rng.normal(size=(40, 4, 4))
    Pi = G @ np.swapaxes(G, 1, 2) + 0.1 * np.eye(4)
    V = kcr.kcr_bound(H, x, xp, point_cov=Pi)
    perm = rng.permutation(40)
    assert _rel(kcr.kcr_bound(H, x[perm], xp[perm], point_cov=Pi[perm]), V) < 1e-10
    mask = np.ones(40, bool)
    mask[rng.choice(40, 12, replace=False)] = False
    x_junk = np.where(mask[:, None], x, 1e4)  # masked points: anything finite
    Vm = kcr.kcr_bound(H, x_junk, xp, point_cov=Pi, mask=mask)
    assert _rel(Vm, kcr.kcr_bound(H, x[mask], xp[mask], point_cov=Pi[mask])) < 1e-10
    assert np.trace(np.asarray(Vm)) > np.trace(np.asarray(V))  # fewer points, larger bound


def test_bad_arguments():
    H, x, xp = _scene(5, n=10)
    with pytest.raises(ValueError, match="at most one"):
        kcr.kcr_bound(H, x, xp, sigma=1.0, sigmas=(1.0, 1.0))
    with pytest.raises(TypeError, match="mask"):
        kcr.kcr_bound(H, x, xp, mask=np.ones(10))
    with pytest.raises(ValueError, match="mask"):
        kcr.kcr_bound(H, x, xp, mask=np.arange(10) < 3)
    with pytest.raises(ValueError, match="mask"):
        kcr.kcr_bound(H, x, xp, mask=np.ones(9, bool))
    with pytest.raises(ValueError, match="H"):
        kcr.kcr_bound(H[:2], x, xp)
