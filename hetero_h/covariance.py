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
import numpy as np
from jaxtyping import Array, Float

from . import _moments
from . import _validation as val
from ._eager import compiled_when_eager, cut_points
from ._linalg import adjugate
from ._nullspace import _svd
from .dlt import (
    DLTInfo,
    _design_matrix,
    _status,
    degenerate_message,
    moments_info,
    moments_info_of,
    svd_info,
)
from .geometry import residual_jacobian
from .normalization import Frame, representative_tangent

_HI = jax.lax.Precision.HIGHEST


class PrecisionWarning(UserWarning):
    """A computation whose accuracy in the given dtype cannot be trusted."""


def _null_vector_jacobian(x, xp, rows: int, exact: bool, mask=None):
    """`(v9, Xi)`: the raw DLT null vector (SVD sign, unit norm) and its noise Jacobian
    (9, n, 4) with respect to the coordinates `x`, `xp` given (eq. 14–21). Masked-out points
    have zero rows in `A`, hence zero rows in `U` and zero columns in `Xi`."""
    n = x.shape[0]
    U, s, V = _svd(_design_matrix(x, xp, rows, mask))  # padded to 9 rows for four points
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


def _null_vector_jacobian_moments(x, xp, exact: bool, mask=None):
    """As [`_null_vector_jacobian`][] for two rows, from the 9×9 normal matrix `N = AᵀA` of the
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
    A = _design_matrix(x, xp, 2, mask).reshape(n, 2, 9)
    J9 = residual_jacobian(v9.reshape(3, 3), x, xp, 2)  # (n, 2, 4): Ē^j v9
    B = jnp.einsum("pri,prj->ipj", A, J9, precision=_HI)
    if exact:
        r9 = jnp.einsum("pri,i->pr", A, v9, precision=_HI)  # A v9 = s9 u9
        basis = jnp.eye(9, dtype=x.dtype).reshape(9, 3, 3)
        Jb = jax.vmap(lambda E: residual_jacobian(E, x, xp, 2))(basis)  # (9, n, 2, 4), linear in h
        B = B + jnp.einsum("pr,kprj->kpj", r9, Jb, precision=_HI)
    aux = jnp.stack([lam9, lam8, steps.astype(x.dtype), ok.astype(x.dtype)])
    return v9, -jnp.matmul(X, B.reshape(9, -1), precision=_HI).reshape(B.shape), (N, sc1, sc2, aux, v9)


def _host_checks(x, xp, *, mask=None, **_):
    """The value checks of the noise Jacobians, on the host (`_eager`)."""
    val.point_pair(x, xp, mask=mask)


def _checked(x, xp, rows, mask):
    x, xp = val.point_pair(x, xp, mask=mask)
    mask = val.mask_arg(mask, x.shape[0])
    if mask is not None:  # padding never reaches the maths
        x, xp = jnp.where(mask[:, None], x, 0.0), jnp.where(mask[:, None], xp, 0.0)
    return x, xp, val.rows_arg(rows), mask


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
    x, xp, rows, mask = _checked(x, xp, rows, mask)
    if x.dtype == jnp.float32 or xp.dtype == jnp.float32:
        warnings.warn(
            "dlt_noise_jacobian in float32: the raw DLT's design matrix in pixel coordinates has a "
            "condition number of ~1e6-1e8, so this covariance is not trustworthy in float32; use "
            "normalized_dlt_noise_jacobian or float64",
            PrecisionWarning,
            stacklevel=2,
        )
    v9, Xi, s = _null_vector_jacobian(x, xp, rows, exact, mask)
    s = jax.lax.stop_gradient(s)
    Hn = jax.lax.stop_gradient(Frame.of(x, xp, mask).to_normalized(v9.reshape(3, 3)))
    info = svd_info(_status(x, xp, s, Hn, mask), s)
    Xi = representative_tangent(v9, Xi).reshape(9, -1)
    return _nan_unless_ok(Xi, info, "dlt", x, xp, mask, False)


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


def _normalized_frame_jacobian(x, xp, rows, exact, mask=None, with_t_terms=True, solver="moments"):
    """The [`NormalizedJacobian`][] of the normalised DLT at `x`, `xp` (eq. 30–35); the inner
    Jacobian from the 9×9 normal matrix (`solver="moments"`, two rows, see `_null_vector_jacobian_moments`) or the SVD."""
    n = x.shape[0]
    w = jnp.ones(n, x.dtype) if mask is None else mask.astype(x.dtype)
    k = jnp.sum(w)
    frame = Frame.of(x, xp, mask)
    (c, l), (cp, lp) = frame
    xc, xpc = (x - c) * w[:, None], (xp - cp) * w[:, None]
    xn, xpn = xc / l, xpc / lp
    if solver == "moments" and rows == 2:
        v9, Xu, mom = _null_vector_jacobian_moments(xn, xpn, exact, mask)
        Ht = v9.reshape(3, 3)
        info = moments_info(x, xp, xn, xpn, *mom, mask)
    else:
        v9, Xu, s = _null_vector_jacobian(xn, xpn, rows, exact, mask)
        Ht = v9.reshape(3, 3)
        s = jax.lax.stop_gradient(s)
        info = svd_info(_status(x, xp, s, jax.lax.stop_gradient(Ht), mask), s)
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
        dc = -(jnp.eye(2, dtype=x.dtype) / (k * lv))[None] * w[:, None, None]  # −Δc/l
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


def _pixel_map(frame, Ht):
    """`R` (9, 9) with `R vec(Δ) = ` [`NormalizedJacobian.pixel`][] of `Δ`: `vec(T₀'⁻¹ Δ T₀)`
    (`= (T₀'⁻¹ ⊗ T₀ᵀ) vec Δ`, row-major `vec`) followed by eq. 25 at `H = T₀'⁻¹ H̃ T₀`."""
    kron = frame.pixel_map()
    h = frame.to_pixels(Ht).reshape(9)
    nrm = jnp.linalg.norm(h)
    hn = h / nrm
    sign = jnp.where(jnp.linalg.det(h.reshape(3, 3)) < 0, -1.0, 1.0).astype(h.dtype)
    return (sign / nrm) * (kron - hn[:, None] * jnp.matmul(hn, kron, precision=_HI)[None, :])


def _onehot(i, k, dtype):
    return jnp.asarray(np.eye(k)[i], dtype)


def _frame_moments(x, xp, mask):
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


def _eq16_columns(x, xp, frame, Ht, W, w):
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


def _eq16_jacobian(x, xp, mask):
    """The default route of [`normalized_dlt_noise_jacobian`][] (eq. 16, two rows, moments): the
    estimator's own moments and status ([`_moments.normalized_moments`][], `moments_info_of`),
    then `Ξ = W B` with `W = −R X` (9, 9) (`X` the inverse of `N` on `v9⊥`, `R` the pixel map)
    from one small product and one elementwise pass, [`_eq16_columns`][] (the T-terms vanish here,
    `_skip_t`). Returns `(Ξ, info)` with `Ξ` NaN unless the status is OK."""
    mo = _frame_moments(x, xp, mask)
    v9, lam9, lam8, steps, ok, X = _moments.eigen_jacobian_kernel(mo.N)
    aux = jnp.stack([lam9, lam8, steps.astype(x.dtype), ok.astype(x.dtype)])
    info = moments_info_of(x, xp, mo, aux, v9, mask)
    frame, Ht = Frame(mo.c, mo.l, mo.cp, mo.lp), v9.reshape(3, 3)
    # the NaN policy on R, before the product: `W` is then the product's output, computed once;
    # a select on `W` itself would be fused into the (9, 4n) pass with the whole status logic
    # (XLA drops optimization barriers on CPU), which then ran once per element
    R = jnp.where(info.status == val.Status.OK, _pixel_map(frame, Ht), jnp.nan)
    W = -jnp.matmul(R, X, precision=_HI)
    return _eq16_columns(x, xp, frame, Ht, W, None if mask is None else mask.astype(x.dtype)), info


def _skip_t(rows, exact, return_parts):
    # With eq. 16 and two rows the T-terms vanish identically, at any data: T, T' move the
    # normalised points by an isotropic scaling and a translation, which maps the two-row
    # residual block of every point to a multiple of itself, so the induced ΔA v9 is A δh plus
    # a multiple of the residual A v9 = s9 u9, and eq. 16 (Σ_{i<9}) annihilates the latter.
    # (Tested to 1e-13; with three rows, or the exact derivative, they are O(residual).)
    return not (exact or rows == 3 or return_parts)


def normalized_jacobian(
    x, xp, *, rows: int = 2, exact: bool = False, mask=None, solver: str = "moments"
) -> NormalizedJacobian:
    """The normalised DLT's noise Jacobian in its normalised frame (a [`NormalizedJacobian`][]);
    what [`normalized_dlt_noise_jacobian`][] maps to pixels. For accurate products at large
    pixel offsets (transfer covariance, eq. 40)."""
    x, xp, rows, mask = _checked(x, xp, rows, mask)
    nj = _normalized_frame_jacobian(x, xp, rows, exact, mask, not _skip_t(rows, exact, False), val.solver_arg(solver))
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
    no parts) takes a short route of few XLA kernels, [`_eq16_jacobian`][]; the moments route
    is accurate to ~eps·(s1/s8)² of the normalised design matrix (the normal matrix squares its
    condition number; the SVD route: ~eps·s1/s8), i.e. ~1e-14 at n ≥ 7 but up to ~1e-9 for
    ill-conditioned minimal (4-point) sets.

    **Returns:** `Xi` (9, 4n), equal to `jax.jacfwd` of `normalized_dlt` when `exact=True`.
    Degenerate configurations raise when eager and give NaN under `jit`, as the estimator does.
    """
    x, xp, rows, mask = _checked(x, xp, rows, mask)
    skip_t = _skip_t(rows, exact, return_parts)
    if skip_t and val.solver_arg(solver) == "moments":
        Xi, info = _eq16_jacobian(x, xp, mask)
        if val.is_concrete(info.status) and int(info.status) == val.Status.DEGENERATE:
            raise ValueError(degenerate_message(info, x, xp, mask, normalized=True))
        return Xi
    nj = _normalized_frame_jacobian(x, xp, rows, exact, mask, not skip_t, val.solver_arg(solver))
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


