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
from ._nullspace import null_vector_and_singular_values
from .geometry import algebraic_residual, homogeneous
from .normalization import centroid_and_scale, normalize_points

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
      `solver="svd"`); None on the default path of `normalized_dlt`.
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


def design_matrix(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], rows: int = 2) -> Float[Array, "m 9"]:
    """The DLT matrix `A` (rows·n, 9) of eq. 10–11, point-major (`A_1` first).

    Rows per point `i`, with `x_h = (x_i1, x_i2, 1)`: `[0, −x_hᵀ, x'_i2 x_hᵀ]`,
    `[x_hᵀ, 0, −x'_i1 x_hᵀ]` and, for `rows=3`, `[−x'_i2 x_hᵀ, x'_i1 x_hᵀ, 0]`.
    Any n ≥ 1 and any configuration (it is a matrix, not an estimate).
    """
    x, xp = val.point_pair(x, xp, min_points=1, general_position=False)
    return _design_matrix(x, xp, val.rows_arg(rows))


def _design_matrix(x, xp, rows):
    xh = homogeneous(x)
    z = jnp.zeros_like(xh)
    u, v = xp[:, 0:1], xp[:, 1:2]
    r1 = jnp.concatenate([z, -xh, v * xh], axis=1)
    r2 = jnp.concatenate([xh, z, -u * xh], axis=1)
    blocks = [r1, r2] if rows == 2 else [r1, r2, jnp.concatenate([-v * xh, u * xh, z], axis=1)]
    return jnp.stack(blocks, axis=1).reshape(-1, 9)


def representative(H: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """The representative of SPEC §1: `H / ‖H‖_F`, sign chosen so that `det H > 0`."""
    d = jnp.linalg.det(H)
    return jnp.where(d < 0, -1.0, 1.0).astype(H.dtype) * H / jnp.linalg.norm(H)


def _collinear(x):
    """Under `jit`: the points coincide or lie on one line (the eager test of `_validation`)."""
    sp = jnp.linalg.svd(x - jnp.mean(x, axis=0), compute_uv=False)
    tol = val.degeneracy_tol(x.dtype)
    scale = jnp.maximum(1.0, jnp.max(jnp.abs(x)))
    return ~(sp[0] > tol * scale * np.sqrt(x.shape[0])) | ~(sp[1] > tol * sp[0])


def _status(x, xp, s, Hn):
    """`x`, `xp`: the caller's points (normalised ones are NaN when all coincide); `s`: singular
    values of the design matrix solved; `Hn`: the solution in normalised coordinates.

    DEGENERATE when the null direction is not determined (s8 ≈ 0), when the solution is a
    singular matrix to within its accuracy (`(s8/s1)·(σ3/σ1 of Hn) ≈ 0`: the data of 3 of 4, or
    all but one, collinear points with an unrelated partner), or when either view is collinear."""
    x, xp = jax.lax.stop_gradient((x, xp))
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(xp))
    m = 2 * x.shape[0]
    tol = 30.0 * np.sqrt(m) * float(jnp.finfo(s.dtype).eps)
    sh = jnp.linalg.svd(Hn, compute_uv=False)
    degenerate = ~(s[7] * sh[2] > tol * s[0] * sh[0]) | _collinear(x) | _collinear(xp)
    return jnp.where(
        ~finite, val.Status.NONFINITE_INPUT, jnp.where(degenerate, val.Status.DEGENERATE, val.Status.OK)
    ).astype(jnp.int32)


def _solve(x, xp, rows, raw=None):
    """Null vector of the design matrix as H (3, 3) (sign and scale of the SVD), and info.

    `raw`: the caller's points `(x, xp)` when `x`, `xp` are their normalised versions."""
    v, s = null_vector_and_singular_values(_design_matrix(x, xp, rows))
    s = jax.lax.stop_gradient(s)
    H = v.reshape(3, 3)
    Hn = jax.lax.stop_gradient(H if raw is not None else _to_normalized(H, x, xp))
    status = _status(*(raw or (x, xp)), s, Hn)
    return H, DLTInfo(status, s[7], s[8], jnp.zeros((), jnp.int32), s)


