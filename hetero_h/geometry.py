"""Point transfer and the geometric errors of a homography (per point).

All functions take a single instance: `H` (3, 3), `x`, `xp` (n, 2) pixels, `xp ~ H x`.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validation as val
from ._linalg import adjugate, transfer_points


def homogeneous(x: Float[Array, "n 2"]) -> Float[Array, "n 3"]:
    """Append a 1 to every point."""
    return jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)


def transfer(H: Float[Array, "3 3"], x: Float[Array, "n 2"]) -> Float[Array, "n 2"]:
    """Map points `x` through `H` (any scale and sign) and dehomogenise (eq. 36)."""
    return transfer_points(val.homography_rep("H", H), val.points("x", x, min_points=1))


def _checked(H, x, xp):
    # Errors are defined for any points, also one, collinear or coincident ones; H at any
    # scale and sign (mapped to the representative of SPEC §1).
    H = val.homography_rep("H", H)
    x, xp = val.point_pair(x, xp, min_points=1, general_position=False)
    return H, x, xp


def transfer_error(H: Float[Array, "3 3"], x: Float[Array, "n 2"], xp: Float[Array, "n 2"]) -> Float[Array, " n"]:
    """One-sided transfer error `‖π(H x_i) − x'_i‖` per point (n,), in view-2 pixels."""
    H, x, xp = _checked(H, x, xp)
    return jnp.linalg.norm(transfer_points(H, x) - xp, axis=1)


def symmetric_transfer_error(H: Float[Array, "3 3"], x: Float[Array, "n 2"], xp: Float[Array, "n 2"]) -> Float[Array, " n"]:
    """Symmetric transfer error per point (n,): `sqrt((d(Hx, x')² + d(H⁻¹x', x)²) / 2)`,
    the RMS over the two directions (the per-point, per-direction measure of SPEC §5)."""
    H, x, xp = _checked(H, x, xp)
    Hinv = adjugate(H)  # H⁻¹ up to scale; transfer is scale-invariant
    d1 = jnp.sum((transfer_points(H, x) - xp) ** 2, axis=1)
    d2 = jnp.sum((transfer_points(Hinv, xp) - x) ** 2, axis=1)
    return jnp.sqrt(0.5 * (d1 + d2))


def algebraic_residual(H, x, xp, rows: int = 2):
    """Algebraic residual `x'_h × (H x_h)` per point: (n, rows) (rows 1..rows of eq. 10)."""
    r = jnp.cross(homogeneous(xp), homogeneous(x) @ H.T)
    return r[:, :rows]


def residual_jacobian(H, x, xp, rows: int = 2):
    """`J_i = ∂(A_i h)/∂(x_i1, x_i2, x'_i1, x'_i2)` per point: (n, rows, 4).

    These are the non-zero blocks of the matrices Ē of eq. 18 applied to `h` (App. C, derived
    from eq. 14): with `a = H x_h` and `x'_h = (x'_1, x'_2, 1)`, the residual is `x'_h × a`, so
    `∂/∂x_j = x'_h × H[:, j]`, `∂/∂x'_1 = e_1 × a`, `∂/∂x'_2 = e_2 × a`.
    """
    xph = homogeneous(xp)
    a = homogeneous(x) @ H.T
    d1 = jnp.cross(xph, jnp.broadcast_to(H[:, 0], xph.shape))
    d2 = jnp.cross(xph, jnp.broadcast_to(H[:, 1], xph.shape))
    z = jnp.zeros_like(a[:, 0])
    d3 = jnp.stack([z, -a[:, 2], a[:, 1]], axis=1)
    d4 = jnp.stack([a[:, 2], z, -a[:, 0]], axis=1)
    J = jnp.stack([d1, d2, d3, d4], axis=2)
    return J[:, :rows, :]


def sampson_error(H: Float[Array, "3 3"], x: Float[Array, "n 2"], xp: Float[Array, "n 2"]) -> Float[Array, " n"]:
    """Sampson error per point (n,): `sqrt(e_iᵀ (J_i J_iᵀ)⁻¹ e_i)` with the two-row algebraic
    residual `e_i` and its Jacobian `J_i` (SPEC §4, i.i.d. unit noise); a first-order
    approximation of the geometric distance to the correspondence variety, in pixels."""
    H, x, xp = _checked(H, x, xp)
    e = algebraic_residual(H, x, xp)
    J = residual_jacobian(H, x, xp)
    G = J @ jnp.swapaxes(J, 1, 2)  # (n, 2, 2)
    det = G[:, 0, 0] * G[:, 1, 1] - G[:, 0, 1] * G[:, 1, 0]
    q = (G[:, 1, 1] * e[:, 0] ** 2 - 2 * G[:, 0, 1] * e[:, 0] * e[:, 1] + G[:, 0, 0] * e[:, 1] ** 2) / det
    return jnp.sqrt(q)
