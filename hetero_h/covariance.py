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

from . import _moments
from . import _validation as val
from ._nullspace import _svd
from .dlt import _design_matrix, design_matrix
from .geometry import residual_jacobian
from .normalization import _transform, centroid_and_scale, normalize_points

_HI = jax.lax.Precision.HIGHEST


class PrecisionWarning(UserWarning):
    """A computation whose accuracy in the given dtype cannot be trusted."""


def _null_vector_jacobian(x, xp, rows: int, exact: bool):
    """`(v9, Xi)`: the raw DLT null vector (SVD sign, unit norm) and its noise Jacobian
    (9, n, 4) with respect to the coordinates `x`, `xp` given (eq. 14–21)."""
    n = x.shape[0]
    U, s, V = _svd(design_matrix(x, xp, rows))  # padded to 9 rows for four points
    Ub = U.reshape(n, rows, 9)
    v9 = V[:, 8]
    J9 = residual_jacobian(v9.reshape(3, 3), x, xp, rows)  # (n, rows, 4): Ē^j v9
    c9 = jnp.einsum("pri,prj->ipj", Ub[:, :, :8], J9, precision=_HI)  # c^j_{i,9}, i < 9
    if exact:
        Ji = jax.vmap(lambda v: residual_jacobian(v.reshape(3, 3), x, xp, rows))(V[:, :8].T)
        c9_rev = jnp.einsum("pr,iprj->ipj", Ub[:, :, 8], Ji, precision=_HI)  # u9ᵀ Ē^j v_i
        coef = (s[:8, None, None] * c9 + s[8] * c9_rev) / (s[:8] ** 2 - s[8] ** 2)[:, None, None]
    else:
        coef = c9 / s[:8, None, None]  # eq. 21
    Xi = -jnp.einsum("ki,ipj->kpj", V[:, :8], coef, precision=_HI)
    return v9, Xi


def _null_vector_jacobian_moments(x, xp, exact: bool):
    """As [`_null_vector_jacobian`][] for two rows, from the 9×9 normal matrix `N = AᵀA` of the
    (normalised) points, with no SVD: `Xi = −(I − v9 v9ᵀ) K⁻¹ B`, where `B` (9, n, 4) holds
    `Aᵀ Ē^j v9` (`= s_i u_iᵀ Ē^j v9` in the basis of the v_i) and, for `exact`, the residual
    terms `(Ē^j)ᵀ A v9` (`= s9 u9ᵀ Ē^j v_i`), and `K⁻¹` restricted to v9⊥ is
    `Σ_{i<9} v_i v_iᵀ / λ_i` (eq. 16) or `/ (λ_i − λ9)` (exact): eq. 21 and SPEC §3 with
    `λ_i = s_i²`. O(n)."""
    n = x.shape[0]
    N = _moments.normal_matrix(x, xp)[0]
    v9, lam9 = _moments.smallest_eigenpairs(N)[:2]
    A = _design_matrix(x, xp, 2).reshape(n, 2, 9)
    J9 = residual_jacobian(v9.reshape(3, 3), x, xp, 2)  # (n, 2, 4): Ē^j v9
    B = jnp.einsum("pri,prj->ipj", A, J9, precision=_HI)
    if exact:
        r9 = jnp.einsum("pri,i->pr", A, v9, precision=_HI)  # A v9 = s9 u9
        basis = jnp.eye(9, dtype=x.dtype).reshape(9, 3, 3)
        Jb = jax.vmap(lambda E: residual_jacobian(E, x, xp, 2))(basis)  # (9, n, 2, 4), linear in h
        B = B + jnp.einsum("pr,kprj->kpj", r9, Jb, precision=_HI)
    return v9, _moments._pseudo_solve(N, v9, lam9, exact, B)


def _to_representative(h, dh):
    """Eq. 25 and the sign fix: tangent map of `h ↦ sign(det)·h/‖h‖` applied to `dh` (9, …)."""
    nrm = jnp.linalg.norm(h)
    hn = h / nrm
    sign = jnp.where(jnp.linalg.det(h.reshape(3, 3)) < 0, -1.0, 1.0).astype(h.dtype)
    flat = dh.reshape(9, -1)
    proj = flat - hn[:, None] * (hn @ flat)[None, :]
    return (sign / nrm * proj).reshape(dh.shape)


def _checked(x, xp, rows):
    x, xp = val.point_pair(x, xp)
    return x, xp, val.rows_arg(rows)


