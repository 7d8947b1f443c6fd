"""Robust front end: batched RANSAC / MSAC / σ-consensus with σ-consistent thresholds, and the
detection of several planes in unlabelled matches.

[`robust_homography`][] draws 4-point hypotheses in batches under `vmap`, scores each on all
points and keeps the best; [`detect_planes`][] fits planes one after the other, re-assigns
every point to its best plane and refines the planes jointly with
[`joint_homographies`][hetero_h.joint_homographies].

The design of the search (the frame, the hypotheses and their rejection, the errors and
thresholds, the scores, σ unknown, the stopping bound and its pre-test, the local optimisation,
the batched lanes) is written down, with the measurements behind its choices, in
`docs/design.md` ("Robust search").

**Status** (`info.status`): `OK`; `MAX_STEPS` (the bound was not reached within
`max_hypotheses`; H kept); `NO_CONSENSUS` (fewer than `min_inliers` inliers: e.g. all outliers;
H is NaN and no point is an inlier; also when σ̂ reached its cap `sigma_max`, or when the
inliers of the final fit at the final threshold differ from the final inliers in more than
half as many points: a model its own inliers do not support); `DEGENERATE` (fewer than 5 kept points, or no
non-degenerate sample); `NONFINITE_INPUT`.
"""

import functools
import math
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching
from jaxtyping import Array, Float, Int

from . import _moments
from . import _validation as val
from ._eager import compiled_when_eager
from .fit import Fit, fit, unpadded
from .normalization import _transform, centroid_and_scale

__all__ = ["RobustInfo", "PlanesInfo", "robust_homography", "detect_planes", "misclassification_error",
           "match_planes", "INLIER_QUANTILE", "chi2_2_quantile"]

_HI = jax.lax.Precision.HIGHEST

#: quantile of χ²₂ that sets the inlier threshold from σ
INLIER_QUANTILE = 0.999
#: sine of the smallest angle of a sample triangle below which the sample is rejected
_COLLINEAR_SIN = 1e-3
#: size of the first batch of hypotheses
_FIRST_BATCH = 16
#: inverse-iteration steps of the search's LO refit (`_refit_from`)
_LO_STEPS = 2
#: points of the pre-test of a batch; batches above `_PRETEST_MIN_BATCH` hypotheses keep
#: 3 in 8 of them for the full score; `_PRETEST_ALPHA`: the largest survival probability of
#: an all-inlier sample that the bound assumes (docs/design.md, Pre-test)
_PRETEST = 16
_PRETEST_MIN_BATCH = 8
_PRETEST_ALPHA = 0.995
#: σ levels of the σ-consensus marginalisation
_SIGMA_LEVELS = 8
#: default upper bound of σ (px) when σ is unknown
SIGMA_MAX = 3.0
#: default upper bound of σ (px) of [`detect_planes`][] when σ is unknown (its docstring says why)
PLANES_SIGMA_MAX = 1.0
METHODS = ("ransac", "msac", "sigma_consensus")
ERRORS = ("sampson", "transfer")


def chi2_2_quantile(p: float) -> float:
    """The `p` quantile of χ²₂, `−2 log(1 − p)` (closed form)."""
    return -2.0 * math.log1p(-p)


def _truncation_factor(c):
    """`E[χ²₂ | χ²₂ < c] / 2` (1 at c = ∞)."""
    e = jnp.exp(-0.5 * c)
    return 1.0 - 0.5 * c * e / jnp.maximum(1.0 - e, 1e-300)


class RobustInfo(eqx.Module):
    """Diagnostics of [`robust_homography`][] (a PyTree; under `vmap` every field gains a batch axis).

    - `status`: a [`Status`][hetero_h.Status] code (module docstring).
    - `hypotheses`: samples drawn (rejected ones included), ≤ `max_hypotheses`;
      `rejected`: samples rejected as degenerate or orientation-inconsistent;
      `required`: the RANSAC bound at the end (`inf` when no hypothesis had inliers).
    - `n_inliers`: inliers of the final estimate (the consensus found, also for NO_CONSENSUS).
    - `sigma`: σ behind the final threshold (the given one, or the estimate of the module
      docstring); `threshold`: the final inlier threshold on the error (px).
    - `fit`: the [`Fit`][hetero_h.Fit] of the final inliers: `H`, the noise Jacobian, the 9×9
      covariance (§5) with σ given or σ̂ of eq. 40, and its own status.
    """

    status: Int[Array, ""]
    hypotheses: Int[Array, ""]
    rejected: Int[Array, ""]
    required: Float[Array, ""]
    n_inliers: Int[Array, ""]
    sigma: Float[Array, ""]
    threshold: Float[Array, ""]
    fit: Fit

    def __repr__(self):
        return val.repr_fields("RobustInfo", status=self.status, hypotheses=self.hypotheses,
                               rejected=self.rejected, n_inliers=self.n_inliers, sigma=self.sigma,
                               threshold=self.threshold)


# --------------------------------------------------------------------------------------------
# geometry in the normalised frame


def _basis_map(P):
    """For four points `P` (4, 2) (homogeneous `(x, y, 1)`): `(M, M⁻¹ ∝ diag(λ₂λ₃, λ₁λ₃, λ₁λ₂)
    adj(A))` as nested lists of scalars, `M e_k ∝ P_k` (k = 1..3) and `M (1,1,1) ∝ P_4`.
    Scalar arithmetic throughout: under `vmap` each entry is one vector of the batch (tiny
    batched matrix products and stacks cost several times the arithmetic on CPU)."""
    xs, ys = [P[k, 0] for k in range(4)], [P[k, 1] for k in range(4)]
    # rows of adj(A), A = [P1 P2 P3] as columns: cross products of the columns
    def cross(i, j):
        return (ys[i] - ys[j], xs[j] - xs[i], xs[i] * ys[j] - xs[j] * ys[i])

    adjA = [cross(1, 2), cross(2, 0), cross(0, 1)]
    lam = [r[0] * xs[3] + r[1] * ys[3] + r[2] for r in adjA]
    M = [[xs[k] * lam[k] for k in range(3)], [ys[k] * lam[k] for k in range(3)], list(lam)]
    d = (lam[1] * lam[2], lam[0] * lam[2], lam[0] * lam[1])
    Minv = [[d[r] * adjA[r][cidx] for cidx in range(3)] for r in range(3)]
    return M, Minv


