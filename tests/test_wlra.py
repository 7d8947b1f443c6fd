"""Weighted low-rank approximation (App. A, SPEC §6): closed forms, brute force, the singular
covariance, status, derivatives, backends."""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from hetero_h import Status, wlra

A_, B_, R_ = 4, 3, 1  # one problem size for most tests (one compilation)


def _problem(seed, a=A_, b=B_, r=R_, noise=0.1):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(a, r)) @ rng.normal(size=(r, b)) + noise * rng.normal(size=(a, b))
    G = rng.normal(size=(a * b, a * b))
    C = G @ G.T / (a * b) + 0.05 * np.eye(a * b)
    return M, C


def _cost(M, X, C):
    d = (M - X).reshape(-1)
    return d @ np.linalg.solve(C, d)


def _truncated_svd(M, r):
    U, s, Vt = np.linalg.svd(M)
    return (U[:, :r] * s[:r]) @ Vt[:r], np.sum(s[r:] ** 2)


@pytest.mark.parametrize("method", ["grassmann", "alternating"])
def test_identity_covariance_is_truncated_svd(method):
    M, _ = _problem(0)
    res = wlra.weighted_low_rank(M, np.eye(M.size), R_, method=method)
    X, c = _truncated_svd(M, R_)
    assert int(res.status) == Status.OK
    np.testing.assert_allclose(res.X, X, atol=1e-8)
    np.testing.assert_allclose(res.cost, c, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(res.X) @ np.asarray(res.kernel), 0, atol=1e-12)


def test_matches_brute_force_and_alternating():
    M, C = _problem(1)
    res = wlra.weighted_low_rank(M, C, R_)
    alt = wlra.weighted_low_rank(M, C, R_, method="alternating", max_steps=5000)
    # brute force: X = u vᵀ, the cost itself, BFGS from many random starts
    rng = np.random.default_rng(2)
    f = lambda p: _cost(M, np.outer(p[:A_], p[A_:]), C)  # noqa: E731
    best = min((minimize(f, rng.normal(size=A_ + B_), method="BFGS", options={"gtol": 1e-12}) for _ in range(20)),
               key=lambda o: o.fun)
    assert int(res.status) == Status.OK and int(alt.status) == Status.OK
    np.testing.assert_allclose(res.cost, best.fun, rtol=1e-7)
    np.testing.assert_allclose(res.X, np.outer(best.x[:A_], best.x[A_:]), atol=1e-5)
    np.testing.assert_allclose(alt.X, res.X, atol=1e-5)
    np.testing.assert_allclose(res.cost, _cost(M, np.asarray(res.X), C), rtol=1e-10)
    assert np.linalg.svd(np.asarray(res.X), compute_uv=False)[R_] < 1e-12 * np.abs(M).max()


def test_singular_covariance_unique_and_in_range():
    """rank C = 9 ≥ a(b − r) = 8 (of 12): the range-constrained minimiser is isolated (no
    zero-cost family as with a plain pseudo-inverse, SPEC §6), the same from perturbed starts,
    M − X lies in range(C), and it is the global minimum of a constrained brute force. (Like any
    WLRA the cost has other, higher local minima: starts far from the SVD may end there.)"""
    rng = np.random.default_rng(3)
    M, _ = _problem(3)
    W = rng.normal(size=(A_ * B_, 9))
    C = W @ W.T
    outs = [wlra.weighted_low_rank(M, C, R_)]
    outs += [wlra.weighted_low_rank(M, C, R_, N0=rng.normal(size=(B_, B_ - R_))) for _ in range(7)]
    assert all(int(o.status) == Status.OK for o in outs)
    costs = np.array([float(o.cost) for o in outs])
    best_runs = [o for o, c in zip(outs, costs, strict=True) if c <= costs.min() * (1 + 1e-9)]
    assert len(best_runs) >= 3  # the global minimum is reached from several starts ...
    for o in best_runs:  # ... and is one point, not a family
        np.testing.assert_allclose(o.X, best_runs[0].X, atol=1e-7)
    outs = best_runs
    X = np.asarray(outs[0].X)
    d = (M - X).reshape(-1)
    Q = np.linalg.svd(W, full_matrices=False)[0]
    np.testing.assert_allclose(d - Q @ (Q.T @ d), 0, atol=1e-10)  # correction in range(C)
    # brute force: min ‖z‖² s.t. W z = vec(M − u vᵀ), SLSQP over (z, u, v) from many starts
    cons = {"type": "eq", "fun": lambda p: W @ p[:9] - (M - np.outer(p[9:13], p[13:])).reshape(-1)}
    best = None
    for _ in range(12):
        o = minimize(lambda p: p[:9] @ p[:9], rng.normal(size=16), constraints=[cons], method="SLSQP",
                     options={"ftol": 1e-14, "maxiter": 1000})
        if o.success and np.abs(cons["fun"](o.x)).max() < 1e-8 and (best is None or o.fun < best.fun):
            best = o
    np.testing.assert_allclose(outs[0].cost, best.fun, rtol=1e-6)
    np.testing.assert_allclose(X, np.outer(best.x[9:13], best.x[13:]), atol=1e-5)


