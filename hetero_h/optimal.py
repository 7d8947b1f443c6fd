"""Statistically optimal single-homography estimators (SPEC §4), with per-point noise.

Every estimator here is single-instance, `jit`/`vmap`-able and differentiable (`jax.jacfwd`
goes through the solvers by optimistix's implicit adjoint), accepts the noise model like
[`hetero_h.homography_covariance`][] (`sigma`, `sigmas` = (σ1, σ2), or `point_cov` (n, 4, 4))
and a point `mask` ((n,) bool: masked points contribute nothing; the result equals the call on
the kept points). Only the *shape* of the noise matters for the estimates (a common scale of
`Π` changes nothing); the scale matters for the covariance.

- [`gold_standard`][]: two-image maximum likelihood (Hartley–Zisserman Alg. 4.3), minimising
  `Σ_α (ξ_α − ξ̂_α)ᵀ Σ_α⁻¹ (ξ_α − ξ̂_α)` over `H` and the corrected points `x̂_α` (with
  `x̂'_α = π(H x̂_α)`), by optimistix's Levenberg–Marquardt (`AbstractGaussNewton` with the
  classical trust region) whose damped normal equations are solved by eliminating the 2×2
  per-point blocks (Schur complement): O(n) per step.
- [`sampson_fit`][]: minimiser of the Sampson cost `Σ_α e_αᵀ (J_α Σ_α J_αᵀ)⁻¹ e_α` by the same
  Levenberg–Marquardt (9 unknowns).
- [`fns`][]: the fundamental numerical scheme of Chojnacki, Brooks, van den Hengel & Gawley
  (IEEE TPAMI 22(11), 2000): the fixed point `X_θ θ = 0` of the Sampson cost's variational
  equation, iterated as `θ ← ` the eigenvector of `X_θ` of the eigenvalue closest to 0.
- [`hyper_renormalization`][] (Kanatani, Al-Sharadqah, Chernov & Sugaya, ECCV 2012 / IPSJ TCVA
  2014; the homography form with several constraint rows): `M θ = λ N θ` with the weights
  `W_α` updated from θ until they agree, and [`hyper_least_squares`][], its first step
  (`W_α = I`, non-iterative apart from the generalised eigenproblem).

Sampson, FNS and the two hyper methods run in Hartley-normalised coordinates (`T`, `T'` of the
kept points, noise blocks scaled accordingly) and map back by `T'⁻¹ H̃ T`; the Gold Standard
too (its cost is the same in any coordinates). Sampson, FNS and Gold Standard give the same
answer for any normalisation; the hyper methods depend on it at second order (Kanatani uses
`f0` scaling instead).

**First-order covariance.** [`FIT_METHODS`][] gives each estimator with its noise Jacobian
`Xi` (9, 4n), `C_h = Xi Π Xiᵀ`. These are *Gauss–Newton* Jacobians at the estimate:
for the Gold Standard `Δh = −S⁻¹ Σ_α (J_h,α − J_x,α V_α⁻¹ W_αᵀ)ᵀ L_α⁻¹ Δξ_α` (S the Schur
complement of the Gauss–Newton matrix over the corrected points, `L_α L_αᵀ = Σ_α`); for the
others the zero-residual form `Ξ_α = −M⁺ A_αᵀ W_α J_α` (hyper-LS: `W_α = I`). At noise-free
data both equal the exact derivative (`jax.jacfwd` of the estimator) and the first-order
covariance of the ML-type estimators equals the KCR bound; at noisy data they differ from
the exact implicit derivative by O(residual) (measured in experiment `optimality`).

**Status** (`return_info=True`, [`OptimalInfo`][]): `OK`, `NONFINITE_INPUT`, `DEGENERATE`
(the initial DLT's null direction is not determined, e.g. fewer than 4 kept points or all
collinear), `MAX_STEPS` (the bound `max_steps` was hit) or `NONFINITE_RESULT`; the estimate is
NaN unless the status is `OK`. The optimistix solvers run with their `throw=False`, so this
also holds under `vmap`; the estimators' own `throw=` says whether a non-OK status raises
([`hetero_h.status`][]).
"""

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from . import _validation as val
from . import kcr as K
from ._linalg import cholesky, eye, inv2, lower_solve, spd_solve
from ._noise_jacobian import noise_cov_blocks
from ._nullspace import _svd, masked_design_matrix, null_vector, null_vector_and_singular_values
from .geometry import homogeneous
from .status import Status

_HI = jax.lax.Precision.HIGHEST

__all__ = [
    "FIT_METHODS",
    "OptimalInfo",
    "fns",
    "gold_standard",
    "hyper_least_squares",
    "hyper_renormalization",
    "sampson_fit",
]


