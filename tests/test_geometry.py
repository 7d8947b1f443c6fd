"""Transfer errors, Sampson error, algebraic residual and its Jacobian (geometry.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import apply_h, near_collinear, scene
from scipy.optimize import least_squares

import hetero_h as hh
from hetero_h.geometry import algebraic_residual, residual_jacobian

ERRORS = {
    "transfer_error": hh.transfer_error,
    "symmetric_transfer_error": hh.symmetric_transfer_error,
    "sampson_error": hh.sampson_error,
}


@pytest.mark.parametrize("name", list(ERRORS))
def test_zero_on_exact_data(name):
    for seed in range(4):
        H, x, xp = scene(np.random.default_rng([1, seed]), 10, perspective=seed % 2 == 1)
        e = np.asarray(ERRORS[name](H, x, xp))
        assert e.shape == (10,) and np.abs(e).max() <= 1e-9


@pytest.mark.parametrize("name", list(ERRORS))
def test_invariant_to_the_scale_and_sign_of_H(name):
    H, x, xp = scene(np.random.default_rng(2), 10, sigma=1.0)
    e = np.asarray(ERRORS[name](H, x, xp))
    for c in (1e-6, -1.0, -250.0):
        np.testing.assert_allclose(ERRORS[name](c * H, x, xp), e, rtol=1e-10)


def test_transfer_error_matches_numpy():
    H, x, xp = scene(np.random.default_rng(3), 10, sigma=1.0, perspective=True)
    e = np.linalg.norm(apply_h(H, x) - xp, axis=1)
    np.testing.assert_allclose(hh.transfer_error(H, x, xp), e, rtol=1e-12)
    np.testing.assert_allclose(hh.transfer(H, x), apply_h(H, x), rtol=1e-13)


def test_symmetric_transfer_error_formula_and_swap_symmetry():
    """RMS of the two directions, and symmetric under (H, x, xp) → (H⁻¹, xp, x)."""
    for seed in range(4):
        H, x, xp = scene(np.random.default_rng([4, seed]), 10, sigma=1.0, perspective=seed % 2 == 0)
        d1 = np.sum((apply_h(H, x) - xp) ** 2, axis=1)
        d2 = np.sum((apply_h(np.linalg.inv(H), xp) - x) ** 2, axis=1)
        e = np.asarray(hh.symmetric_transfer_error(H, x, xp))
        np.testing.assert_allclose(e, np.sqrt((d1 + d2) / 2), rtol=1e-10)
        np.testing.assert_allclose(hh.symmetric_transfer_error(np.linalg.inv(H), xp, x), e, rtol=1e-10)


def gold_standard_distance(H, x, xp):
    """Per point: min over x̂ of ‖x̂ − x‖² + ‖π(H x̂) − x'‖² (the correspondence-variety
    distance the Sampson error approximates), by scipy least squares from x̂ = x."""
    out = []
    for xi, xpi in zip(x, xp, strict=True):
        res = least_squares(
            lambda z, xi=xi, xpi=xpi: np.concatenate([z - xi, apply_h(H, z[None])[0] - xpi]),
            xi,
            xtol=1e-15,
            ftol=1e-15,
            gtol=1e-15,
        )
        out.append(np.sqrt(2 * res.cost))
    return np.array(out)


@pytest.mark.parametrize("perspective", [False, True])
def test_sampson_approximates_gold_standard_distance(perspective):
    """σ = 0.5 px: Sampson and the numerically minimised geometric distance agree to 1e-3
    relative (measured ≤ 1.5e-4; 1.5e-3 at 5 px, 1.5e-2 at 50 px: first order only)."""
    H, x, xp = scene(np.random.default_rng(5), 8, sigma=0.5, perspective=perspective)
    gold = gold_standard_distance(H, x, xp)
    samp = np.asarray(hh.sampson_error(H, x, xp))
    np.testing.assert_allclose(samp, gold, rtol=1e-3)
    H, x, xp = scene(np.random.default_rng(5), 8, sigma=50.0, perspective=perspective)
    gold = gold_standard_distance(H, x, xp)
    samp = np.asarray(hh.sampson_error(H, x, xp))
    assert np.abs(samp / gold - 1).max() > 1e-3


def test_sampson_below_transfer_errors():
    """The geometric distance corrects both points, so it is at most the one-sided transfer
    error; to first order also at most it (checked here at small noise)."""
    H, x, xp = scene(np.random.default_rng(6), 10, sigma=0.5)
    assert (np.asarray(hh.sampson_error(H, x, xp)) <= np.asarray(hh.transfer_error(H, x, xp)) * (1 + 1e-6)).all()


@pytest.mark.parametrize("rows", [2, 3])
def test_residual_jacobian_equals_autodiff(rows):
    """App. C / eq. 14: the hand-written ∂(A_i h)/∂(x, y, x', y') equals jax.jacfwd."""
    H, x, xp = scene(np.random.default_rng(7), 6, sigma=1.0, perspective=True)
    H = jnp.asarray(H)

    def per_point(z):
        return algebraic_residual(H, z[None, :2], z[None, 2:], rows)[0]

    z = np.concatenate([x, xp], axis=1)
    Jad = jax.vmap(jax.jacfwd(per_point))(z)
    np.testing.assert_allclose(residual_jacobian(H, x, xp, rows), Jad, rtol=1e-12, atol=1e-12)


def test_errors_accept_any_point_configuration():
    """Regression: the errors validated points as for estimation and refused one point (or
    two), collinear or coincident points, which are all fine to evaluate an error on."""
    rng = np.random.default_rng(8)
    H = scene(rng, 4)[0]
    configs = {
        "one point": rng.uniform(0, 640, (1, 2)),
        "collinear": near_collinear(rng, 10, 0.0),
        "coincident": np.full((10, 2), 123.0),
    }
    for x in configs.values():
        xp = apply_h(H, x)
        for f in ERRORS.values():
            e = np.asarray(f(H, x, xp))
            assert e.shape == (len(x),) and np.abs(e).max() <= 1e-9
        np.testing.assert_allclose(hh.transfer(H, x), xp, rtol=1e-13)


def test_jit_and_vmap_agree_with_eager():
    rng = np.random.default_rng(9)
    scenes = [scene(rng, 10, sigma=1.0) for _ in range(3)]
    Hs = np.stack([s[0] for s in scenes])
    X = np.stack([s[1] for s in scenes])
    XP = np.stack([s[2] for s in scenes])
    # to rounding: the symmetric transfer error maps through H⁻¹ (its adjugate), where eager and
    # fused arithmetic differ by ~cond(H)·eps (measured 1.8e-13 relative)
    for f in ERRORS.values():
        eb = jax.jit(jax.vmap(f))(Hs, X, XP)
        for k in range(3):
            np.testing.assert_allclose(eb[k], f(Hs[k], X[k], XP[k]), rtol=1e-12)


def test_singular_H_gives_nonfinite_not_wrong_numbers():
    """Documented: H is only checked for shape and finiteness; a rank-1 "homography" maps
    everything to one point (finite one-sided error) and has no inverse (the symmetric and
    Sampson errors are NaN or Inf, never a finite wrong number)."""
    rng = np.random.default_rng(10)
    x, xp = rng.uniform(0, 640, (2, 10, 2))
    H = np.outer([1.0, 2.0, 1.0], [0.0, 0.0, 1.0])
    assert np.isfinite(np.asarray(hh.transfer_error(H, x, xp))).all()
    assert not np.isfinite(np.asarray(hh.symmetric_transfer_error(H, x, xp))).any()
    with pytest.raises(ValueError, match="H is the zero matrix, not a homography"):
        hh.sampson_error(np.zeros((3, 3)), x, xp)  # no representative: refused (issue 8)