def four_point_homography(p: Float[Array, "4 2"], q: Float[Array, "4 2"]) -> Float[Array, "3 3"]:
    """The homography through four correspondences `q_k ~ H p_k`, closed-form (module
    docstring), unit Frobenius norm, sign arbitrary; not finite or singular for degenerate
    samples (three collinear points)."""
    Mb, _ = _basis_map(q)
    _, Ma_inv = _basis_map(p)
    H = [[sum(Mb[r][k] * Ma_inv[k][cidx] for k in range(3)) for cidx in range(3)] for r in range(3)]
    nrm = jax.lax.rsqrt(sum(h * h for row in H for h in row))
    return jnp.stack([jnp.stack([h * nrm for h in row]) for row in H])


#: the four triangles of four points
_TRIANGLES = ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3))


def _triangles(p):
    """The four triangles of four points: `(cross, flat)`, lists of the signed doubled areas and
    of whether the triangle's smallest angle has a sine below `_COLLINEAR_SIN` (`|cross|` over
    the largest product of two sides, compared squared: no square root, no division)."""
    cr, flat = [], []
    for i, j, k in _TRIANGLES:
        ux, uy = p[j, 0] - p[i, 0], p[j, 1] - p[i, 1]
        vx, vy = p[k, 0] - p[i, 0], p[k, 1] - p[i, 1]
        wx, wy = p[k, 0] - p[j, 0], p[k, 1] - p[j, 1]
        c = ux * vy - uy * vx
        nu, nv, nw = ux * ux + uy * uy, vx * vx + vy * vy, wx * wx + wy * wy
        longest = jnp.maximum(jnp.maximum(nu * nv, nu * nw), nv * nw)
        cr.append(c)
        flat.append(~(c * c >= _COLLINEAR_SIN**2 * longest) | (longest <= 0))
    return cr, flat


def _sample_ok(p, q):
    """Neither view has three collinear points, and the sample is orientation-consistent."""
    c1, f1 = _triangles(p)
    c2, f2 = _triangles(q)
    flat = f1[0] | f1[1] | f1[2] | f1[3] | f2[0] | f2[1] | f2[2] | f2[3]
    pos = [(a > 0) == (b > 0) for a, b in zip(c1, c2, strict=True)]  # sign(c1·c2) > 0 (zeros are flat anyway)
    same = (pos[0] == pos[1]) & (pos[0] == pos[2]) & (pos[0] == pos[3])
    return ~flat & same