class OptimalInfo(eqx.Module):
    """Diagnostics of one optimal-estimator solve (a PyTree; under `vmap` fields gain a batch axis).

    - `status`: a [`Status`][hetero_h.Status] code (module docstring).
    - `steps`: iterations taken (Levenberg–Marquardt steps, or fixed-point iterations).
    - `cost`: the final cost in the noise model given (unit noise when none): the ML cost
      `Σ ‖L_α⁻¹(ξ_α − ξ̂_α)‖²` for the Gold Standard, the Sampson cost for the others.
    - `dof`: `2N − 8` for N kept points; `sqrt(cost / dof)` estimates the noise scale
      relative to the `Π` given (SPEC §4: `σ̂² = RSS / (2N − 8)`), property `sigma_hat`.
    """

    status: Int[Array, ""]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    dof: Float[Array, ""]

    @property
    def converged(self):
        return self.status == Status.OK

    @property
    def sigma_hat(self):
        return jnp.sqrt(self.cost / self.dof)


# --------------------------------------------------------------------------------------------
# Levenberg–Marquardt with the per-point blocks eliminated (optimistix descent)

_BIG = 1e30


def _structured_blocks(mv, y):
    """Per-point Jacobian blocks of a residual `(R (n, q), g (1,))` whose point `α` rows depend
    on `h` and on its own `X_α` only: `J_h` (n, q, 9), `J_x` (n, q, 2) or None, gauge row (9,).
    Eleven (or nine) Jacobian-vector products; the `X` tangents seed every point at once."""
    h, X = (y, None) if not isinstance(y, tuple) else y
    dt = h.dtype

    def tan_h(e):
        return e if X is None else (e, jnp.zeros_like(X))

    Rh, Gh = jax.vmap(lambda e: mv(tan_h(e)))(eye(9, dtype=dt))
    Jh = jnp.moveaxis(Rh, 0, -1)
    Jx = None
    if X is not None:
        cols = [mv((jnp.zeros(9, dt), jnp.zeros_like(X).at[:, c].set(1.0)))[0] for c in range(2)]
        Jx = jnp.stack(cols, -1)
    return Jh, Jx, Gh[:, 0]


def _schur_parts(Jh, Jx, gh, lam):
    """`(S, Vinv, Wm)`: Schur complement S (9, 9) of the (damped) Gauss–Newton matrix over the
    per-point unknowns, the inverse per-point blocks V_α⁻¹ (n, 2, 2), and W_α = J_hᵀ J_x (n, 9, 2)."""
    U = jnp.einsum("pqi,pqj->ij", Jh, Jh, precision=_HI) + jnp.outer(gh, gh) + lam * eye(9, dtype=Jh.dtype)
    if Jx is None:
        return U, None, None
    V = jnp.einsum("pqa,pqb->pab", Jx, Jx, precision=_HI) + lam * eye(2, dtype=Jh.dtype)
    Vinv = inv2(V)
    Wm = jnp.einsum("pqi,pqa->pia", Jh, Jx, precision=_HI)
    S = U - jnp.einsum("pia,pab,pjb->ij", Wm, Vinv, Wm, precision=_HI)
    return 0.5 * (S + S.T), Vinv, Wm


class _BlockState(eqx.Module):
    Jh: Array
    Jx: Array | None
    gh: Array
    r: Array
    g: Array


class _SchurDampedNewtonDescent(optx.AbstractDescent):
    """The damped Newton (Levenberg–Marquardt) step `−(JᵀJ + λI)⁻¹ Jᵀ r`, λ = 1/step size, as
    `optimistix.DampedNewtonDescent` computes it, but solved through the per-point block
    structure (Schur complement over the 2-vectors `X_α`) with written-out Cholesky."""

    def init(self, y, f_info_struct):
        h = y[0] if isinstance(y, tuple) else y
        R = f_info_struct.residual[0]
        n, q = R.shape
        z = jnp.zeros((n, q, 9), h.dtype)
        return _BlockState(z, jnp.zeros((n, q, 2), h.dtype) if isinstance(y, tuple) else None,
                           jnp.zeros(9, h.dtype), jnp.zeros((n, q), h.dtype), jnp.zeros((), h.dtype))

    def query(self, y, f_info, state):
        Jh, Jx, gh = _structured_blocks(f_info.jac.mv, y)
        R, g = f_info.residual
        return _BlockState(Jh, Jx, gh, R, g[0])

    def step(self, step_size, state):
        dt = state.r.dtype
        pred = step_size > jnp.finfo(dt).eps
        lam = jnp.where(pred, 1.0 / jnp.where(pred, step_size, 1.0), _BIG)
        S, Vinv, Wm = _schur_parts(state.Jh, state.Jx, state.gh, lam)
        bh = jnp.einsum("pqi,pq->i", state.Jh, state.r, precision=_HI) + state.gh * state.g
        if state.Jx is None:
            dh = spd_solve(S, bh[:, None])[:, 0]
            return -dh, optx.RESULTS.successful
        bx = jnp.einsum("pqa,pq->pa", state.Jx, state.r, precision=_HI)
        rhs = bh - jnp.einsum("pia,pab,pb->i", Wm, Vinv, bx, precision=_HI)
        dh = spd_solve(S, rhs[:, None])[:, 0]
        dx = jnp.einsum("pab,pb->pa", Vinv, bx - jnp.einsum("pia,i->pa", Wm, dh, precision=_HI), precision=_HI)
        return (-dh, -dx), optx.RESULTS.successful