def dlt_noise_jacobian(
    x: Float[Array, "n 2"], xp: Float[Array, "n 2"], *, rows: int = 2, exact: bool = False
) -> Float[Array, "9 4n"]:
    """Noise Jacobian `Xi` (9, 4n) of the plain DLT (eq. 14–22 and 25), `Δh = Xi e`.

    **Arguments:**
    - `x`, `xp`: (n, 2) points (the data at which the analysis is evaluated), n ≥ 4.
    - `rows`: 2 or 3 rows per point, as in [`hetero_h.dlt`][].
    - `exact`: `False` for the report's eq. 16 (exact at zero residual); `True` for the exact
      derivative at the data (equals `jax.jacfwd` of `dlt`).

    **Returns:** `Xi` (9, 4n), columns ordered `(ε_i1, ε_i2, ε'_i1, ε'_i2)` per point; `Xi`
    is orthogonal to `h` (so `C_h` has rank 8 with null vector `h`, §5.1.2).
    """
    x, xp, rows = _checked(x, xp, rows)
    if x.dtype == jnp.float32 or xp.dtype == jnp.float32:
        warnings.warn(
            "dlt_noise_jacobian in float32: the raw DLT's design matrix in pixel coordinates has a "
            "condition number of ~1e6-1e8, so this covariance is not trustworthy in float32; use "
            "normalized_dlt_noise_jacobian or float64",
            PrecisionWarning,
            stacklevel=2,
        )
    v9, Xi = _null_vector_jacobian(x, xp, rows, exact)
    return _to_representative(v9, Xi).reshape(9, -1)


def _normalized_parts(x, xp, rows, exact, with_t_terms=True, solver="moments"):
    """`(h, direct, t_terms)`: the un-normalised `T'⁻¹ H̃ T` (9,), and its noise Jacobian split
    into the part with `T`, `T'` held fixed and the part through the random `T`, `T'`
    (eq. 31–35), each (9, n, 4). `with_t_terms=False` returns `t_terms = None`."""
    n = x.shape[0]
    c, l = centroid_and_scale(x)
    cp, lp = centroid_and_scale(xp)
    xc, xpc = x - c, xp - cp
    xn, xpn = normalize_points(x), normalize_points(xp)
    if solver == "moments" and rows == 2:
        v9, Xu = _null_vector_jacobian_moments(xn, xpn, exact)
    else:
        v9, Xu = _null_vector_jacobian(xn, xpn, rows, exact)
    Ht = v9.reshape(3, 3)
    T = _transform(c, l, inverse=False)
    Tpi = _transform(cp, lp, inverse=True)

    def sandwich(dHt):  # T'⁻¹ ΔH̃ T for a stack (9, n, k) of ΔH̃
        M = dHt.reshape(3, 3, -1)
        return jnp.einsum("ab,bcz,cd->adz", Tpi, M, T, precision=_HI).reshape(dHt.shape)

    # Direct part: normalised points move by ε/l, ε'/l' (T fixed).
    scale = jnp.stack([1 / l, 1 / l, 1 / lp, 1 / lp])
    direct = sandwich(Xu * scale)
    if not with_t_terms:
        return (Tpi @ Ht @ T).reshape(9), direct, None

    # Through T, T': Δu_k = −Δc/l + x̲_k Δ(1/l) with Δc = Σε/n (eq. 33) and
    # Δ(1/l) = −Σ x̲ᵀε / (2 n l³) (eq. 31); same for view 2.
    def via_points(B, xcent, lv):  # B (9, n, 2): ∂H̃/∂u for one view
        S = B.sum(axis=1)  # (9, 2)
        g = jnp.einsum("kpa,pa->k", B, xcent, precision=_HI)  # Σ_p B_p x̲_p
        return -S[:, None, :] / (lv * n) - g[:, None, None] * xcent[None] / (2 * n * lv**3)

    dHt_T = jnp.concatenate(
        [via_points(Xu[:, :, :2], xc, l), via_points(Xu[:, :, 2:], xpc, lp)], axis=2
    )
    t_terms = sandwich(dHt_T)

    # ΔT for each noise coordinate (eq. 34), and Δ(T'⁻¹) = −T'⁻¹ ΔT' T'⁻¹ (eq. 35).
    def delta_T(xcent, cv, lv):  # (n, 2, 3, 3)
        dd = -xcent / (2 * n * lv**3)  # ∂Δ(1/l)/∂ε_{k,a}
        dc = jnp.eye(2, dtype=x.dtype) / n  # ∂Δc/∂ε_{k,a}
        z = jnp.zeros_like(dd)
        r0 = jnp.stack([dd, z, -cv[0] * dd - dc[0][None] / lv], axis=-1)
        r1 = jnp.stack([z, dd, -cv[1] * dd - dc[1][None] / lv], axis=-1)
        return jnp.stack([r0, r1, jnp.zeros_like(r0)], axis=-2)

    dT = delta_T(xc, c, l)
    dTp = delta_T(xpc, cp, lp)
    HtT = Ht @ T
    left = jnp.einsum("ab,bc,pkcd->pkad", Tpi, Ht, dT, precision=_HI)  # T'⁻¹ H̃ ΔT
    right = -jnp.einsum("ab,pkbc,cd,de->pkae", Tpi, dTp, Tpi, HtT, precision=_HI)
    t_terms = t_terms + jnp.concatenate(
        [left.reshape(n, 2, 9).transpose(2, 0, 1), right.reshape(n, 2, 9).transpose(2, 0, 1)],
        axis=2,
    )
    h = (Tpi @ Ht @ T).reshape(9)
    return h, direct, t_terms


