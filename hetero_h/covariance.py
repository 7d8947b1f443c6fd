"""First-order covariance of the DLT and normalised-DLT estimates (§5.1–5.2, eq. 14–35).

The estimate's first-order error is linear in the image noise,
$\\Delta h = \\Xi\\, e$ (eq. 22), with `e` (4n,) ordered per point as
$(\\varepsilon_{i1}, \\varepsilon_{i2}, \\varepsilon'_{i1}, \\varepsilon'_{i2})$ and `Xi` (9, 4n)
the *noise Jacobian*; the covariance is $C_h = \\Xi\\,\\Pi\\,\\Xi^\\top$ (eq. 23).

The analytic route, not autodiff (autodiff is the independent check in the tests):

- Each matrix $\\mathbf E^j$ of eq. 17–18 has a single non-zero 3×9 block $\\bar{\\mathbf E}^j$
  (App. C, derived from eq. 14), and eq. 21 only needs $c^j_{i,9} = u_i^\\top \\mathbf E^j v_9$,
  i.e. the block of $u_i$ times $\\bar{\\mathbf E}^j v_9$. The vectors $\\bar{\\mathbf E}^j v_9$
  for the four noise directions of point `p` are the columns of $J_p = \\partial(A_p h)/\\partial
  (x_p, x'_p)$ at `h = v9` ([`hetero_h.geometry.residual_jacobian`][]). So
  $\\Xi = -\\sum_{i<9} v_i\\, s_i^{-1} [u_i^\\top J]$ costs O(n), not O(n²).
- `exact=False` is eq. 16 (the perturbation about a zero-residual A, evaluated at the data, as
  §5.1.2 does). `exact=True` adds the residual terms,
  $\\Delta v_9 = -\\sum_{i<9} v_i (s_i u_i^\\top \\Delta A v_9 + s_9 u_9^\\top \\Delta A v_i)
  / (s_i^2 - s_9^2)$, the true derivative of the estimator at noisy data (SPEC §3); it needs
  $\\bar{\\mathbf E}^j v_i$ for all `i`, again O(n).
- The Frobenius normalisation (eq. 25) and the sign convention (`det H > 0`) follow.
- Normalised DLT (eq. 30–35): the noise of the normalised points (matrix P, eq. 31–32) and the
  random `T`, `T'` (eq. 33–35) enter through the centroid and the scale only, i.e. as rank-3
  corrections per view, so this is O(n) as well.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _validation as val
from ._eager import compiled_when_eager, cut_points
from ._linalg import eye, trace
from ._noise_jacobian import (
    NormalizedJacobian,
    checked_points,
    eq16_jacobian,
    noise_cov_blocks,
    normalized_frame_jacobian,
    null_vector_jacobian,
    point_transfer_jacobians,
    skip_t,
)
from ._nullspace import dlt_status
from .dlt import degenerate_message, svd_info
from .normalization import Frame, representative_tangent

_HI = jax.lax.Precision.HIGHEST


class PrecisionWarning(UserWarning):
    """A computation whose accuracy in the given dtype cannot be trusted."""


def _host_checks(x, xp, *, mask=None, **_):
    """The value checks of the noise Jacobians, on the host (`_eager`)."""
    val.point_pair(x, xp, mask=mask, host=True)


def _nan_unless_ok(Xi, status, estimator, x, xp, mask, normalized):
    """The estimator's status policy for its noise Jacobian: eager `ValueError` on a degenerate
    configuration (as the estimator raises), NaN under `jit`."""
    if val.is_concrete(status.status) and int(status.status) == val.Status.DEGENERATE:
        raise ValueError(degenerate_message(status, x, xp, mask, normalized=normalized))
    if mask is not None:  # masked-out columns exactly 0
        Xi = (Xi.reshape(9, -1, 4) * mask.astype(Xi.dtype)[None, :, None]).reshape(Xi.shape)
    return jnp.where(status.status == val.Status.OK, Xi, jnp.nan)


@compiled_when_eager(checks=_host_checks, unpad=cut_points)
def dlt_noise_jacobian(
    x: Float[Array, "n 2"], xp: Float[Array, "n 2"], *, rows: int = 2, exact: bool = False, mask=None
) -> Float[Array, "9 4n"]:
    """Noise Jacobian `Xi` (9, 4n) of the plain DLT (eq. 14–22 and 25), `Δh = Xi e`.

    **Arguments:**
    - `x`, `xp`: (n, 2) points (the data at which the analysis is evaluated), n ≥ 4.
    - `rows`: 2 or 3 rows per point, as in [`hetero_h.dlt`][].
    - `exact`: `False` for the report's eq. 16 (exact at zero residual); `True` for the exact
      derivative at the data (equals `jax.jacfwd` of `dlt`).
    - `mask`: optional (n,) bool of the points used; masked-out columns of `Xi` are 0 and the
      kept columns equal the call on the kept points only.

    **Returns:** `Xi` (9, 4n), columns ordered `(ε_i1, ε_i2, ε'_i1, ε'_i2)` per point; `Xi`
    is orthogonal to `h` (so `C_h` has rank 8 with null vector `h`, §5.1.2). Degenerate
    configurations raise the estimator's `ValueError` when eager and give NaN under `jit`.
    """
    x, xp, rows, mask = checked_points(x, xp, rows, mask)
    if x.dtype == jnp.float32 or xp.dtype == jnp.float32:
        warnings.warn(
            "dlt_noise_jacobian in float32: the raw DLT's design matrix in pixel coordinates has a "
            "condition number of ~1e6-1e8, so this covariance is not trustworthy in float32; use "
            "normalized_dlt_noise_jacobian or float64",
            PrecisionWarning,
            stacklevel=2,
        )
    v9, Xi, s = null_vector_jacobian(x, xp, rows, exact, mask)
    s = jax.lax.stop_gradient(s)
    Hn = jax.lax.stop_gradient(Frame.of(x, xp, mask).to_normalized(v9.reshape(3, 3)))
    info = svd_info(dlt_status(x, xp, s, Hn, mask), s)
    Xi = representative_tangent(v9, Xi).reshape(9, -1)
    return _nan_unless_ok(Xi, info, "dlt", x, xp, mask, False)


def normalized_jacobian(
    x, xp, *, rows: int = 2, exact: bool = False, mask=None, solver: str = "moments"
) -> NormalizedJacobian:
    """The normalised DLT's noise Jacobian in its normalised frame (a [`NormalizedJacobian`][]);
    what [`normalized_dlt_noise_jacobian`][] maps to pixels. For accurate products at large
    pixel offsets (transfer covariance, eq. 40)."""
    x, xp, rows, mask = checked_points(x, xp, rows, mask)
    nj = normalized_frame_jacobian(x, xp, rows, exact, mask, not skip_t(rows, exact, False), val.solver_arg(solver))
    _nan_unless_ok(nj.Ht, nj.info, "normalized_dlt", x, xp, mask, True)
    ok = nj.info.status == val.Status.OK
    return eqx.tree_at(lambda t: t.Ht, nj, jnp.where(ok, nj.Ht, jnp.nan))


@compiled_when_eager(checks=_host_checks, unpad=cut_points)
def normalized_dlt_noise_jacobian(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    rows: int = 2,
    exact: bool = False,
    return_parts: bool = False,
    mask=None,
    solver: str = "moments",
):
    """Noise Jacobian `Xi` (9, 4n) of the normalised DLT (eq. 30–35, then eq. 25).

    `ΔH = Δ(T'⁻¹) H̃ T + T'⁻¹ ΔH̃ T + T'⁻¹ H̃ ΔT` (eq. 30), with `ΔH̃ = Ξ P e` (eq. 32) the inner
    DLT's Jacobian (eq. 16, or the exact one with `exact=True`) applied to the noise of the
    normalised points, and `ΔT`, `Δ(T'⁻¹)` from eq. 31, 33–35. Every term is formed in the
    normalised frame and mapped to pixels once.

    **Arguments:** as [`dlt_noise_jacobian`][] (including `mask`); `return_parts=True` returns
    `(Xi, Xi_direct, Xi_T)` with `Xi = Xi_direct + Xi_T`, where `Xi_T` collects every term that
    comes from the data dependence of `T`, `T'` (the centroid and scale, also as they move the
    normalised points). `Xi_T` vanishes at noise-free data (SPEC §3). `solver`: as for
    [`hetero_h.normalized_dlt`][]: `"moments"` (default, two rows) takes the inner Jacobian from
    the 9×9 normal matrix (no LAPACK; equal to the SVD route to ~1e-13), `"svd"` from the thin
    SVD of the design matrix (also used for `rows=3`). The default (eq. 16, two rows, moments,
    no parts) takes a short route of few XLA kernels (`_noise_jacobian.eq16_jacobian`); the moments route
    is accurate to ~eps·(s1/s8)² of the normalised design matrix (the normal matrix squares its
    condition number; the SVD route: ~eps·s1/s8), i.e. ~1e-14 at n ≥ 7 but up to ~1e-9 for
    ill-conditioned minimal (4-point) sets.

    **Returns:** `Xi` (9, 4n), equal to `jax.jacfwd` of `normalized_dlt` when `exact=True`.
    Degenerate configurations raise when eager and give NaN under `jit`, as the estimator does.
    """
    x, xp, rows, mask = checked_points(x, xp, rows, mask)
    no_t = skip_t(rows, exact, return_parts)
    if no_t and val.solver_arg(solver) == "moments":
        Xi, info = eq16_jacobian(x, xp, mask)
        if val.is_concrete(info.status) and int(info.status) == val.Status.DEGENERATE:
            raise ValueError(degenerate_message(info, x, xp, mask, normalized=True))
        return Xi
    nj = normalized_frame_jacobian(x, xp, rows, exact, mask, not no_t, val.solver_arg(solver))
    if not return_parts:  # eq. 25 is linear: apply it once to the sum
        return _nan_unless_ok(nj.pixel(nj.total), nj.info, "normalized_dlt", x, xp, mask, True)
    direct, t_terms = nj.pixel(nj.direct), nj.pixel(nj.t_terms)
    parts = (direct + t_terms, direct, t_terms)
    return tuple(_nan_unless_ok(p, nj.info, "normalized_dlt", x, xp, mask, True) for p in parts)


def autodiff_noise_jacobian(estimator, x: Float[Array, "n 2"], xp: Float[Array, "n 2"]) -> Float[Array, "9 4n"]:
    """`jax.jacfwd` of `estimator(x, xp) -> H (3, 3)`, arranged as a noise Jacobian (9, 4n).

    The independent route for checking the analytic Jacobians, e.g.
    `autodiff_noise_jacobian(hetero_h.normalized_dlt, x, xp)`.
    """
    Jx, Jxp = jax.jacfwd(estimator, argnums=(0, 1))(x, xp)  # (3, 3, n, 2) each
    return jnp.concatenate([Jx.reshape(9, -1, 2), Jxp.reshape(9, -1, 2)], axis=2).reshape(9, -1)


def homography_covariance(
    Xi: Float[Array, "9 4n"], *, sigma=None, sigmas=None, point_cov=None
) -> Float[Array, "9 9"]:
    """First-order covariance `C_h = Xi Π Xiᵀ` (eq. 23; eq. 24 for i.i.d. noise).

    **Arguments:**
    - `Xi`: (9, 4n) noise Jacobian from [`dlt_noise_jacobian`][] or
      [`normalized_dlt_noise_jacobian`][].
    - at most one of: `sigma` (i.i.d. σ on all four coordinates, eq. 24); `sigmas` = (σ1, σ2)
      per view; `point_cov` (n, 4, 4) per-point covariance over `(x1, x2, x'1, x'2)` (symmetric
      PSD). With none, unit noise (the covariance "up to scale" of §5.3).

    **Returns:** `C_h` (9, 9), symmetric PSD, rank ≤ 8 with `h` in its null space.
    """
    Xi = val.float_array("Xi", Xi)
    if Xi.ndim != 2 or Xi.shape[0] != 9 or Xi.shape[1] % 4:
        raise ValueError(f"Xi must have shape (9, 4n), got {tuple(Xi.shape)}")
    n = Xi.shape[1] // 4
    return covariance_product(Xi, noise_cov_blocks(n, Xi.dtype, sigma, sigmas, point_cov))


def covariance_product(Xi: Float[Array, "9 4n"], Pi: Float[Array, "n 4 4"]) -> Float[Array, "9 9"]:
    """`Ξ Π Ξᵀ` (eq. 23), symmetrised, of arrays the caller has checked (or computed: a failed
    fit's NaN blocks give a NaN covariance, not an error)."""
    n = Xi.shape[1] // 4
    # Ξ Π (9, 4n) as a broadcast product and sum (one fused loop), then one (9, 4n)(4n, 9)
    # matmul: XLA's CPU batched dot over n tiny 4×4 blocks costs 1.5× this alone, 3.7× under vmap
    XP = jnp.sum(Xi.reshape(9, n, 4, 1) * Pi[None], axis=2).reshape(9, 4 * n)
    C = jnp.matmul(XP, Xi.T, precision=_HI)
    return 0.5 * (C + C.T)


class RadialCorrection(eqx.Module):
    """Result of [`radial_correction`][] (§5.1.2, eq. 27–29).

    - `scale`: `1 − E(c)`, the factor by which the estimate's mean is shrunk along `h`.
    - `var_c`: `var(c)`, the variance in the 9th direction (along `h`).
    - `cov`: the corrected covariance, `C + var(c) h hᵀ` (9, 9).
    """

    scale: Float[Array, ""]
    var_c: Float[Array, ""]
    cov: Float[Array, "9 9"]

    def __repr__(self):
        return val.repr_fields("RadialCorrection", scale=self.scale, var_c=self.var_c)


def radial_correction(C: Float[Array, "9 9"], h: Float[Array, " 9"]) -> RadialCorrection:
    """The correction of §5.1.2 for the unit-norm constraint (eq. 27–29).

    With `λ_j ~ N(0, σ_j²)` the error components along the 8 principal directions of `C`,
    `c = ½ Σ λ_j²` (eq. 29) has `E(c) = ½ Σ σ_j² = ½ tr C` and `var(c) = ½ Σ σ_j⁴ = ½ ‖C‖_F²`.
    The report scales the normalised homography by `1 − c` and sets the 9th singular value of
    `C` (direction `h`) to `var(c)`.

    **Arguments:** `C` (9, 9) first-order covariance of the representative `h` (9,) (any scale
    and sign of `h` is accepted). Eagerly, `C` must have `h` as its null vector (`ValueError`
    otherwise: a covariance computed at another `h`, or in the `H₃₃ = 1` parameterisation);
    under `jit` the part ⟂ h, `P C P` with `P = I − h hᵀ`, is used.

    **Returns:** a [`RadialCorrection`][].
    """
    C = val.covariance("C", C, (9, 9))
    h = val.float_array("h", h)
    if h.shape != (9,):
        raise ValueError(f"h must have shape (9,), got {tuple(h.shape)}")
    val.check_cov_of("C", C, h, name_h="h")
    hn = h / jnp.linalg.norm(h)
    P = eye(9, dtype=C.dtype) - jnp.outer(hn, hn)
    Cp = P @ C @ P  # only the 8 directions ⟂ h carry σ_j²
    ec = 0.5 * trace(Cp)
    var_c = 0.5 * jnp.sum(Cp * Cp)
    return RadialCorrection(1.0 - ec, var_c, Cp + var_c * jnp.outer(hn, hn))


def transfer_jacobians(H: Float[Array, "3 3"], x: Float[Array, "n 2"]):
    """`(G, D)`: Jacobians of the transfer `π(H x)` per point with respect to `h` (n, 2, 9)
    and to `x` (n, 2, 2) (the linearisation of eq. 37–38), for the representative of `H`
    (any scale and sign is accepted: `G` belongs to the representative's parameterisation)."""
    H = val.homography_rep("H", H)
    x = val.points("x", x, min_points=1)
    return point_transfer_jacobians(H, x)


def point_noise_blocks(n, dtype, sigma=None, sigmas=None, point_cov=None):
    """The per-point noise covariance `Π_p` (n, 4, 4) of the fit points, from at most one of
    `sigma` (a number or a `NoiseLevel`), `sigmas` (σ1, σ2) or `point_cov` (n, 4, 4); unit
    noise when none is given. The one place that reads these arguments."""
    return noise_cov_blocks(n, dtype, sigma, sigmas, point_cov)


def propagate(GX, Pi):
    """`(G Ξ) Π (G Ξ)ᵀ` per query point: `GX` (q, 2, n, 4), `Π` (n, 4, 4) → (q, 2, 2)."""
    return jnp.einsum("qanc,ncd,qbnd->qab", GX, Pi, GX, precision=_HI)


def transfer_covariance(
    H: Float[Array, "3 3"],
    C: Float[Array, "9 9"] | None = None,
    x: Float[Array, "q 2"] | None = None,
    *,
    point_cov=None,
    Xi: Float[Array, "9 4n"] | None = None,
    sigma=None,
    sigmas=None,
    fit_point_cov=None,
) -> Float[Array, "q 2 2"]:
    """Predicted covariance (q, 2, 2) of the transferred points `π(H x_i)` in view 2.

    Two routes:
    - **from `C`** (9, 9), the covariance of the representative of `H` (checked: a covariance
      from another `H`, or in the `H₃₃ = 1` parameterisation, raises and says how to convert):
      `G_i C G_iᵀ`. Its accuracy is limited by `C` itself: far from the origin (≳ 1e4 px in
      float32, ≳ 1e6 px in float64) a 9×9 pixel-frame `C` already holds the cancellation, and
      a `PrecisionWarning` is raised in float32.
    - **from the noise Jacobian** `Xi=` (9, 4n) of the fit (and the fit points' noise: `sigma`,
      `sigmas` or `fit_point_cov` (n, 4, 4), as in [`homography_covariance`][]): `(G_i Ξ) Π
      (G_i Ξ)ᵀ`, the product formed in the order that keeps magnitudes together (SPEC, STYLE).
      `Fit.transfer_covariance` (of [`hetero_h.fit`][]) goes further and works in the fit's
      normalised frame; pass a `Fit` as `H` to use it (`transfer_covariance(fit, x)`).

    `point_cov` (q, 2, 2) adds `D_i Σ_i D_iᵀ`, the noise of the (held-out) points `x`
    themselves. To compare with an observed `x'_i`, add its own covariance in view 2.
    `H` may be given at any scale and sign.
    """
    if hasattr(H, "transfer_covariance") and hasattr(H, "Xi"):  # a Fit
        if x is None and C is not None:
            C, x = None, C
        if C is not None or Xi is not None:
            raise ValueError("transfer_covariance(fit, x): the Fit carries its own covariance; give no C or Xi")
        return H.transfer_covariance(x, point_cov=point_cov)
    H = val.homography_rep("H", H)
    if x is None:
        raise TypeError("transfer_covariance needs the points x")
    x = val.points("x", x, min_points=1)
    G, D = point_transfer_jacobians(H, x)
    if (C is None) == (Xi is None):
        raise ValueError("give exactly one of C (the 9×9 covariance of h) and Xi= (its noise Jacobian)")
    if C is not None:
        if sigma is not None or sigmas is not None or fit_point_cov is not None:
            raise ValueError("sigma, sigmas and fit_point_cov go with Xi=, not with C (already scaled)")
        C = val.covariance("C", C, (9, 9))
        val.check_cov_of("C", C, H)
        if C.dtype == jnp.float32:
            warnings.warn(
                "transfer_covariance from a 9×9 pixel-frame C in float32 cancels far from the "
                "origin (16× the true variance at a 1e4-px offset); pass Xi= or a Fit instead",
                PrecisionWarning,
                stacklevel=2,
            )
        out = jnp.einsum("pak,kl,pbl->pab", G, C, G, precision=_HI)
    else:
        Xi = val.float_array("Xi", Xi)
        if Xi.ndim != 2 or Xi.shape[0] != 9 or Xi.shape[1] % 4:
            raise ValueError(f"Xi must have shape (9, 4n), got {tuple(Xi.shape)}")
        val.check_jacobian_of("Xi", Xi, H)
        n = Xi.shape[1] // 4
        Pi = point_noise_blocks(n, Xi.dtype, sigma, sigmas, fit_point_cov)
        GX = jnp.einsum("qak,knc->qanc", G, Xi.reshape(9, n, 4), precision=_HI)
        out = propagate(GX, Pi)
    if point_cov is not None:
        S = val.covariance("point_cov", point_cov, (x.shape[0], 2, 2))
        out = out + jnp.einsum("pac,pcd,pbd->pab", D, S, D, precision=_HI)
    return 0.5 * (out + jnp.swapaxes(out, 1, 2))


__all__ = [
    "PrecisionWarning",
    "dlt_noise_jacobian",
    "normalized_dlt_noise_jacobian",
    "autodiff_noise_jacobian",
    "homography_covariance",
    "radial_correction",
    "RadialCorrection",
    "transfer_covariance",
    "transfer_jacobians",
    "normalized_jacobian",
    "NormalizedJacobian",
]
