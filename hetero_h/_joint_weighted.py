"""The weighted (η-space) joint fit of SPEC §5 ([`hetero_h.joint`][], "weighted"): starting
points, the variable-projection residual, Gauss–Newton / Levenberg–Marquardt, and the
first-order covariance of the fit.

Private to the joint family (`joint`, `_joint_frame`, `_joint_ml`).
"""

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _validation as val
from ._joint_frame import _HI, _Gauge, _Prepared, _to_frame
from ._linalg import (
    block_diag,
    diagonal,
    eye,
    householder_basis,
    mm,
    mv,
    solve_small,
    spd_solve,
    trace,
)


class _FitResult(NamedTuple):
    """A route's fit (`joint._run`): pixel-frame homographies and their first-order covariance
    in units of the noise factors, with the solver's diagnostics."""

    Hs: Array  # (m, 3, 3)
    cov: Array  # (m, 9, 9), or (9m, 9m) for return_cov="full"
    status: Array  # () int32
    steps: Array  # () int32
    cost: Array  # ()
    starts: Array  # () int32


# --------------------------------------------------------------------------------------------
# starting points


def _hemisphere(k, dtype):
    """`k` near-uniform unit vectors with z ≥ 0 (Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    z = 1 - i / k
    r = np.sqrt(1 - z**2)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return jnp.asarray(np.stack([r * np.cos(phi), r * np.sin(phi), z], 1), dtype)


def _top_eigen(S):
    """`(tr S − λ_max, unit eigenvector)` of a small PSD `S` by 8 power iterations from its
    column of largest diagonal entry."""
    v = jnp.matmul(S, jax.nn.one_hot(jnp.argmax(diagonal(S)), S.shape[0], dtype=S.dtype), precision=_HI)

    def body(_, v):
        v = S @ v
        return v / jnp.linalg.norm(v)

    v = jax.lax.fori_loop(0, 8, body, v / jnp.linalg.norm(v), unroll=True)
    return trace(S) - v @ S @ v, v


def _rank1_fit(Q):
    """Rank-1 fit of the columns of `Q` (k, m): `(residual, unit direction)`."""
    return _top_eigen(jnp.matmul(Q, Q.T, precision=_HI))


@jax.jit
def _start_from_b(b, ht):
    """`(A, b)` for a direction `b`: `A = N_b Y` with `Y` the rank-1 fit of the `N_bᵀ H̃_i`
    (every `H̃_i ∝ A + b w_iᵀ` projects to a multiple of `N_bᵀ A`)."""
    Nb = householder_basis(b / jnp.linalg.norm(b))
    Q = jnp.einsum("ja,mjk->mak", Nb, ht.reshape(-1, 3, 3)).reshape(-1, 6).T
    _, y = _rank1_fit(Q)
    return Nb @ y.reshape(2, 3), b


def _grid_starts(ht, k_grid: int, n_starts: int):
    """The `n_starts` best directions `b` of a hemisphere grid for the unweighted rank-1
    residual of the projected homographies (local minima taken apart by at least 20°).

    For a direction `b` the projected homographies `N_bᵀ H̃_i` (2×3, as the columns of `Q`
    (6, m)) give the residual `tr S − λ_max(S)` of `S = Q Qᵀ = (N_bᵀ ⊗ I₃) R (N_b ⊗ I₃)` with
    `R = Σ_i h̃_i h̃_iᵀ` (9×9, formed once): the grid costs O(1) in `m` per direction."""
    B = _hemisphere(k_grid, ht.dtype)
    R = jnp.einsum("mi,mj->ij", ht, ht, precision=_HI).reshape(3, 3, 3, 3)

    def res(b):
        Nb = householder_basis(b)
        S = jnp.einsum("aA,cB,akcl->AkBl", Nb, Nb, R, precision=_HI).reshape(6, 6)
        return _top_eigen(S)[0]

    r = jax.vmap(res)(B)
    picks = []
    cos_sep = np.cos(np.deg2rad(20.0))
    for _ in range(n_starts):
        b = jnp.matmul(jax.nn.one_hot(jnp.argmin(r), k_grid, dtype=B.dtype), B, precision=_HI)
        picks.append(b)
        r = jnp.where(jnp.abs(B @ b) > cos_sep, jnp.inf, r)
    return jnp.stack(picks)


# --------------------------------------------------------------------------------------------
# the weighted (η-space) fit


class _PlaneFit(NamedTuple):
    """`_plane_fit`: the reduced residual and the eliminated unknowns."""

    r: Array  # (9,)
    u: Array  # (4,) (μ, ω)


def _plane_fit(A, b, ht, W) -> _PlaneFit:
    """One plane for fixed `(A, b)`, in closed form: `g = μ A + b ωᵀ` (4 unknowns `u = (μ, ω)`)
    minimising `‖W (h̃ − g)‖²` subject to `h̃ᵀ g = 1` (the model in the tangent plane of `h̃`).
    With `y = W h̃` (0 at the data, since `W h̃ = 0`, but not under differentiation: `W` is held
    fixed), `Z = W [vec A, b ⊗ I₃]` (9, 4) and `c = [h̃ᵀ vec A, bᵀ H̃]` the constraint is
    `cᵀ u = 1`: `u = c/‖c‖² + N_c v` with `N_c` (4, 3) an orthonormal basis of `c⊥` and `v` the
    least-squares solution of `(Z N_c) v ≈ y − Z c/‖c‖²` (3×3 normal equations, closed form).
    This stays well conditioned at consistent data, where `Z` has a null vector (the exact
    model) and `Zᵀ Z` is singular. Returns `r = y − Z u` and `u`. The small products are
    `dot`s (`_linalg.mv`'s `fused=False`): fewer ops than fused sums, and no slower."""
    mvf = functools.partial(mv, fused=False)
    mmf = functools.partial(mm, fused=False)
    WB = mvf(jnp.swapaxes(W.reshape(-1, 3, 3), 1, 2), b)  # W (b ⊗ I₃), row-major vec
    Z = jnp.concatenate([mvf(W, A.reshape(9))[:, None], WB], axis=1)
    c = jnp.concatenate([jnp.sum(ht * A.reshape(9))[None], jnp.sum(b[:, None] * ht.reshape(3, 3), axis=0)])
    c2 = jnp.sum(c * c)
    Nc = householder_basis(c / jnp.sqrt(c2))
    u0 = c / c2
    r0 = mvf(W, ht) - mvf(Z, u0)
    B = mmf(Z, Nc)
    v = solve_small(mmf(B.T, B), mvf(B.T, r0))
    return _PlaneFit(r0 - mvf(B, v), u0 + mvf(Nc, v))


def _plane_model(A, b, u):
    """`μ A + b ωᵀ` (3, 3) for `u = (μ, ω)`."""
    return u[0] * A + jnp.outer(b, u[1:])


@jax.jit
def _weighted_residuals(p, args):
    """Reduced residuals (9m,; rank 8 per plane): each plane's `(μ, ω)` eliminated in closed form (variable
    projection, exact derivative). A `jit` function: one function of the lowered program
    wherever it is traced (issue 24)."""
    gauge, ht, W = args
    A, b = gauge.ab(p)
    return jax.vmap(lambda h, Wi: _plane_fit(A, b, h, Wi).r)(ht, W).reshape(-1)


class _Solve(NamedTuple):
    """A least-squares solve: the solution, its status, the steps taken and (where computed)
    the cost `‖fn(y)‖²`."""

    value: Array
    status: Array
    steps: Array
    cost: Array | None = None


class _Loop(NamedTuple):
    """The carry of `_damped_gauss_newton`: the last accepted point `y` with its residual `r`
    and Jacobian `J`, the point evaluated next, and the bookkeeping of the current phase
    (Gauss–Newton, then possibly Levenberg–Marquardt from `y0`)."""

    y: Array
    r: Array  # 0 before the phase's first evaluation
    J: Array
    y_eval: Array
    step_size: Array  # trust-region step size 1/λ (Levenberg–Marquardt)
    first: Array  # the phase's first evaluation is next
    lm: Array  # the Levenberg–Marquardt phase
    k: Array  # steps of the phase
    k_gn: Array  # Gauss–Newton steps before it
    terminate: Array  # the phase converged (Cauchy test)
    nonfinite: Array
    c0: Array  # cost at y0
    done: Array


class _LoopOut(NamedTuple):
    """`_damped_gauss_newton`: `_Solve`'s fields and the residual and Jacobian at the solution
    (the solver's last accepted evaluation)."""

    value: Array
    status: Array
    steps: Array
    cost: Array
    r: Array
    J: Array


def _sq(r):
    return jnp.sum(r * r)


def _cost(r):
    """`‖r‖²`, `inf` when `r` is not finite."""
    return jnp.where(jnp.all(jnp.isfinite(r)), _sq(r), jnp.inf)


#: A bound on the rounding of the cost `‖r‖²` near a minimum, in units of `eps ‖r‖²`, with a
#: margin of ~10 over the noise of its change between two nearby points (`_damped_gauss_newton`).
_COST_ROUNDING = 64.0


def _damped_gauss_newton(fn, y0, args, max_steps, rtol, atol, gn_steps) -> _LoopOut:
    """Gauss–Newton for at most `gn_steps` steps, kept when it converged to a finite cost no
    larger than the start's; otherwise (or with `gn_steps = 0`) Levenberg–Marquardt from `y0`
    for at most `max_steps` steps. One `while_loop` with one evaluation of the residual and its
    forward-mode Jacobian per step (one trace of `fn` in the program, issue 24).

    Step for step the iterates of optimistix's `GaussNewton` and `LevenbergMarquardt` (its
    `ClassicalTrustRegion` and `DampedNewtonDescent`) with the normal equations solved by
    [`hetero_h._linalg.spd_solve`][], to rounding: the Cauchy termination test (max norm) on
    the last accepted step and its change of residual. One addition: a rejected step below the
    parameter tolerance whose predicted and actual changes of the cost are within the cost's
    rounding (`_COST_ROUNDING`) also ends the solve, at the last accepted point: there the
    cost no longer resolves the step, and optimistix's trust region would shrink on rounding
    noise for many steps (`benchmarks/README.md`, stop 36). The status of the last phase run (`OK`,
    `MAX_STEPS` when its bound was hit, `NONFINITE_RESULT` when an accepted point or a step
    was not finite) and the steps of both phases. The value is differentiable through the implicit
    function theorem (`_at_minimum`), and so are `r` and `J` (`_at_solution`)."""
    dt = y0.dtype
    args_s = jax.lax.stop_gradient(args)
    y0s = jax.lax.stop_gradient(y0)

    def evaluate(y):
        J, r = jax.jacfwd(lambda z: (fn(z, args_s),) * 2, has_aux=True)(y)
        return r, J

    r_s = jax.eval_shape(lambda: fn(y0s, args_s))
    zero_r = jnp.zeros(r_s.shape, dt)
    zero_J = jnp.zeros(r_s.shape + y0.shape, dt)
    ident = eye(y0.shape[0], dtype=dt)
    # max_steps may be traced (a bound per lane under vmap, `_pose_joint`); a Python int keeps
    # the bounds constants of the program
    max_gn = min(max_steps, gn_steps) if isinstance(max_steps, int) else jnp.minimum(max_steps, gn_steps)

    def start(lm, k_gn, c0):
        return _Loop(y0s, zero_r, zero_J, y0s, jnp.ones((), dt), jnp.array(True), lm, jnp.zeros((), jnp.int32),
                     k_gn, jnp.array(False), ~jnp.all(jnp.isfinite(y0s)), c0, jnp.array(False))

    def small(d, v):  # optimistix's Cauchy test of one quantity (max norm)
        return jnp.max(jnp.abs(d) / (atol + rtol * jnp.abs(v))) < 1

    def body(s: _Loop) -> _Loop:
        nonfinite = ~jnp.all(jnp.isfinite(s.y))  # optimistix tests the point accepted before the step
        r_e, J_e = evaluate(s.y_eval)
        dy = s.y_eval - s.y
        # the trust region (Levenberg–Marquardt); Gauss–Newton accepts every step
        pred = 0.5 * (_sq(mv(s.J, dy, fused=False) + s.r) - _sq(s.r))
        df = 0.5 * _sq(r_e) - 0.5 * _sq(s.r)
        accept = (df <= 0.01 * pred) | s.first | ~s.lm
        good = (df < 0.99 * pred) & (pred < 0) & ~s.first
        mul = jnp.where(accept, jnp.where(good, 3.5, 1.0), 0.25).astype(dt)
        step_size = jnp.where(s.lm, mul * s.step_size, s.step_size)
        # converged: an accepted step passes the Cauchy test (its size and its change of
        # residual), or a rejected step passes it in size and its predicted and actual changes
        # of the cost are within the cost's rounding (`_COST_ROUNDING`)
        y_ok = small(dy, s.y_eval)
        unresolved = jnp.maximum(-pred, jnp.abs(df)) <= _COST_ROUNDING * jnp.finfo(dt).eps * _sq(s.r)
        terminate = jnp.where(accept, y_ok & small(r_e - s.r, r_e), unresolved & y_ok)
        y, r, J = (jnp.where(accept, a, b) for a, b in ((s.y_eval, s.y), (r_e, s.r), (J_e, s.J)))
        c0 = jnp.where(s.first & ~s.lm, _cost(r_e), s.c0)
        # the next point: (Jᵀ J + λ I) δ = Jᵀ r, λ = 0 for Gauss–Newton
        big = step_size > jnp.finfo(dt).eps
        lam = jnp.where(s.lm, jnp.where(big, 1 / jnp.where(big, step_size, 1), jnp.finfo(dt).max), 0).astype(dt)
        JtJ = jnp.matmul(J.T, J, precision=_HI) + lam * ident
        step = spd_solve(JtJ, jnp.matmul(J.T, r, precision=_HI)[:, None])[:, 0]
        nonfinite = nonfinite | ~jnp.all(jnp.isfinite(step))  # lineax's check of a solution
        y_eval = y - step
        k = s.k + 1
        stop = terminate | nonfinite | (k >= jnp.where(s.lm, max_steps, max_gn))
        s = _Loop(y, r, J, y_eval, step_size, jnp.array(False), s.lm, k, s.k_gn, terminate, nonfinite, c0, s.done)
        # a Gauss–Newton phase that ended without converging to a cost ≤ the start's: LM from y0
        c = _cost(r)
        gn_ok = terminate & ~nonfinite & (c <= c0) & jnp.isfinite(c)
        restart = stop & ~s.lm & ~gn_ok
        s = jax.tree.map(lambda a, b: jnp.where(restart, a, b), start(jnp.array(True), k, c0), s)
        return s._replace(done=stop & ~restart)

    init = start(jnp.array(max_gn <= 0), jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, dt))
    init = init._replace(done=init.nonfinite | (max_steps <= 0))
    s = jax.lax.while_loop(lambda s: ~s.done, body, init)
    status = jnp.where(s.nonfinite, val.Status.NONFINITE_RESULT,
                       jnp.where(s.terminate, val.Status.OK, val.Status.MAX_STEPS)).astype(jnp.int32)
    cost = jnp.where(s.k > 0, _cost(s.r), jnp.inf)
    y = _at_minimum(s.y, args, fn=fn)
    r, J = _at_solution(s.r, s.J, y, args, fn=fn)
    return _LoopOut(y, status, s.k_gn + s.k, cost, r, J)