def normalized_dlt_noise_jacobian(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    rows: int = 2,
    exact: bool = False,
    return_parts: bool = False,
    solver: str = "moments",
):
    """Noise Jacobian `Xi` (9, 4n) of the normalised DLT (eq. 30–35, then eq. 25).

    `ΔH = Δ(T'⁻¹) H̃ T + T'⁻¹ ΔH̃ T + T'⁻¹ H̃ ΔT` (eq. 30), with `ΔH̃ = Ξ P e` (eq. 32) the inner
    DLT's Jacobian (eq. 16, or the exact one with `exact=True`) applied to the noise of the
    normalised points, and `ΔT`, `Δ(T'⁻¹)` from eq. 31, 33–35.

    **Arguments:** as [`dlt_noise_jacobian`][]; `return_parts=True` returns
    `(Xi, Xi_direct, Xi_T)` with `Xi = Xi_direct + Xi_T`, where `Xi_T` collects every term that
    comes from the data dependence of `T`, `T'` (the centroid and scale, also as they move the
    normalised points). `Xi_T` vanishes at noise-free data (SPEC §3). `solver`: as for
    [`hetero_h.normalized_dlt`][]: `"moments"` (default, two rows) takes the inner Jacobian from
    the 9×9 normal matrix (no SVD; equal to the SVD route to ~1e-13), `"svd"` from the thin
    SVD of the design matrix (also used for `rows=3`).

    **Returns:** `Xi` (9, 4n), equal to `jax.jacfwd` of `normalized_dlt` when `exact=True`.
    """
    x, xp, rows = _checked(x, xp, rows)
    if solver not in ("moments", "svd"):
        raise ValueError(f"solver must be 'moments' or 'svd', got {solver!r}")
    # With eq. 16 and two rows the T-terms vanish identically, at any data: T, T' move the
    # normalised points by an isotropic scaling and a translation, which maps the two-row
    # residual block of every point to a multiple of itself, so the induced ΔA v9 is A δh plus
    # a multiple of the residual A v9 = s9 u9, and eq. 16 (Σ_{i<9}) annihilates the latter.
    # (Tested to 1e-13; with three rows, or the exact derivative, they are O(residual).)
    skip_t = not (exact or rows == 3 or return_parts)
    h, direct, t_terms = _normalized_parts(x, xp, rows, exact, with_t_terms=not skip_t, solver=solver)
    if not return_parts:  # eq. 25 is linear: apply it once to the sum
        total = direct if skip_t else direct + t_terms
        return _to_representative(h, total).reshape(9, -1)
    direct = _to_representative(h, direct).reshape(9, -1)
    t_terms = _to_representative(h, t_terms).reshape(9, -1)
    return direct + t_terms, direct, t_terms


def autodiff_noise_jacobian(estimator, x: Float[Array, "n 2"], xp: Float[Array, "n 2"]) -> Float[Array, "9 4n"]:
    """`jax.jacfwd` of `estimator(x, xp) -> H (3, 3)`, arranged as a noise Jacobian (9, 4n).

    The independent route for checking the analytic Jacobians, e.g.
    `autodiff_noise_jacobian(hetero_h.normalized_dlt, x, xp)`.
    """
    Jx, Jxp = jax.jacfwd(estimator, argnums=(0, 1))(x, xp)  # (3, 3, n, 2) each
    return jnp.concatenate([Jx.reshape(9, -1, 2), Jxp.reshape(9, -1, 2)], axis=2).reshape(9, -1)