def _quiet(**kwargs):
    return None


class _BlockLevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg–Marquardt (classical trust region on the damping) with
    [`_SchurDampedNewtonDescent`][]."""

    rtol: float
    atol: float
    norm: Callable
    descent: _SchurDampedNewtonDescent
    search: optx.ClassicalTrustRegion
    verbose: Callable

    def __init__(self, rtol: float, atol: float):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = _SchurDampedNewtonDescent()
        self.search = optx.ClassicalTrustRegion()
        self.verbose = _quiet


# --------------------------------------------------------------------------------------------
# common set-up


class _Problem(eqx.Module):
    """Data of one solve in normalised coordinates (module docstring)."""

    x: Array  # (n, 2) normalised, masked points replaced by the centroid
    xp: Array
    Pi: Array  # (n, 4, 4) normalised noise blocks (unit for masked points)
    w: Array  # (n,) weights in {0, 1}
    status: Array  # input status: OK, NONFINITE_INPUT or DEGENERATE
    h0: Array  # (9,) unit start in normalised coordinates


def _validated(x, xp, H0, mask, sigma, sigmas, point_cov, max_steps, throw=None):
    """Eager layer: shapes, dtypes and (when concrete) values; `(x, xp, H0, w, Pi, max_steps)`.
    With `throw=False` the value checks are skipped (the layer runs traced, as under `jit`): bad
    values become statuses."""
    max_steps = val.max_steps_arg(max_steps)
    if throw is False and val.is_concrete(x, xp, H0, mask, sigma, sigmas, point_cov):
        arrays = jax.tree.map(jnp.asarray, (x, xp, H0, mask, sigma, sigmas, point_cov))
        return jax.jit(_checked_inputs)(*arrays) + (max_steps,)
    return _checked_inputs(x, xp, H0, mask, sigma, sigmas, point_cov) + (max_steps,)


def _checked_inputs(x, xp, H0, mask, sigma, sigmas, point_cov):
    x, xp = val.point_pair(x, xp, mask=mask)
    n = x.shape[0]
    mask = val.mask_arg(mask, n)
    w = K.kept(mask, n, x.dtype)
    Pi = noise_cov_blocks(n, x.dtype, sigma, sigmas, val.masked_blocks(point_cov, mask))
    H0 = None if H0 is None else val.homography("H0", H0)
    return x, xp, H0, w, Pi


def _setup(x, xp, H0, w, Pi):
    n = x.shape[0]
    fr = K.NormalizedData.of(x, xp, w, Pi)
    finite = jnp.all(jnp.isfinite(jnp.where(w[:, None] > 0, jnp.concatenate([x, xp], 1), 0.0)))
    finite &= jnp.all(jnp.isfinite(jnp.where(w[:, None, None] > 0, Pi, 0.0)))
    A = masked_design_matrix(fr.x, fr.xp, 2) * jnp.repeat(w, 2)[:, None]
    v, s = null_vector_and_singular_values(A)
    s = jax.lax.stop_gradient(s)
    tol = 30.0 * jnp.sqrt(2.0 * n) * jnp.finfo(x.dtype).eps
    degenerate = ~(s[7] > tol * s[0]) | (jnp.sum(w) < 4)
    status = jnp.where(~finite, Status.NONFINITE_INPUT, jnp.where(degenerate, Status.DEGENERATE, Status.OK))
    h0 = v if H0 is None else fr.to_normalized(H0)
    return fr, _Problem(fr.x, fr.xp, fr.Pi, w, status.astype(jnp.int32), h0)


def _solver_status(result, value_ok):
    return jnp.where(value_ok, val.solver_status(result), Status.NONFINITE_RESULT).astype(jnp.int32)


def _finish(H, Xi, info, return_info, name, throw=None):
    """NaN unless OK; the raising of `throw` (`hetero_h.status`): eagerly `ValueError` for
    DEGENERATE, `RuntimeWarning` (`RuntimeError` with `throw=True`) for MAX_STEPS and
    NONFINITE_RESULT; traced with `throw=True`, `equinox.error_if`.
    `Xi` given: return `(H, Xi, info)` (the `FIT_METHODS` form)."""
    if val.is_concrete(info.status) and throw is not False:
        st = int(info.status)
        if st == Status.DEGENERATE:
            raise ValueError("x, xp: degenerate configuration, the homography is not determined "
                             "(fewer than 4 kept points, or collinear points?)")
        if st == Status.NONFINITE_INPUT and throw:
            raise ValueError("x, xp: a kept point (or noise block) is NaN or Inf")
        _solver_report(info, name, throw, stacklevel=4)  # the caller of the public estimator
    ok = info.status == Status.OK
    H = val.error_if_not_ok(jnp.where(ok, H, jnp.nan), info.status, throw, name)
    if Xi is not None:
        return H, jnp.where(ok, Xi, jnp.nan), info
    return (H, info) if return_info else H


def _solver_report(info, name, throw, stacklevel):
    """Eager `MAX_STEPS` / `NONFINITE_RESULT` of a concrete `info`: `RuntimeWarning` (its frame
    `stacklevel` up), `RuntimeError` with `throw=True` (`_validation.solver_failure`)."""
    st = int(info.status)
    what = ("max_steps reached ({} steps) before convergence; the estimate is NaN (raise max_steps)"
            if st == Status.MAX_STEPS else "an iterate became non-finite ({} steps); the estimate is NaN")
    val.solver_failure(st, throw, f"{name}: " + what.format(int(info.steps)), stacklevel=stacklevel)


def _info(status_in, result, steps, h, cost, w):
    st = jnp.where(status_in != Status.OK, status_in, _solver_status(result, jnp.all(jnp.isfinite(h))))
    return OptimalInfo(st.astype(jnp.int32), jnp.asarray(steps, jnp.int32), cost, 2.0 * jnp.sum(w) - 8.0)


def _chol_factor_inverse(Pi):
    """`L_α⁻¹` (n, 4, 4) with `L_α L_αᵀ = Σ_α`."""
    L = cholesky(Pi)
    return lower_solve(L, jnp.broadcast_to(eye(Pi.shape[-1], dtype=Pi.dtype), Pi.shape))


def _sampson_cost(h, p: _Problem):
    A, J = K.blocks(h, p.x, p.xp)
    e = jnp.einsum("pqi,i->pq", A, h, precision=_HI)
    W = K.weights(J, p.Pi, p.w)
    return jnp.einsum("pa,pab,pb->", e, W, e, precision=_HI)


def _algebraic_xi(h, p: _Problem, unweighted: bool = False):
    A, J = K.blocks(h, p.x, p.xp)
    W = p.w[:, None, None] * eye(2, dtype=h.dtype) if unweighted else K.weights(J, p.Pi, p.w)
    return K.first_order_xi(h, A, J, W)


# --------------------------------------------------------------------------------------------
# Gold Standard


def _gs_residual(y, p: tuple):
    h, X = y
    xt, xpt, Linv, w = p
    Y = jnp.matmul(homogeneous(X), h.reshape(3, 3).T, precision=_HI)
    d = jnp.concatenate([xt - X, xpt - Y[:, :2] / Y[:, 2:]], axis=1)
    r = jnp.einsum("pij,pj->pi", Linv, d, precision=_HI)
    r_masked = jnp.concatenate([X - xt, jnp.zeros_like(X)], axis=1)  # pins X_α, no effect on h
    R = jnp.where(w[:, None] > 0, r, r_masked)
    return R, (h @ h - 1.0)[None]


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "with_xi"))
def _gold_standard(x, xp, H0, w, Pi, max_steps, rtol, atol, with_xi=False):
    fr, p = _setup(x, xp, H0, w, Pi)
    Linv = _chol_factor_inverse(p.Pi)
    args = (p.x, p.xp, Linv, p.w)
    sol = optx.least_squares(_gs_residual, _BlockLevenbergMarquardt(rtol, atol), (p.h0, p.x), args,
                             max_steps=max_steps, throw=False)
    h, X = sol.value
    R, _ = _gs_residual(sol.value, args)
    info = _info(p.status, sol.result, sol.stats["num_steps"], h, jnp.sum(R**2 * p.w[:, None]), p.w)
    H = fr.pixel_H(h)
    if not with_xi:
        return H, None, info
    # the Gauss–Newton (Schur-complement) noise Jacobian at the solution
    _, lin = jax.linearize(lambda y: _gs_residual(y, args), sol.value)
    Jh, Jx, gh = _structured_blocks(lin, sol.value)
    S, Vinv, Wm = _schur_parts(Jh, Jx, gh, 0.0)
    Jeff = Jh - jnp.einsum("pqa,pab,pib->pqi", Jx, Vinv, Wm, precision=_HI)  # (n, 4, 9)
    B = jnp.einsum("pqi,pqj->pij", Jeff, Linv, precision=_HI)  # (n, 9, 4)
    Xt = -spd_solve(S, jnp.moveaxis(B, 0, 1).reshape(9, -1)).reshape(9, -1, 4)
    Xi = K.to_pixel_xi(fr, h, jnp.moveaxis(Xt, 1, 0))
    return H, Xi, info


def gold_standard(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    H0: Float[Array, "3 3"] | None = None,
    sigma=None,
    sigmas=None,
    point_cov=None,
    mask: Bool[Array, " n"] | None = None,
    max_steps: int = 100,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    return_info: bool = False,
    throw: bool | None = None,
):
    """Two-image maximum-likelihood ("Gold Standard") homography (Hartley–Zisserman Alg. 4.3).

    Minimises `Σ_α (ξ_α − ξ̂_α)ᵀ Σ_α⁻¹ (ξ_α − ξ̂_α)` over `H` and the corrected points,
    `ξ̂_α = (x̂_α, π(H x̂_α))`, by Levenberg–Marquardt (optimistix) with the 2×2 per-point
    blocks eliminated (Schur complement); a gauge residual `‖h̃‖² − 1` fixes the scale.

    **Arguments:**
    - `x`, `xp`: (n, 2) pixels, n ≥ 4.
    - `H0`: (3, 3) start, any scale and sign; default the normalised DLT of the kept points.
    - `sigma` / `sigmas` / `point_cov`: the noise model (module docstring); `point_cov` blocks
      must be positive definite (Σ_α⁻¹ is used).
    - `mask`: (n,) bool, the points to use.
    - `max_steps`, `rtol`, `atol`: the solver's bound and (Cauchy) tolerances.
    - `return_info`: also return an [`OptimalInfo`][].
    - `throw`: what a status other than OK does ([`hetero_h.status`][]): `None` (default) an
      eager call raises a `ValueError` for bad or degenerate input and warns (`RuntimeWarning`)
      for MAX_STEPS / NONFINITE_RESULT, a traced one returns NaN; `True` raises for every non-OK
      status, also under `jit`/`vmap` (`equinox.error_if`); `False` never raises for a value
      (eagerly too: NaN and the status).

    **Returns:** `H` (3, 3), the SPEC §1 representative; NaN when the status is not OK.
    """
    throw = val.throw_arg(throw)
    x, xp, H0, w, Pi, max_steps = _validated(x, xp, H0, mask, sigma, sigmas, point_cov, max_steps, throw)
    H, _, info = _gold_standard(x, xp, H0, w, Pi, max_steps, rtol, atol)
    return _finish(H, None, info, return_info, "gold_standard", throw)


# --------------------------------------------------------------------------------------------
# Sampson (Levenberg–Marquardt) and FNS (fixed point)


def _sampson_residual(h, p: _Problem):
    A, J = K.blocks(h, p.x, p.xp)
    e = jnp.einsum("pqi,i->pq", A, h, precision=_HI)
    C = jnp.einsum("pai,pij,pbj->pab", J, p.Pi, J, precision=_HI)
    C = jnp.where(p.w[:, None, None] > 0, C, eye(2, dtype=h.dtype))
    r = lower_solve(cholesky(C), e[:, :, None])[:, :, 0] * p.w[:, None]
    return r, (h @ h - 1.0)[None]


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "with_xi"))
def _sampson(x, xp, H0, w, Pi, max_steps, rtol, atol, with_xi=False):
    fr, p = _setup(x, xp, H0, w, Pi)
    sol = optx.least_squares(_sampson_residual, _BlockLevenbergMarquardt(rtol, atol), p.h0, p,
                             max_steps=max_steps, throw=False)
    h = sol.value
    info = _info(p.status, sol.result, sol.stats["num_steps"], h, _sampson_cost(h, p), p.w)
    Xi = K.to_pixel_xi(fr, h, _algebraic_xi(h, p)) if with_xi else None
    return fr.pixel_H(h), Xi, info


def _point_row_derivatives(p: _Problem):
    """`T` (n, 2, 9, 4): `∂A_α,k/∂ξ_α` of the two design rows (data only; A is bilinear)."""

    def rows(xi):
        return masked_design_matrix(xi[None, :2], xi[None, 2:], 2)

    xi = jnp.concatenate([p.x, p.xp], axis=1)
    return jax.vmap(jax.jacfwd(rows))(xi)


def _fns_map(h, args):
    p, T = args
    A, J = K.blocks(h, p.x, p.xp)
    W = K.weights(J, p.Pi, p.w)
    eta = jnp.einsum("pab,pbi,i->pa", W, A, h, precision=_HI)
    M = K.moment_matrix(A, W)
    Te = jnp.einsum("pk,pkij->pij", eta, T, precision=_HI)
    L = jnp.einsum("pia,pab,pjb->ij", Te, p.Pi, Te, precision=_HI)
    X = M - 0.5 * (L + L.T)
    v = null_vector(X)
    return jnp.where(v @ h < 0, -v, v)


def _fixed_point(fn, h0, args, max_steps, rtol, atol):
    return optx.fixed_point(fn, optx.FixedPointIteration(rtol=rtol, atol=atol, norm=optx.max_norm), h0, args,
                            max_steps=max_steps, throw=False)


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "with_xi"))
def _fns(x, xp, H0, w, Pi, max_steps, rtol, atol, with_xi=False):
    fr, p = _setup(x, xp, H0, w, Pi)
    sol = _fixed_point(_fns_map, p.h0, (p, _point_row_derivatives(p)), max_steps, rtol, atol)
    h = sol.value
    info = _info(p.status, sol.result, sol.stats["num_steps"], h, _sampson_cost(h, p), p.w)
    Xi = K.to_pixel_xi(fr, h, _algebraic_xi(h, p)) if with_xi else None
    return fr.pixel_H(h), Xi, info


_DOC_ARGS = """
    **Arguments:** `x`, `xp` (n, 2) pixels, n ≥ 4; `H0` (3, 3) start, any scale and sign
    (default the normalised DLT of the kept points); `sigma` / `sigmas` / `point_cov` the noise
    model; `mask` (n,) bool; `max_steps`, `rtol`, `atol` the iteration bound and tolerances;
    `return_info` also return an [`OptimalInfo`][]; `throw` what a status other than OK does
    ([`hetero_h.status`][]: `None` eager raise or warn, `True` raise also under `jit`, `False`
    never raise).

    **Returns:** `H` (3, 3), the SPEC §1 representative; NaN when the status is not OK.
    """


def sampson_fit(x, xp, *, H0=None, sigma=None, sigmas=None, point_cov=None, mask=None,
                max_steps: int = 100, rtol: float = 1e-10, atol: float = 1e-10, return_info: bool = False,
                throw: bool | None = None):
    throw = val.throw_arg(throw)
    x, xp, H0, w, Pi, max_steps = _validated(x, xp, H0, mask, sigma, sigmas, point_cov, max_steps, throw)
    H, _, info = _sampson(x, xp, H0, w, Pi, max_steps, rtol, atol)
    return _finish(H, None, info, return_info, "sampson_fit", throw)


def fns(x, xp, *, H0=None, sigma=None, sigmas=None, point_cov=None, mask=None,
        max_steps: int = 200, rtol: float = 1e-12, atol: float = 1e-12, return_info: bool = False,
        throw: bool | None = None):
    throw = val.throw_arg(throw)
    x, xp, H0, w, Pi, max_steps = _validated(x, xp, H0, mask, sigma, sigmas, point_cov, max_steps, throw)
    H, _, info = _fns(x, xp, H0, w, Pi, max_steps, rtol, atol)
    return _finish(H, None, info, return_info, "fns", throw)


sampson_fit.__doc__ = ("Minimiser of the Sampson cost `Σ_α e_αᵀ (J_α Σ_α J_αᵀ)⁻¹ e_α` (SPEC §4) by "
                       "Levenberg–Marquardt (optimistix) on the whitened residuals, with a gauge "
                       "residual `‖h̃‖² − 1`.\n" + _DOC_ARGS)
fns.__doc__ = ("The fundamental numerical scheme (Chojnacki et al. 2000): the Sampson cost's gradient is "
               "`2 X_θ θ` with `X_θ = Σ_α A_αᵀ W_α A_α − Σ_α T_η,α Σ_α T_η,αᵀ`, `η_α = W_α A_α θ`, "
               "`T_η,α = Σ_k η_αk ∂A_αk/∂ξ_α` (9, 4); iterate `θ ←` the eigenvector of `X_θ` of the "
               "eigenvalue closest to zero (its smallest singular vector, sign kept) until it is a fixed "
               "point (optimistix `FixedPointIteration`). Same minimiser as [`sampson_fit`][].\n" + _DOC_ARGS)


# --------------------------------------------------------------------------------------------
# hyper-renormalisation and hyper least squares


def _second_order_rows(p: _Problem):
    """`e` (n, 2, 9): `E[Δ₂ A_α,k] = ½ Σ_ij ∂²A_αk/∂ξ_i∂ξ_j Σ_α,ij` (non-zero only with noise
    correlated between the two views; Kanatani's `e` terms)."""

    def rows(xi):
        return masked_design_matrix(xi[None, :2], xi[None, 2:], 2)

    xi = jnp.concatenate([p.x, p.xp], axis=1)
    Hs = jax.vmap(jax.hessian(rows))(xi)  # (n, 2, 9, 4, 4)
    return 0.5 * jnp.einsum("pkiab,pab->pki", Hs, p.Pi, precision=_HI)


def _hyper_matrices(W, p: _Problem, T, E):
    """`(M, N)` of hyper-renormalisation for weights `W` (n, 2, 2) (Kanatani et al. 2014)."""
    A = masked_design_matrix(p.x, p.xp, 2).reshape(-1, 2, 9)
    nk = jnp.sum(p.w)
    M = K.moment_matrix(A, W) / nk
    _, s, V = _svd(M)
    Mm = (V[:, :8] / s[:8]) @ V[:, :8].T  # M⁻₈
    V0 = jnp.einsum("pkia,pab,pljb->pklij", T, p.Pi, T, precision=_HI)  # (n, 2, 2, 9, 9)
    AE = jnp.einsum("pki,plj->pklij", A, E, precision=_HI)
    N1 = jnp.einsum("pkl,pklij->ij", W, V0 + AE + jnp.swapaxes(AE, -1, -2), precision=_HI) / nk
    P = jnp.einsum("pki,ij,plj->pkl", A, Mm, A, precision=_HI)
    WPW = jnp.einsum("pab,pbc,pcd->pad", W, P, W, precision=_HI)
    a = jnp.einsum("pkl,pli->pki", W, A, precision=_HI)
    t1 = jnp.einsum("pln,plnij->ij", WPW, V0, precision=_HI)
    t2 = jnp.einsum("pkmij,jz,pkz,pmy->iy", V0, Mm, a, a, precision=_HI)  # Σ_km V0^{km} M⁻ a_k a_mᵀ
    N2 = (t1 + t2 + t2.T) / nk**2
    N = N1 - N2
    return M, 0.5 * (N + N.T)


def _gen_eig_map(h, M, N):
    """One step towards `M θ = λ N θ` of smallest |λ|: `θ ←` null vector of `M − λ(θ) N`,
    `λ(θ) = θᵀMθ / θᵀNθ` (a fixed point solves the generalised eigenproblem)."""
    lam = (h @ M @ h) / (h @ N @ h)
    v = null_vector(M - lam * N)
    return jnp.where(v @ h < 0, -v, v)


def _hyper_ls_map(h, args):
    M, N = args
    return _gen_eig_map(h, M, N)


def _hyper_renorm_map(h, args):
    p, T, E = args
    _, J = K.blocks(h, p.x, p.xp)
    M, N = _hyper_matrices(K.weights(J, p.Pi, p.w), p, T, E)
    return _gen_eig_map(h, M, N)


def _hyper_ls_solve(p, T, E, max_steps, rtol, atol):
    W = p.w[:, None, None] * eye(2, dtype=p.x.dtype)
    M, N = _hyper_matrices(W, p, T, E)
    return _fixed_point(_hyper_ls_map, p.h0, (M, N), max_steps, rtol, atol)


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "with_xi"))
def _hyper_ls(x, xp, H0, w, Pi, max_steps, rtol, atol, with_xi=False):
    del H0  # no start: non-iterative apart from the generalised eigenproblem
    fr, p = _setup(x, xp, None, w, Pi)
    sol = _hyper_ls_solve(p, _point_row_derivatives(p), _second_order_rows(p), max_steps, rtol, atol)
    h = sol.value
    info = _info(p.status, sol.result, sol.stats["num_steps"], h, _sampson_cost(h, p), p.w)
    Xi = K.to_pixel_xi(fr, h, _algebraic_xi(h, p, unweighted=True)) if with_xi else None
    return fr.pixel_H(h), Xi, info


