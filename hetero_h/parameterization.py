"""Parameterisations of a homography and its covariance: the representative and `H₃₃ = 1`.

Inside hetero_h a homography is its representative (SPEC §1: `‖H‖_F = 1`, `det H > 0`) and a
covariance of `h = H.reshape(9)` belongs to that parameterisation: its null vector is `h`
(rank 8). OpenCV and most code fix `H₃₃ = 1` instead; a covariance there has the 9th row and
column zero. The two are related by the Jacobians of the normalisations,

$$J_{33} = \\frac{\\partial (h / h_9)}{\\partial h} = \\frac{1}{h_9}\\big(I - \\tfrac{h}{h_9} e_9^\\top\\big),
\\qquad C_{33} = J_{33}\\, C\\, J_{33}^\\top ,$$

and back, `J = ∂ rep(g)/∂g = (s/‖g‖)(I − ĥ ĥᵀ)` at `g = H₃₃`-normalised, `s` the sign of `det`.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validation as val
from ._linalg import eye

_HI = jax.lax.Precision.HIGHEST


def _h33_tol(dtype) -> float:
    return float(1e3 * jnp.finfo(dtype).eps)


def to_h33(H: Float[Array, "3 3"], C: Float[Array, "9 9"] | None = None):
    """`(H / H₃₃, C₃₃)`: the `H₃₃ = 1` parameterisation, for export (OpenCV and most code).

    **Arguments:** `H` (3, 3) at any scale and sign; `C` (9, 9) the covariance of its
    representative (checked), or `None`.

    **Returns:** `H₃₃` (3, 3) with `H₃₃[2, 2] = 1`, and (when `C` is given) `C₃₃` (9, 9) =
    `J C Jᵀ` with `J = ∂(h/h₉)/∂h` at the representative (its 9th row and column are 0).
    `ValueError` (eager; NaN under `jit`) when `|h₉|` of the representative is below
    `1e3·eps`: such a homography maps the origin of view 1 to (near) infinity and has no
    usable `H₃₃ = 1` form.
    """
    h = val.homography_rep("H", H).reshape(9)
    if val.is_concrete(h) and abs(float(h[8])) <= _h33_tol(h.dtype):
        raise ValueError(
            f"H: |H33| = {abs(float(h[8])):.2e} of the representative (‖H‖_F = 1) is too small for "
            "the H33 = 1 parameterisation (the origin of view 1 maps to infinity); keep the "
            "representative and its covariance"
        )
    h9 = jnp.where(jnp.abs(h[8]) > _h33_tol(h.dtype), h[8], jnp.nan)
    # H33[2, 2] = h9/h9 (exactly 1, NaN with h9): XLA may divide by a broadcast scalar as a
    # multiplication by its reciprocal, one ulp off
    H33 = (h / h9).at[8].set(h9 / h9).reshape(3, 3)
    if C is None:
        return H33
    C = val.covariance("C", C, (9, 9))
    val.check_cov_of("C", C, h)
    e9 = jnp.zeros(9, h.dtype).at[8].set(1.0)
    J = (eye(9, dtype=h.dtype) - jnp.outer(h / h9, e9)) / h9
    C33 = jnp.matmul(jnp.matmul(J, C, precision=_HI), J.T, precision=_HI)
    return H33, 0.5 * (C33 + C33.T)


def from_h33(H33: Float[Array, "3 3"], C33: Float[Array, "9 9"] | None = None):
    """`(H, C)` in the representative's parameterisation from an `H₃₃ = 1` pair (the inverse of
    [`to_h33`][]).

    **Arguments:** `H33` (3, 3) (any scale; `C33` refers to `H33 / H33[2, 2]`); `C33` (9, 9) its
    covariance in the `H₃₃ = 1` parameterisation (9th row and column zero, checked), or `None`.

    **Returns:** the representative `H` (3, 3) and `C = J C₃₃ Jᵀ`, `J = ∂ rep(g)/∂g` at
    `g = H33 / H33[2, 2]` (rank 8, null vector `h`).
    """
    H33 = val.homography("H33", H33)
    if val.is_concrete(H33) and abs(float(H33[2, 2])) <= _h33_tol(H33.dtype) * float(jnp.linalg.norm(H33)):
        raise ValueError("H33: H33[2, 2] is (near) zero; this is not an H33 = 1 homography")
    g = (H33 / H33[2, 2]).reshape(9)
    H = val.representative(g.reshape(3, 3))
    if C33 is None:
        return H
    C33 = val.covariance("C33", C33, (9, 9))
    if val.is_concrete(C33):
        import numpy as np

        Cn = np.asarray(C33, np.float64)
        if np.linalg.norm(Cn[8]) > val.consistency_tol(C33.dtype) * max(np.linalg.norm(Cn), 1e-300):
            raise ValueError(
                "C33 is not a covariance in the H33 = 1 parameterisation (its 9th row is not 0); "
                "a covariance of the representative needs no conversion"
            )
    hn = H.reshape(9)
    sign = jnp.sign(jnp.vdot(hn, g))
    J = sign / jnp.linalg.norm(g) * (eye(9, dtype=g.dtype) - jnp.outer(hn, hn))
    C = jnp.matmul(jnp.matmul(J, C33, precision=_HI), J.T, precision=_HI)
    return H, 0.5 * (C + C.T)


__all__ = ["to_h33", "from_h33"]
