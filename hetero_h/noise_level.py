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
from jaxtyping import Array, Float, Int

from . import _validation as val
from ._eager import compiled_when_eager
from ._linalg import eye, transfer_points
from ._noise_jacobian import normalized_frame_jacobian, point_transfer_jacobians
from .dlt import normalized_dlt
from .normalization import Frame
from .status import Status

_HI = jax.lax.Precision.HIGHEST


class NoiseLevel(eqx.Module):
    """Estimated noise levels (eq. 40); a PyTree.

    - `sigma1`, `sigma2`: σ̂ in view 1 and view 2 (equal when `view_ratio = 1`).
    - `rss`: `‖ς‖²`, the squared transfer residuals; `q_norm2`: `‖Q W‖_F²`, the expected value
      of `rss` per unit σ2² to first order.
    - `dof`: `2n − 8` for the n (kept) points, the degrees of freedom of σ̂².
    - `status`: the [`Status`][hetero_h.Status] of the normalised DLT at these points
      (`DEGENERATE`, NaN σ̂ under `jit`, for collinear points); `sv_ratio`: its `s9/s8` — near 1
      the homography, hence the residuals, are not determined and σ̂ is unreliable (measured on
      near-collinear points: σ̂ between 0.2× and 1× the truth). Report it with σ̂.
    """

    sigma1: Float[Array, ""]
    sigma2: Float[Array, ""]
    rss: Float[Array, ""]
    q_norm2: Float[Array, ""]
    dof: Int[Array, ""]
    status: Int[Array, ""]
    sv_ratio: Float[Array, ""]

    @property
    def sigma(self):
        """The common σ̂ of eq. 40 (`= sigma2`; equals `sigma1` when `view_ratio = 1`)."""
        return self.sigma2

    def __repr__(self):
        return val.repr_fields("NoiseLevel", sigma=self.sigma, sigma1=self.sigma1, dof=self.dof,
                     sv_ratio=self.sv_ratio, status=self.status)


def residual_matrix_norm2(H, x, Xi, weights, scales=(1.0, 1.0)) -> Float[Array, ""]:
    """`‖Q W‖_F²` for the `Q` of eq. 39 and column weights `W = diag(w, w, 1, 1)` per point
    (`weights` (4,) or (n, 4); a row of zeros for a masked-out point).

    `Q_i = [s₁ D_i, −s₂ I] E_i + G_i Ξ` (2, 4n) where `E_i` selects point `i`'s four columns,
    `D_i = ∂π/∂x_i`, `G_i = ∂π/∂h` and `scales = (s₁, s₂)` (1 in pixels; `(1/l, 1/l')` in the
    normalised frame). Expanding the square per point is O(n). Accurate when `H`, `x` and `Ξ`
    are of order one (the normalised frame); in pixels far from the origin the term `G K Gᵀ`
    cancels (see [`estimate_noise_level`][]).
    """
    n = x.shape[0]
    weights = jnp.broadcast_to(weights, (n, 4))
    G, D = point_transfer_jacobians(H, x)  # (n, 2, 9), (n, 2, 2); H at the scale Ξ belongs to
    G = G * (weights[:, 3] > 0)[:, None, None]  # a masked-out point has no residual
    Xw = Xi.reshape(9, n, 4) * weights  # Ξ W
    ident = jnp.broadcast_to(eye(2, dtype=x.dtype), D.shape)
    local = jnp.concatenate([scales[0] * D, -scales[1] * ident], axis=2)
    local = local * weights[:, None, :]  # (n, 2, 4): [D_i, −I] W_i
    K = jnp.einsum("kpa,lpa->kl", Xw, Xw, precision=_HI)  # Ξ W² Ξᵀ
    GX_own = jnp.einsum("pak,kpb->pab", G, Xw, precision=_HI)  # G_i Ξ_i W_i (n, 2, 4)
    return (
        jnp.sum(local**2)
        + 2.0 * jnp.sum(local * GX_own)
        + jnp.einsum("pak,kl,pal->", G, K, G, precision=_HI)
    )


def _host_checks(x, xp, H=None, *, mask=None, view_ratio=1.0, rows=2, noise_jacobian=None, **_):
    """The value checks of [`estimate_noise_level`][] its body skips under tracing (`_eager`)."""
    x, xp = val.point_pair(x, xp, min_points=5, mask=mask, host=True)
    val.positive_host("view_ratio", view_ratio)
    if H is not None:
        H = val.homography_rep("H", H)
    if noise_jacobian is not None:
        Xi = val.float_array("noise_jacobian", noise_jacobian)
        if Xi.shape == (9, 4 * x.shape[0]):  # (the shape error is raised by the body)
            Href = H if H is not None else normalized_dlt(x, xp, rows=rows, mask=mask)
            val.check_jacobian_of("noise_jacobian", Xi, Href)


