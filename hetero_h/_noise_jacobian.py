"""The kernels of the first-order analysis of the DLT and the normalised DLT (eq. 14–35):
the null vector's noise Jacobian (SVD and normal-matrix routes), the normalised frame's
Jacobian with the terms of `T`, `T'` (eq. 30–35), the short eq. 16 route, the transfer
Jacobians (eq. 37–38) and the per-point noise blocks. [`hetero_h.covariance`][] is their public
face (checks, the status and NaN policy, pixel-frame results); `fit`, `noise_level`, `kcr`,
`optimal` and the joint frame call these kernels directly.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _moments
from . import _validation as val
from ._linalg import adjugate, det3, eye
from ._nullspace import _svd, dlt_status, masked_design_matrix
from .dlt import DLTInfo, moments_info, moments_info_of, svd_info
from .geometry import residual_jacobian
from .normalization import Frame, representative_tangent

_HI = jax.lax.Precision.HIGHEST


def null_vector_jacobian(x, xp, rows: int, exact: bool, mask=None):
    """`(v9, Xi)`: the raw DLT null vector (SVD sign, unit norm) and its noise Jacobian
    (9, n, 4) with respect to the coordinates `x`, `xp` given (eq. 14–21). Masked-out points
    have zero rows in `A`, hence zero rows in `U` and zero columns in `Xi`."""
    n = x.shape[0]
    U, s, V = _svd(masked_design_matrix(x, xp, rows, mask))  # padded to 9 rows for four points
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
    return v9, Xi, s


def null_vector_jacobian_moments(x, xp, exact: bool, mask=None):
    """As [`null_vector_jacobian`][] for two rows, from the 9×9 normal matrix `N = AᵀA` of the
    (normalised) points, with no SVD: `Xi = −(I − v9 v9ᵀ) K⁻¹ B`, where `B` (9, n, 4) holds
    `Aᵀ Ē^j v9` (`= s_i u_iᵀ Ē^j v9` in the basis of the v_i) and, for `exact`, the residual
    terms `(Ē^j)ᵀ A v9` (`= s9 u9ᵀ Ē^j v_i`), and `K⁻¹` restricted to v9⊥ is
    `Σ_{i<9} v_i v_iᵀ / λ_i` (eq. 16) or `/ (λ_i − λ9)` (exact): eq. 21 and SPEC §3 with
    `λ_i = s_i²`. O(n). Returns `(v9, Xi, moments)`, `moments` the arguments of
    `dlt.moments_info` after the points.

    The eigenproblem is [`hetero_h._moments.pinv_kernel`][]: one unbatched LAPACK `eigh` for
    one instance, the written-out solver under `vmap`. It equals the SVD route to ~1e-13 in the
    normalised frame."""
    n = x.shape[0]
    N, sc1, sc2 = _moments.normal_matrix(x, xp, None if mask is None else mask.astype(x.dtype))
    v9, lam9, lam8, steps, ok, X = _moments.pinv_kernel(N, exact)
    A = masked_design_matrix(x, xp, 2, mask).reshape(n, 2, 9)
    J9 = residual_jacobian(v9.reshape(3, 3), x, xp, 2)  # (n, 2, 4): Ē^j v9
    B = jnp.einsum("pri,prj->ipj", A, J9, precision=_HI)
    if exact:
        r9 = jnp.einsum("pri,i->pr", A, v9, precision=_HI)  # A v9 = s9 u9
        basis = eye(9, dtype=x.dtype).reshape(9, 3, 3)
        Jb = jax.vmap(lambda E: residual_jacobian(E, x, xp, 2))(basis)  # (9, n, 2, 4), linear in h
        B = B + jnp.einsum("pr,kprj->kpj", r9, Jb, precision=_HI)
    aux = jnp.stack([lam9, lam8, steps.astype(x.dtype), ok.astype(x.dtype)])
    return v9, -jnp.matmul(X, B.reshape(9, -1), precision=_HI).reshape(B.shape), (N, sc1, sc2, aux, v9)


def checked_points(x, xp, rows, mask):
    x, xp = val.point_pair(x, xp, mask=mask)
    mask = val.mask_arg(mask, x.shape[0])
    if mask is not None:  # padding never reaches the maths
        x, xp = jnp.where(mask[:, None], x, 0.0), jnp.where(mask[:, None], xp, 0.0)
    return x, xp, val.rows_arg(rows), mask


class NormalizedJacobian(eqx.Module):
    """The normalised DLT's first-order analysis in its own well-conditioned frame.

    - `frame`: the [`Frame`][hetero_h.normalization.Frame] of eq. 12 (§5.2.1) at the data.
    - `Ht`: the solution in normalised coordinates `T' H T⁻¹` (3, 3), SVD scale and sign.
    - `direct`, `t_terms`: (9, n, 4) derivatives of `T₀' H T₀⁻¹` (the normalised-frame
      matrix, `T₀`, `T₀'` frozen at the data, same scale as `Ht`) with respect to the pixel
      noise: `direct` with `T`, `T'` held fixed, `t_terms` through their data dependence (eq.
      31–35), or `None` when skipped. Magnitudes are O(1) whatever the pixel offset, so products
      formed here (the transfer covariance, ‖Q‖² of eq. 40) do not cancel.
    - `status`: the estimator's `DLTInfo`.
    """

    frame: Frame
    Ht: Float[Array, "3 3"]
    direct: Float[Array, "9 n 4"]
    t_terms: Float[Array, "9 n 4"] | None
    info: DLTInfo

    @property
    def total(self):
        return self.direct if self.t_terms is None else self.direct + self.t_terms

    def pixel(self, part):
        """`T₀'⁻¹ Δ T₀` of a normalised-frame stack (9, n, k), then eq. 25 (pixel representative)."""
        g = self.frame.xi_to_pixels(part)
        h = self.frame.to_pixels(self.Ht).reshape(9)
        return representative_tangent(h, g).reshape(9, -1)


def normalized_frame_jacobian(x, xp, rows, exact, mask=None, with_t_terms=True, solver="moments"):
    """The [`NormalizedJacobian`][] of the normalised DLT at `x`, `xp` (eq. 30–35); the inner
    Jacobian from the 9×9 normal matrix (`solver="moments"`, two rows, see `null_vector_jacobian_moments`) or the SVD."""
    n = x.shape[0]
    w = jnp.ones(n, x.dtype) if mask is None else mask.astype(x.dtype)
    k = jnp.sum(w)
    frame = Frame.of(x, xp, mask)
    (c, l), (cp, lp) = frame
    xc, xpc = (x - c) * w[:, None], (xp - cp) * w[:, None]
    xn, xpn = xc / l, xpc / lp
    if solver == "moments" and rows == 2:
        v9, Xu, mom = null_vector_jacobian_moments(xn, xpn, exact, mask)
        Ht = v9.reshape(3, 3)
        info = moments_info(x, xp, xn, xpn, *mom, mask)
    else:
        v9, Xu, s = null_vector_jacobian(xn, xpn, rows, exact, mask)
        Ht = v9.reshape(3, 3)
        s = jax.lax.stop_gradient(s)
        info = svd_info(dlt_status(x, xp, s, jax.lax.stop_gradient(Ht), mask), s)
    # Direct part: normalised points move by ε/l, ε'/l' (T fixed).
    direct = Xu * frame.noise_scales()
    if not with_t_terms:
        return NormalizedJacobian(frame, Ht, direct, None, info)

    # Through T, T': Δu_k = −Δc/l + x̲_k Δ(1/l) with Δc = Σε/n (eq. 33) and
    # Δ(1/l) = −Σ x̲ᵀε / (2 n l³) (eq. 31); same for view 2 (n = the kept points).
    def via_points(B, xcent, lv):  # B (9, n, 2): ∂H̃/∂u for one view
        S = B.sum(axis=1)  # (9, 2)
        g = jnp.einsum("kpa,pa->k", B, xcent, precision=_HI)  # Σ_p B_p x̲_p
        return (-S[:, None, :] / (lv * k) * w[None, :, None]
                - g[:, None, None] * xcent[None] / (2 * k * lv**3))

    t_terms = jnp.concatenate(
        [via_points(Xu[:, :, :2], xc, l), via_points(Xu[:, :, 2:], xpc, lp)], axis=2
    )

    # Eq. 34–35 in the normalised frame: Δ(T₀' T'⁻¹ H̃ T T₀⁻¹) = H̃ N − N' H̃ with
    # N = ΔT T₀⁻¹ = [[l Δ(1/l), 0, −Δc₁/l], [0, l Δ(1/l), −Δc₂/l], [0, 0, 0]] (the centroid's
    # magnitude cancels analytically, so no pixel-sized numbers appear).
    def n_matrices(xcent, lv):  # (n, 2, 3, 3): N for each noise coordinate of one view
        a = -xcent / (2 * k * lv**2)  # l Δ(1/l) per ε_{p,a}
        dc = -(eye(2, dtype=x.dtype) / (k * lv))[None] * w[:, None, None]  # −Δc/l
        z = jnp.zeros_like(a)
        r0 = jnp.stack([a, z, dc[:, :, 0]], axis=-1)
        r1 = jnp.stack([z, a, dc[:, :, 1]], axis=-1)
        return jnp.stack([r0, r1, jnp.zeros_like(r0)], axis=-2)

    N1, N2 = n_matrices(xc, l), n_matrices(xpc, lp)
    left = jnp.einsum("bc,pkcd->pkbd", Ht, N1, precision=_HI)  # H̃ N
    right = -jnp.einsum("pkbc,cd->pkbd", N2, Ht, precision=_HI)  # −N' H̃
    t_terms = t_terms + jnp.concatenate(
        [left.reshape(n, 2, 9).transpose(2, 0, 1), right.reshape(n, 2, 9).transpose(2, 0, 1)],
        axis=2,
    )
    return NormalizedJacobian(frame, Ht, direct, t_terms, info)


def pixel_map(frame, Ht):
    """`R` (9, 9) with `R vec(Δ) = ` [`NormalizedJacobian.pixel`][] of `Δ`: `vec(T₀'⁻¹ Δ T₀)`
    (`= (T₀'⁻¹ ⊗ T₀ᵀ) vec Δ`, row-major `vec`) followed by eq. 25 at `H = T₀'⁻¹ H̃ T₀`."""
    kron = frame.pixel_map()
    h = frame.to_pixels(Ht).reshape(9)
    nrm = jnp.linalg.norm(h)
    hn = h / nrm
    sign = jnp.where(det3(h.reshape(3, 3)) < 0, -1.0, 1.0).astype(h.dtype)
    return (sign / nrm) * (kron - hn[:, None] * jnp.matmul(hn, kron, precision=_HI)[None, :])


def _onehot(i, k, dtype):
    return jnp.asarray(np.eye(k)[i], dtype)


def frame_moments(x, xp, mask):
    """The normalised DLT's frames, normal matrix and status moments (a `_moments.Moments`) for
    ONE instance, in few XLA kernels: two variadic passes over the points (the centroids and
    largest |coordinate|; then the scatters about the centroids, the two-pass form that does
    not cancel at large offsets), the normalised design matrix `Ã` (2n, 9) as one elementwise
    kernel and `N = ÃᵀÃ` as one product. (The batched estimator forms `N` from 24 point
    moments instead, [`_moments.normalized_moments`][]; both equal `ÃᵀÃ` to rounding.)"""
    dt = x.dtype
    w = None if mask is None else mask.astype(dt)
    ext = [jnp.maximum(jnp.abs(x[:, 0]), jnp.abs(x[:, 1])), jnp.maximum(jnp.abs(xp[:, 0]), jnp.abs(xp[:, 1]))]
    terms = [x[:, 0], x[:, 1], xp[:, 0], xp[:, 1]] + ([] if w is None else [w])
    s, (amax1, amax2) = _moments.point_sums(terms, ext)
    k = jnp.asarray(x.shape[0], dt) if w is None else jax.lax.stop_gradient(s[4])
    kk = jnp.where(k > 0, k, 1.0)
    c, cp = jnp.stack([s[0], s[1]]) / kk, jnp.stack([s[2], s[3]]) / kk
    d, dp = x - c, xp - cp
    if w is not None:
        d, dp = d * w[:, None], dp * w[:, None]
    m, _ = _moments.point_sums([d[:, 0] ** 2, d[:, 0] * d[:, 1], d[:, 1] ** 2,
                                dp[:, 0] ** 2, dp[:, 0] * dp[:, 1], dp[:, 1] ** 2])
    l, lp = jnp.sqrt((m[0] + m[2]) / (2 * kk)), jnp.sqrt((m[3] + m[5]) / (2 * kk))
    a, b, u, v = d[:, 0] / l, d[:, 1] / l, dp[:, 0] / lp, dp[:, 1] / lp
    one = jnp.ones_like(a) if w is None else w
    xh = a[:, None] * _onehot(0, 3, dt) + b[:, None] * _onehot(1, 3, dt) + one[:, None] * _onehot(2, 3, dt)
    # the two rows per point: [0, −x̃ᵀ, v x̃ᵀ] and [x̃ᵀ, 0, −u x̃ᵀ], as (row, block) coefficients
    rb = (jnp.asarray([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0]], dt) + v[:, None, None] * jnp.asarray([[0.0, 0, 1], [0, 0, 0]], dt)
          + u[:, None, None] * jnp.asarray([[0.0, 0, 0], [0, 0, -1]], dt))
    A = (rb[:, :, :, None] * xh[:, None, None, :]).reshape(-1, 9)
    N = jnp.matmul(A.T, A, precision=_HI)
    sc1 = jnp.stack([m[0], m[1], m[2]]) / (l * l)
    sc2 = jnp.stack([m[3], m[4], m[5]]) / (lp * lp)
    stop = jax.lax.stop_gradient
    return _moments.Moments(c, l, cp, lp, N, stop(sc1), stop(sc2), k, amax1, amax2)


def eq16_columns(x, xp, frame, Ht, W, w):
    """`Ξ = W B` (9, 4n) of eq. 16 without forming `B`: `B` (9, n, 4) would collect `Ãᵀ Ē^j h̃`
    per point (the two-row DLT of the normalised points, `h̃ = vec H̃`) times the
    `(1/l, 1/l, 1/l', 1/l')` by which pixel noise moves the normalised points (T fixed), and
    `W = −R X` (9, 9). Per point, with `(α, β, γ) = H̃ x̃` and the residual
    `e = (v γ − β, α − u γ)`, `J = ∂e/∂(x, y, x', y')` (n, 2, 4) is affine in the pixel
    coordinates and `Ãᵀ J = [x̃ J₂; −x̃ J₁; x̃ (v J₁ − u J₂)]` (three blocks of three), so
    `Ξ_i = (v P₂ − P₁) J₁ + (P₀ − u P₂) J₂` with `P_c = W_c x̃_i` (9,) and `W_c` the c-th
    (9, 3) block of `W`. `(Q₁, Q₂)` are linear in the point features `Φ = (x̃, u x̃, v x̃)`, so
    they are one (18, 9)·(9, n) product, and the (9, 4n) result one elementwise pass of 3 flops
    per entry: no (9, 4n) `B` and no (9, 9)·(9, 4n) product, cheap under `vmap` too. `w` (n,)
    zeroes masked points. `W` may stack several (9, 9) maps, (9k, 9): the result is then the
    (9k, 4n) stack of their `Ξ`s, from the same per-point terms."""
    (c, l), (cp, lp) = frame
    H = Ht
    il, ilp = 1 / l, 1 / lp
    a, b = (x[:, 0] - c[0]) * il, (x[:, 1] - c[1]) * il
    u, v = (xp[:, 0] - cp[0]) * ilp, (xp[:, 1] - cp[1]) * ilp
    # (α, β, γ) = H̃ (a, b, 1); e1 = v γ − β, e2 = α − u γ; derivatives in pixels
    g = H[2, 0] * a + H[2, 1] * b + H[2, 2]
    z = jnp.zeros_like(a)
    J1 = jnp.stack([(v * H[2, 0] - H[1, 0]) * il, (v * H[2, 1] - H[1, 1]) * il, z, g * ilp], axis=1)
    J2 = jnp.stack([(H[0, 0] - u * H[2, 0]) * il, (H[0, 1] - u * H[2, 1]) * il, -g * ilp, z], axis=1)
    one = jnp.ones_like(a)
    if w is not None:
        a, b, one = a * w, b * w, w
    # Q1 = v P2 − P1, Q2 = P0 − u P2 are linear in the point features Φ = (x̃, u x̃, v x̃):
    # one (2r, 9)·(9, n) product (a kernel of its own, so the (9, 4n) pass below does 3 flops
    # per element instead of recomputing P for each of the 4 columns of a point)
    r = W.shape[0]
    Wb = W.reshape(r, 3, 3)  # (row, block c, component of x̃)
    zero = jnp.zeros_like(Wb[:, 0])
    Wq = jnp.concatenate([jnp.concatenate([-Wb[:, 1], zero, Wb[:, 2]], axis=1),
                          jnp.concatenate([Wb[:, 0], -Wb[:, 2], zero], axis=1)])  # (2r, 9)
    Phi = jnp.stack([a, b, one, u * a, u * b, u * one, v * a, v * b, v * one])  # (9, n)
    Q = jnp.matmul(Wq, Phi, precision=_HI)
    return (Q[:r, :, None] * J1[None] + Q[r:, :, None] * J2[None]).reshape(r, -1)


def eq16_jacobian(x, xp, mask):
    """The default route of [`normalized_dlt_noise_jacobian`][] (eq. 16, two rows, moments): the
    estimator's own moments and status ([`_moments.normalized_moments`][], `moments_info_of`),
    then `Ξ = W B` with `W = −R X` (9, 9) (`X` the inverse of `N` on `v9⊥`, `R` the pixel map)
    from one small product and one elementwise pass, [`eq16_columns`][] (the T-terms vanish here,
    `skip_t`). Returns `(Ξ, info)` with `Ξ` NaN unless the status is OK."""
    mo = frame_moments(x, xp, mask)
    v9, lam9, lam8, steps, ok, X = _moments.eigen_jacobian_kernel(mo.N)
    aux = jnp.stack([lam9, lam8, steps.astype(x.dtype), ok.astype(x.dtype)])
    info = moments_info_of(x, xp, mo, aux, v9, mask)
    frame, Ht = Frame(mo.c, mo.l, mo.cp, mo.lp), v9.reshape(3, 3)
    # the NaN policy on R, before the product: `W` is then the product's output, computed once;
    # a select on `W` itself would be fused into the (9, 4n) pass with the whole status logic
    # (XLA drops optimization barriers on CPU), which then ran once per element
    R = jnp.where(info.status == val.Status.OK, pixel_map(frame, Ht), jnp.nan)
    W = -jnp.matmul(R, X, precision=_HI)
    return eq16_columns(x, xp, frame, Ht, W, None if mask is None else mask.astype(x.dtype)), info


def skip_t(rows, exact, return_parts):
    # With eq. 16 and two rows the T-terms vanish identically, at any data: T, T' move the
    # normalised points by an isotropic scaling and a translation, which maps the two-row
    # residual block of every point to a multiple of itself, so the induced ΔA v9 is A δh plus
    # a multiple of the residual A v9 = s9 u9, and eq. 16 (Σ_{i<9}) annihilates the latter.
    # (Tested to 1e-13; with three rows, or the exact derivative, they are O(residual).)
    return not (exact or rows == 3 or return_parts)


def noise_cov_blocks(n, dtype, sigma, sigmas, point_cov):
    """Per-point noise covariance Π_p (n, 4, 4) from exactly one specification (or unit)."""
    given = [a is not None for a in (sigma, sigmas, point_cov)]
    if sum(given) > 1:
        raise ValueError("give at most one of sigma, sigmas, point_cov")
    if hasattr(sigma, "sigma1"):  # a NoiseLevel: its per-view levels (equal when λ = 1)
        sigma, sigmas = None, sigma
    if hasattr(sigmas, "sigma1"):
        sigmas = jnp.stack([sigmas.sigma1, sigmas.sigma2])
    if point_cov is not None:
        return val.covariance("point_cov", point_cov, (n, 4, 4))
    if sigmas is not None:
        s = val.positive("sigmas", jnp.asarray(sigmas, dtype) if not hasattr(sigmas, "dtype") else sigmas, shape=(2,))
        return view_noise_blocks(n, dtype, s)
    s = jnp.asarray(1.0, dtype) if sigma is None else val.sigma_arg("sigma", sigma)
    return view_noise_blocks(n, dtype, jnp.stack([s, s]))


def view_noise_blocks(n, dtype, s):
    """`Π_p = diag(σ1², σ1², σ2², σ2²)` (n, 4, 4) from the per-view levels `s` (2,), unchecked:
    for levels the library computed (σ̂ of eq. 40, NaN when the fit failed), not arguments."""
    d = jnp.stack([s[0], s[0], s[1], s[1]]).astype(dtype) ** 2
    return jnp.broadcast_to(jnp.diag(d), (n, 4, 4))


def point_transfer_jacobians(H, x):
    xh = jnp.concatenate([x, jnp.ones_like(x[:, :1])], axis=1)
    a = jnp.matmul(xh, H.T, precision=_HI)
    w = a[:, 2:3]
    y = a[:, :2] / w
    z = jnp.zeros_like(xh)
    G = jnp.stack(
        [jnp.concatenate([xh, z, -y[:, :1] * xh], 1), jnp.concatenate([z, xh, -y[:, 1:] * xh], 1)],
        axis=1,
    ) / w[:, :, None]
    D = (H[None, :2, :2] - y[:, :, None] * H[None, 2:3, :2]) / w[:, :, None]
    return G, D


def inverse_transfer_jacobians(H, y):
    """`(G, D)` of the inverse transfer `π(H⁻¹ y)` w.r.t. `h` (n, 2, 9) and `y` (n, 2, 2):
    `Δ(H⁻¹) = −H⁻¹ ΔH H⁻¹`, i.e. `G = −G_inv (H⁻¹ ⊗ H⁻ᵀ)` on row-major `vec`."""
    Hi = adjugate(H) / det3(H)
    Gi, D = point_transfer_jacobians(Hi, y)
    K = jnp.einsum("ac,db->abcd", Hi, Hi).reshape(9, 9)  # vec(Hi ΔH Hi) = K vec(ΔH)
    return -jnp.matmul(Gi, K, precision=_HI), D
