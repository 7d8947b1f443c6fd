"""The rank-4 constraint among the homographies of several planes (report §2–3, App. B, D).

All functions work in the coordinates of the `Hs` they are given (pixels or jointly normalised
ones, §4.2): `Hs` (m, 3, 3), any non-zero scale and sign per plane (SPEC §1). Single instance;
batch with `jax.vmap`.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import _validation as val

_HI = jax.lax.Precision.HIGHEST


def as_padded(planes, *, min_points: int = 4, min_planes: int = 1, route: str | None = None) -> tuple[
    Float[Array, "m n 2"], Float[Array, "m n 2"], Bool[Array, "m n"]
]:
    """The padded form `(x, xp, mask)` of a set of planes, validated.

    **Arguments:**
    - `planes`: a sequence of `(x_i, xp_i)` pairs, each `(n_i, 2)` pixels (n_i may differ), or the
      padded form `(x, xp, mask)` with `x`, `xp` (m, n_max, 2) and `mask` (m, n_max) bool (what
      `jit` / `vmap` over scenes need). Both give the same answer in every joint function.
    - `min_points`: points needed per plane (4); `min_planes`: planes needed (1);
      `route`: a name put into error messages.

    **Returns:** `x`, `xp` (m, n_max, 2) with masked-out entries set to 0, `mask` (m, n_max) bool.

    Eagerly, a plane with fewer than `min_points` points, non-finite, collinear or coincident
    points raises `ValueError` naming the plane (`planes[i]`); under `jit` only the structure is
    checked (SPEC §1, README "Errors and status").
    """
    return val.planes(planes, min_points=min_points, min_planes=min_planes, route=route)
