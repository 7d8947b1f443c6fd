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

from . import _validation as val
from ._nullspace import null_vector_and_singular_values
from .geometry import homogeneous
from .normalization import centroid_and_scale, normalize_points

_HI = jax.lax.Precision.HIGHEST


class DLTInfo(eqx.Module):
    """Diagnostics of one DLT solve (a PyTree: under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status] code; `OK`, `NONFINITE_INPUT` or `DEGENERATE`.
    - `singular_values`: (9,) of the design matrix actually solved (the normalised one for
      `normalized_dlt`), descending.
    - `sv_ratio`: `s9 / s8` ∈ [0, 1]: 0 at noise-free data, near 1 when the null direction is not
      determined (near-degenerate configuration). Report it with any estimate you trust.
    """

    status: Int[Array, ""]
    singular_values: Float[Array, "9"]

    @property
    def sv_ratio(self):
        return self.singular_values[..., 8] / self.singular_values[..., 7]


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
    return H, DLTInfo(_status(*(raw or (x, xp)), s, Hn), s)


def _finish(H, info, return_info):
    if val.is_concrete(info.status) and int(info.status) == val.Status.DEGENERATE:
        sv = np.asarray(info.singular_values)
        raise ValueError(
            "x, xp: degenerate configuration, the homography is not determined "
            f"(design matrix s8/s1 = {sv[7] / sv[0]:.2e}); are 3 of 4 points, or all points, "
            f"collinear? If not, the design matrix is too ill-conditioned for {sv.dtype}: "
            "use normalized_dlt or float64"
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


def normalized_dlt(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], *, rows: int = 2, return_info: bool = False):
    """The normalised DLT (eq. 13): `H = T'⁻¹ H̃ T` with `H̃` the DLT of the normalised points.

    `T`, `T'` are recomputed from the points (so derivatives include their data dependence,
    eq. 31–35). Arguments and returns as for [`dlt`][]; `info.singular_values` are those of the
    normalised design matrix.
    """
    x, xp = val.point_pair(x, xp)
    rows = val.rows_arg(rows)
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
