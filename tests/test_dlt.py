"""`dlt`, `normalized_dlt`, `design_matrix`, `representative`, `DLTInfo` (float64)."""

import functools
import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import apply_h, compiled, exact_four_point, near_collinear, rel, rep, scene, similarity

import hetero_h as hh
from hetero_h import Status
from hetero_h.geometry import algebraic_residual

_dlt = importlib.import_module("hetero_h.dlt")

EPS = np.finfo(np.float64).eps
ESTIMATORS = {"dlt": hh.dlt, "normalized_dlt": hh.normalized_dlt}


def jitted(name, rows, what="value"):
    return compiled(name, rows, what)


def stacked(J):
    """(Jx, Jxp) of shapes (3, 3, n, 2) → (9, n, 4) with the SPEC's per-point order."""
    Jx, Jxp = (np.asarray(j) for j in J)
    n = Jx.shape[2]
    return np.concatenate([Jx, Jxp], axis=-1).reshape(9, n, 4)


def central_differences(f, x, xp, h):
    z = np.concatenate([x, xp], axis=1)
    J = np.zeros((9,) + z.shape)
    for i in range(z.shape[0]):
        for j in range(4):
            zp, zm = z.copy(), z.copy()
            zp[i, j] += h
            zm[i, j] -= h
            J[:, i, j] = (
                np.asarray(f(zp[:, :2], zp[:, 2:])) - np.asarray(f(zm[:, :2], zm[:, 2:]))
            ).reshape(9) / (2 * h)
    return J


# --------------------------------------------------------------------------- noise-free recovery


@pytest.mark.parametrize("rows", [2, 3])
@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
@pytest.mark.parametrize("n", [4, 10, 1000])
def test_noise_free_recovery_well_spread(name, rows, n):
    """Points over the whole 640-px image, H near a similarity: the normalised DLT ≤ 1e-10; the
    raw DLT in pixels ≤ max(1e-10, eps·s1/s8) (its conditioning: with three rows and four points
    s1/s8 reaches ~1e6 here, and the LAPACK of one CI machine gave 2.3e-10)."""
    for seed in range(3):
        H, x, xp = scene(np.random.default_rng([seed, n]), n)
        E, info = ESTIMATORS[name](x, xp, rows=rows, return_info=True)
        assert int(info.status) == Status.OK
        tol = 1e-10
        if name == "dlt":
            s = np.asarray(info.singular_values)
            tol = max(tol, EPS * s[0] / s[7])
        assert np.abs(np.asarray(E) - rep(H)).max() <= tol


@pytest.mark.parametrize("rows", [2, 3])
@pytest.mark.parametrize("n", [4, 10, 1000])
@pytest.mark.parametrize("kind", ["image", "patch"])
def test_noise_free_recovery_perspective_and_patch(kind, n, rows):
    """Strong perspective `K'(R − t vᵀ)K⁻¹` and an 80-px patch. The normalised DLT stays ≤ 1e-10
    (measured ≤ 1.3e-12); the raw DLT in pixels is limited by its conditioning
    (s1/s8 up to 2.4e9 on the patch: errors up to 1.4e-8), and stays below eps·s1/s8
    (measured ≤ 0.1·eps·s1/s8)."""
    for seed in range(3):
        H, x, xp = scene(np.random.default_rng([seed, n, 7]), n, kind=kind, perspective=True)
        E = hh.normalized_dlt(x, xp, rows=rows)
        assert np.abs(np.asarray(E) - rep(H)).max() <= 1e-10
        E, info = hh.dlt(x, xp, rows=rows, return_info=True)
        s = np.asarray(info.singular_values)
        assert np.abs(np.asarray(E) - rep(H)).max() <= EPS * s[0] / s[7]