@eqx.filter_custom_jvp
def _at_minimum(y, args, *, fn):
    """`y`, a minimiser of `‖fn(y, args)‖²`, differentiated through the implicit function
    theorem as optimistix's `ImplicitAdjoint` does: `ẏ = −H⁻¹ ∂ₐg·ȧ` with `g = ∇_y ½‖fn‖²`
    and `H` its Jacobian (the full Hessian). Traced only under differentiation."""
    return y


def _gradient(y, args, fn):
    return jax.grad(lambda z: 0.5 * _sq(fn(z, args)))(y)


@_at_minimum.def_jvp
def _at_minimum_jvp(primals, tangents, *, fn):
    y, args = primals
    _, t_args = tangents
    diff, nondiff = _split(args, t_args)
    _, dg = jax.jvp(lambda d: _gradient(y, eqx.combine(d, nondiff), fn), (diff,), (t_args,))
    H = jax.jacfwd(lambda z: _gradient(z, args, fn))(y)
    return y, -jnp.linalg.solve(H, dg)


def _split(tree, tangents):
    """`(differentiated, rest)` of `tree` by where `tangents` (`filter_custom_jvp`) are not `None`."""
    no_tangent = jax.tree.map(lambda t: t is None, tangents, is_leaf=lambda t: t is None)
    rest, diff = eqx.partition(tree, no_tangent, is_leaf=lambda t: t is None)
    return diff, rest


