"""The direct linear transform (eq. 10–11) and the normalised DLT (eq. 12–13).

Conventions (SPEC §1): `x`, `xp` (n, 2) pixels, `xp ~ H x`, `h = H.reshape(9)` row-major, and
the representative `‖H‖_F = 1`, `det H > 0`, applied inside every estimator so that its
Jacobian is well defined. Single instance; batch with `jax.vmap`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from . import _moments
from . import _validation as val
from ._eager import compiled_when_eager
from ._nullspace import dlt_status, masked_design_matrix, null_vector_and_singular_values
from .geometry import algebraic_residual
from .normalization import Frame, centroid_and_scale, normalize_points, representative

_HI = jax.lax.Precision.HIGHEST


class DLTInfo(eqx.Module):
    """Diagnostics of one DLT solve (a PyTree: under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status] code; `OK`, `NONFINITE_INPUT`, `DEGENERATE`, or
      `MAX_STEPS` (the eigen-solver of `solver="moments"` did not converge).
    - `s8`, `s9`: the two smallest singular values of the design matrix actually solved (the
      normalised one for `normalized_dlt`). With `solver="moments"` they come from the 9×9
      normal matrix and the points: `s9 = ‖Ã v9‖` to rounding, `s8` from a Ritz value (an
      upper bound, at rounding typically and within ≤ 0.4% when s7 ≈ s8).
    - `steps`: inverse-iteration steps of `solver="moments"` (0 for the SVD).
    - `singular_values`: (9,) all of them, descending, with the SVD only (`dlt`,
      `solver="svd"`, `rows=3`); None on the default path of `normalized_dlt`.
    - `sv_ratio`: `s9 / s8` ∈ [0, 1]: 0 at noise-free data, near 1 when the null direction is not
      determined (near-degenerate configuration). Report it with any estimate you trust.
    """

    status: Int[Array, ""]
    s8: Float[Array, ""]
    s9: Float[Array, ""]
    steps: Int[Array, ""]
    singular_values: Float[Array, "9"] | None = None

    @property
    def sv_ratio(self):
        return self.s9 / self.s8

    def __repr__(self):
        return val.repr_fields("DLTInfo", status=self.status, sv_ratio=self.sv_ratio, s8=self.s8, s9=self.s9)


def design_matrix(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], rows: int = 2) -> Float[Array, "m 9"]:
    """The DLT matrix `A` (rows·n, 9) of eq. 10–11, point-major (`A_1` first).

    Rows per point `i`, with `x_h = (x_i1, x_i2, 1)`: `[0, −x_hᵀ, x'_i2 x_hᵀ]`,
    `[x_hᵀ, 0, −x'_i1 x_hᵀ]` and, for `rows=3`, `[−x'_i2 x_hᵀ, x'_i1 x_hᵀ, 0]`.
    Any n ≥ 1 and any configuration (it is a matrix, not an estimate).
    """
    x, xp = val.point_pair(x, xp, min_points=1, general_position=False)
    return masked_design_matrix(x, xp, val.rows_arg(rows))


def _solve(x, xp, rows, raw=None, mask=None):
    """Null vector of the design matrix as H (3, 3) (sign and scale of the SVD), and info.

    `raw`: the caller's points `(x, xp)` when `x`, `xp` are their normalised versions."""
    v, s = null_vector_and_singular_values(masked_design_matrix(x, xp, rows, mask))
    s = jax.lax.stop_gradient(s)
    H = v.reshape(3, 3)
    Hn = jax.lax.stop_gradient(H if raw is not None else _to_normalized(H, x, xp, mask))
    return H, svd_info(dlt_status(*(raw or (x, xp)), s, Hn, mask), s)


def svd_info(status, s):
    """`DLTInfo` of an SVD solve with singular values `s` (9,)."""
    return DLTInfo(status, s[7], s[8], jnp.zeros((), jnp.int32), s)


def _solve_moments(x, xp, mask=None):
    """The two-row normalised DLT on the LAPACK-free kernel of `_moments` (SPEC §3): `H̃`
    (3, 3) in normalised coordinates (sign and scale of the eigenvector), info, and the
    [`Frame`][hetero_h.normalization.Frame] of eq. 12. Two passes over the points (`_moments.normalized_moments`),
    then only O(1) scalar work per instance."""
    mo = _moments.normalized_moments(x, xp, mask)
    v, aux = _moments.smallest_eigenvector(mo.N)
    return v.reshape(3, 3), moments_info_of(x, xp, mo, aux, v, mask), Frame(mo.c, mo.l, mo.cp, mo.lp)