@pytest.mark.parametrize("rows", [2, 3])
@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
def test_four_points_equal_exact_solution(name, rows):
    """Any four points in general position map exactly onto any four others: the DLT is the
    8×8 solve with h9 = 1, also for unrelated random point sets (no model behind them)."""
    rng = np.random.default_rng(4)
    for _ in range(10):
        x = rng.uniform(0, 640, (4, 2))
        xp = rng.uniform(0, 640, (4, 2))
        expected = rep(exact_four_point(x, xp))
        E, info = ESTIMATORS[name](x, xp, rows=rows, return_info=True)
        E = np.asarray(E)
        # the raw DLT in pixels: also its conditioning bound eps·s1/s8 (1.09e-9 on one CI machine)
        tol = max(1e-9, EPS * float(info.singular_values[0] / info.singular_values[7])) if name == "dlt" else 1e-9
        assert rel(E, expected) <= tol
        np.testing.assert_allclose(apply_h(E, x), xp, atol=1e-7)


@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
def test_invariant_to_point_order(name):
    rng = np.random.default_rng(5)
    for rows in (2, 3):  # n = 10: the compiled estimators shared by this module (eager: ~1 s a call)
        H, x, xp = scene(rng, 10, sigma=1.0)
        p = rng.permutation(10)
        E = np.asarray(jitted(name, rows)(x, xp))
        assert rel(jitted(name, rows)(x[p], xp[p]), E) <= 1e-10


def test_duplicated_points_give_same_estimate():
    """Stacking every match twice doubles AᵀA: the null vector is unchanged."""
    H, x, xp = scene(np.random.default_rng(6), 10, sigma=1.0)
    for name in ESTIMATORS:  # n = 20 eager: one call does not pay a compile (~7 s a program)
        f = jitted(name, 2)
        assert rel(ESTIMATORS[name](np.vstack([x, x]), np.vstack([xp, xp])), f(x, xp)) <= 1e-10


def test_rows_2_and_3_differ_at_noisy_data():
    """The third row re-weights the equations (SPEC §1): a different estimate when noisy."""
    H, x, xp = scene(np.random.default_rng(8), 10, sigma=1.0)
    for f in ESTIMATORS.values():
        assert rel(f(x, xp, rows=2), f(x, xp, rows=3)) > 1e-6


# --------------------------------------------------------------------------- representative


@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
def test_output_is_the_representative(name):
    rng = np.random.default_rng(9)
    for seed in range(20):
        H, x, xp = scene(rng, 10, sigma=2.0, kind=["image", "patch"][seed % 2], perspective=seed % 3 == 0)
        E = np.asarray(jitted(name, 2 + seed % 2)(x, xp))  # the module's compiled n = 10 programs
        assert abs(np.linalg.norm(E) - 1) <= 1e-14
        assert np.linalg.det(E) > 0


def test_representative_function():
    rng = np.random.default_rng(10)
    for _ in range(10):
        H = rng.normal(size=(3, 3))
        for c in (1.0, -1.0, 1e-7, -3e5):
            R = np.asarray(hh.representative(jnp.asarray(c * H)))
            assert abs(np.linalg.norm(R) - 1) <= 1e-14 and np.linalg.det(R) > 0
            np.testing.assert_allclose(R, rep(H), atol=1e-14)


# --------------------------------------------------------------------------- coordinate changes


@pytest.mark.parametrize("rows", [2, 3])
def test_normalized_dlt_similarity_covariant_at_noisy_data(rows):
    """H' ∝ S2 H S1⁻¹ exactly (normalisation is similarity invariant), reflections included,
    at noisy data, whole image and patch. Measured ≤ 8e-13 relative."""
    rng = np.random.default_rng(11)
    for seed in range(12):
        H, x, xp = scene(rng, 10, sigma=1.0, kind=["image", "patch"][seed % 2], perspective=seed % 3 == 0)
        S1, S2 = similarity(rng, reflect=seed % 4 == 0), similarity(rng, reflect=seed % 3 == 1)
        f = jitted("normalized_dlt", rows)  # the module's compiled n = 10 programs (eager: ~1 s a call)
        E = np.asarray(f(x, xp))
        E2 = f(apply_h(S1, x), apply_h(S2, xp))
        assert rel(E2, rep(S2 @ E @ np.linalg.inv(S1))) <= 1e-10