@eqx.filter_custom_jvp
def _at_solution(r, J, y, args, *, fn):
    """`(r, J)`, the residual and Jacobian of `fn` at `(y, args)` that the solver formed, with
    the derivatives of `(fn, ∂fn/∂y)` at `(y, args)`: traced only under differentiation."""
    return r, J


@_at_solution.def_jvp
def _at_solution_jvp(primals, tangents, *, fn):
    r, J, y, args = primals
    _, _, t_y, t_args = tangents
    (dy, da), (ry, ra) = zip(_split(y, t_y), _split(args, t_args), strict=True)

    def f(d):
        y_, a_ = eqx.combine(d[0], ry), eqx.combine(d[1], ra)
        J_, r_ = jax.jacfwd(lambda z: (fn(z, a_),) * 2, has_aux=True)(y_)
        return r_, J_

    _, t_out = jax.jvp(f, ((dy, da),), ((t_y, t_args),))
    return (r, J), t_out


def _lm(fn, y0, args, max_steps, rtol, atol) -> _LoopOut:
    """Levenberg–Marquardt on `fn(y, args)` from `y0` (`_damped_gauss_newton`)."""
    return _damped_gauss_newton(fn, y0, args, max_steps, rtol, atol, 0)


#: Gauss–Newton steps tried before Levenberg–Marquardt takes over (`_gauss_newton_or_lm`).
GN_STEPS = 20