def _noise_cov_blocks(n, dtype, sigma, sigmas, point_cov):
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
        d = jnp.stack([s[0], s[0], s[1], s[1]]) ** 2
    else:
        s = jnp.asarray(1.0, dtype) if sigma is None else val.sigma_arg("sigma", sigma)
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
    P = jnp.eye(9, dtype=C.dtype) - jnp.outer(hn, hn)
    Cp = P @ C @ P  # only the 8 directions ⟂ h carry σ_j²
    ec = 0.5 * jnp.trace(Cp)
    var_c = 0.5 * jnp.sum(Cp * Cp)
    return RadialCorrection(1.0 - ec, var_c, Cp + var_c * jnp.outer(hn, hn))


def transfer_jacobians(H: Float[Array, "3 3"], x: Float[Array, "n 2"]):
    """`(G, D)`: Jacobians of the transfer `π(H x)` per point with respect to `h` (n, 2, 9)
    and to `x` (n, 2, 2) (the linearisation of eq. 37–38), for the representative of `H`
    (any scale and sign is accepted: `G` belongs to the representative's parameterisation)."""
    H = val.homography_rep("H", H)
    x = val.points("x", x, min_points=1)
    return _transfer_jacobians(H, x)


def _transfer_jacobians(H, x):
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


def _inverse_transfer_jacobians(H, y):
    """`(G, D)` of the inverse transfer `π(H⁻¹ y)` w.r.t. `h` (n, 2, 9) and `y` (n, 2, 2):
    `Δ(H⁻¹) = −H⁻¹ ΔH H⁻¹`, i.e. `G = −G_inv (H⁻¹ ⊗ H⁻ᵀ)` on row-major `vec`."""
    Hi = adjugate(H) / jnp.linalg.det(H)
    Gi, D = _transfer_jacobians(Hi, y)
    K = jnp.einsum("ac,db->abcd", Hi, Hi).reshape(9, 9)  # vec(Hi ΔH Hi) = K vec(ΔH)
    return -jnp.matmul(Gi, K, precision=_HI), D


def point_noise_blocks(n, dtype, sigma=None, sigmas=None, point_cov=None):
    """The per-point noise covariance `Π_p` (n, 4, 4) of the fit points, from at most one of
    `sigma` (a number or a `NoiseLevel`), `sigmas` (σ1, σ2) or `point_cov` (n, 4, 4); unit
    noise when none is given. The one place that reads these arguments."""
    return _noise_cov_blocks(n, dtype, sigma, sigmas, point_cov)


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
    G, D = _transfer_jacobians(H, x)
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