def moments_info_of(x, xp, mo, aux, v, mask=None):
    """`DLTInfo` of a moments solve from the [`_moments.Moments`][] `mo` of the caller's points
    `x`, `xp` and `(v, aux)` from `_moments.smallest_eigenvector`. `s8` (refined) and
    `s9 = ‖Ã v9‖` are dropped by `jit` when the caller does not use them (sqrt(λ9) would carry
    an absolute error sqrt(eps·tr N))."""
    mo, aux, v = jax.lax.stop_gradient((mo, aux, v))
    lam9, lam8, steps, converged = aux[0], aux[1], aux[2].astype(jnp.int32), aux[3] > 0
    finite = jnp.isfinite(mo.amax1) & jnp.isfinite(mo.amax2)
    status = _status_moments(x.shape[0], finite, mo, lam9, lam8, converged, v.reshape(3, 3))
    s8 = jnp.sqrt(_moments.second_eigenvalue(mo.N, v))
    x, xp = jax.lax.stop_gradient((x, xp))
    xn, xpn = (x - mo.c) / mo.l, (xp - mo.cp) / mo.lp
    r = algebraic_residual(v.reshape(3, 3), xn, xpn)
    s9 = jnp.sqrt(jnp.sum(jnp.square(r if mask is None else jnp.where(mask[:, None], r, 0.0))))
    return DLTInfo(status, s8, s9, steps)


def moments_info(x, xp, xn, xpn, N, sc1, sc2, aux, v, mask=None):
    """`DLTInfo` of a moments solve: `x`, `xp` the caller's points, `xn`, `xpn` the normalised
    ones (0 where masked), `N`, `sc1`, `sc2` from `_moments.normal_matrix`, `(v, aux)` from
    `_moments.smallest_eigenvector` (the route of the noise Jacobian, which forms `xn`, `xpn`
    anyway; [`moments_info_of`][] is the estimator's)."""
    x, xp, xn, xpn, N, sc1, sc2, aux, v = jax.lax.stop_gradient((x, xp, xn, xpn, N, sc1, sc2, aux, v))
    keep = jnp.ones(x.shape[0], bool) if mask is None else mask
    c, l = centroid_and_scale(x, mask)
    cp, lp = centroid_and_scale(xp, mask)

    def amax(p):
        return jnp.max(jnp.where(keep[:, None], jnp.abs(p), 0.0))

    finite = jnp.all(jnp.isfinite(x) | ~keep[:, None]) & jnp.all(jnp.isfinite(xp) | ~keep[:, None])
    mo = _moments.Moments(c, l, cp, lp, N, sc1, sc2, jnp.sum(keep).astype(x.dtype), amax(x), amax(xp))
    lam9, lam8, steps, converged = aux[0], aux[1], aux[2].astype(jnp.int32), aux[3] > 0
    status = _status_moments(x.shape[0], finite, mo, lam9, lam8, converged, v.reshape(3, 3))
    s8 = jnp.sqrt(_moments.second_eigenvalue(N, v))
    r = algebraic_residual(v.reshape(3, 3), xn, xpn)
    s9 = jnp.linalg.norm(r if mask is None else r * mask[:, None])
    return DLTInfo(status, s8, s9, steps)