@pytest.mark.parametrize("rows", [2, 3])
def test_raw_dlt_covariant_only_under_rotations_about_origin(rows):
    """The raw DLT's cost `‖rows of x'_h × H x_h‖` and ‖H‖_F are invariant under rotations about
    the pixel origin (3-D rotations about z), not under general similarities."""
    rng = np.random.default_rng(12)
    worst_similarity = 0.0
    for _ in range(8):
        H, x, xp = scene(rng, 10, sigma=1.0)
        a, b = rng.uniform(-np.pi, np.pi, 2)
        R1 = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        R2 = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
        f = jitted("dlt", rows)  # the module's compiled n = 10 programs
        E = np.asarray(f(x, xp))
        E2 = f(apply_h(R1, x), apply_h(R2, xp))
        assert rel(E2, rep(R2 @ E @ R1.T)) <= 1e-9
        S1, S2 = similarity(rng), similarity(rng)
        E3 = f(apply_h(S1, x), apply_h(S2, xp))
        worst_similarity = max(worst_similarity, rel(E3, rep(S2 @ E @ np.linalg.inv(S1))))
    assert worst_similarity > 1e-4  # the test above would notice a non-covariant estimator


# --------------------------------------------------------------------------- derivatives


# Scenarios share two shapes (n = 10, n = 4) so that each compiled Jacobian is reused.
DERIVATIVE_CASES = [(10, 0.5, "image", 2), (10, 0.0, "image", 2), (4, 0.0, "image", 2), (10, 0.5, "image", 3)]


@pytest.mark.parametrize(
    ("name", "step", "tol"),
    # Raw pixels: s1/s8 ~ 1e7, so rounding limits the differences (best step 1e-2 px);
    # measured ≤ 4e-7 (raw) and ≤ 3e-9 (normalised).
    [("dlt", 1e-2, 1e-5), ("normalized_dlt", 1e-3, 1e-7)],
)
@pytest.mark.parametrize(("n", "sigma", "kind", "rows"), DERIVATIVE_CASES)
def test_jacfwd_matches_central_differences(name, step, tol, n, sigma, kind, rows):
    """Noisy data (exact derivative, SPEC §3), noise-free data and exactly 4 points."""
    H, x, xp = scene(np.random.default_rng([13, n]), n, sigma=sigma, kind=kind)
    J = stacked(jitted(name, rows, "jacfwd")(x, xp))
    assert np.isfinite(J).all()
    Jfd = central_differences(jitted(name, rows), x, xp, step)
    assert rel(J, Jfd) <= tol


@pytest.mark.parametrize(("name", "tol"), [("dlt", 1e-8), ("normalized_dlt", 1e-12)])
@pytest.mark.parametrize(
    ("n", "sigma", "kind", "rows"), [(10, 0.5, "image", 2), (4, 0.0, "image", 2), (10, 0.7, "patch", 2)]
)
def test_jacrev_equals_jacfwd(name, tol, n, sigma, kind, rows):
    """Equal up to rounding (raw pixels: ~ eps·s1/s8 with s1/s8 ~ 1e7; measured ≤ 5e-10)."""
    H, x, xp = scene(np.random.default_rng([14, n]), n, sigma=sigma, kind=kind)
    Jf = stacked(jitted(name, rows, "jacfwd")(x, xp))
    Jr = stacked(jitted(name, rows, "jacrev")(x, xp))
    assert np.isfinite(Jr).all()
    assert rel(Jr, Jf) <= tol


def test_jacobian_is_tangent_to_the_representative():
    """‖H‖_F = 1 fixes the scale: every column of the Jacobian is ⟂ h."""
    H, x, xp = scene(np.random.default_rng(15), 10, sigma=0.5)
    for name in ESTIMATORS:
        h = np.asarray(jitted(name, 2)(x, xp)).reshape(9)
        J = stacked(jitted(name, 2, "jacfwd")(x, xp)).reshape(9, -1)
        assert np.abs(h @ J).max() <= 1e-10 * np.abs(J).max()