def _solve_moments(x, xp):
    """The two-row normalised DLT on the LAPACK-free kernel of `_moments` (SPEC §3): `H̃`
    (3, 3) in normalised coordinates (sign and scale of the eigenvector) and info."""
    xn, xpn = normalize_points(x), normalize_points(xp)
    N, sc1, sc2 = _moments.normal_matrix(xn, xpn)
    v, aux = _moments.smallest_eigenvector(N)
    aux, N, v0 = jax.lax.stop_gradient((aux, N, v))
    lam9, lam8_ritz, steps, converged = aux[0], aux[1], aux[2].astype(jnp.int32), aux[3] > 0
    Ht = v.reshape(3, 3)
    status = _status_moments(x, xp, N, sc1, sc2, lam9, lam8_ritz, converged, v0.reshape(3, 3))
    # dropped by jit when info is not used: s8 refined, s9 = ‖Ã v9‖ from the points (sqrt(λ9)
    # would carry an absolute error sqrt(eps·tr N))
    s8 = jnp.sqrt(_moments.second_eigenvalue(N, v0))
    s9 = jnp.linalg.norm(algebraic_residual(v0.reshape(3, 3), *jax.lax.stop_gradient((xn, xpn))))
    return Ht, DLTInfo(status, s8, s9, steps)


def _status_moments(x, xp, N, sc1, sc2, lam9, lam8, converged, Hn):
    """Status of the moments path, with no LAPACK call: as [`_status`][] but from closed forms.

    DEGENERATE when either view is coincident or collinear (2×2 scatter eigenvalues of the
    normalised points, `λ−/λ+ ≤ tol`: the moments resolve no less), when the null direction is
    not determined (`λ8 − λ9 ≤ tol·tr N`), or when the solution is singular to within its
    accuracy (`sqrt(λ8 / tr N) · |det H̃| / (‖H̃‖_F ‖adj H̃‖_F) ≤ tol`, the closed-form
    counterparts of s8/s1 and σ3/σ1); MAX_STEPS when the eigen-solver did not converge."""
    x, xp = jax.lax.stop_gradient((x, xp))
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(xp))
    n = x.shape[0]
    eps = float(jnp.finfo(N.dtype).eps)
    tol = 30.0 * np.sqrt(2 * n) * eps
    tr = jnp.trace(N)

    def flat(pts, sc):
        _, l = centroid_and_scale(pts)
        lp, lm = _moments.scatter_eigenvalues(sc)
        scale = jnp.maximum(1.0, jnp.max(jnp.abs(pts)))
        coincident = ~(l * jnp.sqrt(lp) > val.degeneracy_tol(pts.dtype) * scale * np.sqrt(n))
        return coincident | ~(lm > tol * lp)

    cond = jnp.sqrt(jnp.maximum(lam8, 0.0) / tr) * _moments.inverse_conditioning(Hn)
    degenerate = ~(cond > tol) | ~(lam8 - lam9 > tol * tr) | flat(x, sc1) | flat(xp, sc2)
    status = jnp.where(degenerate, val.Status.DEGENERATE, jnp.where(converged, val.Status.OK, val.Status.MAX_STEPS))
    return jnp.where(~finite, val.Status.NONFINITE_INPUT, status).astype(jnp.int32)


def _finish(H, info, return_info):
    if val.is_concrete(info.status) and int(info.status) == val.Status.DEGENERATE:
        sv = info.singular_values
        cond = "" if sv is None else f" (design matrix s8/s1 = {float(sv[7] / sv[0]):.2e})"
        raise ValueError(
            f"x, xp: degenerate configuration, the homography is not determined{cond}; are 3 of "
            "4 points, or all points, collinear? If not, the design matrix is too ill-conditioned "
            f"for {info.s8.dtype}: use normalized_dlt (solver='svd' resolves the most) or float64"
        )
    if val.is_concrete(info.status) and int(info.status) == val.Status.MAX_STEPS:
        raise ValueError(
            f"x, xp: the eigen-solver did not converge in {int(info.steps)} steps (s9/s8 = "
            f"{float(info.sv_ratio):.3f}: the null direction is barely determined); "
            "solver='svd' computes it anyway"
        )
    H = jnp.where(info.status == val.Status.OK, H, jnp.nan)
    return (H, info) if return_info else H