def _status_moments(n, finite, mo, lam9, lam8, converged, Hn):
    """Status of the moments path, with no LAPACK call: as [`dlt_status`][] but from closed forms
    (`n` the number of rows of the points, `finite` whether the kept points are finite, `mo`
    the [`_moments.Moments`][] of the points).

    DEGENERATE when either view is coincident or collinear (2×2 scatter eigenvalues of the
    normalised points, `λ−/λ+ ≤ tol`: the moments resolve no less), when the null direction is
    not determined (`λ8 − λ9 ≤ tol·tr N`), when the solution is singular to within its
    accuracy (`3√3 |det H̃| / ‖H̃‖_F³ ≤ 16 eps·tr N/(λ8 − λ9)`: a closed-form measure ≤ σ3/σ1
    against the eigenvector's error), or fewer than 4 points are kept; MAX_STEPS
    when the eigen-solver did not converge."""
    eps = float(jnp.finfo(mo.N.dtype).eps)
    tol = 30.0 * np.sqrt(2 * n) * eps
    tr = sum(mo.N[i, i] for i in range(9))
    k = mo.k

    def flat(l, sc, amax):
        lp, lm = _moments.scatter_eigenvalues(sc)
        scale = jnp.maximum(1.0, amax)
        coincident = ~(l * jnp.sqrt(lp) > val.degeneracy_tol(mo.N.dtype) * scale * jnp.sqrt(k))
        return coincident | ~(lm > tol * lp)

    gap = lam8 - lam9
    # singular to within the accuracy of the eigenvector, eps·tr N/(λ8 − λ9) (the squared
    # counterpart of the SVD route's (s8/s1)·σ3/σ1 test)
    singular = ~(_moments.singularity_measure(Hn) * gap > 16.0 * eps * tr)
    degenerate = singular | ~(gap > tol * tr) | flat(mo.l, mo.sc1, mo.amax1) | flat(mo.lp, mo.sc2, mo.amax2) | (k < 4)
    status = jnp.where(degenerate, val.Status.DEGENERATE, jnp.where(converged, val.Status.OK, val.Status.MAX_STEPS))
    return jnp.where(~finite, val.Status.NONFINITE_INPUT, status).astype(jnp.int32)


def degenerate_message(info, x, xp, mask, *, normalized: bool) -> str:
    """The eager error for a DEGENERATE status: the likely causes, and only the fixes the caller
    is not already using."""
    dtype = np.asarray(info.s8).dtype
    sv = info.singular_values
    measure = (f"normalised design matrix s9/s8 = {float(info.sv_ratio):.2e}" if sv is None
               else f"design matrix s8/s1 = {float(sv[7] / sv[0]):.2e}")
    xk, xpk = val.kept(x, mask), val.kept(xp, mask)
    n = xk.shape[0]
    distinct = np.unique(np.concatenate([np.asarray(xk), np.asarray(xpk)], axis=1), axis=0).shape[0]
    causes = "are 3 of 4 points, or all points, collinear"
    if distinct < n:
        causes += f", or are matches duplicated (only {distinct} distinct of {n})"
    fixes = []
    if not normalized:
        fixes.append("use normalized_dlt")
    elif sv is None:
        fixes.append("solver='svd' (it resolves the most)")
    if dtype != np.float64:
        fixes.append("float64")
    tail = (
        f" If not, the design matrix is too ill-conditioned for {dtype}: " + " or ".join(fixes)
        + (' (jax.config.update("jax_enable_x64", True))' if dtype != np.float64 else "")
        if fixes
        else " The points must include 4 in general position (no 3 collinear) in both views."
    )
    return (
        "x, xp: degenerate configuration, the homography is not determined "
        f"({measure}); {causes}?{tail}"
    )


def _finish(H, info, return_info, x=None, xp=None, mask=None, normalized=False, throw=None):
    """NaN unless OK; the raising of `throw` (`hetero_h.status`): eagerly `ValueError` for
    DEGENERATE, `RuntimeWarning` (`RuntimeError` with `throw=True`) for MAX_STEPS; traced with
    `throw=True`, `equinox.error_if`."""
    if val.is_concrete(info.status) and throw is not False:
        st = int(info.status)
        if st == val.Status.DEGENERATE:
            raise ValueError(degenerate_message(info, x, xp, mask, normalized=normalized))
        if st == val.Status.NONFINITE_INPUT and throw:
            raise ValueError("x, xp: a kept point is NaN or Inf")
        val.solver_failure(st, throw, (
            f"x, xp: the eigen-solver did not converge in {int(info.steps)} steps (s9/s8 = "
            f"{float(info.sv_ratio):.3f}: the null direction is barely determined); the estimate is NaN; "
            "solver='svd' computes it anyway"), stacklevel=4)
    H = jnp.where(info.status == val.Status.OK, H, jnp.nan)
    H = val.error_if_not_ok(H, info.status, throw, "normalized_dlt" if normalized else "dlt")
    return (H, info) if return_info else H