def _gauss_newton_or_lm(fn, y0, args, max_steps, rtol, atol) -> _Solve:
    """Gauss–Newton from `y0`, kept when it converged (optimistix's Cauchy test) to a finite
    cost no larger than the start's; otherwise Levenberg–Marquardt from `y0`. From the good
    starts of the weighted fit GN converges in 6–9 steps of about half the cost of an LM step
    (no trust-region bookkeeping or rejected steps), measured on the SPEC §5 protocol; the LM
    fallback keeps the damped solver's robustness for poor starts. Both are bounded
    (`min(max_steps, GN_STEPS)`, then `max_steps`) and run in one loop
    (`_damped_gauss_newton`), differentiable through the solution (implicit adjoint); under
    `vmap` the loop runs until every instance is done.
    Returns the solution, the status of the phase whose solution is returned, the steps of
    both, and the cost `‖fn(y)‖²` (`inf` when not finite)."""
    s = _damped_gauss_newton(fn, y0, args, max_steps, rtol, atol, GN_STEPS)
    return _Solve(s.value, s.status, s.steps, s.cost)


def _chi2_plausible(cost, dof):
    """`cost ≤ dof + 6 √(2 dof)`: a χ²_dof value, not a local minimum (the rule of
    `rank4.translation_direction`)."""
    return cost <= dof + 6.0 * np.sqrt(2.0 * dof)