@functools.partial(jax.jit, static_argnames=("max_steps", "rtol", "atol", "with_xi"))
def _hyper_renorm(x, xp, H0, w, Pi, max_steps, rtol, atol, with_xi=False):
    fr, p = _setup(x, xp, H0, w, Pi)
    T, E = _point_row_derivatives(p), _second_order_rows(p)
    if H0 is None:  # start from hyper least squares (Kanatani's first iteration)
        h0 = _hyper_ls_solve(p, T, E, max_steps, rtol, atol).value
        p = eqx.tree_at(lambda q: q.h0, p, jnp.where(jnp.all(jnp.isfinite(h0)), h0, p.h0))
    sol = _fixed_point(_hyper_renorm_map, p.h0, (p, T, E), max_steps, rtol, atol)
    h = sol.value
    info = _info(p.status, sol.result, sol.stats["num_steps"], h, _sampson_cost(h, p), p.w)
    Xi = K.to_pixel_xi(fr, h, _algebraic_xi(h, p)) if with_xi else None
    return fr.pixel_H(h), Xi, info


def hyper_renormalization(x, xp, *, H0=None, sigma=None, sigmas=None, point_cov=None, mask=None,
                          max_steps: int = 100, rtol: float = 1e-12, atol: float = 1e-12,
                          return_info: bool = False, throw: bool | None = None):
    throw = val.throw_arg(throw)
    x, xp, H0, w, Pi, max_steps = _validated(x, xp, H0, mask, sigma, sigmas, point_cov, max_steps, throw)
    H, _, info = _hyper_renorm(x, xp, H0, w, Pi, max_steps, rtol, atol)
    return _finish(H, None, info, return_info, "hyper_renormalization", throw)