def test_grad_of_scalar_loss():
    """`jax.grad` through the estimator and a geometric error: finite, equals a directional
    finite difference."""
    rng = np.random.default_rng(16)
    H, x, xp = scene(rng, 10, sigma=0.5)
    H0, xt, xpt = scene(rng, 10, H=H)  # held-out noise-free matches of the same H

    def loss(x, xp):
        return jnp.mean(hh.symmetric_transfer_error(hh.normalized_dlt(x, xp), xt, xpt) ** 2)

    value_and_grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    _, (gx, gxp) = value_and_grad(x, xp)
    assert np.isfinite(gx).all() and np.isfinite(gxp).all()
    dx, dxp = rng.normal(size=x.shape), rng.normal(size=xp.shape)
    h = 1e-4
    lp, _ = value_and_grad(x + h * dx, xp + h * dxp)
    lm, _ = value_and_grad(x - h * dx, xp - h * dxp)
    fd = (float(lp) - float(lm)) / (2 * h)
    an = np.sum(np.asarray(gx) * dx) + np.sum(np.asarray(gxp) * dxp)
    assert abs(an - fd) <= 1e-6 * abs(an)


@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
def test_jit_and_vmap_agree_with_eager(name):
    rng = np.random.default_rng(17)
    scenes = [scene(rng, 10, sigma=0.7, perspective=k % 2 == 0) for k in range(6)]
    X = np.stack([s[1] for s in scenes])
    XP = np.stack([s[2] for s in scenes])
    for rows in (2, 3):
        f = functools.partial(ESTIMATORS[name], rows=rows)
        eager = np.stack([np.asarray(f(x, xp)) for x, xp in zip(X, XP, strict=True)])
        np.testing.assert_allclose(jitted(name, rows)(X[0], XP[0]), eager[0], rtol=0, atol=1e-13)
        Hv, info = jax.jit(jax.vmap(functools.partial(f, return_info=True)))(X, XP)
        # under vmap the SVD is the written-out Jacobi one (no batched LAPACK), another
        # backward-stable algorithm: the two null vectors agree to the perturbation bound
        # eps·s1/s8 of the matrix solved, ~1e-14 normalised, up to ~1e-11 in pixels (dlt)
        atol = 1e-13 if name == "normalized_dlt" else 1e-10
        np.testing.assert_allclose(Hv, eager, rtol=0, atol=atol)
        assert info.status.shape == (6,) and (np.asarray(info.status) == Status.OK).all()
        assert info.s8.shape == (6,) and info.sv_ratio.shape == (6,)
    if name == "normalized_dlt":  # vmap of the Jacobian (one compile is enough)
        Jv = jax.jit(jax.vmap(jax.jacfwd(ESTIMATORS[name], argnums=(0, 1))))(X, XP)
        for k in (0, 5):
            J = stacked(jitted(name, 2, "jacfwd")(X[k], XP[k]))
            assert rel(stacked([Jv[0][k], Jv[1][k]]), J) <= 1e-12


# --------------------------------------------------------------------------- design matrix


@pytest.mark.parametrize("rows", [2, 3])
def test_design_matrix_times_h_is_the_algebraic_residual(rows):
    H, x, xp = scene(np.random.default_rng(18), 7, sigma=1.0)
    A = np.asarray(hh.design_matrix(x, xp, rows))
    assert A.shape == (rows * 7, 9)
    r = np.asarray(algebraic_residual(jnp.asarray(H), x, xp, rows))
    np.testing.assert_allclose(A @ H.reshape(9), r.reshape(-1), rtol=1e-12, atol=1e-9)
    A0 = np.asarray(hh.design_matrix(x, apply_h(H, x), rows))
    assert np.abs(A0 @ rep(H).reshape(9)).max() <= 1e-10 * np.abs(A0).max()
    if rows == 3:  # the third row of each point is a combination of the first two
        for i in range(7):
            assert np.linalg.svd(A[3 * i : 3 * i + 3], compute_uv=False)[2] <= 1e-10 * np.abs(A).max()


# --------------------------------------------------------------------------- condition reporting


def test_sv_ratio_is_zero_at_noise_free_general_data():
    for seed in range(5):
        H, x, xp = scene(np.random.default_rng([19, seed]), 10, perspective=seed % 2 == 0)
        for name in ESTIMATORS:
            _, info = jitted(name, 2, "info")(x, xp)
            assert float(info.sv_ratio) <= 1e-10