class _Best(NamedTuple):
    """The best fit so far over the starts of `_fit_weighted` (`steps`: of all starts)."""

    A: Array
    b: Array
    status: Array
    steps: Array
    cost: Array


class _WeightedFit(NamedTuple):
    """`_fit_weighted`: the solution as a gauge reference (its parameters `p = 0`)."""

    gauge: _Gauge
    status: Array
    steps: Array
    cost: Array
    starts: Array  # starts tried


def _fit_weighted(ht, W, starts, sig2, max_steps, rtol, atol) -> _WeightedFit:
    """The least-squares fit from the starts in turn (a `scan`, so one compiled solver), each tried only while
    the best cost so far, in units of `sig2`, is implausible as a χ² value with
    8m − (3m + 7) degrees of freedom (a local minimum): usually the first start only. The
    solution of least cost, re-centred so that its gauge parameters are 0."""
    m = ht.shape[0]
    dof = 5 * m - 7

    def one(b):
        A0, b0 = _start_from_b(b, ht)
        gauge = _Gauge.make(b0, A0)
        s = _gauss_newton_or_lm(_weighted_residuals, jnp.zeros(7, ht.dtype), (gauge, ht, W), max_steps, rtol, atol)
        A, b = gauge.ab(s.value)
        return _Best(A, b, s.status, jnp.asarray(s.steps, jnp.int32), s.cost)

    def body(carry, b):
        best, tried = carry
        done = (tried > 0) & (_chi2_plausible(best.cost / sig2, dof) | (dof <= 0))

        def run(_):
            cand = one(b)
            better = cand.cost < best.cost
            pick = jax.tree.map(lambda c, o: jnp.where(better, c, o), (cand.A, cand.b, cand.status),
                                (best.A, best.b, best.status))
            return _Best(*pick, best.steps + cand.steps, jnp.minimum(cand.cost, best.cost)), tried + 1

        return jax.lax.cond(done, lambda _: carry, run, None), None

    d = ht.dtype
    init = (_Best(jnp.zeros((3, 3), d), starts[0], jnp.asarray(val.Status.NONFINITE_RESULT, jnp.int32),
                  jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, d)), jnp.zeros((), jnp.int32))
    (best, tried), _ = jax.lax.scan(body, init, starts)
    gauge = _Gauge.make(best.b, best.A)  # re-centred at the solution: p = 0 there
    return _WeightedFit(gauge, best.status, best.steps, best.cost, tried)


