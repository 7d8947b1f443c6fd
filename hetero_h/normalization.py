"""Isotropic (Hartley) normalisation of image points, eq. 12 with the `l` of §5.2.1.

For points $x_i$ with centroid $c$ and
$l = \\sqrt{\\sum_i \\lVert x_i - c\\rVert^2 / (2n)}$, the transform

$$T = \\begin{bmatrix} 1/l & 0 & -c_1/l \\\\ 0 & 1/l & -c_2/l \\\\ 0 & 0 & 1 \\end{bmatrix}$$

moves the centroid to the origin and makes the RMS distance from it $\\sqrt 2$ (SPEC §2: the
report's "average distance" in §4.1 is the RMS distance of §5.2.1). The inverse is closed-form,
$T^{-1} = [[l, 0, c_1], [0, l, c_2], [0, 0, 1]]$: `jnp.linalg.inv` inside large `vmap` batches
hung on jax 0.10.2 (SPEC §3), so it is never used here.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validation as val


def centroid_and_scale(x: Float[Array, "n 2"], mask=None) -> tuple[Float[Array, " 2"], Float[Array, ""]]:
    """Centroid `c` (2,) and scale `l` (the RMS distance to `c` divided by √2) of §5.2.1.

    `mask` ((n,) bool, optional): only the kept points count (the others may hold anything)."""
    if mask is None:
        c = jnp.mean(x, axis=0)
        l = jnp.sqrt(jnp.sum((x - c) ** 2) / (2 * x.shape[0]))
        return c, l
    w = mask.astype(x.dtype)
    k = jnp.sum(w)
    x = jnp.where(mask[:, None], x, 0.0)
    c = jnp.sum(w[:, None] * x, axis=0) / k
    l = jnp.sqrt(jnp.sum(w[:, None] * (x - c) ** 2) / (2 * k))
    return c, l


def fill_masked(x: Float[Array, "n 2"], mask, c) -> Float[Array, "n 2"]:
    """`x` with its masked-out rows replaced by the point `c` (padding never reaches the maths)."""
    return x if mask is None else jnp.where(mask[:, None], x, c)


def _transform(c, l, inverse: bool):
    l = jnp.where(l > 0, l, jnp.nan)  # coincident points under jit: NaN, not a singular T⁻¹
    one, zero = jnp.ones_like(l), jnp.zeros_like(l)
    if inverse:
        rows = [[l, zero, c[0]], [zero, l, c[1]], [zero, zero, one]]
    else:
        rows = [[1 / l, zero, -c[0] / l], [zero, 1 / l, -c[1] / l], [zero, zero, one]]
    return jnp.stack([jnp.stack(r) for r in rows])


def normalization_transform(x: Float[Array, "n 2"]) -> Float[Array, "3 3"]:
    """The normalising transform `T` of eq. 12 for points `x` (n, 2). Returns (3, 3)."""
    x = val.points("x", x, min_points=1)
    val.check_not_coincident("x", x)  # l = 0: T would hold Inf
    return _transform(*centroid_and_scale(x), inverse=False)


def normalization_inverse(x: Float[Array, "n 2"]) -> Float[Array, "3 3"]:
    """`T⁻¹` in closed form for the `T` of [`normalization_transform`][] (3, 3)."""
    x = val.points("x", x, min_points=1)
    val.check_not_coincident("x", x)  # l = 0: T would hold Inf
    return _transform(*centroid_and_scale(x), inverse=True)


def normalize_points(x: Float[Array, "n 2"], mask=None) -> Float[Array, "n 2"]:
    """The normalised points `(x − c) / l` (n, 2), i.e. `T` applied to `x` (masked-out rows: 0)."""
    c, l = centroid_and_scale(x, mask)
    return (fill_masked(x, mask, c) - c) / l
