"""Joint estimation of the homographies of several planes between the same two views.

The homographies of `m` planes seen by two cameras are `H_i = K'(R − t v_iᵀ)K⁻¹` (eq. 2), i.e.
in any pair of image frames

$$H_i \\simeq A + b\\, w_i^\\top, \\qquad b = K' t \\ (\\text{up to scale}),$$

with one `A` (3×3) and one `b` (3,) shared by all planes and one `w_i` (3,) per plane (§2: the
homography matrix has rank 4). Using this *consistency* makes every homography more accurate
(SPEC §5). This module estimates the `H_i` jointly:

- [`constrained_dlt`][]: the DLT restricted to a subspace, `h = U β` (§4.2);
- [`joint_homographies`][]: all routes of the report and of SPEC §5 behind one function.

**Parameterisation and gauge.** `(A, b, w_1 … w_m)` has 3m + 12 numbers but 3m + 7 degrees of
freedom: `b → μ b, w_i → w_i / μ` (1), `A → A + b cᵀ, w_i → w_i − c` (3) and, since each `H_i`
is only defined up to scale, `A → λA, w_i → λ w_i` (1). The gauge is fixed in the parameters
used by the solvers: around a reference `(b₀, A₀)` with `‖b₀‖ = 1`, `b₀ᵀA₀ = 0`, `‖A₀‖_F = 1`,

$$b(\\delta_b) = \\frac{b_0 + N_b\\delta_b}{\\lVert b_0 + N_b\\delta_b\\rVert},\\qquad
  A(\\delta_A) = (I - b b^\\top)\\, N_b (Y_0 + N_Y \\delta_A),$$

`δ_b` (2) in the tangent plane of `b₀`, `δ_A` (5) orthogonal to `A₀` within `{A: b₀ᵀA = 0}`;
`w_i` (3 each) are free. So every Jacobian below has full column rank 3m + 7 and the normal
equations and the implicit derivative are regular. All joint fits work in *jointly*
normalised coordinates (§4.2: one `T` for all view-1 points, one `T'` for all view-2 points) and
return pixel-frame representatives (SPEC §1).

**The weighted fit ("weighted", SPEC §5).** The per-plane 2-row normalised DLT estimates
`h_i` and their first-order covariances `C_i = Ξ_i Π_i Ξ_iᵀ` (eq. 23, [`hetero_h.covariance`][])
are mapped into the joint frame (`h̃_i = rep(T' H_i T⁻¹)`, `C̃_i = J_i C_i J_iᵀ` with the 9×9
Jacobian `J_i` of that map) and

$$\\min_\\theta \\sum_i (\\tilde h_i - g_i(\\theta))^\\top \\tilde C_i^+ (\\tilde h_i - g_i(\\theta)),
  \\qquad g_i = \\mathrm{unit}(A + b w_i^\\top),$$

is solved with whitened residuals (`W_i` (9×9, rank 8) with `W_iᵀ W_i = C̃_i⁺`, from a
Cholesky factorisation, `_whitening`; `C̃_i` has rank 8 and `W_i h̃_i = 0`). Each model is taken in the tangent
plane of its estimate, `g_i = (μ_i A + b ω_iᵀ)` with `h̃_iᵀ g_i = 1` (the same as the unit
`g_i` to first order; the cost changes by a relative O(σ²)), so the residual `W_i (h̃_i − g_i)`
is linear in `(μ_i, ω_i)` under one linear constraint and the 4 unknowns of each
plane are eliminated in closed form (variable projection with the exact derivative,
[`_plane_fit`][]). The least-squares problem (optimistix's Gauss–Newton, Levenberg–Marquardt
when Gauss–Newton fails) has only the 7 gauge-fixed
unknowns of `(A, b)`: 9m residuals (8m independent), 7 unknowns, started at the best direction `b` of a
hemisphere grid; further starts only when the cost is implausible as a χ² value. The cost of
everything (fit and per-plane covariance blocks) is linear in `m`; no pair matrix and no
(9m, 9m) array is formed unless `return_cov="full"`.

**Maximum likelihood ("ml").** Consistent bundle adjustment: the unknowns are `(A, b, w_i)`
and a corrected point `x̂` per match, the cost `Σ ‖x − x̂‖² + ‖x' − π(H_i x̂)‖²` in pixels
(whitened by the point covariances when given). The corrected points are eliminated per point
(2 unknowns, closed-form 2×2 Gauss–Newton steps, the last one differentiable): the Schur
complement of the per-point blocks. Levenberg–Marquardt then runs on the 3m + 7 unknowns.

**Covariances** (`return_cov`). First order, in the representative's parameterisation of each
pixel-frame `H_i`. For "ml" the Schur complement `(J_redᵀ J_red)⁻¹` of the whitened problem
mapped through `∂vec(H_i)/∂θ`; for "weighted" the Gauss–Newton implicit derivative of the fit
(the `w_i` block eliminated, see `_weighted_cov`), which equals `jax.jacfwd` through the
solution at noise-free data. Absolute units: the noise level given (`sigma`, `sigmas`,
`point_cov`) or, when none is given, `σ̂²` of eq. 40 pooled over the independent per-plane fits,
`σ̂² = Σ_i ‖ς_i‖² / Σ_i ‖Q_i‖_F²` (2N − 8m degrees of freedom for N matches in all).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from . import _validation as val
from ._linalg import block_diag, householder_basis, mm, mv, solve_small, sqrt_psd
from ._nullspace import _svd, null_vector_and_singular_values
from .covariance import _checked, _normalized_frame_jacobian
from .dlt import _design_matrix, denormalize_with, representative
from .metrics import transfer_mse
from .noise_level import _noise_level_in_frame
from .normalization import _transform

__all__ = ["JointInfo", "constrained_dlt", "joint_homographies", "joint_normalization", "transfer_mse", "METHODS"]

_HI = jax.lax.Precision.HIGHEST


# Small products written as broadcast-multiply-and-sum (`fused=True`): for a few planes XLA fuses
# them with their neighbours, where a `dot` per tiny product is a kernel call of its own (on CPU
# about a microsecond each, most of the weighted fit's residual). For many planes the fused sums
# become slow reduction kernels (8× slower at m = 200 than batched `dot`s), so the plane count
# decides (`_FUSED_MAX_PLANES`). Float64 either way; the same values to rounding.
_FUSED_MAX_PLANES = 16


#: The routes of [`joint_homographies`][] and the fewest planes each needs.
METHODS = {"independent": 1, "svd": 4, "translation": 3, "wlra": 3, "weighted": 2, "ml": 2}
_RANK4_ROUTES = ("svd", "translation", "wlra")


class JointInfo(eqx.Module):
    """Diagnostics of a joint fit (a PyTree; under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status]: `OK`, `NONFINITE_INPUT`, `DEGENERATE` (a plane's
      DLT failed), `MAX_STEPS` (the solver hit `max_steps`; the last iterate is returned),
      `NONFINITE_RESULT`.
    - `plane_status` (m,): the status of each plane's own normalised DLT.
    - `steps`: solver steps taken, over all starts ("weighted": Gauss–Newton steps plus, where
      Gauss–Newton failed, Levenberg–Marquardt steps; "ml": also its own LM steps; 0 for the
      closed-form routes).
    - `cost`: the final cost in units of the noise factors (whitened sum of squares; for "ml"
      the bundle-adjustment cost, for "weighted" the Mahalanobis cost of SPEC §5; for the
      closed-form routes "independent", "svd", "translation", "wlra", which have no cost of
      their own, the Sampson χ² of the returned homographies against the matches: over the
      kept matches, `Σ_p e_pᵀ (J_p Π_p J_pᵀ)⁻¹ e_p` with `e_p` the 2-row algebraic residual of
      eq. 10, `J_p` its Jacobian in the four coordinates (eq. 18, App. C) and `Π_p` the point
      covariance given: `σ² I`, `diag(σ1², σ1², σ2², σ2²)`, `point_cov`, or `I` (pixels²) when
      none is given).
    - `sigma`: the noise level the covariances are scaled by (given, or pooled σ̂ of eq. 40;
      for `sigmas`/`point_cov` 1, as those are absolute already).
    - `starts`: number of starting points tried ("weighted", "ml": 1, or `n_starts` when the
      cost from the first was implausible as a χ² value; 1 for the other routes).
    - `chi2_per_dof`: `cost / sigma² / dof`, the cost in units of the noise level per degree of
      freedom (every route). About 1 (within `6·sqrt(2/dof)`) when the planes are consistent
      with one camera motion and the noise level and the route is efficient; far above 1 when
      the data reject the route's model (mislabelled or outlying matches, a "plane" that is not
      planar, a `sigma` too small, or a rank-4 route whose subspace does not fit). With no
      noise level given, `sigma` is the pooled σ̂ of eq. 40 of the independent per-plane fits
      (the weighted route's convention), so for "independent" it is ≈ 1 by construction and
      the other routes are measured against the independent fits' residuals. The rank-4
      routes are not efficient, so their value exceeds 1 on consistent data too (SPEC §5
      protocol, σ = 0.1 px given, mean of 30 draws: "translation" 3.4 and "wlra" 6.1 at
      3 planes × 20 points, "svd" 2.4 at 5 planes, against 1.02 for "independent"): a large
      value there says the route does not fit, not necessarily that the data are wrong. The
      status does not change with it: check it on data you do not trust.
    - `dof` (int): the degrees of freedom of `chi2_per_dof`, `5m − 7` for "weighted" (8 per
      plane estimate, less the 3m + 7 parameters of the consistent model) and `2N − p` for the
      other routes (N kept matches in all, 2 constraints each; p the route's free parameters:
      `8m` "independent", `3m + 7` "ml", "translation", "wlra" (the consistent model,
      `H_i ≃ A + b w_iᵀ`), `3m + 20` "svd" (any 4-dimensional subspace of ℝ⁹, 20, and 3 per
      plane)). Not clipped; `chi2_per_dof` divides by `max(dof, 1)`.
    """

    status: Int[Array, ""]
    plane_status: Int[Array, " m"]
    steps: Int[Array, ""]
    cost: Float[Array, ""]
    sigma: Float[Array, ""]
    starts: Int[Array, ""]
    chi2_per_dof: Float[Array, ""]
    dof: Int[Array, ""]


# --------------------------------------------------------------------------------------------
# input


def _noise_factors(m, n, dtype, sigma, sigmas, point_cov, mask=None):
    """Per-point factors `L` (m, n, 4, 4) with `L Lᵀ = Π_p`, their inverses (for whitening the
    ML residuals), and whether the level is absolute (given) rather than unit. Blocks at masked
    slots (`mask` (m, n)) are ignored (replaced by the identity; NaN padding included)."""
    given = [a is not None for a in (sigma, sigmas, point_cov)]
    if sum(given) > 1:
        raise ValueError("give at most one of sigma, sigmas, point_cov")
    if point_cov is not None:
        if not (hasattr(point_cov, "shape") and np.ndim(point_cov) == 4):
            point_cov = jnp.stack([jnp.concatenate(
                [jnp.asarray(c, dtype), jnp.broadcast_to(jnp.eye(4, dtype=dtype), (n - np.shape(c)[0], 4, 4))])
                for c in point_cov])
        P = val.covariance("point_cov", val.masked_blocks(point_cov, mask), (m, n, 4, 4))
        L = sqrt_psd(P.astype(dtype))
        if val.is_concrete(L):  # once per call, not inside a large vmap (SPEC §3)
            Li = jnp.asarray(np.linalg.pinv(np.asarray(L, np.float64)), dtype)
        else:
            Li = jnp.linalg.pinv(L)
        return L, Li, True
    if sigmas is not None:
        s = val.positive("sigmas", jnp.asarray(sigmas, dtype), shape=(2,))
        d = jnp.stack([s[0], s[0], s[1], s[1]])
        absolute = True
    else:
        s = jnp.asarray(1.0, dtype) if sigma is None else val.positive("sigma", sigma).astype(dtype)
        d = jnp.full((4,), s, dtype)
        absolute = sigma is not None
    eye = lambda v: jnp.broadcast_to(jnp.diag(v), (m, n, 4, 4))  # noqa: E731
    return eye(d), eye(1.0 / d), absolute


# --------------------------------------------------------------------------------------------
# per-plane estimates (2-row normalised DLT), covariances and the noise level


def _plane_estimate(x, xp, L, mask):
    """One plane (padded, `mask` (n,) its points): `(H, G, status, rss, q2)`: the normalised
    DLT of the kept points (pixel representative), the noise-weighted Jacobian `G = Ξ Π^{1/2}`
    (9, 4n; zero columns at padding), status, and eq. 40's `‖ς‖²`, `‖Q‖_F²`.

    One analysis of the normalised DLT in its own frame gives all three (the estimate, eq. 16's
    Jacobian, for which the T-terms vanish with two rows, and eq. 40's terms): what
    `normalized_dlt`, `normalized_dlt_noise_jacobian` and `estimate_noise_level` compute one
    by one (tested equal)."""
    x, xp, _, mask = _checked(x, xp, 2, mask)
    # a few planes per call: LAPACK's eigensolver beats the written-out iteration (built for large
    # batches) by ~700 small kernels per call
    nj = _normalized_frame_jacobian(x, xp, 2, False, mask, with_t_terms=False, eigen="lapack")
    ok = nj.info.status == val.Status.OK
    H = jnp.where(ok, representative(denormalize_with(nj.Ht, *nj.frame)), jnp.nan)
    # the weights and the noise level are held constant under differentiation (their data
    # dependence moves the fit only in proportion to the residuals, SPEC §3)
    nj = jax.lax.stop_gradient(nj)
    n = x.shape[0]
    cols = jnp.repeat(mask, 4)[None, :]
    Xi = jnp.where(cols & ok, nj.pixel(nj.direct), 0.0)
    # zero at padding whatever the padded noise factors hold (NaN included)
    X3 = Xi.reshape(9, n, 4)  # Ξ_p L_p per point as four multiply-adds (a dot per point is slow)
    G = jnp.where(cols, sum(X3[:, :, a, None] * L[None, :, a, :] for a in range(4)).reshape(9, 4 * n), 0.0)
    w = mask.astype(x.dtype)
    nl = _noise_level_in_frame(x, xp, w, nj.frame, nj.Ht, nj.direct.reshape(9, -1), jnp.ones((), x.dtype),
                               nj.info.status, nj.info.sv_ratio)
    return H, G, nj.info.status, nl.rss, nl.q_norm2


_plane_estimates = jax.jit(jax.vmap(_plane_estimate))
"""All planes (m, …) at once, eager or under `jit`/`vmap` (one compilation per padded shape):
`_plane_estimate` per plane on its masked points."""


def _masked_centroid_scale(x, mask):
    """Centroid and scale `l` of §5.2.1 over the points of all planes where `mask` is True."""
    w = mask.astype(x.dtype)[..., None]
    N = jnp.sum(w)
    c = jnp.sum(w * x, axis=(0, 1)) / N
    l = jnp.sqrt(jnp.sum(w * (x - c) ** 2) / (2 * N))
    return c, l


def _joint_frame(x, xp, mask):
    """`(T, T⁻¹, T', T'⁻¹)` of the joint normalisation (§4.2), closed form."""
    c, l = _masked_centroid_scale(x, mask)
    cp, lp = _masked_centroid_scale(xp, mask)
    return (_transform(c, l, False), _transform(c, l, True), _transform(cp, lp, False), _transform(cp, lp, True))


def _to_frame(H, Tl, Tr):
    """`rep(Tl H Tr)` as a vector (9,)."""
    return representative(jnp.matmul(Tl, jnp.matmul(H, Tr, precision=_HI), precision=_HI)).reshape(9)


def _whitening(G, h):
    """`(W (9, 9), V (9, 9))` with `Wᵀ W = C⁺` and `V Vᵀ = C` for `C = G Gᵀ` of rank 8 whose
    null vector is `h` (9,) (the estimate: a representative's Jacobian `G` (9, k) is orthogonal
    to it). With `P = I − ĥĥᵀ` (`ĥ = h/‖h‖`) and the Cholesky factor `L` of the regular
    `C + s ĥĥᵀ` (`s = tr C / 8`): `W = L⁻¹ P`, `V = P L`. Both have rank 8 (`W h = 0`), so
    `‖W d‖² = dᵀ C⁺ d` for every `d`. A 9×9 Cholesky factorisation per plane: cheaper than
    the thin SVD of `Gᵀ` (k × 9) it replaces, and equal to it to ~1e-13 relative here (`C`
    squares the condition number of `G`, 40–130 in the jointly normalised frame)."""
    C = jnp.matmul(G, G.T, precision=_HI)
    u = h / jnp.linalg.norm(h)
    P = jnp.eye(9, dtype=G.dtype) - jnp.outer(u, u)
    L = jnp.linalg.cholesky(C + (jnp.trace(C) / 8) * jnp.outer(u, u))
    return jax.scipy.linalg.solve_triangular(L, P, lower=True), jnp.matmul(P, L, precision=_HI)


def _prepare(x, xp, mask, L):
    """Per-plane estimates, the joint frame, the joint-frame estimates `h̃_i` and whitening `W_i`."""
    H, G, st, rss, q2 = _plane_estimates(x, xp, L, mask)
    return dict(H=H, G=G, status=st, **_to_joint_frame(x, xp, mask, H, G, rss, q2))


@jax.jit
def _to_joint_frame(x, xp, mask, H, G, rss, q2):
    T, Ti, Tp, Tpi = _joint_frame(x, xp, mask)
    to_joint = lambda h: _to_frame(h.reshape(3, 3), Tp, Ti)  # noqa: E731
    ht = jax.vmap(to_joint)(H.reshape(-1, 9))
    J = jax.vmap(jax.jacfwd(to_joint))(H.reshape(-1, 9))  # (m, 9, 9)
    Gt = jnp.einsum("mij,mjk->mik", J, G, precision=_HI)
    # The weights are held constant under differentiation: their data dependence moves the
    # estimate only in proportion to the residuals (zero at noise-free data, SPEC §3).
    Gt = jax.lax.stop_gradient(Gt)
    W, V = jax.vmap(_whitening)(Gt, ht)
    sig2 = jnp.sum(rss) / jnp.sum(q2)
    return dict(ht=ht, W=W, V=V, Gt=Gt, sig2=sig2, T=T, Ti=Ti, Tp=Tp, Tpi=Tpi)


# --------------------------------------------------------------------------------------------
# gauge-fixed parameterisation of (A, b)


class _Frame(eqx.Module):
    """Reference `(b₀, A₀)` of the gauge-fixed parameters (module docstring)."""

    b0: Array  # (3,)
    Nb: Array  # (3, 2)
    Y0: Array  # (6,) A₀ = N_b Y₀ (2×3), unit
    NY: Array  # (6, 5)

    @staticmethod
    def make(b, A):
        b0 = b / jnp.linalg.norm(b)
        Nb = householder_basis(b0)
        Y0 = mm(Nb.T, A).reshape(6)
        Y0 = Y0 / jnp.linalg.norm(Y0)
        return _Frame(b0, Nb, Y0, householder_basis(Y0))

    def ab(self, p):
        """`(A (3, 3), b (3,))` for the 7 gauge parameters `p = (δ_b, δ_A)`."""
        b = self.b0 + mv(self.Nb, p[:2])
        b = b / jnp.linalg.norm(b)
        A = mm(self.Nb, (self.Y0 + mv(self.NY, p[2:7])).reshape(2, 3))
        A = A - jnp.outer(b, jnp.sum(b[:, None] * A, axis=0))
        return A, b


# --------------------------------------------------------------------------------------------
# starting points


def _hemisphere(k, dtype):
    """`k` near-uniform unit vectors with z ≥ 0 (Fibonacci lattice)."""
    i = np.arange(k) + 0.5
    z = 1 - i / k
    r = np.sqrt(1 - z**2)
    phi = np.pi * (3 - np.sqrt(5)) * i
    return jnp.asarray(np.stack([r * np.cos(phi), r * np.sin(phi), z], 1), dtype)


def _top_eigen(S):
    """`(tr S − λ_max, unit eigenvector)` of a small PSD `S` by 8 power iterations from its
    column of largest diagonal entry."""
    v = S[:, jnp.argmax(jnp.diagonal(S))]

    def body(_, v):
        v = S @ v
        return v / jnp.linalg.norm(v)

    v = jax.lax.fori_loop(0, 8, body, v / jnp.linalg.norm(v), unroll=True)
    return jnp.trace(S) - v @ S @ v, v


def _rank1_fit(Q):
    """Rank-1 fit of the columns of `Q` (k, m): `(residual, unit direction)`."""
    return _top_eigen(jnp.matmul(Q, Q.T, precision=_HI))


def _start_from_b(b, ht):
    """`(A, b)` for a direction `b`: `A = N_b Y` with `Y` the rank-1 fit of the `N_bᵀ H̃_i`
    (every `H̃_i ∝ A + b w_iᵀ` projects to a multiple of `N_bᵀ A`)."""
    Nb = householder_basis(b / jnp.linalg.norm(b))
    Q = jnp.einsum("ja,mjk->mak", Nb, ht.reshape(-1, 3, 3)).reshape(-1, 6).T
    _, y = _rank1_fit(Q)
    return Nb @ y.reshape(2, 3), b


def _grid_starts(ht, k_grid: int, n_starts: int):
    """The `n_starts` best directions `b` of a hemisphere grid for the unweighted rank-1
    residual of the projected homographies (local minima taken apart by at least 20°).

    For a direction `b` the projected homographies `N_bᵀ H̃_i` (2×3, as the columns of `Q`
    (6, m)) give the residual `tr S − λ_max(S)` of `S = Q Qᵀ = (N_bᵀ ⊗ I₃) R (N_b ⊗ I₃)` with
    `R = Σ_i h̃_i h̃_iᵀ` (9×9, formed once): the grid costs O(1) in `m` per direction."""
    B = _hemisphere(k_grid, ht.dtype)
    R = jnp.einsum("mi,mj->ij", ht, ht, precision=_HI).reshape(3, 3, 3, 3)

    def res(b):
        Nb = householder_basis(b)
        S = jnp.einsum("aA,cB,akcl->AkBl", Nb, Nb, R, precision=_HI).reshape(6, 6)
        return _top_eigen(S)[0]

    r = jax.vmap(res)(B)
    picks = []
    cos_sep = np.cos(np.deg2rad(20.0))
    for _ in range(n_starts):
        i = jnp.argmin(r)
        picks.append(B[i])
        r = jnp.where(jnp.abs(B @ B[i]) > cos_sep, jnp.inf, r)
    return jnp.stack(picks)


# --------------------------------------------------------------------------------------------
# the weighted (η-space) fit


def _plane_fit(A, b, ht, W, fused=True):
    """One plane for fixed `(A, b)`, in closed form: `g = μ A + b ωᵀ` (4 unknowns `u = (μ, ω)`)
    minimising `‖W (h̃ − g)‖²` subject to `h̃ᵀ g = 1` (the model in the tangent plane of `h̃`).
    With `y = W h̃` (0 at the data, since `W h̃ = 0`, but not under differentiation: `W` is held
    fixed), `Z = W [vec A, b ⊗ I₃]` (9, 4) and `c = [h̃ᵀ vec A, bᵀ H̃]` the constraint is
    `cᵀ u = 1`: `u = c/‖c‖² + N_c v` with `N_c` (4, 3) an orthonormal basis of `c⊥` and `v` the
    least-squares solution of `(Z N_c) v ≈ y − Z c/‖c‖²` (3×3 normal equations, closed form).
    This stays well conditioned at consistent data, where `Z` has a null vector (the exact
    model) and `Zᵀ Z` is singular. Returns `(r (9,), u (4,))`, `r = y − Z u`. `fused`: how the
    small products are formed (`_linalg.mv`)."""
    mvf = functools.partial(mv, fused=fused)
    mmf = functools.partial(mm, fused=fused)
    WB = mvf(jnp.swapaxes(W.reshape(-1, 3, 3), 1, 2), b)  # W (b ⊗ I₃), row-major vec
    Z = jnp.concatenate([mvf(W, A.reshape(9))[:, None], WB], axis=1)
    c = jnp.concatenate([jnp.sum(ht * A.reshape(9))[None], jnp.sum(b[:, None] * ht.reshape(3, 3), axis=0)])
    c2 = jnp.sum(c * c)
    Nc = householder_basis(c / jnp.sqrt(c2))
    u0 = c / c2
    r0 = mvf(W, ht) - mvf(Z, u0)
    B = mmf(Z, Nc)
    v = solve_small(mmf(B.T, B), mvf(B.T, r0))
    return r0 - mvf(B, v), u0 + mvf(Nc, v)


def _plane_model(A, b, u):
    """`μ A + b ωᵀ` (3, 3) for `u = (μ, ω)`."""
    return u[0] * A + jnp.outer(b, u[1:])


def _weighted_residuals(p, args):
    """Reduced residuals (9m,; rank 8 per plane): each plane's `(μ, ω)` eliminated in closed form (variable
    projection, exact derivative)."""
    frame, ht, W = args
    A, b = frame.ab(p)
    fused = ht.shape[0] <= _FUSED_MAX_PLANES
    return jax.vmap(lambda h, Wi: _plane_fit(A, b, h, Wi, fused)[0])(ht, W).reshape(-1)


def _lm(fn, y0, args, max_steps, rtol, atol):
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(fn, solver, y0, args=args, max_steps=max_steps, throw=False)
    return sol.value, val.solver_status(sol.result), sol.stats["num_steps"]


#: Gauss–Newton steps tried before Levenberg–Marquardt takes over (`_gauss_newton_or_lm`).
GN_STEPS = 20


def _gauss_newton_or_lm(fn, y0, args, max_steps, rtol, atol):
    """Gauss–Newton from `y0`, kept when it converged (optimistix's Cauchy test) to a finite
    cost no larger than the start's; otherwise Levenberg–Marquardt from `y0`. From the good
    starts of the weighted fit GN converges in 6–9 steps of about half the cost of an LM step
    (no trust-region bookkeeping or rejected steps), measured on the SPEC §5 protocol; the LM
    fallback keeps the damped solver's robustness for poor starts. Both are bounded
    (`min(max_steps, GN_STEPS)`, then `max_steps`) and differentiable through the solution
    (implicit adjoint). Under `vmap` the `cond` becomes a select and both run.
    Returns `(y, status, steps, cost)`: the status of the solver whose solution is returned,
    the steps of both, and the cost `‖fn(y)‖²` (`inf` when not finite)."""
    gn = optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(fn, gn, y0, args=args, max_steps=min(max_steps, GN_STEPS), throw=False)

    def cost(y):
        r = fn(y, args)
        return jnp.where(jnp.all(jnp.isfinite(r)), jnp.sum(r**2), jnp.inf)

    c, c0 = jax.vmap(cost)(jnp.stack([sol.value, y0]))  # one trace of the residual for both
    ok = (sol.result == optx.RESULTS.successful) & (c <= c0) & jnp.isfinite(c)
    k = jnp.asarray(sol.stats["num_steps"], jnp.int32)

    def lm(_):
        y, st, k_lm = _lm(fn, y0, args, max_steps, rtol, atol)
        return y, st, k + jnp.asarray(k_lm, jnp.int32), cost(y)

    return jax.lax.cond(ok, lambda _: (sol.value, jnp.asarray(val.Status.OK, jnp.int32), k, c), lm, None)


def _chi2_plausible(cost, dof):
    """`cost ≤ dof + 6 √(2 dof)`: a χ²_dof value, not a local minimum (the rule of
    `rank4.translation_direction`)."""
    return cost <= dof + 6.0 * np.sqrt(2.0 * dof)


def _fit_weighted(ht, W, starts, sig2, max_steps, rtol, atol):
    """The least-squares fit from the starts in turn (a `scan`, so one compiled solver), each tried only while
    the best cost so far, in units of `sig2`, is implausible as a χ² value with
    8m − (3m + 7) degrees of freedom (a local minimum): usually the first start only. The
    solution of least cost. Returns `(frame, p, status, steps, cost, starts_tried)`."""
    m = ht.shape[0]
    dof = 5 * m - 7

    def one(b):
        A0, b0 = _start_from_b(b, ht)
        frame = _Frame.make(b0, A0)
        p, st, k, cost = _gauss_newton_or_lm(_weighted_residuals, jnp.zeros(7, ht.dtype), (frame, ht, W),
                                             max_steps, rtol, atol)
        A, b = frame.ab(p)
        return A, b, st, jnp.asarray(k, jnp.int32), cost

    def body(carry, b):
        best, tried = carry
        done = (tried > 0) & (_chi2_plausible(best[4] / sig2, dof) | (dof <= 0))

        def run(_):
            cand = one(b)
            better = cand[4] < best[4]
            pick = jax.tree.map(lambda c, o: jnp.where(better, c, o), cand[:3], best[:3])
            return (*pick, best[3] + cand[3], jnp.minimum(cand[4], best[4])), tried + 1

        return jax.lax.cond(done, lambda _: carry, run, None), None

    d = ht.dtype
    init = ((jnp.zeros((3, 3), d), starts[0], jnp.asarray(val.Status.NONFINITE_RESULT, jnp.int32),
             jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, d)), jnp.zeros((), jnp.int32))
    ((A, b, st, k, cost), tried), _ = jax.lax.scan(body, init, starts)
    frame = _Frame.make(b, A)  # re-centred at the solution: p = 0 there
    return frame, jnp.zeros(7, d), st, k, cost, tried


def _weighted_solution(frame, ht, W):
    """`(μ_i, ω_i)` (m, 4) at `p = 0`."""
    A, b = frame.ab(jnp.zeros(7, ht.dtype))
    fused = ht.shape[0] <= _FUSED_MAX_PLANES
    return jax.vmap(lambda h, Wi: _plane_fit(A, b, h, Wi, fused)[1])(ht, W)


def _plane_out(frame, p, h, Wi, Tpi, T, fused=True):
    """`(r_i, out_i)`: the reduced residual (9,) and the pixel-frame representative (9,) of
    one plane as functions of the gauge parameters `p` and the joint-frame estimate `h̃_i`."""
    A, b = frame.ab(p)
    r, u = _plane_fit(A, b, h, Wi, fused)
    return r, _to_frame(_plane_model(A, b, u), Tpi, T)


def _weighted_cov(frame, ht, W, V, Tpi, T):
    """First-order covariance factors of the weighted fit, in units of the weights
    (`Δh̃_i = V_i ζ_i`, `ζ_i` white, `V_i Vᵢᵀ = C̃_i`). With `J_i = ∂r_i/∂p`, `D_i = ∂r_i/∂h̃_i`,
    `E_i = ∂out_i/∂p`, `F_i = (∂out_i/∂h̃_i) V_i` and `S = Σ J_iᵀ J_i` (Gauss–Newton, exact
    at zero residual): `Δp = −Σ_k P_k ζ_k` with `P_k = S⁻¹ J_kᵀ D_k V_k` (7, 9), and
    `Δout_i = −E_i Δp … = Σ_k (δ_ik F_i − E_i P_k) ζ_k`, so

    `Cov_ij = E_i G E_jᵀ − E_i Z_j − Z_iᵀ E_jᵀ + δ_ij F_i F_iᵀ`, `G = Σ_k P_k P_kᵀ`, `Z_k = P_k F_kᵀ`.

    Everything is per plane (O(m)); the (9m, 9m) matrix only when asked for.
    Returns `(E (m, 9, 7), G (7, 7), Z (m, 7, 9), F (m, 9, 9))`."""
    p = jnp.zeros(7, ht.dtype)
    fused = ht.shape[0] <= _FUSED_MAX_PLANES

    def blocks(h, Wi, Vi):
        (Jp, Jh), (Ep, Eh) = jax.jacfwd(_plane_out, argnums=(1, 2))(frame, p, h, Wi, Tpi, T, fused)
        return Jp, jnp.matmul(Jh, Vi, precision=_HI), Ep, jnp.matmul(Eh, Vi, precision=_HI)

    J, DV, E, F = jax.vmap(blocks)(ht, W, V)
    S = jnp.einsum("mra,mrb->ab", J, J, precision=_HI)
    Si = jnp.linalg.inv(S)  # 7×7, once per fit (not inside a vmap)
    P = jnp.einsum("ab,mrb,mrk->mak", Si, J, DV, precision=_HI)
    G = jnp.einsum("mak,mbk->ab", P, P, precision=_HI)
    Z = jnp.einsum("mak,mik->mai", P, F, precision=_HI)
    return E, G, Z, F


def _weighted_cov_assemble(E, G, Z, F, full: bool):
    """The covariance of [`_weighted_cov`][]: per-plane blocks (m, 9, 9), or (9m, 9m)."""
    FF = jnp.einsum("mik,mjk->mij", F, F, precision=_HI)
    if not full:
        EZ = jnp.einsum("mia,maj->mij", E, Z, precision=_HI)
        return jnp.einsum("mia,ab,mjb->mij", E, G, E, precision=_HI) - EZ - jnp.swapaxes(EZ, 1, 2) + FF
    m = E.shape[0]
    Ef = E.reshape(9 * m, 7)
    EZ = Ef @ jnp.swapaxes(Z, 0, 1).reshape(7, 9 * m)
    return Ef @ G @ Ef.T - EZ - EZ.T + block_diag(FF)


# --------------------------------------------------------------------------------------------
# maximum likelihood (consistent bundle adjustment)


def _ml_point_residual(H, u, x, xp, Li, lv):
    """Whitened pixel residual (4,) of one match for the corrected normalised point `u` (2,)."""
    (c, l), (cp, lp) = lv
    y = H @ jnp.append(u, 1.0)
    r = jnp.concatenate([x - (c + l * u), xp - (cp + lp * y[:2] / y[2])])
    return Li @ r


def _ml_point_jacobian(H, u, Li, lv):
    """`∂r/∂u` (4, 2) of [`_ml_point_residual`][], closed form."""
    (c, l), (cp, lp) = lv
    y = H @ jnp.append(u, 1.0)
    Dpi = jnp.stack([jnp.stack([1 / y[2], 0.0 * y[2], -y[0] / y[2] ** 2]),
                     jnp.stack([0.0 * y[2], 1 / y[2], -y[1] / y[2] ** 2])])
    J = jnp.concatenate([-l * jnp.eye(2, dtype=u.dtype), -lp * (Dpi @ H[:, :2])], axis=0)
    return Li @ J


def _ml_correct(H, x, xp, Li, lv, iters):
    """Corrected point of one match: Gauss–Newton on 2 unknowns (closed-form 2×2 solves),
    `iters` steps not differentiated, then one differentiable step."""
    (c, l), _ = lv

    def gn(H_, u):
        r = _ml_point_residual(H_, u, x, xp, Li, lv)
        J = _ml_point_jacobian(H_, u, Li, lv)
        return u - solve_small(J.T @ J, J.T @ r)

    Hs = jax.lax.stop_gradient(H)
    u = jax.lax.fori_loop(0, iters, lambda _, u: gn(Hs, u), (x - c) / l)
    return gn(H, jax.lax.stop_gradient(u))


def _ml_residuals(q, args):
    frame, x, xp, mask, Li, lv, iters = args
    m = x.shape[0]
    A, b = frame.ab(q[:7])
    Hs = A[None] + b[None, :, None] * q[7:].reshape(m, 1, 3)

    def plane(H, xi, xpi, Lii):
        def point(a, ap, La):
            u = _ml_correct(H, a, ap, La, lv, iters)
            return _ml_point_residual(H, u, a, ap, La, lv)

        return jax.vmap(point)(xi, xpi, Lii)

    r = jax.vmap(plane)(Hs, x, xp, Li)
    return jnp.where(mask[..., None], r, 0.0).reshape(-1)


# --------------------------------------------------------------------------------------------
# public functions


def constrained_dlt(x: Float[Array, "n 2"], xp: Float[Array, "n 2"], U: Float[Array, "9 k"], *, mask=None,
                    rows: int = 2) -> Float[Array, "3 3"]:
    """The DLT restricted to a subspace (§4.2): minimise `‖A U β‖` over `‖β‖ = 1`, `h = U β`.

    Works in the coordinates given: `U` must describe homographies in the frame of `x`, `xp`
    (for the report's route, jointly normalised coordinates; [`joint_homographies`][] does
    that). `U` is orthonormalised first (its column space is what counts).

    **Arguments:**
    - `x`, `xp`: (n, 2) matches of one plane; `mask`: optional (n,) bool, False rows ignored.
    - `U`: (9, k), 1 ≤ k ≤ 9, full column rank (the subspace of §3, e.g. k = 4).
    - `rows`: DLT rows per match (2 or 3, eq. 10).

    **Returns:** `H` (3, 3), the representative (SPEC §1) of `U β`. With `k = 9` it is the DLT.
    """
    x, xp = val.point_pair(x, xp, min_points=1, general_position=False, mask=mask)
    mask = val.mask_arg(mask, x.shape[0])
    if mask is not None:  # masked rows are ignored: padding (NaN included) never reaches A
        x = jnp.where(mask[:, None], x, jnp.zeros((), x.dtype))
        xp = jnp.where(mask[:, None], xp, jnp.zeros((), xp.dtype))
    U = val.float_array("U", U)
    if U.ndim != 2 or U.shape[0] != 9 or not 1 <= U.shape[1] <= 9:
        raise ValueError(f"U must have shape (9, k) with 1 ≤ k ≤ 9, got {tuple(U.shape)}")
    val.check_finite("U", U)
    Q, s, _ = _svd(U)
    if val.is_concrete(s) and not float(s[-1]) > val.degeneracy_tol(U.dtype) * float(s[0]):
        raise ValueError("U must have full column rank")
    A = _design_matrix(x, xp, val.rows_arg(rows))
    if mask is not None:
        A = jnp.where(jnp.repeat(mask, A.shape[0] // x.shape[0])[:, None], A, jnp.zeros((), A.dtype))
    beta, _ = null_vector_and_singular_values(jnp.matmul(A, Q, precision=_HI))
    return representative(jnp.matmul(Q, beta, precision=_HI).reshape(3, 3))


def joint_homographies(
    planes,
    *,
    method: str = "weighted",
    return_cov=False,
    sigma=None,
    sigmas=None,
    point_cov=None,
    return_info: bool = False,
    max_steps: int = 100,
    rtol: float = 1e-8,
    atol: float = 1e-8,
    n_starts: int = 3,
    throw: bool = True,
):
    """Homographies of `m` planes between the same two views, estimated jointly (module docstring).

    **Arguments:**
    - `planes`: a sequence of `(x, xp)` pairs, each (n_i, 2) pixels (n_i may differ), or the
      padded form `(x, xp, mask)`: (m, n_max, 2), (m, n_max, 2), (m, n_max) bool (what `jit`/
      `vmap` over scenes need; any mask, also under `jit`).
    - `method`: `"independent"` (per-plane 2-row normalised DLT), `"svd"` (rank-4 projection by
      plain SVD, m ≥ 4), `"translation"` (t from the pair matrix by plain SVD, subspace,
      constrained DLT, m ≥ 3), `"wlra"` (the report's route: t from the weighted rank-3
      approximation of the pair matrix with eq. 43's covariance, m ≥ 3), `"weighted"` (default;
      the η-space fit of SPEC §5, m ≥ 2), `"ml"` (joint maximum likelihood, m ≥ 2; meant for
      m ≲ 10).
    - `return_cov`: `True` for the per-plane first-order covariances (m, 9, 9); `"full"` for the
      whole (9m, 9m) (planes are correlated through `A`, `b`).
    - at most one of `sigma`, `sigmas = (σ1, σ2)`, `point_cov` (per plane (n_i, 4, 4), or padded
      (m, n_max, 4, 4)): the noise model. It weights "weighted" and "ml" (a common `sigma` does
      not change the estimates) and scales the covariances. With none, the covariances are
      scaled by the pooled σ̂² of eq. 40 over the independent per-plane fits (2N − 8m degrees of
      freedom).
    - `return_info`: also return a [`JointInfo`][].
    - `max_steps`, `rtol`, `atol`: the solvers' step bound (per solver run; "weighted" tries
      at most `GN_STEPS` Gauss–Newton steps first) and tolerances (optimistix's
      Cauchy test, entry by entry: every parameter change below `atol + rtol·|parameter|` and
      every whitened residual's change below `atol + rtol·|residual|`; parameters and
      residuals are O(1) in the normalised frame and the whitened units). Near a minimum the
      cost resolves the parameters only to about √eps ≈ 1.5e-8 in float64 (it is quadratic
      there), so much smaller tolerances are not attainable: the solver then rejects steps on
      rounding noise until the trust region collapses (measured on the SPEC §5 protocol: the
      weighted fit converged in 5 steps, then 14–25 more at rtol 1e-10, atol 1e-12).
    - `n_starts`: starting directions of `b` for "weighted" (the best of a hemisphere grid for
      the unweighted rank-1 residual, 20° apart). The fit starts from the first; the others are
      tried only when its cost, in units of the noise level, exceeds `dof + 6√(2 dof)`
      (dof = 5m − 7: a local minimum); the fit of least cost is kept.
    - `throw`: raise a `RuntimeError` (eager calls) if the solver did not converge or a plane
      failed; under `jit`/`vmap` it has no effect: read `info.status` (NaN for failed fits, the
      last iterate for `MAX_STEPS`).

    **Returns:** `Hs` (m, 3, 3) pixel-frame representatives; then the covariance and/or info
    when asked for (`Hs, cov`, `Hs, info` or `Hs, cov, info`).
    Under `jit`: NaN and a status instead of errors.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    if return_cov not in (False, True, "full"):
        raise ValueError(f"return_cov must be False, True or 'full', got {return_cov!r}")
    from .rank4 import as_padded

    x, xp, mask = as_padded(planes, min_points=4, min_planes=METHODS[method], route=method)
    m, n = mask.shape
    L, Linv, absolute = _noise_factors(m, n, x.dtype, sigma, sigmas, point_cov, mask)
    prep = _prepare(x, xp, mask, L)
    plane_status = prep["status"]
    if val.is_concrete(plane_status):
        bad = np.flatnonzero(np.asarray(plane_status) != val.Status.OK)
        if bad.size:
            raise ValueError(f"planes[{int(bad[0])}]: degenerate configuration (its own DLT failed; "
                             f"collinear or coincident points?); method={method!r}")
    sig2 = jnp.ones((), x.dtype) if absolute else prep["sig2"]
    if method != "independent":
        _check_distinct(prep, method, sig2)
    out = _run(method, x, xp, mask, Linv, prep, sig2, max_steps, rtol, atol, n_starts, return_cov == "full")
    Hs, cov, status, steps, cost, tried = out
    bad = plane_status != val.Status.OK
    if method == "independent":  # planes are separate: only the failed ones are NaN
        status = jnp.max(plane_status).astype(jnp.int32)
        keep = ~bad[:, None, None]
    else:
        status = jnp.where(jnp.any(bad), plane_status[jnp.argmax(bad)], status).astype(jnp.int32)
        status = jnp.where(jnp.all(jnp.isfinite(Hs)) | (status != val.Status.OK), status,
                           val.Status.NONFINITE_RESULT).astype(jnp.int32)
        keep = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    if throw and val.is_concrete(status) and int(status) != val.Status.OK:
        raise RuntimeError(
            f"joint_homographies(method={method!r}): {val.Status(int(status)).name} after {int(steps)} "
            f"solver steps in all (max_steps={max_steps} per solver run, rtol={rtol}, atol={atol}); pass "
            "throw=False to get the last iterate and the status"
        )
    Hs = jnp.where(keep, Hs, jnp.nan)
    result = [Hs]
    if return_cov:
        if method == "independent" and return_cov == "full":
            ok9 = jnp.repeat(~bad, 9)
            keep_cov = ok9[:, None] & ok9[None, :]
        else:
            keep_cov = keep
        cov = jnp.where(keep_cov, cov * sig2, jnp.nan)
        result.append(0.5 * (cov + jnp.swapaxes(cov, -1, -2)))
    if return_info:
        if method not in ("weighted", "ml"):  # the routes without a cost of their own
            cost = _sampson_cost(Hs, x, xp, mask, L)
        dof = _dof(method, m, jnp.sum(mask))
        result.append(JointInfo(status, plane_status, steps, cost, jnp.sqrt(sig2), tried,
                                cost / sig2 / jnp.maximum(dof, 1), dof))
    return result[0] if len(result) == 1 else tuple(result)


def _dof(method, m, n_points):
    """Degrees of freedom of `JointInfo.chi2_per_dof` for `m` planes and `n_points` kept matches
    N in all (an int32 scalar).

    "weighted": 8 independent numbers per plane estimate `h̃_i` (9 entries, one scale), less the
    3m + 7 parameters of the consistent model: 5m − 7. Every other route is measured by the
    Sampson χ² of its homographies against the matches (2 independent constraints per match),
    so dof = 2N − p with p the dimension of the set of outputs the route can return (each `H_i`
    up to scale):

    - "independent": 8 per plane, p = 8m;
    - "ml", "translation", "wlra": the consistent model `H_i ≃ A + b w_iᵀ` (module docstring):
      12 + 3m numbers less the 5-dimensional gauge, p = 3m + 7. For "translation"/"wlra" the
      output is `H_i = U β_i` with `U = [U_t, u_4]` (`rank4.subspace_from_translation`): `t` up
      to scale (2), `u_4` a direction modulo `span U_t` (9 − 3 − 1 = 5), `β_i` (4) up to scale
      (3 per plane): the same 3m + 7;
    - "svd": `H_i = U β_i` with `U` any 4-dimensional subspace of ℝ⁹ (the Grassmannian
      Gr(4, 9): 4·(9 − 4) = 20) and `β_i` up to scale (3 per plane): p = 3m + 20 (equivalently a
      rank-4 9 × m matrix, 4(9 + m − 4) = 4m + 20 numbers, less the m column scales). At m = 4
      this is 8m: four planes always span a rank-4 subspace, no constraint.
    """
    n_params = {"independent": 8 * m, "svd": 3 * m + 20, "translation": 3 * m + 7, "wlra": 3 * m + 7,
                "ml": 3 * m + 7}
    if method == "weighted":
        return jnp.asarray(5 * m - 7, jnp.int32)
    return (2 * n_points - n_params[method]).astype(jnp.int32)


@jax.jit
def _sampson_cost(Hs, x, xp, mask, L):
    """Sampson χ² of homographies `Hs` (m, 3, 3) against padded matches (m, n, 2) in units of the
    noise factors `L` (m, n, 4, 4), `L Lᵀ = Π_p`: `Σ_p e_pᵀ (J_p Π_p J_pᵀ)⁻¹ e_p` over the kept
    points, `e_p` the 2-row algebraic residual (eq. 10) and `J_p` its Jacobian in the four
    coordinates (`geometry.residual_jacobian`), i.e. the squared Sampson error whitened by the
    point covariance (for `Π_p = I`: `geometry.sampson_error²`). Masked points are ignored
    (NaN padding included); NaN where a homography is NaN."""
    from .geometry import algebraic_residual, residual_jacobian

    def plane(H, a, ap, Lp, mk):
        a = jnp.where(mk[:, None], a, jnp.zeros((), a.dtype))
        ap = jnp.where(mk[:, None], ap, jnp.zeros((), ap.dtype))
        H = H / jnp.linalg.norm(H)
        e = algebraic_residual(H, a, ap)  # (n, 2)
        JL = jnp.matmul(residual_jacobian(H, a, ap), Lp, precision=_HI)  # (n, 2, 4)
        S = jnp.matmul(JL, jnp.swapaxes(JL, 1, 2), precision=_HI)  # (n, 2, 2)
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        q = (S[:, 1, 1] * e[:, 0] ** 2 - 2 * S[:, 0, 1] * e[:, 0] * e[:, 1] + S[:, 0, 0] * e[:, 1] ** 2) / det
        return jnp.sum(jnp.where(mk, q, jnp.zeros((), q.dtype)))

    return jnp.sum(jax.vmap(plane)(Hs, x, xp, L, mask))


def _check_distinct(prep, method, sig2):
    """Eager checks on the per-plane estimates `h̃_i` (joint frame) with their covariances
    `C̃_i` scaled by `sig2`:

    - zero baseline: no pair of planes differs significantly, `d²_ij = Δhᵀ (C̃_i + C̃_j)⁺ Δh`
      below the 99.9 % point of χ²₉ (27.9) for all pairs, or all equal to rounding: the pair
      matrix is 0 and `b` (the translation) is not determined;
    - duplicate planes: two estimates equal to rounding (`‖h̃_i ∓ h̃_j‖ ≤ 1e-9`), fatal for the
      rank-4 routes (a zero block of the pair matrix, a repeated column) and for any route
      left with fewer distinct planes than it needs.

    Cost O(m log m) for distinct planes with a baseline (the pairs against plane 0 decide the
    zero-baseline test unless they are all "same"; duplicates are found among neighbours in the
    order of a fixed projection), so it stays cheap at m = 200.
    """
    ht, Gt = prep["ht"], prep["Gt"]
    if not (val.is_concrete(ht) and val.is_concrete(sig2)):
        return
    h, Gn, s2 = np.asarray(ht, np.float64), np.asarray(Gt, np.float64), float(sig2)
    m = h.shape[0]
    if m < 2:
        return
    C = np.einsum("mik,mjk->mij", Gn, Gn) * s2

    def same(i, js):
        """Whether plane i and each plane of `js` are equal within noise (or to rounding)."""
        d = h[js] - np.sign(h[js] @ h[i] + 0.5 * (h[js] @ h[i] == 0))[:, None] * h[i]
        Cs = C[js] + C[i]
        d2 = np.einsum("ka,kab,kb->k", d, np.linalg.pinv(Cs, rcond=1e-12, hermitian=True), d)
        d2 = np.where(np.abs(Cs).max(axis=(1, 2)) > 0, d2, np.inf)
        return (np.linalg.norm(d, axis=1) <= 1e-9) | (d2 < 27.88)

    if same(0, np.arange(1, m)).all() and all(same(i, np.arange(i + 1, m)).all() for i in range(1, m - 1)):
        raise ValueError(
            f"zero baseline: all {m} homographies are equal up to scale (within noise), so the "
            f"pair matrix is 0 and the translation is not determined; method={method!r} needs two "
            "views with a baseline (use method='independent')"
        )
    r = np.random.default_rng(0).normal(size=9)
    r /= np.linalg.norm(r)
    hs = h * np.where(h @ r < 0, -1.0, 1.0)[:, None]  # a sign fixed by the projection
    order = np.argsort(hs @ r)
    proj = (hs @ r)[order]
    pairs = []
    for a in range(m):  # neighbours within 1e-9 in the projection (|Δ(h·r)| ≤ ‖Δh‖)
        for bb in range(a + 1, m):
            if proj[bb] - proj[a] > 1e-9:
                break
            i, j = sorted((int(order[a]), int(order[bb])))
            if min(np.linalg.norm(h[i] - h[j]), np.linalg.norm(h[i] + h[j])) <= 1e-9:
                pairs.append((i, j))
    pairs.sort()
    distinct = m - len({j for _, j in pairs})
    if pairs and (method in _RANK4_ROUTES or distinct < METHODS[method]):
        i, j = pairs[0]
        raise ValueError(
            f"planes[{i}] and planes[{j}] are duplicates (the same homography); method={method!r} "
            "needs distinct planes (merge their points into one plane)"
        )


def _run(method, x, xp, mask, Linv, prep, sig2, max_steps, rtol, atol, n_starts, full):
    """The fit of `method` and its first-order covariance in units of the noise factors: the
    per-plane blocks (m, 9, 9), or the whole (9m, 9m) when `full` (cheap next to the fit, so
    always computed: one compilation per method and shape; under `jit` it is dropped when
    unused). Returns `(Hs, cov, status, steps, cost, starts)`."""
    one = jnp.ones((), jnp.int32)
    if method == "independent":
        return (*_run_independent(prep, full), one)
    if method in _RANK4_ROUTES:
        return (*_run_rank4(method, x, xp, mask, prep, max_steps, full), one)
    out = _run_weighted(prep, sig2, max_steps, rtol, atol, n_starts, full)
    if method == "weighted":
        return out[:6]
    frame, w, steps = out[6], out[7], out[3]
    Hs, cov, status, steps_ml, cost = _run_ml(x, xp, mask, Linv, prep, frame, w, max_steps, rtol, atol, full)
    return Hs, cov, status, steps + steps_ml, cost, out[5]


def _run_rank4(method, x, xp, mask, prep, max_steps, full):
    """The routes through [`hetero_h.rank4`][] in the joint frame (§3–4.2):

    - "svd": the per-plane estimates projected onto the rank-4 subspace of their plain SVD;
    - "translation": `t` from the pair matrix by plain SVD, the subspace `U_t` plus the 4th
      direction (`rank4.subspace_from_translation`), then the constrained DLT per plane;
    - "wlra": the same with `t` from the weighted rank-3 approximation of M, weighted by the
      joint-frame covariances `C̃_i` (eq. 43 and its second-order term, `rank4`).

    Eager calls run the `rank4` functions eagerly, so their `ValueError`s (parallel, duplicate
    planes, zero baseline) reach the caller. Covariances are not propagated for these routes
    (NaN; use "weighted" or "ml")."""
    from . import rank4

    ht, Gt, T, Tpi = prep["ht"], prep["Gt"], prep["T"], prep["Tpi"]
    Hs = ht.reshape(-1, 3, 3)
    m = Hs.shape[0]
    if method == "svd":
        U, info = rank4.subspace_svd(Hs, return_info=True)
        status, steps = info.status, jnp.zeros((), jnp.int32)
        Hn = jnp.einsum("kj,mj->mk", U, jnp.einsum("kj,mk->mj", U, ht))
    else:
        Cs = jnp.einsum("mik,mjk->mij", Gt, Gt) if method == "wlra" else None
        t, tinfo = rank4.translation_direction(Hs, Cs=Cs, return_info=True, max_steps=max_steps)
        U, uinfo = rank4.subspace_from_translation(Hs, t, return_info=True)
        status = jnp.where(tinfo.status != val.Status.OK, tinfo.status, uinfo.status).astype(jnp.int32)
        steps = jnp.asarray(tinfo.steps, jnp.int32)
        Hn = _constrained_all(x, xp, mask, U, T, prep["Tp"])
    Hs_pix = _pixel_all(Hn, Tpi, T)
    nan = jnp.full((9 * m, 9 * m) if full else (m, 9, 9), jnp.nan, x.dtype)
    return Hs_pix, nan, status.astype(jnp.int32), steps, jnp.full((), jnp.nan, x.dtype)


@jax.jit
def _constrained_all(x, xp, mask, U, T, Tp):
    """The constrained DLT of every plane in jointly normalised coordinates, (m, 9)."""
    apply = lambda P, a: jnp.matmul(a, P[:2, :2].T, precision=_HI) + P[:2, 2]  # noqa: E731
    return jax.vmap(lambda a, b, mk: constrained_dlt(apply(T, a), apply(Tp, b), U, mask=mk).reshape(9))(
        x, xp, mask)


@jax.jit
def _pixel_all(Hn, Tpi, T):
    """Pixel-frame representatives (m, 3, 3) of joint-frame homographies (m, 9)."""
    return jax.vmap(lambda h: _to_frame(h.reshape(3, 3), Tpi, T))(Hn).reshape(-1, 3, 3)


@functools.partial(jax.jit, static_argnames=("full",))
def _run_independent(prep, full):
    G = prep["G"]
    cov = jnp.einsum("mik,mjk->mij", G, G, precision=_HI)
    dtype = G.dtype
    return (prep["H"], block_diag(cov) if full else cov, jnp.asarray(val.Status.OK, jnp.int32),
            jnp.zeros((), jnp.int32), jnp.full((), jnp.nan, dtype))


@functools.partial(jax.jit, static_argnames=("max_steps", "n_starts", "full"))
def _run_weighted(prep, sig2, max_steps, rtol, atol, n_starts, full):
    ht, W, T, Tpi = prep["ht"], prep["W"], prep["T"], prep["Tpi"]
    m = ht.shape[0]
    starts = jax.lax.stop_gradient(_grid_starts(ht, 256, n_starts))
    frame, p, status, steps, cost, tried = _fit_weighted(ht, W, starts, sig2, max_steps, rtol, atol)
    u = _weighted_solution(frame, ht, W)
    A, b = frame.ab(p)
    Hs = jax.vmap(lambda ui: _to_frame(_plane_model(A, b, ui), Tpi, T))(u).reshape(m, 3, 3)
    cov = _weighted_cov_assemble(*_weighted_cov(frame, ht, W, prep["V"], Tpi, T), full)
    return Hs, cov, status, steps, cost, tried, frame, u[:, 1:] / u[:, :1]


@functools.partial(jax.jit, static_argnames=("max_steps", "full"))
def _run_ml(x, xp, mask, Linv, prep, frame, w, max_steps, rtol, atol, full):
    """Joint ML started from the weighted solution `(frame, w)` (its `p = 0`)."""
    m = x.shape[0]
    T, Tpi = prep["T"], prep["Tpi"]
    c, l = _masked_centroid_scale(x, mask)
    cp, lp = _masked_centroid_scale(xp, mask)
    args = (frame, x, xp, mask, Linv, ((c, l), (cp, lp)), 4)
    q0 = jnp.concatenate([jnp.zeros(7, x.dtype), w.reshape(-1)])
    q, status, steps = _lm(_ml_residuals, q0, args, max_steps, rtol, atol)
    r = _ml_residuals(q, args)

    def out(q):
        A, b = frame.ab(q[:7])
        return jax.vmap(lambda wi: _to_frame(A + jnp.outer(b, wi), Tpi, T))(q[7:].reshape(m, 3))

    Hs = out(q).reshape(m, 3, 3)
    J = jax.jacfwd(_ml_residuals)(q, args)  # the reduced (Schur-complement) Jacobian
    O = jax.jacfwd(out)(q).reshape(9 * m, -1)
    cov = O @ jnp.linalg.solve(J.T @ J, O.T)  # m ≲ 10: the (9m, 9m) matrix is small
    if not full:
        cov = jnp.einsum("iaib->iab", cov.reshape(m, 9, m, 9))
    return Hs, cov, status, steps, jnp.sum(r**2)


def joint_normalization(planes) -> tuple[Float[Array, "3 3"], Float[Array, "3 3"]]:
    """`(T, T′)`: the joint normalisation of §4.2 (eq. 12 with the `l` of §5.2.1 over all
    view-1 points, resp. all view-2 points, of all planes). The joint routes work in the frame
    `H̃_i = T′ H_i T⁻¹`. `planes` as for [`joint_homographies`][]."""
    from .rank4 import as_padded

    x, xp, mask = as_padded(planes, min_points=1)
    T, _, Tp, _ = _joint_frame(x, xp, mask)
    return T, Tp