def test_sv_ratio_grows_toward_one_near_collinearity():
    """30 points within ±offset px of a line, σ = 0.5 px. Medians over 10 scenes measured
    (normalised DLT): 0.006 (200 px), 0.019 (50), 0.095 (10), 0.31 (3), 0.74 (1), 0.90 (0)."""
    f = jitted("normalized_dlt", 2, "info")
    medians = []
    for offset in (200.0, 50.0, 10.0, 3.0, 1.0, 0.0):
        ratios = []
        for seed in range(10):
            rng = np.random.default_rng([20, seed])
            H = scene(rng, 4)[0]
            x0 = near_collinear(rng, 30, offset)
            x = x0 + 0.5 * rng.normal(size=x0.shape)
            xp = apply_h(H, x0) + 0.5 * rng.normal(size=x0.shape)
            _, info = f(x, xp)
            assert int(info.status) == Status.OK
            ratios.append(float(info.sv_ratio))
        medians.append(np.median(ratios))
    assert all(a < b for a, b in zip(medians, medians[1:], strict=False)), medians
    assert medians[0] < 0.02 and medians[-1] > 0.7


# --------------------------------------------------------------------------- status under jit


def test_jit_coincident_points_report_degenerate_not_nonfinite():
    """Regression: `normalized_dlt` judged finiteness on the *normalised* points, which are NaN
    (0/0) when all points coincide, and reported NONFINITE_INPUT for finite input."""
    x = np.full((10, 2), 3.0)
    xp = np.random.default_rng(21).uniform(0, 640, (10, 2))
    for name in ESTIMATORS:
        H, info = jitted(name, 2, "info")(x, xp)
        assert int(info.status) == Status.DEGENERATE
        assert np.isnan(np.asarray(H)).all()


def test_unrelated_partner_of_a_degenerate_view_is_flagged():
    """Regression: 3 of 4 (or all but one) collinear points with a partner view that no
    homography explains have a *unique* algebraic solution, the singular `x'_4 lᵀ`; it was
    returned as an estimate (eager and jit). The status now flags singular solutions."""
    rng = np.random.default_rng(23)
    for n in (4, 10):
        x = np.vstack([near_collinear(rng, n - 1, 0.0), [[100.0, 600.0]]])
        xp = rng.uniform(0, 640, (n, 2))
        for name in ESTIMATORS:
            H, info = jitted(name, 2, "info")(x, xp)
            assert int(info.status) == Status.DEGENERATE and np.isnan(np.asarray(H)).all()
            with pytest.raises(ValueError, match="degenerate configuration"):
                ESTIMATORS[name](x, xp)


def test_singular_solution_check_keeps_valid_ill_conditioned_data():
    """The tightest valid case measured for that check: the raw DLT on an 80-px patch with
    1000 noisy points (s1/s8 ~ 1e9; margin ≥ 24× over the tolerance)."""
    for seed in range(3):
        H, x, xp = scene(np.random.default_rng([24, seed]), 1000, sigma=1.0, kind="patch", perspective=True)
        for name in ESTIMATORS:
            _, info = ESTIMATORS[name](x, xp, return_info=True)
            assert int(info.status) == Status.OK


def test_to_normalized_inverts_denormalize():
    rng = np.random.default_rng(25)
    _, x, xp = scene(rng, 10, sigma=1.0)
    Ht = rng.normal(size=(3, 3))
    np.testing.assert_allclose(_dlt._to_normalized(_dlt.denormalize(Ht, x, xp), x, xp), Ht, atol=1e-12)


# --------------------------------------------------------------------------- outliers


@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
def test_single_gross_outlier_has_the_largest_residual(name):
    """Documented behaviour: one match displaced by 50 px among 50 (σ = 0.5 px) has the largest
    one-sided transfer residual of the fit, ≥ 2.5× the next (measured ≥ 3.3× over 20 scenes),
    although the least-squares fit spreads part of it over the inliers."""
    f = jitted(name, 2)
    for seed in range(10):
        rng = np.random.default_rng([22, seed])
        H, x, xp = scene(rng, 50, sigma=0.5)
        k = int(rng.integers(50))
        d = rng.normal(size=2)
        xp[k] += 50.0 * d / np.linalg.norm(d)
        e = np.asarray(hh.transfer_error(f(x, xp), x, xp))
        order = np.argsort(e)
        assert order[-1] == k
        assert e[order[-1]] >= 2.5 * e[order[-2]]