def dlt(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], *, rows: int = 2, return_info: bool = False):
    """The DLT estimate of `H` (eq. 10–11) in the coordinates given.

    **Arguments:**
    - `x`, `xp`: (n, 2) float arrays, n ≥ 4, `xp ~ H x`.
    - `rows`: 2 (default, the two independent rows of eq. 10) or 3 (the report's three).
    - `return_info`: also return a [`DLTInfo`][] (status, singular values).

    **Returns:** `H` (3, 3), `‖H‖_F = 1`, `det H > 0`; NaN under `jit` when the status is not OK.
    Differentiable (`jacfwd`, `jacrev`, `grad`) with the exact derivative, also at noise-free
    data and with exactly four points.
    """
    x, xp = val.point_pair(x, xp)
    rows = val.rows_arg(rows)
    Ht, info = _solve(x, xp, rows)
    return _finish(representative(Ht), info, return_info)


def normalized_dlt(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    rows: int = 2,
    return_info: bool = False,
    solver: str = "moments",
):
    """The normalised DLT (eq. 13): `H = T'⁻¹ H̃ T` with `H̃` the DLT of the normalised points.

    `T`, `T'` are recomputed from the points (so derivatives include their data dependence,
    eq. 31–35). Arguments and returns as for [`dlt`][], and:

    - `solver`: `"moments"` (default; two rows) solves the 9×9 normal matrix `ÃᵀÃ`, built
      from 24 point moments, by a written-out Cholesky factorisation and inverse iteration: no
      LAPACK call, O(n) with small constants, equal to the SVD route to ~1e-13 on well-posed
      data (in normalised coordinates s1/s8 ≈ 3, so forming `ÃᵀÃ` costs no accuracy, SPEC §3;
      near-degenerate data lose `eps·‖Ã‖²/(s8² − s9²)`). `"svd"`: the thin SVD of the
      normalised design matrix (also used for `rows=3`). The exact derivative either way.

    `info` refers to the normalised design matrix; `info.singular_values` only with the SVD.
    """
    x, xp = val.point_pair(x, xp)
    rows = val.rows_arg(rows)
    if solver not in ("moments", "svd"):
        raise ValueError(f"solver must be 'moments' or 'svd', got {solver!r}")
    if solver == "moments" and rows == 2:
        Ht, info = _solve_moments(x, xp)
    else:
        Ht, info = _solve(normalize_points(x), normalize_points(xp), rows, raw=(x, xp))
    return _finish(representative(denormalize(Ht, x, xp)), info, return_info)


def _to_normalized(H, x, xp):
    """`T' H T⁻¹` (the inverse of `denormalize`), closed-form."""
    c, l = centroid_and_scale(x)
    cp, lp = centroid_and_scale(xp)
    HTi = jnp.concatenate([H[:, :2] * l, (H[:, 2] + jnp.matmul(H[:, :2], c, precision=_HI))[:, None]], axis=1)
    return jnp.concatenate([(HTi[:2] - cp[:, None] * HTi[2:3]) / lp, HTi[2:3]], axis=0)


def denormalize(Ht: Float[Array, "3 3"], x, xp) -> Float[Array, "3 3"]:
    """`T'⁻¹ H̃ T` (eq. 13) with `T`, `T'` of `x`, `xp`, written without matrix inverses."""
    c, l = centroid_and_scale(x)
    cp, lp = centroid_and_scale(xp)
    # H̃ T : scale the first two columns by 1/l and fold the translation into the third.
    Htc = jnp.matmul(Ht[:, :2], c, precision=_HI)
    HT = jnp.concatenate([Ht[:, :2] / l, (Ht[:, 2] - Htc / l)[:, None]], axis=1)
    # T'⁻¹ (·) : rows 1-2 times l' plus c' times row 3.
    return jnp.concatenate([lp * HT[:2] + cp[:, None] * HT[2:3], HT[2:3]], axis=0)