def hyper_least_squares(x, xp, *, sigma=None, sigmas=None, point_cov=None, mask=None,
                        max_steps: int = 100, rtol: float = 1e-12, atol: float = 1e-12,
                        return_info: bool = False, throw: bool | None = None):
    throw = val.throw_arg(throw)
    x, xp, _, w, Pi, max_steps = _validated(x, xp, None, mask, sigma, sigmas, point_cov, max_steps, throw)
    H, _, info = _hyper_ls(x, xp, None, w, Pi, max_steps, rtol, atol)
    return _finish(H, None, info, return_info, "hyper_least_squares", throw)


hyper_renormalization.__doc__ = (
    "Hyper-renormalisation (Kanatani, Al-Sharadqah, Chernov & Sugaya 2012/2014), homography "
    "form with two constraint rows per match: solve `M θ = λ N θ` for the λ of smallest |λ| with "
    "`M = (1/N) Σ_α Σ_kl W_α^{kl} ξ_α^k ξ_α^{lᵀ}` and the hyper matrix `N = (1/N) Σ_α Σ_kl "
    "W^{kl}(V0^{kl} + 2S[ξ^k e^{lᵀ}]) − (1/N²) Σ_α Σ_klmn W^{kl}W^{mn}[(ξ^k, M⁻₈ ξ^m) V0^{ln} + "
    "2S[V0^{km} M⁻₈ ξ^l ξ^{nᵀ}]]`, `V0^{kl} = ∂ξ^k/∂ξ Σ_α (∂ξ^l/∂ξ)ᵀ`, updating "
    "`W_α = (J_α Σ_α J_αᵀ)⁻¹` from θ until θ is a fixed point (started from "
    "[`hyper_least_squares`][]). The generalised eigenproblem is solved by the fixed point "
    "`θ ← null(M − λ(θ) N)`, `λ(θ) = θᵀMθ/θᵀNθ`. Hartley-normalised coordinates.\n" + _DOC_ARGS)
