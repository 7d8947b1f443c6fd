"""Noise-level estimation from the transfer residuals (§5.3, eq. 36–40).

To first order the transfer residual of point `i`,
`ς_i = π(H x_i) − x'_i` (2,), is linear in the image noise: `ς = Q e` (eq. 38–39), with
`Q` (2n, 4n) collecting, per point, `∂π/∂x_i` (the `h1 ε_i1 + h2 ε_i2` terms of `A`, `B`), `−I`
for `ε'_i`, and the `Δh` terms `∂π/∂h · Ξ` through the noise Jacobian of the estimator.
For i.i.d. noise `E‖ς‖² = σ² ‖Q‖_F²`, hence `σ̂ = ‖ς‖ / ‖Q‖_F` (eq. 40).

Unequal views, `σ1 = λ σ2`: the view-1 columns of `Q` (SPEC §2: the report's "(4•+1)th and
(4•+2)th") are multiplied by λ, eq. 40 then gives `σ̂2`, and `σ̂1 = λ σ̂2`.

`‖Q‖_F²` is computed in O(n) from the per-point blocks and the 9×9 matrix `Ξ W² Ξᵀ`; `Q` is never
formed.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validation as val
from .covariance import normalized_dlt_noise_jacobian, transfer_jacobians
from .dlt import normalized_dlt
from .geometry import transfer

_HI = jax.lax.Precision.HIGHEST


class NoiseLevel(eqx.Module):
    """Estimated noise levels (eq. 40); a PyTree.

    - `sigma1`, `sigma2`: σ̂ in view 1 and view 2 (equal when `view_ratio = 1`).
    - `rss`: `‖ς‖²`, the squared transfer residuals; `q_norm2`: `‖Q W‖_F²`, the expected value
      of `rss` per unit σ2² to first order.
    """

    sigma1: Float[Array, ""]
    sigma2: Float[Array, ""]
    rss: Float[Array, ""]
    q_norm2: Float[Array, ""]

    @property
    def sigma(self):
        """The common σ̂ of eq. 40 (`= sigma2`; equals `sigma1` when `view_ratio = 1`)."""
        return self.sigma2


def residual_matrix_norm2(H, x, Xi, weights) -> Float[Array, ""]:
    """`‖Q W‖_F²` for the `Q` of eq. 39 and column weights `W = diag(w, w, 1, 1)` per point.

    `Q_i = [D_i, −I] E_i + G_i Ξ` (2, 4n) where `E_i` selects point `i`'s four columns,
    `D_i = ∂π/∂x_i`, `G_i = ∂π/∂h`. Expanding the square per point is O(n).
    """
    n = x.shape[0]
    G, D = transfer_jacobians(H, x)  # (n, 2, 9), (n, 2, 2)
    Xw = Xi.reshape(9, n, 4) * weights  # Ξ W
    local = jnp.concatenate([D, -jnp.broadcast_to(jnp.eye(2, dtype=x.dtype), D.shape)], axis=2)
    local = local * weights  # (n, 2, 4): [D_i, −I] W_i
    K = jnp.einsum("kpa,lpa->kl", Xw, Xw, precision=_HI)  # Ξ W² Ξᵀ
    GX_own = jnp.einsum("pak,kpb->pab", G, Xw, precision=_HI)  # G_i Ξ_i W_i (n, 2, 4)
    return (
        jnp.sum(local**2)
        + 2.0 * jnp.sum(local * GX_own)
        + jnp.einsum("pak,kl,pal->", G, K, G, precision=_HI)
    )


def estimate_noise_level(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    H: Float[Array, "3 3"] | None = None,
    *,
    view_ratio=1.0,
    rows: int = 2,
    noise_jacobian: Float[Array, "9 4n"] | None = None,
) -> NoiseLevel:
    """Estimate the image noise level from the residuals of a fit (eq. 36–40).

    **Arguments:**
    - `x`, `xp`: (n, 2) matches, n ≥ 5 (four points leave no residual).
    - `H`: the estimate; default the [`normalized_dlt`][hetero_h.normalized_dlt] of the data.
    - `view_ratio`: λ = σ1/σ2 (> 0), assumed known; 1 for equal noise in both views.
    - `rows`: DLT rows of the estimator (2 or 3), used for the default `H` and `Ξ`.
    - `noise_jacobian`: `Ξ` (9, 4n) of the estimator that produced `H`, for the `Δh` terms of
      eq. 37; default the normalised DLT's ([`normalized_dlt_noise_jacobian`][]).

    **Returns:** a [`NoiseLevel`][] with `σ̂1 = λ σ̂2` and `σ̂2 = ‖ς‖ / ‖Q W‖_F`.
    """
    x, xp = val.point_pair(x, xp, min_points=5)
    rows = val.rows_arg(rows)
    lam = val.positive("view_ratio", view_ratio).astype(x.dtype)
    H = normalized_dlt(x, xp, rows=rows) if H is None else val.homography("H", H)
    if noise_jacobian is None:
        Xi = normalized_dlt_noise_jacobian(x, xp, rows=rows)
    else:
        Xi = val.float_array("noise_jacobian", noise_jacobian)
        if Xi.shape != (9, 4 * x.shape[0]):
            raise ValueError(
                f"noise_jacobian must have shape (9, {4 * x.shape[0]}), got {tuple(Xi.shape)}"
            )
    one = jnp.ones((), x.dtype)
    weights = jnp.stack([lam, lam, one, one])
    rss = jnp.sum((transfer(H, x) - xp) ** 2)
    q2 = residual_matrix_norm2(H, x, Xi, weights)
    s2 = jnp.sqrt(rss / q2)
    return NoiseLevel(lam * s2, s2, rss, q2)