def _sq_errors(Hn, xn, xpn, scales, error):
    """Squared errors in pixels² (n,) of `Hn` (normalised frame) for every point.

    `scales = (l, l')` of the frame: pixel noise σ is σ/l, σ/l' there. Sampson: `eᵀ (J S Jᵀ)⁻¹ e`
    with the two-row algebraic residual `e` of `x'_h × H x_h`, its Jacobian `J` in
    `(x, y, x', y')` (as `geometry.sampson_error`) and `S = diag(1/l², 1/l², 1/l'², 1/l'²)`;
    transfer: `rᵀ (I + D Dᵀ)⁻¹ r` in pixels. Written out in elementwise operations (tiny
    batched matrix products are slow on CPU)."""
    l, lp = scales
    a, b, cc, d, e, f, g, h, i = (Hn[k // 3, k % 3] for k in range(9))
    x, y, u, v = xn[:, 0], xn[:, 1], xpn[:, 0], xpn[:, 1]
    p = a * x + b * y + cc
    q = d * x + e * y + f
    w = g * x + h * y + i
    if error == "sampson":
        s1, s2 = 1.0 / l**2, 1.0 / lp**2
        e1, e2 = v * w - q, p - u * w
        j11, j12 = v * g - d, v * h - e  # ∂e1/∂(x, y); ∂e1/∂(x', y') = (0, w)
        j21, j22 = a - u * g, b - u * h  # ∂e2/∂(x, y); ∂e2/∂(x', y') = (−w, 0)
        G11 = s1 * (j11 * j11 + j12 * j12) + s2 * w * w
        G22 = s1 * (j21 * j21 + j22 * j22) + s2 * w * w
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


# --------------------------------------------------------------------------------------------
# the jitted core


class _Config(eqx.Module):
    """The static settings (one compilation each); the method, σ and thresholds are traced, so
    that every method and noise setting shares one compiled program per shape."""

    error: str = eqx.field(static=True)
    batch: int = eqx.field(static=True)
    max_hypotheses: int = eqx.field(static=True)
    lo_rounds: int = eqx.field(static=True)
    fit_method: str = eqx.field(static=True)
    with_fit: bool = eqx.field(static=True, default=True)


class _Settings(eqx.Module):
    """The traced settings: `method` index into `METHODS`, `sigma` (0 when unknown),
    `threshold` (0 when not given), `sigma_max`, `confidence`, `min_inliers`."""

    method: Int[Array, ""]
    sigma: Float[Array, ""]
    threshold: Float[Array, ""]
    sigma_max: Float[Array, ""]
    confidence: Float[Array, ""]
    min_inliers: Int[Array, ""]


def _frame(x, xp, valid):
    (c, l), (cp, lp) = centroid_and_scale(x, valid), centroid_and_scale(xp, valid)
    xn = jnp.where(valid[:, None], (x - c) / l, 0.0)
    xpn = jnp.where(valid[:, None], (xp - cp) / lp, 0.0)
    return xn, xpn, ((c, l), (cp, lp))


def _prepare(x, xp, valid, st: _Settings):
    """What the search and the final fit of one pair need: the kept points (0 elsewhere), their
    normalised frame, the search threshold `t2` (given, from σ, or from σ_max) and whether the
    kept points are finite."""
    dtype = x.dtype
    c = jnp.asarray(chi2_2_quantile(INLIER_QUANTILE), dtype)
    finite = jnp.all(jnp.isfinite(x) | ~valid[:, None]) & jnp.all(jnp.isfinite(xp) | ~valid[:, None])
    x = jnp.where(valid[:, None], x, 0.0)
    xp = jnp.where(valid[:, None], xp, 0.0)
    xn, xpn, frame = _frame(x, xp, valid)
    sigma_given, thr_given = st.sigma > 0, st.threshold > 0
    t2 = jnp.where(thr_given, st.threshold**2, c * jnp.where(sigma_given, st.sigma, st.sigma_max) ** 2)
    return dict(x=x, xp=xp, xn=xn, xpn=xpn, valid=valid, scales=(frame[0][1], frame[1][1]), frame=frame,
                t2=t2, c=c, finite=finite, order=jnp.argsort(~valid, stable=True))  # order: kept points first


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
    hi = jax.lax.Precision.HIGHEST
    # H0 in the inliers' frame, T'ᵢ H0 Tᵢ⁻¹ (Tᵢ p = (p − c)/l), as the start vector
    v = jnp.matmul(_transform(mo.cp, mo.lp, inverse=False),
                   jnp.matmul(H0, _transform(mo.c, mo.l, inverse=True), precision=hi), precision=hi)
    v = _moments.inverse_iteration(mo.N, v.reshape(9), _LO_STEPS)
    # back to the global frame: T'ᵢ⁻¹ Hᵢ Tᵢ, unit norm
    g = jnp.matmul(_transform(mo.cp, mo.lp, inverse=True),
                   jnp.matmul(v.reshape(3, 3), _transform(mo.c, mo.l, inverse=False), precision=hi), precision=hi)
    H = g * jax.lax.rsqrt(jnp.sum(g * g))
    return H, (mo.k >= 5) & jnp.all(jnp.isfinite(H))


def _kept(size):
    """Hypotheses of a batch of `size` scored on all points after the pre-test."""
    return size if size <= _PRETEST_MIN_BATCH else max(1, (3 * size) // 8)


def _smallest(s, k):
    """Indices (k,) of the `k` smallest entries of `s` (ties: the first), by `k` passes of
    argmin (no sort: a batch is a few dozen entries)."""
    out = []
    for _ in range(k):
        i = jnp.argmin(s)
        out.append(i)
        s = s.at[i].set(jnp.inf)
    return jnp.stack(out)


def _init_state(kd, dtype):
    """The search state before the first batch: `(key data, drawn, rejected, best score,
    best Hn, best inlier count)`."""
    zero = jnp.zeros((), jnp.int32)
    return (kd, zero, zero, jnp.asarray(jnp.inf, dtype), jnp.eye(3, dtype=dtype) / jnp.sqrt(3.0), zero)


def _search_fns(ctx, st: _Settings, cfg: _Config):
    """The hypothesis loop's pieces for one pair: `draw(state, size)` (one batch),
    `more(state)` (whether to draw another: before the first batch, or while the RANSAC bound
    of the best inlier count is not reached and fewer than `max_hypotheses` were drawn) and
    `required(count)` (the bound)."""
    xn, xpn, valid, scales, t2, c = ctx["xn"], ctx["xpn"], ctx["valid"], ctx["scales"], ctx["t2"], ctx["c"]
    dtype = xn.dtype
    kv = jnp.sum(valid)
    order = ctx["order"]
    xx = jnp.concatenate([xn, xpn], axis=1)  # one gather per sample
    kf = jnp.maximum(kv, 4).astype(dtype)
    log_fail = jnp.log1p(-st.confidence)

    def required(count):
        w = jnp.minimum(count.astype(dtype) / jnp.maximum(kv, 1).astype(dtype), 1.0)
        w4 = w**4
        p = w4
        if _kept(cfg.batch) < cfg.batch:  # an all-inlier sample survives the pre-test (docstring)
            q = 1.0 - w
            p = w4 * jnp.minimum(1.0 - q**_PRETEST - _PRETEST * w * q ** (_PRETEST - 1), _PRETEST_ALPHA)
        return jnp.where(w4 >= 1.0, 0.0, jnp.where(p > 0, log_fail / jnp.log1p(-p), jnp.inf))

    def more(s):
        return (s[1] == 0) | ((s[1] < required(s[5])) & (s[1] < cfg.max_hypotheses))

    def hypothesis(u):
        idx = order[_distinct_ranks(u, kf)]
        pq = xx[idx]
        p, q = pq[:, :2], pq[:, 2:]
        H = four_point_homography(p, q)
        return H, _sample_ok(p, q) & jnp.all(jnp.isfinite(H))

    def score(H, a, b, v):
        return _scores(_sq_errors(H, a, b, scales, cfg.error), v, t2, st.method, st.sigma_max, c)

    def draw(state, size):
        kd, drawn, rejected, best_score, best_H, best_k = state
        bkey, sub = jax.random.split(jax.random.wrap_key_data(kd))
        u = jax.random.uniform(sub, (size, 4), dtype)
        live = (drawn + jnp.arange(size) < cfg.max_hypotheses) & ((drawn > 0) | (jnp.arange(size) < _FIRST_BATCH))
        Hs, ok = jax.vmap(hypothesis)(u)
        n_live, n_rejected = jnp.sum(live), jnp.sum(live & ~ok)
        keep = _kept(size)
        if keep < size:
            # pre-test: every hypothesis scored on the same `_PRETEST` random kept points, only
            # the `keep` best of them scored on all points (docs/design.md, Pre-test)
            up = jax.random.uniform(jax.random.fold_in(sub, 1), (_PRETEST,), dtype)
            pidx = order[jnp.minimum(jnp.floor(up * kf), kf - 1).astype(jnp.int32)]
            ones = jnp.ones(_PRETEST, bool)
            pre = jax.vmap(lambda H: score(H, xn[pidx], xpn[pidx], ones)[0])(Hs)
            sel = _smallest(jnp.where(live & ok, pre, jnp.inf), keep)
            Hs, ok, live = Hs[sel], ok[sel], live[sel]
        s, k = jax.vmap(lambda H: score(H, xn, xpn, valid))(Hs)
        s = jnp.where(live & ok, s, jnp.inf)
        k = jnp.where(ok, k, 0)
        i = jnp.argmin(s)
        cand_s, cand_H, cand_k = s[i], Hs[i], k[i]
        if cfg.lo_rounds:
            # LO-RANSAC (Chum, Matas, Kittler 2003): the batch's best hypothesis refitted once on
            # its inliers, kept if it scores better; the stopping bound then uses the refined
            # inlier count (a 4-point fit's count is low by the noise of its four points, which
            # at 50 % outliers more than doubled the hypotheses drawn)
            inl = valid & (_sq_errors(cand_H, xn, xpn, scales, cfg.error) < t2)
            Hr, ok_r = _refit_from(xn, xpn, inl, cand_H)
            sr, kr = _scores(_sq_errors(Hr, xn, xpn, scales, cfg.error), valid, t2, st.method, st.sigma_max, c)
            use = ok_r & (sr < cand_s)
            cand_s, cand_H, cand_k = jnp.where(use, sr, cand_s), jnp.where(use, Hr, cand_H), jnp.where(use, kr, cand_k)
        better = cand_s < best_score
        i32 = jnp.int32
        return (
            jax.random.key_data(bkey),
            (drawn + n_live).astype(i32),
            (rejected + n_rejected).astype(i32),
            jnp.where(better, cand_s, best_score),
            jnp.where(better, cand_H, best_H),
            jnp.where(better, cand_k, best_k).astype(i32),
        )

    return draw, more, required


def _search(x, xp, kd, valid, st: _Settings, cfg: _Config):
    """The hypothesis loop of one pair (one traced batch body, compile time: the first batch
    uses only its first 16 draws): the final search state."""
    draw, more, _ = _search_fns(_prepare(x, xp, valid, st), st, cfg)
    return jax.lax.while_loop(more, lambda s: draw(s, cfg.batch), _init_state(kd, x.dtype))


def _finish(x, xp, valid, st: _Settings, state, cfg: _Config):
    """From the search state of one pair: the local optimisation, the final fit, the status."""
    ctx = _prepare(x, xp, valid, st)
    x, xp, xn, xpn, scales, t2, c = ctx["x"], ctx["xp"], ctx["xn"], ctx["xpn"], ctx["scales"], ctx["t2"], ctx["c"]
    _, _, required = _search_fns(ctx, st, cfg)
    dtype = x.dtype
    sigma_given, thr_given = st.sigma > 0, st.threshold > 0
    estimate_sigma = ~sigma_given & ~thr_given
    kv = jnp.sum(valid)
    _, drawn, rejected, best_score, Hn, best_k = state
    need = required(best_k)
    found = jnp.isfinite(best_score)

    # local optimisation: DLT rounds on the inliers (one traced body; each refit by inverse
    # iteration from the current model, `_refit_from`: the rounds only choose the inliers, the
    # returned H is the full solve of `_inlier_dlt` or `fit`), stopped early at a fixed point:
    # when the next round would refit the same inliers at the same threshold it would return
    # the same H, so the result is that of all `lo_rounds` rounds
    def lo_round(carry):
        i, Hn, d2, t2, s2, _ = carry
        inl0 = valid & (d2 < t2)
        Hnew, ok = _refit_from(xn, xpn, inl0, Hn)
        Hn = jnp.where(ok, Hnew, Hn)
        d2 = jnp.where(ok, _sq_errors(Hn, xn, xpn, scales, cfg.error), d2)
        inl = valid & (d2 < t2)
        k = jnp.sum(inl)
        rss = jnp.sum(jnp.where(inl, d2, 0.0))
        s2_new = rss / jnp.maximum(2 * k - 8, 1).astype(dtype) / _truncation_factor(t2 / s2)
        good = estimate_sigma & ok & (k >= 5) & (s2_new > 0) & jnp.isfinite(s2_new)
        # σ̂ ≤ σ_max: on points that are mostly outliers the fixed point runs away upwards
        # (a wider threshold takes more outliers in; measured on AdelaideRMF: σ̂ 26–103 px)
        s2n = jnp.where(good, jnp.minimum(s2_new, st.sigma_max**2), s2)
        t2n = jnp.where(good, c * s2n, t2)
        fixed = jnp.all(inl == inl0) & (t2n == t2)
        return i + 1, Hn, d2, t2n, s2n, fixed

    s2 = t2 / c
    d2 = _sq_errors(Hn, xn, xpn, scales, cfg.error)
    if cfg.lo_rounds:
        _, Hn, d2, t2, s2, _ = jax.lax.while_loop(lambda cr: (cr[0] < cfg.lo_rounds) & ~cr[5], lo_round,
                                                  (jnp.int32(0), Hn, d2, t2, s2, jnp.asarray(False)))
    inl = valid & (d2 < t2) & found
    k = jnp.sum(inl)
    sig_used = jnp.where(sigma_given, st.sigma, jnp.sqrt(jnp.where(estimate_sigma, s2, t2 / c)))

    if cfg.with_fit:
        kw = {} if cfg.fit_method == "normalized_dlt" else {"max_steps": 50}
        F = fit(x, xp, mask=inl, method=cfg.fit_method, **kw)
        F = _with_sigma(F, jnp.where(sigma_given, st.sigma, 1.0), sigma_given)
        H_fit, fit_status = F.H, F.info.status
    else:  # (H, inliers) only: the same normalised DLT without its noise Jacobian, σ̂ and covariance
        F = None
        H_fit, fit_ok = _inlier_dlt(x, xp, inl)
        fit_status = jnp.where(fit_ok, val.Status.OK, val.Status.DEGENERATE)
    # issue 25 item 1: not OK when σ̂ sits at its cap σ_max, or when the final fit does not keep
    # its own inliers (the inliers of the final fit at the final threshold differ from them in
    # more than half as many points as there are inliers: most of them beyond it, or not a
    # self-consistent set); reported as NO_CONSENSUS (H NaN)
    capped = estimate_sigma & (cfg.lo_rounds > 0) & ~(s2 < st.sigma_max**2)
    (fc, fl), (fcp, flp) = ctx["frame"]
    Hn_fit = _transform(fcp, flp, inverse=False) @ H_fit @ _transform(fc, fl, inverse=True)
    inl_fit = valid & (_sq_errors(Hn_fit, xn, xpn, scales, cfg.error) < t2)
    suspect = capped | (jnp.sum(inl ^ inl_fit) > 0.5 * k)
    status = jnp.where(
        ~ctx["finite"],
        val.Status.NONFINITE_INPUT,
        jnp.where(
            (kv < 5) | ~found,
            val.Status.DEGENERATE,
            jnp.where(
                k < _min_inliers(st, kv),
                val.Status.NO_CONSENSUS,
                jnp.where(fit_status != val.Status.OK, fit_status,
                          jnp.where(suspect, val.Status.NO_CONSENSUS,
                                    jnp.where(drawn < need, val.Status.MAX_STEPS, val.Status.OK))),
            ),
        ),
    ).astype(jnp.int32)
    usable = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    H = jnp.where(usable, H_fit, jnp.nan)
    inliers = inl & usable
    info = RobustInfo(status, drawn, rejected, need, k.astype(jnp.int32), sig_used, jnp.sqrt(t2), F)
    return H, inliers, info


def _core(x, xp, kd, valid, st: _Settings, cfg: _Config):
    return _finish(x, xp, valid, st, _search(x, xp, kd, valid, st, cfg), cfg)


def _inlier_dlt(x, xp, inl):
    """The normalised DLT of the inliers `inl` in their own frame (eq. 12), on the moments kernel
    of [`fit`][hetero_h.fit]'s default method: `(H, ok)`, `H` the representative (pixels)."""
    xn, xpn, ((c, l), (cp, lp)) = _frame(x, xp, inl)
    Hn, ok = _refit(xn, xpn, inl)
    H = _transform(cp, lp, inverse=True) @ Hn @ _transform(c, l, inverse=False)
    return val.representative(H), ok


def _with_sigma(F: Fit, sigma, given):
    """`F` with its covariance, σ and point noise from the known σ (eq. 24) where `given`."""
    n = F.Xi.shape[1] // 4
    Pi = jnp.broadcast_to(sigma**2 * jnp.eye(4, dtype=F.Xi.dtype), (n, 4, 4))
    Xb = F.Xi.reshape(9, n, 4)
    cov = sigma**2 * jnp.einsum("kpa,lpa->kl", Xb, Xb, precision=_HI)
    cov = jnp.where(jnp.isfinite(F.H[0, 0]), 0.5 * (cov + cov.T), jnp.nan)
    pick = lambda a, b: jnp.where(given, a, b)  # noqa: E731
    return eqx.tree_at(lambda f: (f.cov, f.sigma, f.point_cov), F,
                       (pick(cov, F.cov), pick(jnp.stack([sigma, sigma]), F.sigma), pick(Pi, F.point_cov)))


#: search lanes when `robust_homography` is batched on CPU (see `_batched`)
LANES = 8
#: pairs per chunk of the local optimisation and final fit when batched on CPU: `FINISH_CHUNK`
#: without the `Fit`, `LANES` with it (its O(n²) residual matrices)
FINISH_CHUNK = 64


def _lanes(P, bat, search_step, init_all):
    """The searches of `P` pairs on `LANES` lanes (a work queue): each iteration draws one batch
    on every lane; a lane whose pair has finished writes that pair's state out and takes the
    next pair. A finished pair stops costing (in a chunk of a `vmap`, every pair waits for the
    slowest: at 50 % outliers the hypotheses drawn have median 112 and max 240), and the lanes
    keep each batch's scores in cache. Returns the final states of all pairs (as `init_all`)."""
    L = LANES
    take = lambda tree, idx: jax.tree.map(lambda a: a[idx], tree)  # noqa: E731

    def body(carry):
        lane, nxt, ls, out = carry
        ls, go = jax.vmap(search_step)(take(bat, jnp.minimum(lane, P - 1)), ls)
        done = (lane < P) & ~go
        w = jnp.where(done, lane, P)  # out of range: dropped
        out = jax.tree.map(lambda o, v: o.at[w].set(v, mode="drop"), out, ls)
        lane = jnp.where(done, nxt + jnp.cumsum(done) - 1, lane).astype(jnp.int32)
        nxt = (nxt + jnp.sum(done)).astype(jnp.int32)
        fresh = take(init_all, jnp.minimum(lane, P - 1))
        ls = jax.tree.map(lambda f, v: jnp.where(done.reshape((L,) + (1,) * (v.ndim - 1)), f, v), fresh, ls)
        return lane, nxt, ls, out

    lane = jnp.arange(L, dtype=jnp.int32)
    carry = (lane, jnp.int32(L), take(init_all, lane), init_all)
    return jax.lax.while_loop(lambda c: jnp.any(c[0] < P), body, carry)[3]


def _chunked_map(fn, args, size, chunk):
    """`vmap(fn)(*args)` as `lax.map` over chunks of `chunk` (the last padded with copies)."""
    k = -(-size // chunk)
    pad = k * chunk - size

    def chunks(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, axis=0)]) if pad else a
        return a.reshape((k, chunk) + a.shape[1:])

    out = jax.lax.map(lambda c: jax.vmap(fn)(*c), jax.tree.map(chunks, args))
    return jax.tree.map(lambda a: a.reshape((k * chunk,) + a.shape[2:])[:size], out)


@functools.cache
def _batched(cfg: _Config):
    """`_core` for one static `cfg`, with a batching rule: under `vmap` on CPU the searches run
    on `LANES` lanes fed from a queue of the pairs ([`_lanes`][]; measured 1000 pairs × 100
    matches: one vmap of everything streamed every intermediate through memory, ~10× slower
    per hypothesis than one pair alone; chunks of 8 pairs waited for their slowest pair), then
    the local optimisation and the final fit in chunks of `FINISH_CHUNK` pairs (`lax.map`
    over chunks, `vmap` inside: the written-out eigen-solver costs ~6× more per instance at a
    width of 8 than at 64)."""

    def plain(x, xp, kd, valid, st):
        return _core(x, xp, kd, valid, st, cfg)

    @custom_batching.custom_vmap
    def f(x, xp, kd, valid, st):
        return plain(x, xp, kd, valid, st)

    @f.def_vmap
    def rule(axis_size, in_batched, x, xp, kd, valid, st):
        # Unbatched leaves (the settings, usually) stay unbatched: closed over, not broadcast, so
        # that `lax.switch` on the method remains one real branch (a batched index would run
        # every score branch, σ-consensus's eight levels included, for every hypothesis).
        leaves, tree = jax.tree.flatten((x, xp, kd, valid, st))
        flags = jax.tree.leaves(tuple(in_batched))
        bat = [a for a, b in zip(leaves, flags, strict=True) if b]

        def per_pair(fn):
            def g(b, *extra):
                it = iter(b)
                full = [next(it) if f_ else a for a, f_ in zip(leaves, flags, strict=True)]
                return fn(*jax.tree.unflatten(tree, full), *extra)

            return g

        if jax.default_backend() != "cpu" or axis_size <= LANES:
            out = jax.vmap(per_pair(plain))(bat)
        else:
            def step(x, xp, kd, valid, st, ctx, s):
                draw, more, _ = _search_fns(ctx, st, cfg)
                s = draw(s, cfg.batch)
                return s, more(s)

            init_all = jax.vmap(per_pair(lambda x, xp, kd, valid, st: _init_state(kd, x.dtype)))(bat)
            ctx_all = jax.vmap(per_pair(lambda x, xp, kd, valid, st: _prepare(x, xp, valid, st)))(bat)
            states = _lanes(axis_size, (bat, ctx_all), lambda b, s: per_pair(step)(*b, s), init_all)
            fin = per_pair(lambda x, xp, kd, valid, st, s: _finish(x, xp, valid, st, s, cfg))
            out = _chunked_map(fin, (bat, states), axis_size, LANES if cfg.with_fit else FINISH_CHUNK)
        return out, jax.tree.map(lambda _: True, out)

    return f


@functools.partial(jax.jit, static_argnames="cfg")
def _robust(x, xp, key, valid, st, cfg):
    return _batched(cfg)(x, xp, jax.random.key_data(key), valid, st)


def _key_arg(key):
    if key is None:
        raise TypeError("key must be a jax.random key (e.g. jax.random.key(0)), got None")
    if isinstance(key, (int, np.integer)):
        raise TypeError("key must be a jax.random key, got an int; use jax.random.key(seed)")
    return key


def _options(n, sigma, method, threshold, confidence, max_hypotheses, batch, local_optimization,
             error, sigma_max, min_inliers, dtype, with_fit=True):
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    if isinstance(confidence, bool) or not (isinstance(confidence, (float, int)) and 0 < confidence < 1):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    max_hypotheses = val.max_steps_arg(max_hypotheses)
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    if local_optimization not in (True, False, "gold_standard"):
        raise ValueError(f"local_optimization must be True, False or 'gold_standard', got {local_optimization!r}")
    sig = None if sigma is None else val.sigma_arg("sigma", sigma).astype(dtype)
    thr = None if threshold is None else val.positive("threshold", threshold).astype(dtype)
    smax = sigma_max if sigma_max is not None else (2.0 * sig if sig is not None else SIGMA_MAX)
    smax = val.positive("sigma_max", smax).astype(dtype)
    if min_inliers is not None and (
            isinstance(min_inliers, bool) or not isinstance(min_inliers, (int, np.integer)) or min_inliers < 5):
        raise ValueError(f"min_inliers must be an integer >= 5, got {min_inliers!r}")
    cfg = _Config(
        error=error,
        batch=int(batch),
        max_hypotheses=max_hypotheses,
        lo_rounds=4 if local_optimization else 0,
        fit_method="gold_standard" if local_optimization == "gold_standard" else "normalized_dlt",
        with_fit=bool(with_fit) or local_optimization == "gold_standard",  # its H is the Fit's
    )
    zero = jnp.zeros((), dtype)
    st = _Settings(
        method=jnp.asarray(METHODS.index(method), jnp.int32),
        sigma=zero if sig is None else sig,
        threshold=zero if thr is None else thr,
        sigma_max=smax,
        confidence=jnp.asarray(confidence, dtype),
        min_inliers=jnp.asarray(-1 if min_inliers is None else int(min_inliers), jnp.int32),
    )
    return cfg, st


def _min_inliers(st, kept, cap: bool = True):
    """The consensus bound: `min_inliers` when given, else `max(10, ⌈0.05 k⌉)` of the `kept`
    point count (traced: a padded call counts its real points); at most `kept` with `cap`."""
    k = jnp.asarray(kept, jnp.int32)
    default = jnp.maximum(10, (k * 5 + 99) // 100)  # ⌈0.05 k⌉ in integers
    bound = jnp.where(st.min_inliers > 0, st.min_inliers, default)
    return jnp.minimum(bound, k) if cap else bound


def _robust_checks(x, xp, *, key=None, sigma=None, method="msac", threshold=None, confidence=0.999,
                   max_hypotheses=20_000, batch=32, local_optimization=True, mask=None, error="sampson",
                   sigma_max=None, min_inliers=None, **_):
    """The host checks of [`robust_homography`][] (`_eager`): the points, the key and the
    options (value checks its body skips under tracing)."""
    x, _ = val.point_pair(x, xp, min_points=5, mask=mask, general_position=False)
    _key_arg(key)
    _options(x.shape[0], sigma, method, threshold, confidence, max_hypotheses, batch, local_optimization,
             error, sigma_max, min_inliers, x.dtype)


def _robust_unpadded(out, n):
    H, inl, *info = out
    inl = jax.device_put(np.asarray(inl)[:n])
    if info and info[0].fit is not None:
        info = [eqx.tree_at(lambda i: i.fit, info[0], unpadded(info[0].fit, n))]
    return (H, inl, *info)


def _robust_accepted(out):
    """A compiled result stands when it has a model (OK or MAX_STEPS: the eager route returns
    those too); anything else is recomputed eagerly for its message. Without `return_info`
    (no status in the output) the model must be finite. (The two settings are two programs:
    the info's fit costs several times the search, see Local optimisation.)"""
    if len(out) > 2:
        return int(out[2].status) in (val.Status.OK, val.Status.MAX_STEPS)
    return bool(np.all(np.isfinite(np.asarray(out[0]))))


@compiled_when_eager(checks=_robust_checks, unpad=_robust_unpadded, accept=_robust_accepted)
def robust_homography(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    key,
    sigma=None,
    method: str = "msac",
    threshold=None,
    confidence: float = 0.999,
    max_hypotheses: int = 20_000,
    batch: int = 32,
    local_optimization=True,
    mask=None,
    return_info: bool = False,
    error: str = "sampson",
    sigma_max=None,
    min_inliers: int | None = None,
):
    """Robust homography from matches with outliers (module docstring; design: docs/design.md).

    **Arguments:**
    - `x`, `xp`: (n, 2) matches in pixels, n ≥ 5, `xp ~ H x` for the inliers.
    - `key`: a `jax.random` key; the result is a deterministic function of it.
    - `sigma`: the noise level σ (px, i.i.d. on all four coordinates) when known: the
      threshold is `χ²₂(0.999) σ²` on the squared error and the covariance uses σ. `None`: σ
      is estimated (docs/design.md, σ unknown).
    - `method`: `"msac"` (default), `"ransac"` or `"sigma_consensus"` (MAGSAC-style).
    - `threshold`: an explicit inlier threshold on the error (px), overriding σ's.
    - `confidence`: of the RANSAC stopping bound.
    - `max_hypotheses`: hard bound on the samples drawn; `batch`: hypotheses per batch after
      a first batch of 16 (static).
    - `local_optimization`: `True` (normalised-DLT rounds on the inliers), `False` (the
      final fit only), or `"gold_standard"` (DLT rounds, then the Gold Standard fit).
    - `mask`: optional (n,) bool of the points that exist (padded sets under `vmap`).
    - `return_info`: also return a [`RobustInfo`][].
    - `error`: `"sampson"` (default) or `"transfer"` (whitened one-sided transfer error).
    - `sigma_max`: the largest σ considered (σ-consensus, and the search threshold when σ is
      unknown); default `2σ` when σ is given, else 3 px.
    - `min_inliers`: below this many inliers the status is `NO_CONSENSUS` (default
      `max(10, ⌈0.05 n⌉)`, at most the number of kept points).

    **Returns:** `(H, inliers)`: `H` (3, 3) the representative (SPEC §1) of the final fit, NaN
    unless the status is OK or MAX_STEPS; `inliers` (n,) bool. With `return_info`,
    `(H, inliers, info)`. Eager calls raise `ValueError` for bad input (fewer than 5 points,
    non-finite kept points) and, without `return_info`, when there is no consensus; under
    `jit`/`vmap` read `info.status`.
    """
    x, xp = val.point_pair(x, xp, min_points=5, mask=mask, general_position=False)
    mask = val.mask_arg(mask, x.shape[0])
    key = _key_arg(key)
    valid = jnp.ones(x.shape[0], bool) if mask is None else mask
    cfg, settings = _options(x.shape[0], sigma, method, threshold, confidence, max_hypotheses, batch,
                       local_optimization, error, sigma_max, min_inliers, x.dtype, with_fit=return_info)
    H, inliers, info = _robust(x, xp, key, valid, settings, cfg)
    if val.is_concrete(info.status):
        st, k_min = int(info.status), int(_min_inliers(settings, jnp.sum(valid)))
        if st == val.Status.NO_CONSENSUS and int(info.n_inliers) >= k_min:
            why = (f"σ̂ = {float(info.sigma):.3g} px reached its cap sigma_max = {float(settings.sigma_max):.3g}"
                   if sigma is None and threshold is None and float(info.sigma) >= float(settings.sigma_max) else
                   "the final fit does not keep its own inliers (most beyond its threshold, or not a "
                   "self-consistent set)")
            msg = (f"x, xp: no consistent model: {why} ({int(info.n_inliers)} inliers); the estimate is not "
                   "trustworthy (status NO_CONSENSUS, H NaN): too few inliers or too much noise for this scale change")
            if not return_info:
                raise ValueError(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
    if val.is_concrete(info.status) and not return_info:
        st = int(info.status)
        if st == val.Status.NO_CONSENSUS:
            raise ValueError(
                f"x, xp: no consensus: the best model has {int(info.n_inliers)} inliers (< min_inliers = "
                f"{int(_min_inliers(settings, jnp.sum(valid)))}) after {int(info.hypotheses)} hypotheses; the matches may be "
                "all outliers, or σ / threshold too small. Pass return_info=True to get the status instead"
            )
        if st == val.Status.DEGENERATE:
            raise ValueError("x, xp: degenerate configuration: no sample of 4 points in general position "
                             "(all points collinear or coincident?)")
    return (H, inliers, info) if return_info else (H, inliers)


# --------------------------------------------------------------------------------------------
# several planes


class PlanesInfo(eqx.Module):
    """Diagnostics of [`detect_planes`][] (eager; plain arrays).

    - `sequential`: the [`RobustInfo`][] of each sequential fit, in order (the last one is the
      fit that stopped the search, unless `max_planes` were found).
    - `thresholds` (m,): the inlier threshold (px) of each detected plane; `sigmas` (m,) its σ.
    - `joint`: the route used for the final refinement (`"weighted"`, `"ml"`,
      `"independent"`, or `"none"` for fewer than one plane), and `joint_note`: why a
      fallback was taken (empty when the requested route ran).
    """

    sequential: tuple
    thresholds: Float[Array, " m"]
    sigmas: Float[Array, " m"]
    joint: str = eqx.field(static=True)
    joint_note: str = eqx.field(static=True)


@functools.partial(jax.jit, static_argnames="error")
def _plane_errors(x, xp, valid, Hs, error):
    """Squared errors (m, n) of every point to every plane, in pixels²."""
    xn, xpn, ((c, l), (cp, lp)) = _frame(x, xp, valid)

    def one(H):
        # H (pixels) → the frame: T' H T⁻¹
        T = jnp.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], x.dtype)
        Ti = T.at[:2, :2].multiply(l).at[:2, 2].set(c)
        Tp = T.at[:2, :2].multiply(1 / lp).at[:2, 2].set(-cp / lp)
        Hn = Tp @ H @ Ti
        return _sq_errors(Hn / jnp.linalg.norm(Hn), xn, xpn, (l, lp), error)

    return jax.vmap(one)(Hs)


def _padded(planes, dtype, n_max):
    """The padded form `(x, xp, mask)` of a list of planes, each padded to `n_max` points: the
    number of input points of [`detect_planes`][], so that the joint fit's shape is `(m, n)`
    whatever the planes' sizes, and a caller who pads its inputs to a few sizes (with `mask`)
    compiles one joint program per size and number of planes (a subset or re-split of the
    same matches included)."""
    m = len(planes)
    X, XP = np.zeros((m, n_max, 2)), np.zeros((m, n_max, 2))
    M = np.zeros((m, n_max), bool)
    for i, (a, b) in enumerate(planes):
        X[i, : len(a)], XP[i, : len(a)], M[i, : len(a)] = a, b, True
    return jnp.asarray(X, dtype), jnp.asarray(XP, dtype), jnp.asarray(M)


def _assign(d2, t2, valid):
    """Best plane per point among those within their threshold; −1 otherwise."""
    r = d2 / t2[:, None]
    best = np.argmin(r, axis=0)
    lab = np.where((np.min(r, axis=0) < 1.0) & valid, best, -1)
    return lab


def detect_planes(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    key,
    max_planes: int = 8,
    min_inliers: int | None = None,
    sigma=None,
    method: str = "msac",
    threshold=None,
    confidence: float = 0.999,
    max_hypotheses: int = 20_000,
    batch: int = 32,
    error: str = "sampson",
    sigma_max=None,
    joint: str = "weighted",
    mask=None,
    return_info: bool = False,
):
    """Planes in *unlabelled* matches of a multi-plane scene.

    1. Sequential robust fitting ([`robust_homography`][] on the points not yet explained,
       the same compiled program for every fit), stopped at the first fit without consensus
       (`min_inliers`) or after `max_planes`.
    2. Each point re-assigned to the plane of smallest error relative to that plane's
       threshold (a point within no plane's threshold is an outlier, −1); planes left with
       fewer than `min_inliers` points are dropped.
    3. The planes refined jointly with [`joint_homographies`][hetero_h.joint_homographies]
       (`joint`: `"weighted"` (default), `"ml"`, or `"independent"`; one plane: its
       normalised DLT), then step 2 once more with the refined homographies.

    Eager only (the number of planes found is data-dependent). Arguments as for
    [`robust_homography`][]; `min_inliers` default `max(10, ⌈0.05 n⌉)`; `sigma_max` (σ unknown)
    default `PLANES_SIGMA_MAX` = 1 px, not 3: in a multi-plane scene the search threshold must
    separate neighbouring planes. At 3 px (an 11-px Sampson threshold) the best MSAC hypothesis
    was a compromise across planes, and the σ̂ iteration on its inliers ran up to the cap (with
    more than ~29 % of the window's points from other planes the truncated-mean σ̂ grows each
    round): on AdelaideRMF the first fit took 806 of bonhall's 1068 matches (6 planes) at
    σ̂ = 2.0 px and 1375 of unihouse's 2084 at 3.0 px, and 2 planes of 6 and 5 were found (mean
    misclassification over the 19 sequences 0.184); at 1 px 4 and 4 (mean 0.105; one setting
    for all sequences, not tuned per sequence). A median-based σ̂ (robust to contamination)
    was tried as well and was worse (0.214 vs 0.172 on the six hardest sequences): real
    inlier residuals are heavier-tailed than Gaussian, so it under-estimates σ and splits planes.

    **Returns:** `(labels, Hs)`: `labels` (n,) int, −1 for outliers, `k` for plane `k` (planes
    ordered by detection); `Hs` (m, 3, 3) the representatives. With `return_info`, also a
    [`PlanesInfo`][].
    """
    from .joint import joint_homographies

    x, xp = val.point_pair(x, xp, min_points=5, mask=mask, general_position=False)
    mask = val.mask_arg(mask, x.shape[0])
    key = _key_arg(key)
    if isinstance(max_planes, bool) or not isinstance(max_planes, (int, np.integer)) or max_planes < 1:
        raise ValueError(f"max_planes must be a positive integer, got {max_planes!r}")
    if joint not in ("weighted", "ml", "independent"):
        raise ValueError(f"joint must be 'weighted', 'ml' or 'independent', got {joint!r}")
    n = x.shape[0]
    valid = jnp.ones(n, bool) if mask is None else mask
    if sigma_max is None and sigma is None:
        sigma_max = PLANES_SIGMA_MAX
    cfg, st = _options(n, sigma, method, threshold, confidence, max_hypotheses, batch, True, error, sigma_max,
                       min_inliers, x.dtype, with_fit=return_info)
    mi = int(_min_inliers(st, jnp.sum(valid), cap=False))
    # 1. sequential fits (the compiled program of robust_homography, shared)
    remaining = valid
    found, infos = [], []
    for k in jax.random.split(key, int(max_planes)):
        if int(jnp.sum(remaining)) < max(mi, 5):
            break
        H, inl, info = _robust(x, xp, k, remaining, st, cfg)
        infos.append(info)
        if int(info.status) not in (val.Status.OK, val.Status.MAX_STEPS) or int(info.n_inliers) < mi:
            break
        found.append((np.asarray(H), float(info.threshold), float(info.sigma)))
        remaining = remaining & ~inl
    Hs_seq = np.array([f[0] for f in found]).reshape(-1, 3, 3)
    t2 = np.array([f[1] for f in found]) ** 2
    sigmas = np.array([f[2] for f in found])
    vnp = np.asarray(valid)
    xn_np, xpn_np = np.asarray(x), np.asarray(xp)

    def assign(H_stack, t2):
        if len(H_stack) == 0:
            return np.full(n, -1)
        d2 = np.asarray(_plane_errors(x, xp, valid, jnp.asarray(H_stack, x.dtype), error))
        return _assign(d2, t2, vnp)

    labels = assign(Hs_seq, t2)
    keep = [k for k in range(len(Hs_seq)) if np.sum(labels == k) >= mi]
    Hs_seq, t2, sigmas = Hs_seq[keep], t2[keep], sigmas[keep]
    labels = assign(Hs_seq, t2)
    m = len(Hs_seq)
    route, note = ("none", "") if m == 0 else (joint if m >= 2 else "independent", "")
    Hs_out = Hs_seq
    if m >= 1:
        planes = [(xn_np[labels == k], xpn_np[labels == k]) for k in range(m)]
        if any(len(p[0]) < 5 for p in planes):
            note = "a plane has fewer than 5 points after re-assignment: sequential estimates kept"
            route = "none"
        else:
            try:
                kw = {} if sigma is None else {"sigma": float(st.sigma)}
                Hj = joint_homographies(_padded(planes, x.dtype, n), method=route, throw=False, **kw)
                if np.all(np.isfinite(np.asarray(Hj))):
                    Hs_out = np.asarray(Hj)
                else:
                    note = f"joint route {route!r} gave NaN (status not OK): sequential estimates kept"
                    route = "none"
            except (ValueError, RuntimeError) as err:
                note = f"joint route {route!r} failed ({err}); independent normalised DLT used"
                route = "independent"
                Hs_out = np.asarray(joint_homographies(_padded(planes, x.dtype, n), method="independent", throw=False))
        labels = assign(Hs_out, t2)
    labels = jnp.asarray(labels, jnp.int32)
    Hs_out = jnp.asarray(Hs_out, x.dtype).reshape(-1, 3, 3)
    if return_info:
        info = PlanesInfo(tuple(infos), jnp.sqrt(jnp.asarray(t2, x.dtype)), jnp.asarray(sigmas, x.dtype),
                          route, note)
        return labels, Hs_out, info
    return labels, Hs_out


def _plane_overlap(labels, truth):
    """`(lab, tru, overlap, pairs)`: the labels as int arrays, `overlap[i, j]` the number of
    points detected in plane `i` and labelled plane `j + 1`, and `pairs = (rows, cols)` of the
    best one-to-one matching (Hungarian algorithm, maximal total overlap)."""
    from scipy.optimize import linear_sum_assignment

    lab = np.asarray(labels).astype(int)
    tru = np.asarray(truth).astype(int)
    if lab.shape != tru.shape or lab.ndim != 1:
        raise ValueError(f"labels and truth must be (n,) arrays of one length, got {lab.shape} and {tru.shape}")
    m = int(lab.max(initial=-1)) + 1
    K = int(tru.max(initial=0))
    overlap = np.zeros((m, K))
    for i in range(m):
        for j in range(K):
            overlap[i, j] = np.sum((lab == i) & (tru == j + 1))
    pairs = linear_sum_assignment(-overlap) if m and K else (np.zeros(0, int), np.zeros(0, int))
    return lab, tru, overlap, pairs


def match_planes(labels, truth) -> np.ndarray:
    """The best one-to-one matching of detected planes to labelled planes, the one behind
    [`misclassification_error`][] (Hungarian algorithm on the point overlaps).

    **Arguments:** `labels` (n,) int from [`detect_planes`][] (−1 outlier, planes `0..m−1`);
    `truth` (n,) int, AdelaideRMF's convention (0 outlier, planes `1..K`).

    **Returns:** (K,) int: entry `j` is the detected plane matched to labelled plane `j + 1`,
    or −1 when it has none (fewer detected than labelled planes, or a pair of the matching
    without a common point: such a pair adds nothing to the misclassification error either).
    """
    _, tru, overlap, (r, c) = _plane_overlap(labels, truth)
    out = np.full(overlap.shape[1], -1)
    common = overlap[r, c] > 0
    out[c[common]] = r[common]
    return out


def misclassification_error(labels, truth) -> float:
    """The usual multi-model fitting measure: the fraction of points whose label is wrong after
    the best one-to-one matching of the detected planes to the true ones ([`match_planes`][],
    Hungarian algorithm), outliers counted as a class of their own (matched to the true outliers).
    `labels` follows [`detect_planes`][] (−1 outlier, planes `0..m−1`), `truth` AdelaideRMF's
    convention (0 outlier, planes `1..K`).

    **Arguments:** `labels` (n,) int from [`detect_planes`][]; `truth` (n,) int, 0 = outlier.

    **Returns:** a float in [0, 1].
    """
    lab, tru, overlap, (r, c) = _plane_overlap(labels, truth)
    correct = np.sum((lab == -1) & (tru == 0)) + overlap[r, c].sum()
    return float(1.0 - correct / len(lab))