@compiled_when_eager(checks=_host_checks)
def estimate_noise_level(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    H: Float[Array, "3 3"] | None = None,
    *,
    view_ratio=1.0,
    rows: int = 2,
    noise_jacobian: Float[Array, "9 4n"] | None = None,
    mask=None,
) -> NoiseLevel:
    """Estimate the image noise level from the residuals of a fit (eq. 36–40).

    **Arguments:**
    - `x`, `xp`: (n, 2) matches, n ≥ 5 (four points leave no residual).
    - `H`: the estimate, at any scale and sign (mapped to the representative inside); default
      the [`normalized_dlt`][hetero_h.normalized_dlt] of the data.
    - `view_ratio`: λ = σ1/σ2 (> 0), assumed known; 1 for equal noise in both views.
    - `rows`: DLT rows of the estimator (2 or 3), used for the default `H` and `Ξ`.
    - `noise_jacobian`: `Ξ` (9, 4n) of the estimator that produced `H` (a Jacobian of the
      representative of `H`, checked), for the `Δh` terms of eq. 37; default the normalised
      DLT's ([`normalized_dlt_noise_jacobian`][]).
    - `mask`: optional (n,) bool of the points used (the others contribute nothing).

    **Returns:** a [`NoiseLevel`][] with `σ̂1 = λ σ̂2` and `σ̂2 = ‖ς‖ / ‖Q W‖_F`.

    **Accuracy.** `‖Q‖²` contains `G Ξ Ξᵀ Gᵀ`, which in pixel coordinates far from the origin
    cancels catastrophically. Everything is therefore formed in the normalised frame of the data
    (eq. 12): with the default `Ξ`, natively (the normalised DLT's own frame, `Q` evaluated at its
    solution: `H` enters through the residuals only); with a given pixel `Ξ`, mapped there
    first. Translating both views changes σ̂ by ≤ 1e-6 relative up to 1e5 px in float64.
    """
    x, xp = val.point_pair(x, xp, min_points=5, mask=mask)
    rows = val.rows_arg(rows)
    mask = val.mask_arg(mask, x.shape[0])
    lam = val.positive("view_ratio", view_ratio).astype(x.dtype)
    if H is not None:
        H = val.homography_rep("H", H)
    if mask is not None:
        x, xp = jnp.where(mask[:, None], x, 0.0), jnp.where(mask[:, None], xp, 0.0)
    n = x.shape[0]
    w = jnp.ones(n, x.dtype) if mask is None else mask.astype(x.dtype)
    nj = normalized_frame_jacobian(x, xp, rows, False, mask, with_t_terms=rows == 3)
    if noise_jacobian is None:
        Hn, Xn = nj.Ht, nj.total.reshape(9, -1)
    else:
        Xi = val.float_array("noise_jacobian", noise_jacobian)
        if Xi.shape != (9, 4 * n):
            raise ValueError(f"noise_jacobian must have shape (9, {4 * n}), got {tuple(Xi.shape)}")
        Href = H if H is not None else normalized_dlt(x, xp, rows=rows, mask=mask)
        val.check_jacobian_of("noise_jacobian", Xi, Href)
        Hn, Xn = nj.frame.to_normalized(Href), nj.frame.xi_to_normalized(Xi)
    return _noise_level_in_frame(x, xp, w, nj.frame, Hn, Xn, lam, nj.info.status, nj.info.sv_ratio, H=H)


def _noise_level_in_frame(x, xp, w, frame: Frame, Hn, Xn, lam, status, sv_ratio, H=None) -> NoiseLevel:
    """Eq. 40 with `Q` formed in the normalised [`Frame`][hetero_h.normalization.Frame] `frame`: `Hn`, `Xn` the estimate
    and its noise Jacobian there; `w` (n,) point weights (0 = masked out); residuals from the
    pixel-frame `H` when given, else from `Hn` in the frame (ς = l' ς̃)."""
    (c, l), (cp, lp) = frame
    xn, xpn = (x - c) / l * w[:, None], (xp - cp) / lp * w[:, None]
    if H is None:
        rss = lp**2 * jnp.sum(w[:, None] * (transfer_points(Hn, xn) - xpn) ** 2)
    else:
        rss = jnp.sum(w[:, None] * (transfer_points(H, x) - xp) ** 2)
    one = jnp.ones((), x.dtype)
    weights = jnp.stack([lam, lam, one, one])[None, :] * w[:, None]
    q2 = lp**2 * residual_matrix_norm2(Hn, xn, Xn, weights, scales=(1 / l, 1 / lp))
    s2 = jnp.where(status == Status.OK, jnp.sqrt(rss / q2), jnp.nan)
    k = jnp.sum(w).astype(jnp.int32)
    return NoiseLevel(lam * s2, s2, rss, q2, 2 * k - 8, status, sv_ratio)
