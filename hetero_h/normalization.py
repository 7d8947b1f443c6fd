"""Isotropic (Hartley) normalisation of image points, eq. 12 with the `l` of §5.2.1.

For points $x_i$ with centroid $c$ and
$l = \\sqrt{\\sum_i \\lVert x_i - c\\rVert^2 / (2n)}$, the transform

$$T = \\begin{bmatrix} 1/l & 0 & -c_1/l \\\\ 0 & 1/l & -c_2/l \\\\ 0 & 0 & 1 \\end{bmatrix}$$

moves the centroid to the origin and makes the RMS distance from it $\\sqrt 2$ (SPEC §2: the
report's "average distance" in §4.1 is the RMS distance of §5.2.1). The inverse is closed-form,
$T^{-1} = [[l, 0, c_1], [0, l, c_2], [0, 0, 1]]$: `jnp.linalg.inv` inside large `vmap` batches
hung on jax 0.10.2 (SPEC §3), so it is never used here.

[`Frame`][] is the one home of a normalisation: its `T`, `T⁻¹` and how `H`, a noise Jacobian
`Ξ` and a 9×9 covariance map through it. [`representative`][] is the SPEC §1 representative.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validation as val
from ._linalg import det3, eye

_HI = jax.lax.Precision.HIGHEST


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
    """`T` (3, 3) of the view with centroid `c` and scale `l`, or `T⁻¹` in closed form
    (`[[l I, c], [0, 1]]`), from two concatenations (a stack of nine scalars lowers to ~25
    operations, in every program that maps a frame, issue 24)."""
    l = jnp.where(l > 0, l, jnp.nan)  # coincident points under jit: NaN, not a singular T⁻¹
    s, t = (l, c) if inverse else (1 / l, -c / l)
    top = jnp.concatenate([s * eye(2, dtype=c.dtype), t[:, None]], axis=1)
    return jnp.concatenate([top, eye(3, dtype=c.dtype)[2:]])


class Frame(eqx.Module):
    """The Hartley normalisation frame of a correspondence set (eq. 12): `T` of view 1 (points
    `x`), `T'` of view 2 (`xp`), and how a homography, a noise Jacobian and a 9×9 covariance
    map between pixels and the normalised coordinates. A PyTree (batches under `vmap`).

    - `c`, `cp` (2,): the centroids of the kept points of the two views; `l`, `lp` (): their
      scales ([`centroid_and_scale`][]). Build it with [`Frame.of`][].
    - `T`, `Ti`, `Tp`, `Tpi` (3, 3): `T`, `T⁻¹`, `T'`, `T'⁻¹`, all in closed form (no
      `jnp.linalg.inv`, SPEC §3).
    - `H` in pixels ↔ `H̃ = T' H T⁻¹` normalised: [`to_normalized`][Frame.to_normalized],
      [`to_pixels`][Frame.to_pixels] (the same scale and sign; no representative is taken).
    - Noise Jacobians `Ξ` (9, k), row-major `vec`: [`xi_to_pixels`][Frame.xi_to_pixels]
      (`vec(T'⁻¹ Δ T)` per column), [`xi_to_normalized`][Frame.xi_to_normalized]; their
      (9, 9) matrices [`pixel_map`][Frame.pixel_map] `= T'⁻¹ ⊗ Tᵀ` and
      [`normalized_map`][Frame.normalized_map] `= T' ⊗ T⁻ᵀ`; a 9×9 covariance maps as
      `K C Kᵀ` ([`cov_to_pixels`][Frame.cov_to_pixels], [`cov_to_normalized`][Frame.cov_to_normalized]).
    - [`noise_scales`][Frame.noise_scales] (4,): pixel noise `(ε, ε')` is `(ε/l, ε'/l')` in
      the frame.

    Unpacks as the two views, `(c, l), (cp, lp) = frame`.
    """

    c: Float[Array, " 2"]
    l: Float[Array, ""]
    cp: Float[Array, " 2"]
    lp: Float[Array, ""]

    @classmethod
    def of(cls, x: Float[Array, "n 2"], xp: Float[Array, "n 2"], mask=None) -> "Frame":
        """The frame of the matches `x`, `xp` (n, 2); `mask` ((n,) bool): only kept points count."""
        return cls(*centroid_and_scale(x, mask), *centroid_and_scale(xp, mask))

    def __iter__(self):
        return iter(((self.c, self.l), (self.cp, self.lp)))

    def swapped(self) -> "Frame":
        """The frame with the two views exchanged (for `H⁻¹`, view 2 → view 1)."""
        return Frame(self.cp, self.lp, self.c, self.l)

    #: `T`, `T⁻¹` of view 1 and `T'`, `T'⁻¹` of view 2 (3, 3), closed form
    T = property(lambda self: _transform(self.c, self.l, inverse=False))
    Ti = property(lambda self: _transform(self.c, self.l, inverse=True))
    Tp = property(lambda self: _transform(self.cp, self.lp, inverse=False))
    Tpi = property(lambda self: _transform(self.cp, self.lp, inverse=True))

    def noise_scales(self) -> Float[Array, " 4"]:
        """`(1/l, 1/l, 1/l', 1/l')`: normalised noise = this times pixel noise, per coordinate."""
        return jnp.stack([1 / self.l, 1 / self.l, 1 / self.lp, 1 / self.lp])

    def normalize(self, x, xp):
        """The normalised points `((x − c)/l, (xp − c')/l')`."""
        return (x - self.c) / self.l, (xp - self.cp) / self.lp

    def to_pixels(self, Hn: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
        """`T'⁻¹ H̃ T` (eq. 13), written without matrix products."""
        c, l, cp, lp = self.c, self.l, self.cp, self.lp
        # H̃ T : scale the first two columns by 1/l and fold the translation into the third.
        Htc = jnp.matmul(Hn[:, :2], c, precision=_HI)
        HT = jnp.concatenate([Hn[:, :2] / l, (Hn[:, 2] - Htc / l)[:, None]], axis=1)
        # T'⁻¹ (·) : rows 1-2 times l' plus c' times row 3.
        return jnp.concatenate([lp * HT[:2] + cp[:, None] * HT[2:3], HT[2:3]], axis=0)

    def to_normalized(self, H: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
        """`T' H T⁻¹` (the inverse of [`to_pixels`][Frame.to_pixels]), written without products."""
        c, l, cp, lp = self.c, self.l, self.cp, self.lp
        HTi = jnp.concatenate([H[:, :2] * l, (H[:, 2] + jnp.matmul(H[:, :2], c, precision=_HI))[:, None]], axis=1)
        return jnp.concatenate([(HTi[:2] - cp[:, None] * HTi[2:3]) / lp, HTi[2:3]], axis=0)

    def xi_to_pixels(self, Xi):
        """`vec(T'⁻¹ Δ T)` for every column `Δ` of a normalised-frame `Ξ` (9, ...)."""
        M = Xi.reshape(3, 3, -1)
        return jnp.einsum("ab,bcz,cd->adz", self.Tpi, M, self.T, precision=_HI).reshape(Xi.shape)

    def xi_to_normalized(self, Xi):
        """`vec(T' Δ T⁻¹)` for every column `Δ` of a pixel-frame `Ξ` (9, ...)."""
        M = Xi.reshape(3, 3, -1)
        return jnp.einsum("ab,bcz,cd->adz", self.Tp, M, self.Ti, precision=_HI).reshape(Xi.shape)

    def pixel_map(self) -> Float[Array, "9 9"]:
        """`K = T'⁻¹ ⊗ Tᵀ` (9, 9): `K vec(H̃) = vec(T'⁻¹ H̃ T)` (row-major `vec`), the Jacobian
        of [`to_pixels`][Frame.to_pixels]."""
        return (self.Tpi[:, None, :, None] * self.T.T[None, :, None, :]).reshape(9, 9)

    def normalized_map(self) -> Float[Array, "9 9"]:
        """`T' ⊗ T⁻ᵀ` (9, 9), the Jacobian of [`to_normalized`][Frame.to_normalized]."""
        return (self.Tp[:, None, :, None] * self.Ti.T[None, :, None, :]).reshape(9, 9)

    def cov_to_pixels(self, C: Float[Array, "9 9"]) -> Float[Array, "9 9"]:
        """`K C Kᵀ` with `K` = [`pixel_map`][Frame.pixel_map] (a covariance of `vec H̃`)."""
        K = self.pixel_map()
        return jnp.matmul(jnp.matmul(K, C, precision=_HI), K.T, precision=_HI)

    def cov_to_normalized(self, C: Float[Array, "9 9"]) -> Float[Array, "9 9"]:
        """`K C Kᵀ` with `K` = [`normalized_map`][Frame.normalized_map] (a covariance of `vec H`)."""
        K = self.normalized_map()
        return jnp.matmul(jnp.matmul(K, C, precision=_HI), K.T, precision=_HI)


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


def representative(H: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """The representative of SPEC §1 (`‖H‖_F = 1`, `det H > 0`) of a (3, 3) array."""
    d = det3(H)
    return jnp.where(d < 0, -1.0, 1.0).astype(H.dtype) * H / jnp.linalg.norm(H)


def representative_tangent(h: Float[Array, " 9"], dh):
    """The tangent map of [`representative`][] at `h` (9,) (eq. 25 and the sign fix of
    `h ↦ sign(det)·h/‖h‖`) applied to `dh` (9, …)."""
    nrm = jnp.linalg.norm(h)
    hn = h / nrm
    sign = jnp.where(det3(h.reshape(3, 3)) < 0, -1.0, 1.0).astype(h.dtype)
    flat = dh.reshape(9, -1)
    proj = flat - hn[:, None] * (hn @ flat)[None, :]
    return (sign / nrm * proj).reshape(dh.shape)