def _plane_out(gauge, p, h, Wi, Tpi, T):
    """`((r_i, out_i), (out_i, u_i))`: the reduced residual (9,) and the pixel-frame
    representative (9,) of one plane as functions of the gauge parameters `p` and the
    joint-frame estimate `h̃_i`, and (for `jacfwd`'s `has_aux`) the representative and the
    eliminated `(μ_i, ω_i)` (4,)."""
    A, b = gauge.ab(p)
    r, u = _plane_fit(A, b, h, Wi)
    out = _to_frame(_plane_model(A, b, u), Tpi, T)
    return (r, out), (out, u)


class _CovFactors(NamedTuple):
    """The per-plane factors of the weighted fit's covariance (`_weighted_cov`)."""

    E: Array  # (m, 9, 7)
    G: Array  # (7, 7)
    Z: Array  # (m, 7, 9)
    F: Array  # (m, 9, 9)
    out: Array  # (m, 9) the pixel-frame representatives at the solution
    u: Array  # (m, 4) the eliminated (μ_i, ω_i) there


def _weighted_cov(gauge, ht, W, V, Tpi, T) -> _CovFactors:
    """First-order covariance factors of the weighted fit, in units of the weights
    (`Δh̃_i = V_i ζ_i`, `ζ_i` white, `V_i Vᵢᵀ = C̃_i`). With `J_i = ∂r_i/∂p`, `D_i = ∂r_i/∂h̃_i`,
    `E_i = ∂out_i/∂p`, `F_i = (∂out_i/∂h̃_i) V_i` and `S = Σ J_iᵀ J_i` (Gauss–Newton, exact
    at zero residual): `Δp = −Σ_k P_k ζ_k` with `P_k = S⁻¹ J_kᵀ D_k V_k` (7, 9), and
    `Δout_i = −E_i Δp … = Σ_k (δ_ik F_i − E_i P_k) ζ_k`, so

    `Cov_ij = E_i G E_jᵀ − E_i Z_j − Z_iᵀ E_jᵀ + δ_ij F_i F_iᵀ`, `G = Σ_k P_k P_kᵀ`, `Z_k = P_k F_kᵀ`.

    Everything is per plane (O(m)); the (9m, 9m) matrix only when asked for. The solution's
    representatives and `(μ_i, ω_i)` come from the same trace (`jacfwd`'s `has_aux`).
    """
    p = jnp.zeros(7, ht.dtype)

    def blocks(h, Wi, Vi):
        ((Jp, Jh), (Ep, Eh)), (out, u) = jax.jacfwd(_plane_out, argnums=(1, 2), has_aux=True)(
            gauge, p, h, Wi, Tpi, T)
        return Jp, jnp.matmul(Jh, Vi, precision=_HI), Ep, jnp.matmul(Eh, Vi, precision=_HI), out, u

    J, DV, E, F, out, u = jax.vmap(blocks)(ht, W, V)
    S = jnp.einsum("mra,mrb->ab", J, J, precision=_HI)
    Si = spd_solve(S, eye(7, dtype=S.dtype))  # 7×7 Gauss–Newton matrix, once per fit
    P = jnp.einsum("ab,mrb,mrk->mak", Si, J, DV, precision=_HI)
    G = jnp.einsum("mak,mbk->ab", P, P, precision=_HI)
    Z = jnp.einsum("mak,mik->mai", P, F, precision=_HI)
    return _CovFactors(E, G, Z, F, out, u)


