"""The KCR lower bound of a single homography and the per-point algebra of the optimal estimators (SPEC §4).

Notation (two DLT rows per match, eq. 10): for point `α` with data `ξ_α = (x, y, x', y')`,
`A_α` (2, 9) its design rows, `e_α = A_α h` the algebraic residual, `J_α = ∂e_α/∂ξ_α` (2, 4)
([`hetero_h.geometry.residual_jacobian`][]), `Σ_α` (4, 4) the noise covariance of `ξ_α` and
`W_α = (J_α Σ_α J_αᵀ)⁻¹` (2, 2). The KCR bound is

$$V_{KCR} = \\Big(\\sum_\\alpha A_\\alpha^\\top W_\\alpha A_\\alpha\\Big)^+_8 ,$$

evaluated at the true `h` and the noise-free points; it has rank 8 and `h` in its null space.
With three rows per match `J Σ Jᵀ` has rank 2 and `W_α` is its rank-2 pseudo-inverse: the same
bound (a test).

**Coordinates.** Every computation here runs in Hartley-normalised coordinates (eq. 12, `T`,
`T'` from the kept points) where `Σ A_αᵀ W_α A_α` is well conditioned; the results are mapped to
the SPEC §1 representative in pixels by the Jacobian of `h̃ ↦ rep(T'⁻¹ H̃ T)` (and the noise by
the scales `1/l`, `1/l'`). The bound does not depend on that choice (it is the bound of the
pixel-representative parameterisation).

The small dense linear algebra (2×2 inverses, the tangent-space pseudo-inverse) is that of
`hetero_h._linalg`.

**Several planes.** [`kcr_bound_joint`][] is the bound of the consistent multi-plane model
`H_i ≃ A + b w_iᵀ` (and of the calibrated pose), built on the per-point blocks below; it
lives in `hetero_h._kcr_joint` and is re-exported here. For one plane it is `kcr_bound`.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import _validation as val
from ._linalg import eye, inv2, pinv_perp
from ._noise_jacobian import noise_cov_blocks
from ._nullspace import masked_design_matrix
from .geometry import residual_jacobian
from .normalization import Frame, representative, representative_tangent

_HI = jax.lax.Precision.HIGHEST

__all__ = ["JointBound", "kcr_bound", "kcr_bound_joint"]


# --------------------------------------------------------------------------------------------
# masks and normalisation


def kept(mask, n: int, dtype):
    """The mask as weights (n,) of `dtype` (ones when `mask` is None)."""
    return jnp.ones((n,), dtype) if mask is None else mask.astype(dtype)


def sanitize(x, w, c):
    """Masked points replaced by the centroid `c` of the kept ones (so that padding in them,
    NaN included, cannot reach any result, and derivatives with respect to them are exactly zero)."""
    return jnp.where(w[:, None] > 0, x, jax.lax.stop_gradient(c))


class NormalizedData(eqx.Module):
    """A correspondence set with a mask in its Hartley [`Frame`][hetero_h.normalization.Frame]
    (of the kept points): the normalised points, the noise blocks there, and the maps between the
    normalised `h̃` and the pixel representative. Build it with [`NormalizedData.of`][].

    - `frame`: the `Frame`; `w` (n,): the point weights (0 = masked out);
    - `x`, `xp` (n, 2): the normalised points (masked ones at the origin, their centroid);
    - `Pi` (n, 4, 4): the noise blocks in the frame (`d Σ_α d`, unit blocks where masked)."""

    frame: Frame
    w: Array
    x: Array
    xp: Array
    Pi: Array

    @classmethod
    def of(cls, x, xp, w, Pi) -> "NormalizedData":
        fr = Frame.of(x, xp, w > 0)
        xn, xpn = fr.normalize(sanitize(x, w, fr.c), sanitize(xp, w, fr.cp))
        d = fr.noise_scales()
        ident = eye(4, dtype=x.dtype)
        Pit = Pi * d[:, None] * d[None, :]
        return cls(fr, w, xn, xpn, jnp.where(w[:, None, None] > 0, Pit, ident))  # masked: unit blocks

    @property
    def d(self):
        """`(1/l, 1/l, 1/l', 1/l')`: normalised noise = `d` times pixel noise, per coordinate."""
        return self.frame.noise_scales()

    def to_pixels(self, ht):
        """`vec(T'⁻¹ H̃ T)` (9,), not yet the representative."""
        return self.frame.to_pixels(ht.reshape(3, 3)).reshape(9)

    def to_normalized(self, H):
        """`T' H T⁻¹` as a unit 9-vector (any scale/sign of `H` in, the sign of `rep` kept)."""
        Ht = self.frame.to_normalized(representative(H))
        return (Ht / jnp.linalg.norm(Ht)).reshape(9)

    def tangent(self, ht):
        """`G` (9, 9): Jacobian of `h̃ ↦ rep(T'⁻¹ H̃ T)` at `h̃` (the map is linear, then eq. 25)."""
        return representative_tangent(self.to_pixels(ht), self.frame.pixel_map())

    def pixel_H(self, ht):
        return representative(self.to_pixels(ht).reshape(3, 3))


# --------------------------------------------------------------------------------------------
# per-point blocks


def blocks(h, x, xp, rows: int = 2):
    """`(A, J)`: design rows (n, rows, 9) and residual Jacobians (n, rows, 4) at `h`."""
    n = x.shape[0]
    A = masked_design_matrix(x, xp, rows).reshape(n, rows, 9)
    J = residual_jacobian(h.reshape(3, 3), x, xp, rows)
    return A, J


def weights(J, Pi, w):
    """`W_α = (J_α Σ_α J_αᵀ)⁻¹` (n, 2, 2), zero for masked points (two rows)."""
    C = jnp.einsum("pai,pij,pbj->pab", J, Pi, J, precision=_HI)
    return inv2(C) * w[:, None, None]


def moment_matrix(A, W):
    """`Σ_α A_αᵀ W_α A_α` (9, 9)."""
    M = jnp.einsum("pai,pab,pbj->ij", A, W, A, precision=_HI)
    return 0.5 * (M + M.T)


def first_order_xi(h, A, J, W, *, M=None):
    """Normalised-coordinate noise Jacobian (n, 9, 4) of an ML-type estimator at `h`:
    `Ξ_α = −M⁺ A_αᵀ W_α J_α` (`M = Σ A_αᵀ W_α A_α` unless given). Exact at noise-free data
    (the zero-residual, Gauss–Newton form at an estimate)."""
    M = moment_matrix(A, W) if M is None else M
    Mp = pinv_perp(M, h)
    B = jnp.einsum("pai,pab,pbj->pij", A, W, J, precision=_HI)  # (n, 9, 4)
    return -jnp.einsum("ki,pij->pkj", Mp, B, precision=_HI)


def to_pixel_xi(frame: NormalizedData, ht, Xi_t):
    """Map a normalised-coordinate noise Jacobian (n, 9, 4) to the pixel representative
    (9, 4n): `G Ξ̃_α diag(d)`, masked columns zero."""
    G = frame.tangent(ht)
    Xi = jnp.einsum("ki,pij,j->kpj", G, Xi_t, frame.d, precision=_HI) * frame.w[None, :, None]
    return Xi.reshape(9, -1)


# --------------------------------------------------------------------------------------------
# the bound


def kcr_bound(
    H: Float[Array, "3 3"],
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    sigma=None,
    sigmas=None,
    point_cov=None,
    mask: Bool[Array, " n"] | None = None,
    rows: int = 2,
) -> Float[Array, "9 9"]:
    """The KCR lower bound on the covariance of an unbiased estimate of `h` (SPEC §4).

    **Arguments:**
    - `H`: (3, 3) the true homography, any non-zero scale and sign (mapped to the SPEC §1
      representative first).
    - `x`, `xp`: (n, 2) the noise-free points, n ≥ 4.
    - at most one of `sigma` (i.i.d.), `sigmas` = (σ1, σ2) per view, `point_cov` (n, 4, 4)
      per point over `(x1, x2, x'1, x'2)`, as in [`hetero_h.homography_covariance`][]; none:
      unit noise.
    - `mask`: (n,) bool, points to use (default all).
    - `rows`: 2 (default) or 3: the form of the bound (the same matrix; a consistency check).

    **Returns:** `V` (9, 9) in the parameterisation of the pixel representative
    (`‖H‖_F = 1`, `det H > 0`): symmetric PSD, rank 8, `V h = 0`.
    """
    H = val.homography("H", H)
    x, xp = val.point_pair(x, xp, mask=mask)
    rows = val.rows_arg(rows)
    n = x.shape[0]
    mask = val.mask_arg(mask, n)
    w = kept(mask, n, x.dtype)
    Pi = noise_cov_blocks(n, x.dtype, sigma, sigmas, val.masked_blocks(point_cov, mask))
    return _kcr(H, x, xp, w, Pi, rows)


@functools.partial(jax.jit, static_argnames=("rows",))
def _kcr(H, x, xp, w, Pi, rows):
    fr = NormalizedData.of(x, xp, w, Pi)
    ht = fr.to_normalized(H)
    A, J = blocks(ht, fr.x, fr.xp, rows)
    if rows == 2:
        W = weights(J, fr.Pi, w)
    else:  # rank-2 pseudo-inverse of the 3×3 (rank-2) J Σ Jᵀ
        C = jnp.einsum("pai,pij,pbj->pab", J, fr.Pi, J, precision=_HI)
        W = jax.vmap(lambda c: jnp.linalg.pinv(c, hermitian=True, rtol=1e-10))(C) * w[:, None, None]
    Vt = pinv_perp(moment_matrix(A, W), ht)
    G = fr.tangent(ht)
    V = G @ Vt @ G.T
    return 0.5 * (V + V.T)


# the bound of the consistent multi-plane model (its own module; it uses the blocks above)
from ._kcr_joint import JointBound as JointBound  # noqa: E402
from ._kcr_joint import kcr_bound_joint as kcr_bound_joint  # noqa: E402
