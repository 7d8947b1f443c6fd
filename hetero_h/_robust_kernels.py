"""The per-hypothesis kernels of the robust search (private; used by `hetero_h.robust`): the
normalised frame, the closed-form 4-point homography and the rejection of degenerate samples,
the errors and scores of a hypothesis on every point, the inlier refits, and the sampling of
four distinct points.

Written out in scalar and elementwise operations: under `vmap` each entry is one vector of the
batch (tiny batched matrix products, stacks and sorts cost several times the arithmetic on
CPU), and nothing here calls LAPACK (the whole search runs inside `jit(vmap)`). Why each is
built so: `docs/design.md` ("Robust search").
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _moments
from .normalization import centroid_and_scale

#: sine of the smallest angle of a sample triangle below which the sample is rejected
_COLLINEAR_SIN = 1e-3
#: inverse-iteration steps of the search's LO refit (`_refit_from`)
_LO_STEPS = 2
#: σ levels of the σ-consensus marginalisation
_SIGMA_LEVELS = 8


def _frame(x, xp, valid):
    (c, l), (cp, lp) = centroid_and_scale(x, valid), centroid_and_scale(xp, valid)
    xn = jnp.where(valid[:, None], (x - c) / l, 0.0)
    xpn = jnp.where(valid[:, None], (xp - cp) / lp, 0.0)
    return xn, xpn, ((c, l), (cp, lp))


def _affine(c, l, inverse: bool):
    """`T = [[1/l, 0, −c₀/l], [0, 1/l, −c₁/l], [0, 0, 1]]` (3, 3), or `T⁻¹`, in a few array
    operations (the same entries as `normalization._transform`: NaN for `l ≤ 0`)."""
    l = jnp.where(l > 0, l, jnp.nan)
    s, t = (l, c) if inverse else (1 / l, -c / l)
    top = jnp.concatenate([s * np.eye(2, dtype=c.dtype), t[:, None]], axis=1)
    return jnp.concatenate([top, np.array([[0.0, 0.0, 1.0]], c.dtype)])


def _reframe(H, frame, inverse: bool = False):
    """`H` (3, 3) into the frame `((c, l), (c', l'))` (`T p = (p − c)/l`): `T' H T⁻¹`, or with
    `inverse` out of it: `T'⁻¹ H T`."""
    (c, l), (cp, lp) = frame
    hi = jax.lax.Precision.HIGHEST
    return jnp.matmul(_affine(cp, lp, inverse), jnp.matmul(H, _affine(c, l, not inverse), precision=hi),
                      precision=hi)


# --------------------------------------------------------------------------------------------
# geometry in the normalised frame


def _basis_map(xs, ys):
    """For four points per view, `xs`, `ys` (V, 4) (homogeneous `(x, y, 1)`, V views): `(M,
    M⁻¹ ∝ diag(λ₂λ₃, λ₁λ₃, λ₁λ₂) adj(A))` (V, 3, 3), `M e_k ∝ P_k` (k = 1..3) and `M (1,1,1) ∝
    P_4`. Elementwise over the views: under `vmap` each entry is one vector of the batch (tiny
    batched matrix products cost several times the arithmetic on CPU)."""
    x, y = [xs[:, k] for k in range(4)], [ys[:, k] for k in range(4)]

    # rows of adj(A), A = [P1 P2 P3] as columns: cross products of the columns
    def cross(i, j):
        return (y[i] - y[j], x[j] - x[i], x[i] * y[j] - x[j] * y[i])

    adjA = [cross(1, 2), cross(2, 0), cross(0, 1)]
    lam = [r[0] * x[3] + r[1] * y[3] + r[2] for r in adjA]
    M = [[x[k] * lam[k] for k in range(3)], [y[k] * lam[k] for k in range(3)], list(lam)]
    d = (lam[1] * lam[2], lam[0] * lam[2], lam[0] * lam[1])
    Minv = [[d[r] * adjA[r][cidx] for cidx in range(3)] for r in range(3)]
    return jnp.stack([jnp.stack(r, -1) for r in M], -2), jnp.stack([jnp.stack(r, -1) for r in Minv], -2)


def four_point_homography(p: Float[Array, "4 2"], q: Float[Array, "4 2"]) -> Float[Array, "3 3"]:
    """The homography through four correspondences `q_k ~ H p_k`, closed-form (docs/design.md,
    Hypotheses), unit Frobenius norm, sign arbitrary; not finite or singular for degenerate
    samples (three collinear points)."""
    M, Minv = _basis_map(jnp.stack([q[:, 0], p[:, 0]]), jnp.stack([q[:, 1], p[:, 1]]))
    t = M[0][:, :, None] * Minv[1][None, :, :]  # Mb[r, k] Ma⁻¹[k, c]
    H = t[:, 0] + t[:, 1] + t[:, 2]
    h2 = (H * H).reshape(9)
    ss = h2[0]
    for k in range(1, 9):
        ss = ss + h2[k]
    return H * jax.lax.rsqrt(ss)


#: the four triangles of four points
_TRIANGLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))
_TRI_I, _TRI_J, _TRI_K = (np.array(t) for t in zip(*_TRIANGLES, strict=True))


def _triangles(xs, ys):
    """The four triangles of four points per view, `xs`, `ys` (V, 4): `(cross, flat)` (V, 4),
    the signed doubled areas and whether the triangle's smallest angle has a sine below
    `_COLLINEAR_SIN` (`|cross|` over the largest product of two sides, compared squared: no
    square root, no division)."""
    ux, uy = xs[:, _TRI_J] - xs[:, _TRI_I], ys[:, _TRI_J] - ys[:, _TRI_I]
    vx, vy = xs[:, _TRI_K] - xs[:, _TRI_I], ys[:, _TRI_K] - ys[:, _TRI_I]
    wx, wy = xs[:, _TRI_K] - xs[:, _TRI_J], ys[:, _TRI_K] - ys[:, _TRI_J]
    c = ux * vy - uy * vx
    nu, nv, nw = ux * ux + uy * uy, vx * vx + vy * vy, wx * wx + wy * wy
    longest = jnp.maximum(jnp.maximum(nu * nv, nu * nw), nv * nw)
    return c, ~(c * c >= _COLLINEAR_SIN**2 * longest) | (longest <= 0)


def _sample_ok(p, q):
    """Neither view has three collinear points, and the sample is orientation-consistent."""
    c, flat = _triangles(jnp.stack([p[:, 0], q[:, 0]]), jnp.stack([p[:, 1], q[:, 1]]))
    pos = (c[0] > 0) == (c[1] > 0)  # sign(c1·c2) > 0 (zeros are flat anyway)
    return ~jnp.any(flat) & jnp.all(pos == pos[0])


@functools.partial(jax.jit, static_argnames="error")
def _sq_errors(Hn, xn, xpn, scales, error):
    """Squared errors in pixels² (n,) of `Hn` (normalised frame) for every point.

    `scales = (l, l')` of the frame: pixel noise σ is σ/l, σ/l' there. Sampson: `eᵀ (J S Jᵀ)⁻¹ e`
    with the two-row algebraic residual `e` of `x'_h × H x_h`, its Jacobian `J` in
    `(x, y, x', y')` (as `geometry.sampson_error`) and `S = diag(1/l², 1/l², 1/l'², 1/l'²)`;
    transfer: `rᵀ (I + D Dᵀ)⁻¹ r` in pixels. Written out in elementwise operations (tiny
    batched matrix products are slow on CPU)."""
    l, lp = scales
    x, y, u, v = xn[:, 0], xn[:, 1], xpn[:, 0], xpn[:, 1]
    # the entries of Hn broadcast once (not at each use: a broadcast op per use otherwise)
    a, b, cc, d, e, f, g, h, i = jnp.broadcast_to(Hn.reshape(9, 1), (9,) + x.shape)
    p = a * x + b * y + cc
    q = d * x + e * y + f
    w = g * x + h * y + i
    if error == "sampson":
        s1 = jnp.broadcast_to(1.0 / l**2, x.shape)
        ww = 1.0 / lp**2 * w * w
        e1, e2 = v * w - q, p - u * w
        j11, j12 = v * g - d, v * h - e  # ∂e1/∂(x, y); ∂e1/∂(x', y') = (0, w)
        j21, j22 = a - u * g, b - u * h  # ∂e2/∂(x, y); ∂e2/∂(x', y') = (−w, 0)
        G11 = s1 * (j11 * j11 + j12 * j12) + ww
        G22 = s1 * (j21 * j21 + j22 * j22) + ww
        G12 = s1 * (j11 * j21 + j12 * j22)
        r1, r2 = e1, e2
    else:
        pi1, pi2 = p / w, q / w
        r1, r2 = lp * (pi1 - u), lp * (pi2 - v)
        k = lp / (l * w)
        D11, D12, D21, D22 = k * (a - pi1 * g), k * (b - pi1 * h), k * (d - pi2 * g), k * (e - pi2 * h)
        G11 = 1.0 + D11 * D11 + D12 * D12
        G22 = 1.0 + D21 * D21 + D22 * D22
        G12 = D11 * D21 + D12 * D22
    det = G11 * G22 - G12 * G12
    d2 = (G22 * r1 * r1 - 2.0 * G12 * r1 * r2 + G11 * r2 * r2) / det
    ok = jnp.isfinite(d2) & (det > 0)
    return jnp.where(ok, jnp.maximum(d2, 0.0), jnp.inf)


def _scores(d2, valid, t2, method, sigma_max, c):
    """`(score, n_inliers)` of one hypothesis (lower score is better); `method` an index into
    `METHODS` (a `lax.switch`: a real branch, the index is the same for every hypothesis)."""
    inl = valid & (d2 < t2)
    k = jnp.sum(inl)

    def ransac(_):
        return -k.astype(d2.dtype)

    def msac(_):
        return jnp.sum(jnp.where(valid, jnp.minimum(d2, t2), 0.0))

    def sigma_consensus(_):
        levels = sigma_max * jnp.arange(1, _SIGMA_LEVELS + 1, dtype=d2.dtype) / _SIGMA_LEVELS
        ts = c * levels**2
        loss = jnp.mean(jnp.minimum(d2[:, None] / ts[None, :], 1.0), axis=1)
        return jnp.sum(jnp.where(valid, loss, 0.0))

    return jax.lax.switch(method, (ransac, msac, sigma_consensus), None), k


def _refit(xn, xpn, inl):
    """The two-row DLT of the inliers in the (global) normalised frame, on the LAPACK-free
    moments kernel (`_moments`, SPEC §3): `(Hn, ok)`. The frame of all points is kept (not
    re-normalised to the inliers): the inliers of a plane span a good part of it."""
    N, _, _ = _moments.normal_matrix(xn, xpn, inl.astype(xn.dtype))
    v9, lam9, lam8, _, converged = _moments._eigenpairs(N)  # chunked under vmap (SPEC §3)
    H = v9.reshape(3, 3)
    ok = converged & (jnp.sum(inl) >= 5) & jnp.all(jnp.isfinite(H)) & (lam8 > lam9)
    return H, ok


# --------------------------------------------------------------------------------------------
# sampling


def _distinct_ranks(u, k):
    """Four distinct ranks in `[0, k)` from uniforms `u` (4,): the j-th is uniform over the
    ranks not taken yet (incremented past the taken ones in ascending order, the taken ones kept
    sorted by compare-exchange: no sort call)."""
    r = [jnp.minimum(jnp.floor(u[j] * (k - j)), k - j - 1).astype(jnp.int32) for j in range(4)]
    out = [r[0]]
    taken = [r[0]]  # ascending
    for j in range(1, 4):
        i = r[j]
        for t in taken:
            i = i + (i >= t)
        out.append(i)
        # insert i into the sorted list (compare-exchange from the top)
        new = taken + [i]
        for m in range(len(new) - 1, 0, -1):
            lo, hi = jnp.minimum(new[m - 1], new[m]), jnp.maximum(new[m - 1], new[m])
            new[m - 1], new[m] = lo, hi
        taken = new
    return jnp.stack(out)


def _refit_from(xn, xpn, inl, H0):
    """The LO refit of the search: the two-row normalised DLT of the inliers `inl` (in their
    own frame, eq. 12, from the moments of `_moments.normalized_moments`) by `_LO_STEPS` steps
    of inverse iteration on its normal matrix started from the hypothesis `H0` (global frame),
    returned in the global frame, unit norm: `(Hn, ok)`.

    No Rayleigh–Ritz step, residual test or loop (the full solver's, [`_refit`][]): `H0` is
    within the noise of its four points of the inliers' fit, and each step divides the other
    eigen-directions by λ_i/λ9 (≳ 10³ at σ = 1 px), so two steps leave a direction error far
    below the noise (measured: see `tests/test_robust.py`). Only the search uses it (to rank
    the batch's best and count its inliers for the stopping bound); the local optimisation
    and the returned H use the full solver."""
    mo = _moments.normalized_moments(xn, xpn, inl)
    frame = ((mo.c, mo.l), (mo.cp, mo.lp))
    # H0 in the inliers' frame, T'ᵢ H0 Tᵢ⁻¹ (Tᵢ p = (p − c)/l), as the start vector
    v = _moments.inverse_iteration(mo.N, _reframe(H0, frame).reshape(9), _LO_STEPS)
    # back to the global frame: T'ᵢ⁻¹ Hᵢ Tᵢ, unit norm
    g = _reframe(v.reshape(3, 3), frame, inverse=True)
    H = g * jax.lax.rsqrt(jnp.sum(g * g))
    return H, (mo.k >= 5) & jnp.all(jnp.isfinite(H))


# --------------------------------------------------------------------------------------------
# the inliers in general position


#: standard normal quantile of the collinearity test of the final inliers (0.999, the level
#: of the inlier rule)
_COLLINEAR_Z = 3.090232306167813


def _chi2_quantile(nu, z):
    """The quantile of χ²_ν at the standard normal quantile `z` (Wilson–Hilferty, traced ν;
    for z = 3.09, high by < 0.8 % at ν ≥ 8, < 0.5 % at ν ≥ 13: measured against scipy)."""
    a = 2.0 / (9.0 * nu)
    return nu * (1.0 - a + z * jnp.sqrt(a)) ** 3


def _within_noise_of_a_line(pn, inl, s2n):
    """Whether the points `pn` (n, 2) selected by `inl` are consistent with points on one line
    (one point included) under isotropic noise of variance `s2n` (same frame as `pn`): the
    smallest eigenvalue of their scatter matrix (the sum of squared distances to their
    orthogonal-regression line), over `s2n`, is below the 0.999 quantile of χ²_{k−2}, its law
    for k noisy points of one line. Such inliers do not determine a homography (the sample
    test's collinearity, `_sample_ok`, on the final inliers and at the scale of the noise)."""
    w = inl.astype(pn.dtype)
    k = jnp.sum(w)
    kk = jnp.maximum(k, 1.0)
    m = jnp.sum(w[:, None] * pn, axis=0) / kk
    dx, dy = pn[:, 0] - m[0], pn[:, 1] - m[1]
    sxx, syy, sxy = jnp.sum(w * dx * dx), jnp.sum(w * dy * dy), jnp.sum(w * dx * dy)
    lam_min = 0.5 * (sxx + syy - jnp.sqrt((sxx - syy) ** 2 + 4.0 * sxy * sxy))
    return lam_min < s2n * _chi2_quantile(jnp.maximum(k - 2.0, 1.0), _COLLINEAR_Z)


#: rows per block of the pairwise counts of `_largest_cluster` (memory O(block · n))
_CLUSTER_BLOCK = 64


def _largest_cluster(pn, inl, r2n):
    """`(count, others)`: the most points selected by `inl` within squared distance `r2n` of
    one of them, the centre (itself included), and those points but the centre (n,) bool, in
    the frame of `pn` (n, 2): pairwise counts in blocks of `_CLUSTER_BLOCK` rows (O(n²) work,
    O(block · n) memory)."""
    n = pn.shape[0]
    b = min(_CLUSTER_BLOCK, n)
    k = -(-n // b)
    pad = k * b - n
    rows = jnp.concatenate([pn, jnp.zeros((pad, 2), pn.dtype)]) if pad else pn
    live = jnp.concatenate([inl, jnp.zeros(pad, bool)]) if pad else inl
    w = inl.astype(jnp.int32)

    def block(args):
        p, keep = args
        d2 = (p[:, None, 0] - pn[None, :, 0]) ** 2 + (p[:, None, 1] - pn[None, :, 1]) ** 2
        return jnp.where(keep, jnp.sum(jnp.where(d2 < r2n, w[None, :], 0), axis=1), 0)

    counts = jax.lax.map(block, (rows.reshape(k, b, 2), live.reshape(k, b))).reshape(k * b)[:n]
    centre = jnp.argmax(counts)
    d2 = jnp.sum((pn - pn[centre]) ** 2, axis=1)
    return counts[centre], inl & (d2 < r2n) & (jnp.arange(n) != centre)
