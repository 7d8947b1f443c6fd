"""The LAPACK-free normal-matrix kernel (`hetero_h._moments`, `solver="moments"`) against the SVD
route (the reference, `solver="svd"`): values, derivatives, noise Jacobians and every status.

Scenes are stacked and vmapped so that each shape compiles once. Measured (float64): H equal
to ≤ 2e-13 relative, jacfwd / jacrev ≤ 2e-12, noise Jacobians ≤ 5e-13 (docs/robustness.md).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import apply_h, near_collinear, rel, scene

import hetero_h as hh
from hetero_h import Status, _moments
from hetero_h.dlt import design_matrix
from hetero_h.normalization import normalize_points

EPS = np.finfo(np.float64).eps


def stack(scenes):
    return np.stack([s[1] for s in scenes]), np.stack([s[2] for s in scenes])


def scenes(n, seed, k=8, sigma=(0.0, 0.7)):
    rng = np.random.default_rng([seed, n])
    return [scene(rng, n, sigma=sigma[i % 2], kind=("image", "patch")[(i // 2) % 2], perspective=i % 3 == 0)
            for i in range(k)]


# one compiled program per route and shape, shared by the tests below (batches of 12 × 30 points)
with_info = jax.jit(jax.vmap(lambda x, xp: hh.normalized_dlt(x, xp, return_info=True)))
with_info_svd = jax.jit(jax.vmap(lambda x, xp: hh.normalized_dlt(x, xp, return_info=True, solver="svd")))
svd = functools.partial(hh.normalized_dlt, solver="svd")
jac = {
    "moments": jax.jit(jax.jacfwd(hh.normalized_dlt, argnums=(0, 1))),
    "jacrev": jax.jit(jax.jacrev(hh.normalized_dlt, argnums=(0, 1))),
    "svd": jax.jit(jax.jacfwd(svd, argnums=(0, 1))),
}


def flat(J):
    """`(∂H/∂x, ∂H/∂xp)` arranged as a noise Jacobian (9, 4n) (as `autodiff_noise_jacobian`)."""
    return np.concatenate([np.asarray(J[0]).reshape(9, -1, 2), np.asarray(J[1]).reshape(9, -1, 2)], 2).reshape(9, -1)


@pytest.mark.parametrize("rows", [2, 3])
def test_normal_matrix_is_AtWA(rows):
    """24 (36) moments give AᵀA exactly, also with 0/1 weights (a mask drops those rows)."""
    _, x, xp = scene(np.random.default_rng(1), 12, sigma=0.5)
    xn, xpn = normalize_points(jnp.asarray(x)), normalize_points(jnp.asarray(xp))
    w = (np.arange(12) % 3 != 0).astype(float)
    A = np.asarray(design_matrix(xn, xpn, rows))
    for weights in (None, w):
        N, s1, s2 = _moments.normal_matrix(xn, xpn, None if weights is None else jnp.asarray(weights), rows)
        W = np.ones(12) if weights is None else weights
        Aw = A * np.repeat(np.sqrt(W), rows)[:, None]
        np.testing.assert_allclose(N, Aw.T @ Aw, rtol=0, atol=1e-12 * np.abs(A.T @ A).max())
        for s, p in ((s1, xn), (s2, xpn)):
            P = np.asarray(p) * np.sqrt(W)[:, None]
            C = P.T @ P
            np.testing.assert_allclose(s, [C[0, 0], C[0, 1], C[1, 1]], rtol=1e-13, atol=1e-12)
            lp, lm = _moments.scatter_eigenvalues(s)
            np.testing.assert_allclose([lp, lm], np.linalg.eigvalsh(C)[::-1], rtol=1e-12)


def test_moments_equal_svd_route():
    """12 scenes × 30 points (whole image and 80-px patch, strong perspective, σ = 0 and 0.7):
    H, s9 and (a Ritz value) s8 against the SVD. Four points: `tests/test_dlt.py`."""
    X, XP = stack(scenes(30, 2, k=12))
    (H, info), (Hs, infos) = with_info(X, XP), with_info_svd(X, XP)
    assert (np.asarray(info.status) == Status.OK).all()
    for k in range(X.shape[0]):
        assert rel(H[k], Hs[k]) <= 1e-10  # measured ≤ 2e-13
    s = np.asarray(infos.singular_values)
    assert info.singular_values is None
    np.testing.assert_allclose(info.s9, s[:, 8], rtol=0, atol=1e-10 * s[:, 0].max())
    # s8 is a Ritz value: at rounding unless s7 ≈ s8 (then ≤ 0.4%, measured), never below s8
    r8 = np.asarray(info.s8) / s[:, 7] - 1
    assert np.median(np.abs(r8)) <= 1e-8 and r8.max() <= 1e-2 and r8.min() >= -1e-10
    np.testing.assert_allclose(info.sv_ratio, infos.sv_ratio, rtol=1e-2, atol=1e-12)


def test_derivatives_equal_svd_route():
    """The custom_jvp on the normal matrix gives the exact derivative: jacfwd and jacrev (grad
    is jacrev of a scalar) equal jacfwd of the SVD route (noisy data, where eq. 16 would
    differ, and noise-free)."""
    for _, x, xp in scenes(10, 3, k=4):
        ref = flat(jac["svd"](x, xp))
        assert rel(flat(jac["moments"](x, xp)), ref) <= 1e-10  # measured ≤ 2e-12
        assert rel(flat(jac["jacrev"](x, xp)), ref) <= 1e-10


@pytest.mark.parametrize("exact", [False, True])
def test_noise_jacobian_equals_svd_route(exact):
    """`normalized_dlt_noise_jacobian` from the 9×9 eigen-problem equals the SVD route
    (≤ 1e-10; measured ≤ 5e-13); with `exact=True` it also equals jacfwd of the estimator."""
    f = jax.jit(jax.vmap(functools.partial(hh.normalized_dlt_noise_jacobian, exact=exact)))
    fs = jax.jit(jax.vmap(functools.partial(hh.normalized_dlt_noise_jacobian, exact=exact, solver="svd")))
    sc = scenes(10, 3, k=4)
    X, XP = stack(sc)
    Xi, Xs = np.asarray(f(X, XP)), np.asarray(fs(X, XP))
    for k, (_, x, xp) in enumerate(sc):
        assert rel(Xi[k], Xs[k]) <= 1e-10
        if exact:
            assert rel(Xi[k], flat(jac["moments"](x, xp))) <= 1e-10


def test_eigensolver_on_generic_spectra_and_bounded_steps():
    """The solver relies only on the block structure of the two-row N; on N built from points
    it matches eigh; with a near-degenerate spectrum (λ9/λ7 = 0.99) and `max_steps=2` it
    reports non-convergence instead of returning an unconverged vector as converged."""
    _, x, xp = scene(np.random.default_rng(5), 30, sigma=0.5)
    N = _moments.normal_matrix(normalize_points(jnp.asarray(x)), normalize_points(jnp.asarray(xp)))[0]
    v9, lam9, lam8, steps, ok = _moments.smallest_eigenpairs(N)
    w, V = np.linalg.eigh(np.asarray(N))
    assert bool(ok) and 1 <= int(steps) <= 8
    assert abs(abs(float(np.dot(v9, V[:, 0]))) - 1) <= 1e-13
    assert abs(float(lam9) - w[0]) <= 1e-13 * w[-1]
    assert float(lam8) >= w[1] * (1 - 1e-12)
    assert float(_moments.second_eigenvalue(N, v9)) == pytest.approx(w[1], rel=1e-10)
    # a near-null pair that inverse iteration separates slowly: honest non-convergence
    Nd = _moments.normal_matrix(normalize_points(jnp.asarray(near_collinear(np.random.default_rng(6), 30, 0.0)
                                                              + 1e-3 * np.random.default_rng(7).normal(size=(30, 2)))),
                                normalize_points(jnp.asarray(xp)))[0]
    *_, steps, ok = _moments.smallest_eigenpairs(Nd, max_steps=1)
    assert not bool(ok) and int(steps) == 1
    v9, lam9, lam8, steps, ok = _moments.smallest_eigenpairs(Nd)
    w, V = np.linalg.eigh(np.asarray(Nd))
    assert bool(ok) and int(steps) > 1
    assert np.linalg.norm(np.asarray(Nd) @ v9 - float(lam9) * v9) <= 64 * EPS * np.trace(np.asarray(Nd))


def test_status_near_collinear_is_ok_and_accurate_to_its_conditioning():
    """30 points within ±offset px of a line, σ = 0.5 px (the sv_ratio test of test_dlt): the
    moments path reports OK and agrees with the SVD to its own accuracy, which the squared
    condition limits: ≤ 1e3·eps·‖A‖²/(s8² − s9²) (measured ≤ 1.5e-8 at offset 0)."""
    out = []
    for offset in (10.0, 0.0):  # 12 × 30 points: the shapes of test_moments_equal_svd_route
        for seed in range(6):
            rng = np.random.default_rng([20, seed])
            H = scene(rng, 4)[0]
            x0 = near_collinear(rng, 30, offset)
            out.append((x0 + 0.5 * rng.normal(size=x0.shape), apply_h(H, x0) + 0.5 * rng.normal(size=x0.shape)))
    X, XP = np.stack([o[0] for o in out]), np.stack([o[1] for o in out])
    (H, info), (Hs, infos) = with_info(X, XP), with_info_svd(X, XP)
    assert (np.asarray(info.status) == Status.OK).all()
    s = np.asarray(infos.singular_values)
    bound = 1e3 * EPS * np.sum(s**2, axis=1) / (s[:, 7] ** 2 - s[:, 8] ** 2)
    for k in range(X.shape[0]):
        assert rel(H[k], Hs[k]) <= bound[k]
    assert np.median(np.asarray(info.sv_ratio)[6:]) > 0.7


def test_status_degenerate_and_nonfinite_under_jit():
    """Each flag of the closed-form status: NaN input; coincident and collinear views (2×2
    scatter eigenvalues); 3 of 4 collinear with an unrelated partner (a singular H̃, the
    det/Frobenius measure); three distinct points in view 1 (a null space of dimension 3,
    the gap test). NaN H under jit, ValueError eagerly."""
    rng = np.random.default_rng(8)
    good = scene(rng, 6, sigma=0.3)[1:]
    cases = {}
    x, xp = map(np.copy, good)
    x[2, 1] = np.nan
    cases["nan"] = (x, xp, Status.NONFINITE_INPUT)
    cases["coincident"] = (np.tile(good[0][:1], (6, 1)), good[1], Status.DEGENERATE)
    line = np.linspace(0, 1, 6)[:, None] * np.array([[300.0, 200.0]]) + 50
    cases["collinear x"] = (line, good[1], Status.DEGENERATE)
    cases["collinear xp"] = (good[0], line, Status.DEGENERATE)
    x4 = np.array([[0.0, 0.0], [100.0, 0.0], [200.0, 0.0], [50.0, 300.0]])
    cases["3 of 4 collinear"] = (x4, rng.uniform(0, 640, (4, 2)), Status.DEGENERATE)
    # three distinct points in view 1: null space of dimension 3
    x5 = np.array([[10.0, 10.0], [10.0, 10.0], [10.0, 10.0], [300.0, 40.0], [50.0, 500.0]])
    cases["null space of dim 2"] = (x5, rng.uniform(0, 640, (5, 2)), Status.DEGENERATE)
    f = jax.jit(lambda x, xp: hh.normalized_dlt(x, xp, return_info=True))
    for name, (x, xp, expected) in cases.items():
        H, info = f(x, xp)
        assert int(info.status) == expected, name
        assert np.isnan(np.asarray(H)).all(), name
        if expected == Status.DEGENERATE:
            with pytest.raises(ValueError):
                hh.normalized_dlt(x, xp)


def test_gap_flag_fires_where_the_null_space_is_not_one_dimensional():
    """Three distinct points in view 1 (two of them repeated), five matches: not collinear, but
    the two-row DLT has a 3-dimensional null space, so `λ8 − λ9 ≤ tol·tr N` must be what flags
    it; a valid scene passes the same test by a factor > 1e6."""
    x5 = np.array([[10.0, 10.0], [10.0, 10.0], [10.0, 10.0], [300.0, 40.0], [50.0, 500.0]])
    xp5 = np.random.default_rng(10).uniform(0, 640, (5, 2))
    _, x, xp = scene(np.random.default_rng(9), 5, sigma=0.5)
    for pts, degenerate in (((x5, xp5), True), ((x, xp), False)):
        xn, xpn = (normalize_points(jnp.asarray(p)) for p in pts)
        N = _moments.normal_matrix(xn, xpn)[0]
        _, lam9, lam8, _, _ = _moments.smallest_eigenpairs(N)
        tol = 30 * np.sqrt(10) * EPS * float(jnp.trace(N))
        gap = float(lam8) - float(lam9)
        assert (gap <= tol) if degenerate else (gap > 1e6 * tol)