@compiled_when_eager(checks=lambda x, xp, mask=None, **_: val.point_pair(x, xp, mask=mask, host=True), unpad=lambda out, n: out)
def dlt(
    x: Float[Array, "n 2"], xp: Float[Array, "n 2"], *, rows: int = 2, mask=None, return_info: bool = False,
    throw: bool | None = None,
):
    """The DLT estimate of `H` (eq. 10–11) in the coordinates given.

    **Arguments:**
    - `x`, `xp`: (n, 2) float arrays, n ≥ 4, `xp ~ H x`.
    - `rows`: 2 (default, the two independent rows of eq. 10) or 3 (the report's three).
    - `mask`: optional (n,) bool, the points to use (padded point sets under `vmap`); the
      result equals the call on the kept points only. Masked-out rows may hold any padding.
    - `return_info`: also return a [`DLTInfo`][] (status, singular values).
    - `throw`: what a status other than OK does ([`hetero_h.status`][]): `None` (default) an eager
      call raises a `ValueError` for bad or degenerate input and warns for MAX_STEPS, a traced
      one returns NaN; `True` raises for every non-OK status, also under `jit`/`vmap`
      (`equinox.error_if`); `False` never raises for a value (eagerly too: NaN and the status).

    **Returns:** `H` (3, 3), `‖H‖_F = 1`, `det H > 0`; NaN when the status is not OK.
    Differentiable (`jacfwd`, `jacrev`, `grad`) with the exact derivative, also at noise-free
    data and with exactly four points.
    """
    x, xp = val.point_pair(x, xp, mask=mask)
    rows = val.rows_arg(rows)
    mask = val.mask_arg(mask, x.shape[0])
    if mask is not None:
        x, xp = jnp.where(mask[:, None], x, 0.0), jnp.where(mask[:, None], xp, 0.0)
    throw = val.throw_arg(throw)
    Ht, info = _solve(x, xp, rows, mask=mask)
    return _finish(representative(Ht), info, return_info, x, xp, mask, throw=throw)


@compiled_when_eager(checks=lambda x, xp, mask=None, **_: val.point_pair(x, xp, mask=mask, host=True), unpad=lambda out, n: out)
def normalized_dlt(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    rows: int = 2,
    mask=None,
    return_info: bool = False,
    solver: str = "moments",
    throw: bool | None = None,
):
    """The normalised DLT (eq. 13): `H = T'⁻¹ H̃ T` with `H̃` the DLT of the normalised points.

    `T`, `T'` are recomputed from the (kept) points (so derivatives include their data
    dependence, eq. 31–35). Arguments and returns as for [`dlt`][], and:

    - `solver`: `"moments"` (default; two rows) solves the 9×9 normal matrix `ÃᵀÃ`, built
      from 24 point moments, by a written-out Cholesky factorisation and inverse iteration: no
      LAPACK call, O(n) with small constants, equal to the SVD route to ~1e-13 on well-posed
      data (in normalised coordinates s1/s8 ≈ 3, so forming `ÃᵀÃ` costs no accuracy, SPEC §3;
      near-degenerate data lose `eps·‖Ã‖²/(s8² − s9²)`). `"svd"`: the thin SVD of the
      normalised design matrix (also used for `rows=3`). The exact derivative either way.

    `info` refers to the normalised design matrix; `info.singular_values` only with the SVD.
    `throw` as for [`dlt`][].
    """
    x, xp = val.point_pair(x, xp, mask=mask)
    rows = val.rows_arg(rows)
    mask = val.mask_arg(mask, x.shape[0])
    solver = val.solver_arg(solver)
    throw = val.throw_arg(throw)
    if solver == "moments" and rows == 2:
        Ht, info, frame = _solve_moments(x, xp, mask)
        H = frame.to_pixels(Ht)
    else:
        Ht, info = _solve(normalize_points(x, mask), normalize_points(xp, mask), rows, raw=(x, xp), mask=mask)
        H = denormalize(Ht, x, xp, mask)
    return _finish(representative(H), info, return_info, x, xp, mask, True, throw)


def _to_normalized(H, x, xp, mask=None):
    """`T' H T⁻¹` (the inverse of `denormalize`), closed-form."""
    return Frame.of(x, xp, mask).to_normalized(H)


def denormalize(Ht: Float[Array, "3 3"], x, xp, mask=None) -> Float[Array, "3 3"]:
    """`T'⁻¹ H̃ T` (eq. 13) with `T`, `T'` of `x`, `xp`, written without matrix inverses."""
    return Frame.of(x, xp, mask).to_pixels(Ht)


def denormalize_with(Ht, frame1, frame2):
    """`T'⁻¹ H̃ T` for the `(c, l)` of view 1 and `(c', l')` of view 2
    ([`Frame.to_pixels`][hetero_h.normalization.Frame.to_pixels])."""
    return Frame(*frame1, *frame2).to_pixels(Ht)