hyper_least_squares.__doc__ = (
    "Hyper least squares (Kanatani's HyperLS): the first step of [`hyper_renormalization`][] with "
    "`W_α = I`; non-iterative except for the generalised eigenproblem `M θ = λ N θ` (solved as "
    "there, `info.steps` its iterations). Its first-order covariance is the unweighted "
    "(normalised-DLT) one; the hyper term removes the second-order bias.\n" + _DOC_ARGS.replace(
        "`H0` (3, 3) start, any scale and sign\n    (default the normalised DLT of the kept points); ", ""))


# --------------------------------------------------------------------------------------------
# hh.fit integration


def _fit_entry(impl, defaults):
    def fn(x, xp, *, mask=None, sigma=None, sigmas=None, point_cov=None, rows=2, throw=None, **options):
        val.rows_arg(rows)  # hh.fit passes the DLT's row count; these estimators do not depend on it
        opts = dict(defaults, **options)
        H0, max_steps, rtol, atol = (opts.pop(k, None) for k in ("H0", "max_steps", "rtol", "atol"))
        if opts:
            raise TypeError(f"unknown options {sorted(opts)}")
        throw = val.throw_arg(throw)
        x, xp, H0, w, Pi, max_steps = _validated(x, xp, H0, mask, sigma, sigmas, point_cov, max_steps, throw)
        H, Xi, info = impl(x, xp, H0, w, Pi, max_steps, float(rtol), float(atol), with_xi=True)
        return _finish(H, Xi, info, True, impl.__name__.lstrip("_"), throw)

    def report(info, throw, stacklevel):
        """What `fn` says eagerly of a solver failure in `info` (`hh.fit` reads it from its
        compiled result: `fit._fit_report`)."""
        _solver_report(info, impl.__name__.lstrip("_"), throw, stacklevel + 1)

    fn.report = report
    fn.__doc__ = (f"`(H, Xi, info)` of `{impl.__name__.lstrip('_')}`: `Xi` (9, 4n) its Gauss–Newton "
                  "noise Jacobian at the estimate in the representative's parameterisation (module "
                  "docstring), masked columns zero; `info` an [`OptimalInfo`][].")
    return fn


#: `hh.fit` methods: name -> `fn(x, xp, *, mask, sigma, sigmas, point_cov, **options) -> (H, Xi, info)`.
#: `Xi` is the Gauss–Newton noise Jacobian at the estimate (the Schur-complement one for the Gold
#: Standard, `−M⁺AᵀWJ` for the others): the exact derivative at noise-free data, the first-order
#: covariance `Xi Π Xiᵀ` (equal to the KCR bound for every method but hyper least squares there).
FIT_METHODS = {
    "gold_standard": _fit_entry(_gold_standard, dict(max_steps=100, rtol=1e-10, atol=1e-10)),
    "sampson": _fit_entry(_sampson, dict(max_steps=100, rtol=1e-10, atol=1e-10)),
    "fns": _fit_entry(_fns, dict(max_steps=200, rtol=1e-12, atol=1e-12)),
    "hyper_renormalization": _fit_entry(_hyper_renorm, dict(max_steps=100, rtol=1e-12, atol=1e-12)),
    "hyper_least_squares": _fit_entry(_hyper_ls, dict(max_steps=100, rtol=1e-12, atol=1e-12)),
}