def _weighted_cov_assemble(f: _CovFactors, full: bool):
    """The covariance of [`_weighted_cov`][]: per-plane blocks (m, 9, 9), or (9m, 9m)."""
    E, G, Z, F = f.E, f.G, f.Z, f.F
    FF = jnp.einsum("mik,mjk->mij", F, F, precision=_HI)
    if not full:
        EZ = jnp.einsum("mia,maj->mij", E, Z, precision=_HI)
        return jnp.einsum("mia,ab,mjb->mij", E, G, E, precision=_HI) - EZ - jnp.swapaxes(EZ, 1, 2) + FF
    m = E.shape[0]
    Ef = E.reshape(9 * m, 7)
    EZ = Ef @ jnp.swapaxes(Z, 0, 1).reshape(7, 9 * m)
    return Ef @ G @ Ef.T - EZ - EZ.T + block_diag(FF)


class _WeightedRun(NamedTuple):
    """`_run_weighted`: the fit, and the solution's gauge reference and `w_i` (m, 3) (the start
    of "ml")."""

    fit: _FitResult
    gauge: _Gauge
    w: Array


@functools.partial(jax.jit, static_argnames=("max_steps", "n_starts", "full"))
def _run_weighted(prep: _Prepared, sig2, max_steps, rtol, atol, n_starts, full) -> _WeightedRun:
    """The weighted fit of `prep` from the best `n_starts` grid directions, its pixel-frame
    homographies and covariance (units of the noise factors)."""
    ht, W, T, Tpi = prep.ht, prep.W, prep.T, prep.Tpi
    m = ht.shape[0]
    starts = jax.lax.stop_gradient(_grid_starts(ht, 256, n_starts))
    fw = _fit_weighted(ht, W, starts, sig2, max_steps, rtol, atol)
    cf = _weighted_cov(fw.gauge, ht, W, prep.V, Tpi, T)
    fit = _FitResult(cf.out.reshape(m, 3, 3), _weighted_cov_assemble(cf, full), fw.status, fw.steps, fw.cost,
                     fw.starts)
    return _WeightedRun(fit, fw.gauge, cf.u[:, 1:] / cf.u[:, :1])