def _noise_cov_blocks(n, dtype, sigma, sigmas, point_cov):
    """Per-point noise covariance Π_p (n, 4, 4) from exactly one specification (or unit)."""
    given = [a is not None for a in (sigma, sigmas, point_cov)]
    if sum(given) > 1:
        raise ValueError("give at most one of sigma, sigmas, point_cov")
    if point_cov is not None:
        return val.covariance("point_cov", point_cov, (n, 4, 4))
    if sigmas is not None:
        s = val.positive("sigmas", jnp.asarray(sigmas, dtype) if not hasattr(sigmas, "dtype") else sigmas, shape=(2,))
        d = jnp.stack([s[0], s[0], s[1], s[1]]) ** 2
    else:
        s = jnp.asarray(1.0, dtype) if sigma is None else val.positive("sigma", sigma)
        d = jnp.full((4,), s**2, dtype)
    return jnp.broadcast_to(jnp.diag(d.astype(dtype)), (n, 4, 4))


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
    Pi = _noise_cov_blocks(n, Xi.dtype, sigma, sigmas, point_cov)
    Xb = Xi.reshape(9, n, 4)
    C = jnp.einsum("kpa,pab,lpb->kl", Xb, Pi, Xb, precision=_HI)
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


def radial_correction(C: Float[Array, "9 9"], h: Float[Array, " 9"]) -> RadialCorrection:
    """The correction of §5.1.2 for the unit-norm constraint (eq. 27–29).

    With `λ_j ~ N(0, σ_j²)` the error components along the 8 principal directions of `C`,
    `c = ½ Σ λ_j²` (eq. 29) has `E(c) = ½ Σ σ_j² = ½ tr C` and `var(c) = ½ Σ σ_j⁴ = ½ ‖C‖_F²`.
    The report scales the normalised homography by `1 − c` and sets the 9th singular value of
    `C` (direction `h`) to `var(c)`.

    **Arguments:** `C` (9, 9) first-order covariance, `h` (9,) the unit-norm estimate.

    **Returns:** a [`RadialCorrection`][].
    """
    C = val.covariance("C", C, (9, 9))
    h = val.float_array("h", h)
    if h.shape != (9,):
        raise ValueError(f"h must have shape (9,), got {tuple(h.shape)}")
    hn = h / jnp.linalg.norm(h)
    Cp = C - jnp.outer(hn, hn) * (hn @ C @ hn)  # only the 8 directions ⟂ h carry σ_j²
    ec = 0.5 * jnp.trace(Cp)
    var_c = 0.5 * jnp.sum(Cp * Cp)
    return RadialCorrection(1.0 - ec, var_c, Cp + var_c * jnp.outer(hn, hn))


def transfer_jacobians(H: Float[Array, "3 3"], x: Float[Array, "n 2"]):
    """`(G, D)`: Jacobians of the transfer `π(H x)` per point with respect to `h` (n, 2, 9)
    and to `x` (n, 2, 2) (the linearisation of eq. 37–38)."""
    xh = jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)
    a = xh @ H.T
    w = a[:, 2:3]
    y = a[:, :2] / w
    z = jnp.zeros_like(xh)
    G = jnp.stack(
        [jnp.concatenate([xh, z, -y[:, :1] * xh], 1), jnp.concatenate([z, xh, -y[:, 1:] * xh], 1)],
        axis=1,
    ) / w[:, :, None]
    D = (H[None, :2, :2] - y[:, :, None] * H[None, 2:3, :2]) / w[:, :, None]
    return G, D


def transfer_covariance(
    H: Float[Array, "3 3"], C: Float[Array, "9 9"], x: Float[Array, "n 2"], *, point_cov=None
) -> Float[Array, "n 2 2"]:
    """Predicted covariance (n, 2, 2) of the transferred points `π(H x_i)` in view 2.

    `G_i C G_iᵀ` from the uncertainty `C` of `h`, plus `D_i Σ_i D_iᵀ` when `point_cov` (n, 2, 2)
    gives the noise of the (held-out) points `x` themselves. To compare with an observed
    `x'_i`, add its own covariance in view 2.
    """
    H = val.homography("H", H)
    C = val.covariance("C", C, (9, 9))
    x = val.points("x", x, min_points=1)
    G, D = transfer_jacobians(H, x)
    out = jnp.einsum("pak,kl,pbl->pab", G, C, G, precision=_HI)
    if point_cov is not None:
        S = val.covariance("point_cov", point_cov, (x.shape[0], 2, 2))
        out = out + jnp.einsum("pac,pcd,pbd->pab", D, S, D, precision=_HI)
    return out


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
]