def test_range_too_small_raises_and_alternating_needs_regular_c():
    rng = np.random.default_rng(4)
    M, _ = _problem(4)
    W = rng.normal(size=(A_ * B_, 5))  # rank 5 < a(b − r) = 8
    with pytest.raises(ValueError, match="singular for the kernels visited"):
        wlra.weighted_low_rank(M, W @ W.T, R_)
    W = rng.normal(size=(A_ * B_, 10))
    with pytest.raises(ValueError, match="alternating"):
        wlra.weighted_low_rank(M, W @ W.T, R_, method="alternating")


def test_bad_arguments():
    M, C = _problem(5)
    for bad in (0, B_, 1.0, True):
        with pytest.raises(ValueError, match="rank"):
            wlra.weighted_low_rank(M, C, bad)
    with pytest.raises(ValueError, match="method"):
        wlra.weighted_low_rank(M, C, R_, method="svd")
    with pytest.raises(ValueError, match="C must have shape"):
        wlra.weighted_low_rank(M, C[:5, :5], R_)
    with pytest.raises(ValueError, match="positive semi-definite"):
        wlra.weighted_low_rank(M, -C, R_)
    with pytest.raises(ValueError, match="NaN"):
        wlra.weighted_low_rank(np.where(np.eye(A_, B_) > 0, np.nan, M), C, R_)
    with pytest.raises(ValueError, match="max_steps"):
        wlra.weighted_low_rank(M, C, R_, max_steps=0)


def test_status_under_jit_and_vmap():
    Ms, Cs = zip(*[_problem(s) for s in range(3)], strict=True)
    Ms, Cs = np.stack(Ms), np.stack(Cs)
    Ms[1, 0, 0] = np.nan
    f = jax.jit(jax.vmap(lambda M, C: wlra.weighted_low_rank(M, C, R_)))
    out = f(Ms, Cs)
    assert [int(s) for s in out.status] == [Status.OK, Status.NONFINITE_INPUT, Status.OK]
    assert np.isnan(out.X[1]).all() and np.isfinite(np.asarray(out.X)[[0, 2]]).all()
    # the iteration bound is honest: MAX_STEPS, the last iterate returned, steps == bound
    short = jax.jit(lambda M, C: wlra.weighted_low_rank(M, C, R_, max_steps=2))(Ms[0], Cs[0])
    assert int(short.status) == Status.MAX_STEPS and int(short.steps) == 2
    alt = wlra.weighted_low_rank(Ms[0], Cs[0], R_, method="alternating", max_steps=2)
    assert int(alt.status) == Status.MAX_STEPS and int(alt.steps) == 2


def test_derivative_through_the_solution():
    """jacfwd of X(M) (implicit differentiation through BFGS) equals central differences."""
    M, C = _problem(6)
    f = jax.jit(lambda M: wlra.weighted_low_rank(M, C, R_, rtol=1e-13, atol=1e-15).X)
    J = np.asarray(jax.jit(jax.jacfwd(f))(jnp.asarray(M))).reshape(M.size, M.size)
    eps = 1e-5
    Jfd = np.zeros_like(J)
    for k in range(M.size):
        E = np.zeros(M.size)
        E[k] = eps
        E = E.reshape(M.shape)
        Jfd[:, k] = (np.asarray(f(M + E)) - np.asarray(f(M - E))).reshape(-1) / (2 * eps)
    np.testing.assert_allclose(J, Jfd, atol=1e-5 * np.abs(J).max())  # FD error ~ solver tol / eps


@pytest.mark.skipif(importlib.util.find_spec("jaxopt") is None, reason="jaxopt (optional extra) not installed")
def test_jaxopt_backend_agrees():
    import warnings

    M, C = _problem(7)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # jaxopt warns on import (unmaintained)
        res = wlra.weighted_low_rank(M, C, R_, backend="jaxopt")
    ref = wlra.weighted_low_rank(M, C, R_)
    np.testing.assert_allclose(res.X, ref.X, atol=1e-6)
    np.testing.assert_allclose(res.cost, ref.cost, rtol=1e-8)
