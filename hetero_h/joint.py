"""Joint estimation of the homographies of several planes between the same two views.

The homographies of `m` planes seen by two cameras are `H_i = K'(R − t v_iᵀ)K⁻¹` (eq. 2), i.e.
in any pair of image frames

$$H_i \\simeq A + b\\, w_i^\\top, \\qquad b = K' t \\ (\\text{up to scale}),$$

with one `A` (3×3) and one `b` (3,) shared by all planes and one `w_i` (3,) per plane (§2: the
homography matrix has rank 4). Using this *consistency* makes every homography more accurate
(SPEC §5). This module estimates the `H_i` jointly:

- [`constrained_dlt`][]: the DLT restricted to a subspace, `h = U β` (§4.2);
- [`joint_homographies`][]: all routes of the report and of SPEC §5 behind one function.

**Parameterisation and gauge.** `(A, b, w_1 … w_m)` has 3m + 12 numbers but 3m + 7 degrees of
freedom: `b → μ b, w_i → w_i / μ` (1), `A → A + b cᵀ, w_i → w_i − c` (3) and, since each `H_i`
is only defined up to scale, `A → λA, w_i → λ w_i` (1). The gauge is fixed in the parameters
used by the solvers: around a reference `(b₀, A₀)` with `‖b₀‖ = 1`, `b₀ᵀA₀ = 0`, `‖A₀‖_F = 1`,

$$b(\\delta_b) = \\frac{b_0 + N_b\\delta_b}{\\lVert b_0 + N_b\\delta_b\\rVert},\\qquad
  A(\\delta_A) = (I - b b^\\top)\\, N_b (Y_0 + N_Y \\delta_A),$$

`δ_b` (2) in the tangent plane of `b₀`, `δ_A` (5) orthogonal to `A₀` within `{A: b₀ᵀA = 0}`;
`w_i` (3 each) are free. So every Jacobian below has full column rank 3m + 7 and the normal
equations and the implicit derivative are regular. All joint fits work in *jointly*
normalised coordinates (§4.2: one `T` for all view-1 points, one `T'` for all view-2 points) and
return pixel-frame representatives (SPEC §1).

**The weighted fit ("weighted", SPEC §5).** The per-plane 2-row normalised DLT estimates
`h_i` and their first-order covariances `C_i = Ξ_i Π_i Ξ_iᵀ` (eq. 23, [`hetero_h.covariance`][])
are mapped into the joint frame (`h̃_i = rep(T' H_i T⁻¹)`, `C̃_i = J_i C_i J_iᵀ` with the 9×9
Jacobian `J_i` of that map) and

$$\\min_\\theta \\sum_i (\\tilde h_i - g_i(\\theta))^\\top \\tilde C_i^+ (\\tilde h_i - g_i(\\theta)),
  \\qquad g_i = \\mathrm{unit}(A + b w_i^\\top),$$

is solved with whitened residuals (`W_i` (9×9, rank 8) with `W_iᵀ W_i = C̃_i⁺`, from a
Cholesky factorisation, `_joint_frame._whitening`; `C̃_i` has rank 8 and `W_i h̃_i = 0`). Each model is taken in the tangent
plane of its estimate, `g_i = (μ_i A + b ω_iᵀ)` with `h̃_iᵀ g_i = 1` (the same as the unit
`g_i` to first order; the cost changes by a relative O(σ²)), so the residual `W_i (h̃_i − g_i)`
is linear in `(μ_i, ω_i)` under one linear constraint and the 4 unknowns of each
plane are eliminated in closed form (variable projection with the exact derivative,
`_joint_weighted._plane_fit`). The least-squares problem (Gauss–Newton, Levenberg–Marquardt
when Gauss–Newton fails; the iterates of optimistix's solvers, in one loop of our own,
`_joint_weighted._damped_gauss_newton`) has only the 7 gauge-fixed
unknowns of `(A, b)`: 9m residuals (8m independent), 7 unknowns, started at the best direction `b` of a
hemisphere grid; further starts only when the cost is implausible as a χ² value. The cost of
everything (fit and per-plane covariance blocks) is linear in `m`; no pair matrix and no
(9m, 9m) array is formed unless `return_cov="full"`.

**Maximum likelihood ("ml").** Consistent bundle adjustment: the unknowns are `(A, b, w_i)`
and a corrected point `x̂` per match, the cost `Σ ‖x − x̂‖² + ‖x' − π(H_i x̂)‖²` in pixels
(whitened by the point covariances when given). The corrected points are eliminated per point
(2 unknowns, closed-form 2×2 Gauss–Newton steps, the last one differentiable): the Schur
complement of the per-point blocks. Levenberg–Marquardt then runs on the 3m + 7 unknowns.

**Covariances** (`return_cov`). First order, in the representative's parameterisation of each
pixel-frame `H_i`. For "ml" the Schur complement `(J_redᵀ J_red)⁻¹` of the whitened problem
mapped through `∂vec(H_i)/∂θ`; for "weighted" the Gauss–Newton implicit derivative of the fit
(the `w_i` block eliminated, see `_joint_weighted._weighted_cov`), which equals `jax.jacfwd` through the
solution at noise-free data. Absolute units: the noise level given (`sigma`, `sigmas`,
`point_cov`) or, when none is given, `σ̂²` of eq. 40 pooled over the independent per-plane fits,
`σ̂² = Σ_i ‖ς_i‖² / Σ_i ‖Q_i‖_F²` (2N − 8m degrees of freedom for N matches in all).

**Code layout.** This module holds the public functions, their eager checks and the dispatch to the
routes; the noise model, per-plane estimates, joint frame and gauge are in `_joint_frame`, the
weighted fit in `_joint_weighted` and the ML fit in `_joint_ml` (private modules).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from . import _validation as val
from ._joint_frame import (
    _HI,
    RANK4_ROUTES,
    _joint_frame,
    _noise_factors,
    _prepare,
    _Prepared,
    _to_frame,
    check_distinct_planes,
    check_plane_status,
)
from ._joint_ml import _run_ml
from ._joint_weighted import GN_STEPS as GN_STEPS
from ._joint_weighted import _FitResult, _run_weighted
from ._linalg import block_diag
from ._nullspace import _svd, masked_design_matrix, null_vector_and_singular_values
from .dlt import representative
from .estimators import JOINT_ROUTES
from .metrics import transfer_mse

__all__ = ["JointInfo", "constrained_dlt", "joint_homographies", "joint_normalization", "transfer_mse", "METHODS"]


#: The routes of [`joint_homographies`][] and the fewest planes each needs.
METHODS = JOINT_ROUTES  # the route -> least number of planes table lives in the registry


class JointInfo(eqx.Module):
    """Diagnostics of a joint fit (a PyTree; under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status]: `OK`, `NONFINITE_INPUT`, `DEGENERATE` (a plane's
      DLT failed), `MAX_STEPS` (the solver hit `max_steps`; the last iterate is returned),
      `NONFINITE_RESULT`.
    - `plane_status` (m,): the status of each plane's own normalised DLT.
    - `steps`: solver steps taken, over all starts ("weighted": Gauss–Newton steps plus, where
      Gauss–Newton failed, Levenberg–Marquardt steps; "ml": also its own LM steps; 0 for the
      closed-form routes).
    - `cost`: the final cost in units of the noise factors (whitened sum of squares; for "ml"
      the bundle-adjustment cost, for "weighted" the Mahalanobis cost of SPEC §5; for the
      closed-form routes "independent", "svd", "translation", "wlra", which have no cost of
      their own, the Sampson χ² of the returned homographies against the matches: over the
      kept matches, `Σ_p e_pᵀ (J_p Π_p J_pᵀ)⁻¹ e_p` with `e_p` the 2-row algebraic residual of
      eq. 10, `J_p` its Jacobian in the four coordinates (eq. 18, App. C) and `Π_p` the point
      covariance given: `σ² I`, `diag(σ1², σ1², σ2², σ2²)`, `point_cov`, or `I` (pixels²) when
      none is given).
    - `sigma`: the noise level the covariances are scaled by (given, or pooled σ̂ of eq. 40;
      for `sigmas`/`point_cov` 1, as those are absolute already).
    - `starts`: number of starting points tried ("weighted", "ml": 1, or `n_starts` when the
      cost from the first was implausible as a χ² value; 1 for the other routes).
    - `chi2_per_dof`: `cost / sigma² / dof`, the cost in units of the noise level per degree of
      freedom (every route). About 1 (within `6·sqrt(2/dof)`) when the planes are consistent
      with one camera motion and the noise level and the route is efficient; far above 1 when
      the data reject the route's model (mislabelled or outlying matches, a "plane" that is not
      planar, a `sigma` too small, or a rank-4 route whose subspace does not fit). With no
      noise level given, `sigma` is the pooled σ̂ of eq. 40 of the independent per-plane fits
      (the weighted route's convention), so for "independent" it is ≈ 1 by construction and
      the other routes are measured against the independent fits' residuals. The rank-4
      routes are not efficient, so their value exceeds 1 on consistent data too (SPEC §5
      protocol, σ = 0.1 px given, mean of 30 draws: "translation" 3.4 and "wlra" 6.1 at
      3 planes × 20 points, "svd" 2.4 at 5 planes, against 1.02 for "independent"): a large
      value there says the route does not fit, not necessarily that the data are wrong. The
      status does not change with it: check it on data you do not trust.
    - `dof` (int): the degrees of freedom of `chi2_per_dof`, `5m − 7` for "weighted" (8 per
      plane estimate, less the 3m + 7 parameters of the consistent model) and `2N − p` for the
      other routes (N kept matches in all, 2 constraints each; p the route's free parameters:
      `8m` "independent", `3m + 7` "ml", "translation", "wlra" (the consistent model,
      `H_i ≃ A + b w_iᵀ`), `3m + 20` "svd" (any 4-dimensional subspace of ℝ⁹, 20, and 3 per
      plane)). Not clipped; `chi2_per_dof` divides by `max(dof, 1)`.
    """

    status: Int[Array, ""]
    plane_status: Int[Array, " m"]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    sigma: Float[Array, ""]
    starts: Int[Array, ""]
    chi2_per_dof: Float[Array, ""]
    dof: Int[Array, ""]


# --------------------------------------------------------------------------------------------
# public functions


def constrained_dlt(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], U: Float[Array, "9 k"], *, mask=None,
                    rows: int = 2) -> Float[Array, "3 3"]:
    """The DLT restricted to a subspace (§4.2): minimise `‖A U β‖` over `‖β‖ = 1`, `h = U β`.

    Works in the coordinates given: `U` must describe homographies in the frame of `x`, `xp`
    (for the report's route, jointly normalised coordinates; [`joint_homographies`][] does
    that). `U` is orthonormalised first (its column space is what counts).

    **Arguments:**
    - `x`, `xp`: (n, 2) matches of one plane; `mask`: optional (n,) bool, False rows ignored.
    - `U`: (9, k), 1 ≤ k ≤ 9, full column rank (the subspace of §3, e.g. k = 4).
    - `rows`: DLT rows per match (2 or 3, eq. 10).

    **Returns:** `H` (3, 3), the representative (SPEC §1) of `U β`. With `k = 9` it is the DLT.
    """
    x, xp = val.point_pair(x, xp, min_points=1, general_position=False, mask=mask)
    mask = val.mask_arg(mask, x.shape[0])
    if mask is not None:  # masked rows are ignored: padding (NaN included) never reaches A
        x = jnp.where(mask[:, None], x, jnp.zeros((), x.dtype))
        xp = jnp.where(mask[:, None], xp, jnp.zeros((), xp.dtype))
    U = val.float_array("U", U)
    if U.ndim != 2 or U.shape[0] != 9 or not 1 <= U.shape[1] <= 9:
        raise ValueError(f"U must have shape (9, k) with 1 ≤ k ≤ 9, got {tuple(U.shape)}")
    val.check_finite("U", U)
    Q, s, _ = _svd(U)
    if val.is_concrete(s) and not float(s[-1]) > val.degeneracy_tol(U.dtype) * float(s[0]):
        raise ValueError("U must have full column rank")
    A = masked_design_matrix(x, xp, val.rows_arg(rows))
    if mask is not None:
        A = jnp.where(jnp.repeat(mask, A.shape[0] // x.shape[0])[:, None], A, jnp.zeros((), A.dtype))
    beta, _ = null_vector_and_singular_values(jnp.matmul(A, Q, precision=_HI))
    return representative(jnp.matmul(Q, beta, precision=_HI).reshape(3, 3))


def joint_homographies(
    planes,
    *,
    method: str = "weighted",
    return_cov=False,
    sigma=None,
    sigmas=None,
    point_cov=None,
    return_info: bool = False,
    max_steps: int = 100,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    n_starts: int = 3,
    throw: bool | None = None,
):
    """Homographies of `m` planes between the same two views, estimated jointly (module docstring).

    **Arguments:**
    - `planes`: a sequence of `(x, xp)` pairs, each (n_i, 2) pixels (n_i may differ), or the
      padded form `(x, xp, mask)`: (m, n_max, 2), (m, n_max, 2), (m, n_max) bool (what `jit`/
      `vmap` over scenes need; any mask, also under `jit`).
    - `method`: `"independent"` (per-plane 2-row normalised DLT), `"svd"` (rank-4 projection by
      plain SVD, m ≥ 4), `"translation"` (t from the pair matrix by plain SVD, subspace,
      constrained DLT, m ≥ 3), `"wlra"` (the report's route: t from the weighted rank-3
      approximation of the pair matrix with eq. 43's covariance, m ≥ 3), `"weighted"` (default;
      the η-space fit of SPEC §5, m ≥ 2), `"ml"` (joint maximum likelihood, m ≥ 2; meant for
      m ≲ 10).
    - `return_cov`: `True` for the per-plane first-order covariances (m, 9, 9); `"full"` for the
      whole (9m, 9m) (planes are correlated through `A`, `b`).
    - at most one of `sigma`, `sigmas = (σ1, σ2)`, `point_cov` (per plane (n_i, 4, 4), or padded
      (m, n_max, 4, 4)): the noise model. It weights "weighted" and "ml" (a common `sigma` does
      not change the estimates) and scales the covariances. With none, the covariances are
      scaled by the pooled σ̂² of eq. 40 over the independent per-plane fits (2N − 8m degrees of
      freedom).
    - `return_info`: also return a [`JointInfo`][].
    - `max_steps`, `rtol`, `atol`: the solvers' step bound (per solver run; "weighted" tries
      at most `GN_STEPS` Gauss–Newton steps first) and tolerances (the Cauchy test of
      optimistix, entry by entry: every parameter change below `atol + rtol·|parameter|` and
      every whitened residual's change below `atol + rtol·|residual|`; parameters and
      residuals are O(1) in the normalised frame and the whitened units). Near a minimum the
      cost resolves the parameters only to about √eps ≈ 1.5e-8 in float64 (it is quadratic
      there), so much smaller tolerances are not attainable: the solver then rejects steps on
      rounding noise until the trust region collapses (measured on the SPEC §5 protocol: the
      weighted fit converged in 5 steps, then 14–25 more at rtol 1e-10, atol 1e-12).
    - `n_starts`: starting directions of `b` for "weighted" (the best of a hemisphere grid for
      the unweighted rank-1 residual, 20° apart). The fit starts from the first; the others are
      tried only when its cost, in units of the noise level, exceeds `dof + 6√(2 dof)`
      (dof = 5m − 7: a local minimum); the fit of least cost is kept.
    - `throw`: `None` (default): an eager call raises a `RuntimeError` if the solver did not
      converge or the fit failed; under `jit`/`vmap` nothing raises: read `info.status` (NaN
      for failed fits, the last iterate for `MAX_STEPS`). `True`: the same eagerly, and under
      `jit`/`vmap` every status but `OK` raises through `equinox.error_if` (one failed scene
      fails the batch). `False`: no `RuntimeError` eagerly either (the last iterate and the
      status). Input errors (`ValueError`: a degenerate plane, parallel planes, duplicates)
      are raised eagerly whatever `throw`.

    **Returns:** `Hs` (m, 3, 3) pixel-frame representatives; then the covariance and/or info
    when asked for (`Hs, cov`, `Hs, info` or `Hs, cov, info`).
    Under `jit`: NaN and a status instead of errors.
    """
    _check_options(method, return_cov)
    val.throw_arg(throw)
    from .rank4 import as_padded

    x, xp, mask = as_padded(planes, min_points=4, min_planes=METHODS[method], route=method)
    m, n = mask.shape
    noise = _noise_factors(m, n, x.dtype, sigma, sigmas, point_cov, mask)
    prep = _prepare(x, xp, mask, noise.L)
    check_plane_status(prep.status, method)
    sig2 = jnp.ones((), x.dtype) if noise.absolute else prep.sig2
    if method != "independent":
        check_distinct_planes(prep, method, sig2)
    fit = _run(method, x, xp, mask, noise.Linv, prep, sig2, max_steps, rtol, atol, n_starts, return_cov == "full")
    status = _status(method, prep.status, fit.Hs, fit.status)
    if throw is not False:
        _raise_if_failed(method, status, fit.steps, max_steps, rtol, atol)
    keep = _keep(method, prep.status, status)
    Hs = val.error_if_not_ok(jnp.where(keep, fit.Hs, jnp.nan), status, throw, "joint_homographies")
    result = [Hs]
    if return_cov:
        result.append(_scaled_cov(method, fit.cov, keep, prep.status, sig2, return_cov == "full"))
    if return_info:
        result.append(_info(method, Hs, x, xp, mask, noise.L, prep.status, fit, status, sig2))
    return result[0] if len(result) == 1 else tuple(result)


# --------------------------------------------------------------------------------------------
# the steps of joint_homographies


def _check_options(method, return_cov):
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    if return_cov not in (False, True, "full"):
        raise ValueError(f"return_cov must be False, True or 'full', got {return_cov!r}")


def _status(method, plane_status, Hs, status):
    """The status of the call from the planes' and the fit's (int32): for "independent" the
    worst plane's; otherwise the first failed plane's, else the fit's, else `NONFINITE_RESULT`
    where `Hs` is not finite."""
    if method == "independent":  # planes are separate: only the failed ones are NaN
        return jnp.max(plane_status).astype(jnp.int32)
    bad = plane_status != val.Status.OK
    first = jnp.arange(bad.shape[0]) == jnp.argmax(bad)  # the first failed plane (a one-hot: no gather)
    status = jnp.where(jnp.any(bad), jnp.sum(jnp.where(first, plane_status, 0)), status).astype(jnp.int32)
    return jnp.where(jnp.all(jnp.isfinite(Hs)) | (status != val.Status.OK), status,
                     val.Status.NONFINITE_RESULT).astype(jnp.int32)


def _keep(method, plane_status, status):
    """Where the homographies are returned (elsewhere NaN): for "independent" the planes whose
    DLT succeeded, (m, 1, 1); otherwise all or none, for `OK` or `MAX_STEPS`."""
    if method == "independent":
        return ~(plane_status != val.Status.OK)[:, None, None]
    return (status == val.Status.OK) | (status == val.Status.MAX_STEPS)


def _raise_if_failed(method, status, steps, max_steps, rtol, atol):
    if val.is_concrete(status) and int(status) != val.Status.OK:
        raise RuntimeError(
            f"joint_homographies(method={method!r}): {val.Status(int(status)).name} after {int(steps)} "
            f"solver steps in all (max_steps={max_steps} per solver run, rtol={rtol}, atol={atol}); pass "
            "throw=False to get the last iterate and the status"
        )


def _scaled_cov(method, cov, keep, plane_status, sig2, full):
    """The covariance in absolute units (`sig2`), symmetrised, NaN where not kept (for
    "independent" and `full`: the rows and columns of the failed planes)."""
    if method == "independent" and full:
        ok9 = jnp.repeat(~(plane_status != val.Status.OK), 9)
        keep = ok9[:, None] & ok9[None, :]
    cov = jnp.where(keep, cov * sig2, jnp.nan)
    return 0.5 * (cov + jnp.swapaxes(cov, -1, -2))


def _info(method, Hs, x, xp, mask, L, plane_status, fit, status, sig2):
    """The `JointInfo` of a call (the Sampson χ² as the cost of the closed-form routes)."""
    cost = fit.cost
    if method not in ("weighted", "ml"):  # the routes without a cost of their own
        cost = _sampson_cost(Hs, x, xp, mask, L)
    dof = _dof(method, x.shape[0], jnp.sum(mask))
    return JointInfo(status, plane_status, fit.steps, cost, jnp.sqrt(sig2), fit.starts,
                     cost / sig2 / jnp.maximum(dof, 1), dof)


def _dof(method, m, n_points):
    """Degrees of freedom of `JointInfo.chi2_per_dof` for `m` planes and `n_points` kept matches
    N in all (an int32 scalar).

    "weighted": 8 independent numbers per plane estimate `h̃_i` (9 entries, one scale), less the
    3m + 7 parameters of the consistent model: 5m − 7. Every other route is measured by the
    Sampson χ² of its homographies against the matches (2 independent constraints per match),
    so dof = 2N − p with p the dimension of the set of outputs the route can return (each `H_i`
    up to scale):

    - "independent": 8 per plane, p = 8m;
    - "ml", "translation", "wlra": the consistent model `H_i ≃ A + b w_iᵀ` (module docstring):
      12 + 3m numbers less the 5-dimensional gauge, p = 3m + 7. For "translation"/"wlra" the
      output is `H_i = U β_i` with `U = [U_t, u_4]` (`rank4.subspace_from_translation`): `t` up
      to scale (2), `u_4` a direction modulo `span U_t` (9 − 3 − 1 = 5), `β_i` (4) up to scale
      (3 per plane): the same 3m + 7;
    - "svd": `H_i = U β_i` with `U` any 4-dimensional subspace of ℝ⁹ (the Grassmannian
      Gr(4, 9): 4·(9 − 4) = 20) and `β_i` up to scale (3 per plane): p = 3m + 20 (equivalently a
      rank-4 9 × m matrix, 4(9 + m − 4) = 4m + 20 numbers, less the m column scales). At m = 4
      this is 8m: four planes always span a rank-4 subspace, no constraint.
    """
    n_params = {"independent": 8 * m, "svd": 3 * m + 20, "translation": 3 * m + 7, "wlra": 3 * m + 7,
                "ml": 3 * m + 7}
    if method == "weighted":
        return jnp.asarray(5 * m - 7, jnp.int32)
    return (2 * n_points - n_params[method]).astype(jnp.int32)


@jax.jit
def _sampson_cost(Hs, x, xp, mask, L):
    """Sampson χ² of homographies `Hs` (m, 3, 3) against padded matches (m, n, 2) in units of the
    noise factors `L` (m, n, 4, 4), `L Lᵀ = Π_p`: `Σ_p e_pᵀ (J_p Π_p J_pᵀ)⁻¹ e_p` over the kept
    points, `e_p` the 2-row algebraic residual (eq. 10) and `J_p` its Jacobian in the four
    coordinates (`geometry.residual_jacobian`), i.e. the squared Sampson error whitened by the
    point covariance (for `Π_p = I`: `geometry.sampson_error²`). Masked points are ignored
    (NaN padding included); NaN where a homography is NaN."""
    from .geometry import algebraic_residual, residual_jacobian

    def plane(H, a, ap, Lp, mk):
        a = jnp.where(mk[:, None], a, jnp.zeros((), a.dtype))
        ap = jnp.where(mk[:, None], ap, jnp.zeros((), ap.dtype))
        H = H / jnp.linalg.norm(H)
        e = algebraic_residual(H, a, ap)  # (n, 2)
        JL = jnp.matmul(residual_jacobian(H, a, ap), Lp, precision=_HI)  # (n, 2, 4)
        S = jnp.matmul(JL, jnp.swapaxes(JL, 1, 2), precision=_HI)  # (n, 2, 2)
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        q = (S[:, 1, 1] * e[:, 0] ** 2 - 2 * S[:, 0, 1] * e[:, 0] * e[:, 1] + S[:, 0, 0] * e[:, 1] ** 2) / det
        return jnp.sum(jnp.where(mk, q, jnp.zeros((), q.dtype)))

    return jnp.sum(jax.vmap(plane)(Hs, x, xp, L, mask))


# --------------------------------------------------------------------------------------------
# dispatch


def _run(method, x, xp, mask, Linv, prep: _Prepared, sig2, max_steps, rtol, atol, n_starts, full) -> _FitResult:
    """The fit of `method` and its first-order covariance in units of the noise factors: the
    per-plane blocks (m, 9, 9), or the whole (9m, 9m) when `full` (cheap next to the fit, so
    always computed: one compilation per method and shape; under `jit` it is dropped when
    unused). "ml" starts from the weighted fit; its steps count both."""
    if method == "independent":
        return _run_independent(prep, full)
    if method in RANK4_ROUTES:
        return _run_rank4(method, x, xp, mask, prep, sig2, max_steps, full)
    wr = _run_weighted(prep, sig2, max_steps, rtol, atol, n_starts, full)
    if method == "weighted":
        return wr.fit
    ml = _run_ml(x, xp, mask, Linv, prep, wr.gauge, wr.w, max_steps, rtol, atol, full)
    return ml._replace(steps=wr.fit.steps + ml.steps, starts=wr.fit.starts)


def _run_rank4(method, x, xp, mask, prep: _Prepared, sig2, max_steps, full) -> _FitResult:
    """The routes through [`hetero_h.rank4`][] in the joint frame (§3–4.2):

    - "svd": the per-plane estimates projected onto the rank-4 subspace of their plain SVD;
    - "translation": `t` from the pair matrix by plain SVD, the subspace `U_t` plus the 4th
      direction (`rank4.subspace_from_translation`), then the constrained DLT per plane;
    - "wlra": the same with `t` from the weighted rank-3 approximation of M, weighted by the
      joint-frame covariances `C̃_i` (eq. 43 and its second-order term, `rank4`).

    "translation" and "wlra" test the rank of the homography matrix against the noise level
    (`rank4.translation_direction` with `noise_cov`, the absolute covariances `sig2 · C̃_i`):
    planes parallel or of one pencil within the noise give `DEGENERATE` (t is not determined).
    Eager calls run the `rank4` functions eagerly, so their `ValueError`s (parallel, duplicate
    planes, zero baseline) reach the caller. Covariances are not propagated for these routes
    (NaN; use "weighted" or "ml")."""
    from . import rank4

    ht, Gt, T, Tpi = prep.ht, prep.Gt, prep.T, prep.Tpi
    Hs = ht.reshape(-1, 3, 3)
    m = Hs.shape[0]
    if method == "svd":
        U, info = rank4.subspace_svd(Hs, return_info=True)
        status, steps = info.status, jnp.zeros((), jnp.int32)
        Hn = jnp.einsum("kj,mj->mk", U, jnp.einsum("kj,mk->mj", U, ht))
    else:
        C = jnp.einsum("mik,mjk->mij", Gt, Gt)
        Cs = C if method == "wlra" else None
        t, tinfo = rank4.translation_direction(Hs, Cs=Cs, return_info=True, max_steps=max_steps, noise_cov=C * sig2)
        U, uinfo = rank4.subspace_from_translation(Hs, t, return_info=True)
        status = jnp.where(tinfo.status != val.Status.OK, tinfo.status, uinfo.status).astype(jnp.int32)
        steps = jnp.asarray(tinfo.steps, jnp.int32)
        Hn = _constrained_all(x, xp, mask, U, T, prep.Tp)
    Hs_pix = _pixel_all(Hn, Tpi, T)
    nan = jnp.full((9 * m, 9 * m) if full else (m, 9, 9), jnp.nan, x.dtype)
    return _FitResult(Hs_pix, nan, status.astype(jnp.int32), steps, jnp.full((), jnp.nan, x.dtype),
                      jnp.ones((), jnp.int32))


@jax.jit
def _constrained_all(x, xp, mask, U, T, Tp):
    """The constrained DLT of every plane in jointly normalised coordinates, (m, 9)."""
    apply = lambda P, a: jnp.matmul(a, P[:2, :2].T, precision=_HI) + P[:2, 2]  # noqa: E731
    return jax.vmap(lambda a, b, mk: constrained_dlt(apply(T, a), apply(Tp, b), U, mask=mk).reshape(9))(
        x, xp, mask)


@jax.jit
def _pixel_all(Hn, Tpi, T):
    """Pixel-frame representatives (m, 3, 3) of joint-frame homographies (m, 9)."""
    return jax.vmap(lambda h: _to_frame(h.reshape(3, 3), Tpi, T))(Hn).reshape(-1, 3, 3)


@functools.partial(jax.jit, static_argnames=("full",))
def _run_independent(prep: _Prepared, full) -> _FitResult:
    """The per-plane estimates and their covariances (block diagonal for `full`)."""
    G = prep.G
    cov = jnp.einsum("mik,mjk->mij", G, G, precision=_HI)
    dtype = G.dtype
    return _FitResult(prep.H, block_diag(cov) if full else cov, jnp.asarray(val.Status.OK, jnp.int32),
                      jnp.zeros((), jnp.int32), jnp.full((), jnp.nan, dtype), jnp.ones((), jnp.int32))


def joint_normalization(planes) -> tuple[Float[Array, "3 3"], Float[Array, "3 3"]]:
    """`(T, T′)`: the joint normalisation of §4.2 (eq. 12 with the `l` of §5.2.1 over all
    view-1 points, resp. all view-2 points, of all planes). The joint routes work in the frame
    `H̃_i = T′ H_i T⁻¹`. `planes` as for [`joint_homographies`][]."""
    from .rank4 import as_padded

    x, xp, mask = as_padded(planes, min_points=1)
    fr = _joint_frame(x, xp, mask)
    return fr.T, fr.Tp
