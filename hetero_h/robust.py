"""Robust front end: batched RANSAC / MSAC / σ-consensus with σ-consistent thresholds, for
one pair of views.

[`robust_homography`][] draws 4-point hypotheses in batches under `vmap`, scores each on all
points and keeps the best, refines it on its inliers (local optimisation) and fits the final
inliers. Several planes in unlabelled matches: [`detect_planes`][hetero_h.detect_planes]
(`hetero_h.planes`), built on this search; the measures of a detection:
`hetero_h.metrics`.

The design of the search (the frame, the hypotheses and their rejection, the errors and
thresholds, the scores, σ unknown, the stopping bound and its pre-test, the local optimisation,
the batched lanes) is written down, with the measurements behind its choices, in
`docs/design.md` ("Robust search").

**Exact duplicates** (a match `(x, x')` repeated, as real match lists hold 20–35 % of them)
count once: the search draws, scores, estimates σ and fits the final inliers on the distinct
matches, and the consensus bounds and checks count them; the returned `inliers` mark every
copy of an inlier (a copy has its first copy's error). A copy carries no information of its
own: counted twice it shrinks the covariance and can make a marginal consensus look
self-consistent (measured: `experiments/robust/README.md`, hard pairs).

**Status** (`info.status`): `OK`; `MAX_STEPS` (the bound was not reached within
`max_hypotheses`; H kept); `NO_CONSENSUS` (fewer than `min_inliers` inliers: e.g. all outliers;
H is NaN and no point is an inlier; also when σ̂ reached its cap `sigma_max` (at the default
cap, after a second search with the cap doubled whose consensus is refused or not meaningful:
[`_attempts`][]), or when the
inliers of the final fit at the final threshold differ from the final inliers in more than
half as many points: a model its own inliers do not support; or when the inliers do not
determine it: in one view within the noise of one line, or fewer than 8 distinct points, a
group within the noise of one point in one view counted once: then another search leaves
that group out but for one point, at most twice, [`_attempts`][]); `DEGENERATE` (fewer
than 5 kept points, or no non-degenerate sample); `NONFINITE_INPUT`.
"""

import functools
import importlib
import math
import warnings
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching
from jaxtyping import Array, Float, Int

from . import _validation as val
from ._eager import compiled_when_eager, cut_leaves
from ._linalg import adjugate, eye, transfer_points
from ._robust_kernels import (
    _distinct_ranks,
    _frame,
    _largest_cluster,
    _refit,
    _refit_from,
    _reframe,
    _sample_ok,
    _scores,
    _sq_errors,
    _within_noise_of_a_line,
    four_point_homography,
)
from ._robust_lanes import FINISH_CHUNK, LANES, _chunked_map, _lanes
from ._robust_options import ERRORS as ERRORS
from ._robust_options import METHODS as METHODS
from ._robust_options import SIGMA_MAX as SIGMA_MAX
from ._robust_options import _Config, _inputs, _key_arg, _min_inliers, _options, _Settings
from .fit import Fit, _duplicates_host, _first_copies, _first_points, _fit_point_leaves, fit

__all__ = ["RobustInfo", "robust_homography", "INLIER_QUANTILE", "chi2_2_quantile"]

_HI = jax.lax.Precision.HIGHEST

#: quantile of χ²₂ that sets the inlier threshold from σ
INLIER_QUANTILE = 0.999
#: size of the first batch of hypotheses
_FIRST_BATCH = 16
#: points of the pre-test of a batch; batches above `_PRETEST_MIN_BATCH` hypotheses keep
#: 3 in 8 of them for the full score; `_PRETEST_ALPHA`: the largest survival probability of
#: an all-inlier sample that the bound assumes (docs/design.md, Pre-test)
_PRETEST = 16
_PRETEST_MIN_BATCH = 8
_PRETEST_ALPHA = 0.995
#: the second search after a refusal for σ̂ at its default cap (`_attempts`): the cap times
#: `RETRY_CAP_FACTOR`, and an OK result only when its consensus is meaningful, at most
#: 10^`NFA_LOG10_MAX` false alarms expected (`_log10_nfa`)
RETRY_CAP_FACTOR = 2.0
NFA_LOG10_MAX = -3.0
#: searches of one pair at most (`_attempts`): the first, and up to two that leave out a group
#: within the noise of one point (the first of them also the cap's second search)
_ROUNDS = 3
#: shifted pairings of the chance-inlier rate of `_log10_nfa` (`_NFA_SHIFTS` · n pairs)
_NFA_SHIFTS = 16
#: fewest distinct inliers (`_distinct`) of an OK result: 2k − 8 residual degrees of freedom
#: (those of σ̂) at least the 8 of H
_MIN_DISTINCT = 8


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
    - `n_inliers`: distinct inliers of the final estimate (the consensus found, also for
      NO_CONSENSUS; exact copies of a match counted once, module docstring).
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
# the jitted core


class _Context(NamedTuple):
    """What the search and the final fit of one pair need (`_prepare`): the kept points `x`, `xp`
    (0 elsewhere), `valid` (the kept points less the exact copies of an earlier kept match:
    what the search, σ̂, the final fit and the checks count) and `first` (each point's first
    copy: itself but for a copy), their normalised frame (`xn`, `xpn`, 0 outside `valid`;
    `frame` = `((c, l), (c', l'))`, `scales` = `(l, l')`), the search threshold `t2` (given, from σ, or from σ_max), the χ²₂
    quantile `c` (`t2 = c σ²`), whether the kept points are `finite`, and `order`: the indices
    of the kept points first."""

    x: Any
    xp: Any
    xn: Any
    xpn: Any
    first: Any
    valid: Any
    scales: Any
    frame: Any
    t2: Any
    c: Any
    finite: Any
    order: Any


def _prepare(x, xp, valid, st: _Settings) -> _Context:
    """The [`_Context`][] of one pair."""
    dtype = x.dtype
    c = jnp.asarray(chi2_2_quantile(INLIER_QUANTILE), dtype)
    finite = jnp.all(jnp.isfinite(x) | ~valid[:, None]) & jnp.all(jnp.isfinite(xp) | ~valid[:, None])
    x = jnp.where(valid[:, None], x, 0.0)
    xp = jnp.where(valid[:, None], xp, 0.0)
    idx = jnp.arange(x.shape[0], dtype=jnp.int32)
    first = jnp.where(st.dedupe, _first_copies(x, xp, valid), idx)
    valid = valid & (first == idx)
    xn, xpn, frame = _frame(x, xp, valid)
    sigma_given, thr_given = st.sigma > 0, st.threshold > 0
    t2 = jnp.where(thr_given, st.threshold**2, c * jnp.where(sigma_given, st.sigma, st.sigma_max) ** 2)
    return _Context(x=x, xp=xp, xn=xn, xpn=xpn, first=first, valid=valid, scales=(frame[0][1], frame[1][1]), frame=frame,
                    t2=t2, c=c, finite=finite, order=_kept_first(valid))


def _kept_first(valid):
    """The indices (n,) of the kept points in index order, then the others: the stable argsort
    of `~valid` from a running count and one scatter (under `vmap` on CPU ~11× cheaper than
    the sort, measured at 500 × 100)."""
    n = valid.shape[0]
    c = jnp.cumsum(valid) - 1
    pos = jnp.where(valid, c, c[-1] + jnp.arange(n) - c)  # others after the c[-1] + 1 kept ones
    return jnp.zeros(n, jnp.int32).at[pos].set(jnp.arange(n, dtype=jnp.int32))


def _kept(size):
    """Hypotheses of a batch of `size` scored on all points after the pre-test."""
    return size if size <= _PRETEST_MIN_BATCH else max(1, (3 * size) // 8)


def _smallest(s, k):
    """Indices (k,) of the `k` smallest entries of `s` (ties: the first): a stable argsort (one
    sort op; the `k` passes of argmin it replaces were written out, ~9 ops each)."""
    return jnp.argsort(s, stable=True)[:k]


class _SearchState(NamedTuple):
    """The state of the hypothesis loop of one pair: the PRNG `key_data`, the samples `drawn`
    and `rejected` so far, and the best hypothesis: its `best_score`, `best_H` (normalised
    frame), inlier count `best_k` and squared errors `best_d2` (n,) (the local optimisation
    starts from them: no second trace of the error kernel), and `need`, the RANSAC bound of
    `best_k` (∞ before the first batch)."""

    key_data: Any
    drawn: Any
    rejected: Any
    best_score: Any
    best_H: Any
    best_k: Any
    best_d2: Any
    need: Any


def _init_state(kd, n, dtype) -> _SearchState:
    """The search state of `n` points before the first batch (errors ∞: no inliers)."""
    zero = jnp.zeros((), jnp.int32)
    inf = jnp.asarray(jnp.inf, dtype)
    H0 = np.eye(3, dtype=dtype) / np.sqrt(np.asarray(3.0, dtype))
    return _SearchState(kd, zero, zero, inf, H0, zero, jnp.full(n, jnp.inf, dtype), inf)


def _search_fns(ctx: _Context, st: _Settings, cfg: _Config):
    """The hypothesis loop's pieces for one pair: `draw(state, size)` (one batch),
    `more(state)` (whether to draw another: before the first batch, or while the RANSAC bound
    of the best inlier count is not reached and fewer than `max_hypotheses` were drawn) and
    `required(count)` (the bound)."""
    xn, xpn, valid, scales, t2, c, order = ctx.xn, ctx.xpn, ctx.valid, ctx.scales, ctx.t2, ctx.c, ctx.order
    dtype = xn.dtype
    kv = jnp.sum(valid)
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

    def more(s: _SearchState):
        return (s.drawn == 0) | ((s.drawn < s.need) & (s.drawn < cfg.max_hypotheses))

    def hypothesis(u):
        idx = order[_distinct_ranks(u, kf)]
        pq = xx[idx]
        p, q = pq[:, :2], pq[:, 2:]
        H = four_point_homography(p, q)
        return H, _sample_ok(p, q) & jnp.all(jnp.isfinite(H))

    def errors(H, a, b):
        return _sq_errors(H, a, b, scales, cfg.error)

    def score(d2, v):
        return _scores(d2, v, t2, st.method, st.sigma_max, c)

    def draw(state: _SearchState, size) -> _SearchState:
        drawn = state.drawn
        bkey, sub = jax.random.split(jax.random.wrap_key_data(state.key_data))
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
            pre = jax.vmap(lambda H: score(errors(H, xn[pidx], xpn[pidx]), ones)[0])(Hs)
            sel = _smallest(jnp.where(live & ok, pre, jnp.inf), keep)
            Hs, ok, live = Hs[sel], ok[sel], live[sel]
        d2s = jax.vmap(lambda H: errors(H, xn, xpn))(Hs)
        s, k = jax.vmap(lambda d2: score(d2, valid))(d2s)
        s = jnp.where(live & ok, s, jnp.inf)
        k = jnp.where(ok, k, 0)
        i = jnp.argmin(s)
        cand_s, cand_H, cand_k, cand_d2 = s[i], Hs[i], k[i], d2s[i]
        if cfg.lo_rounds:
            # LO-RANSAC (Chum, Matas, Kittler 2003): the batch's best hypothesis refitted once on
            # its inliers, kept if it scores better; the stopping bound then uses the refined
            # inlier count (a 4-point fit's count is low by the noise of its four points, which
            # at 50 % outliers more than doubled the hypotheses drawn)
            Hr, ok_r = _refit_from(xn, xpn, valid & (cand_d2 < t2), cand_H)
            d2r = errors(Hr, xn, xpn)
            sr, kr = score(d2r, valid)
            use = ok_r & (sr < cand_s)
            cand_s, cand_H, cand_k, cand_d2 = (jnp.where(use, a, b) for a, b in
                                               ((sr, cand_s), (Hr, cand_H), (kr, cand_k), (d2r, cand_d2)))
        better = cand_s < state.best_score
        i32 = jnp.int32
        best_k = jnp.where(better, cand_k, state.best_k).astype(i32)
        return _SearchState(
            jax.random.key_data(bkey),
            (drawn + n_live).astype(i32),
            (state.rejected + n_rejected).astype(i32),
            jnp.where(better, cand_s, state.best_score),
            jnp.where(better, cand_H, state.best_H),
            best_k,
            jnp.where(better, cand_d2, state.best_d2),
            required(best_k),
        )

    return draw, more, required


def _search(ctx: _Context, kd, st: _Settings, cfg: _Config):
    """The hypothesis loop of one pair (one traced batch body, compile time: the first batch
    uses only its first 16 draws): the final search state."""
    draw, more, _ = _search_fns(ctx, st, cfg)
    return jax.lax.while_loop(more, lambda s: draw(s, cfg.batch), _init_state(kd, ctx.x.shape[0], ctx.x.dtype))


class _LOState(NamedTuple):
    """The local optimisation's loop state: rounds done `i`, the model `Hn` (normalised frame),
    its squared errors `d2`, the threshold `t2` and σ² `s2` (σ̂² when σ is estimated), and
    whether the last round reached a `fixed` point."""

    i: Any
    Hn: Any
    d2: Any
    t2: Any
    s2: Any
    fixed: Any


class _FinalFit(NamedTuple):
    """The final fit of the inliers: the [`Fit`][hetero_h.Fit] (None without it), its `H`
    (pixels) and `status`."""

    fit: Any
    H: Any
    status: Any


def _estimates_sigma(st: _Settings):
    """Whether σ is estimated: neither σ nor a threshold given."""
    return ~(st.sigma > 0) & ~(st.threshold > 0)


def _local_optimization(ctx: _Context, st: _Settings, cfg: _Config, Hn, d2) -> _LOState:
    """Up to `lo_rounds` DLT rounds on the inliers from the search's best model `Hn` and its
    squared errors `d2` (σ re-estimated after each when unknown): the final model, errors,
    threshold and σ².

    One traced body; each refit by inverse iteration from the current model (`_refit_from`:
    the rounds only choose the inliers, the returned H is the full solve of `_inlier_dlt` or
    `fit`), stopped early at a fixed point: when the next round would refit the same inliers at
    the same threshold it would return the same H, so the result is that of all rounds."""
    xn, xpn, valid, scales, c = ctx.xn, ctx.xpn, ctx.valid, ctx.scales, ctx.c
    estimate_sigma = _estimates_sigma(st)

    def lo_round(s: _LOState) -> _LOState:
        inl0 = valid & (s.d2 < s.t2)
        Hnew, ok = _refit_from(xn, xpn, inl0, s.Hn)
        Hn = jnp.where(ok, Hnew, s.Hn)
        d2 = jnp.where(ok, _sq_errors(Hn, xn, xpn, scales, cfg.error), s.d2)
        inl = valid & (d2 < s.t2)
        k = jnp.sum(inl)
        rss = jnp.sum(jnp.where(inl, d2, 0.0))
        s2_new = rss / jnp.maximum(2 * k - 8, 1).astype(xn.dtype) / _truncation_factor(s.t2 / s.s2)
        good = estimate_sigma & ok & (k >= 5) & (s2_new > 0) & jnp.isfinite(s2_new)
        # σ̂ ≤ σ_max: on points that are mostly outliers the fixed point runs away upwards
        # (a wider threshold takes more outliers in; measured on AdelaideRMF: σ̂ 26–103 px)
        s2n = jnp.where(good, jnp.minimum(s2_new, st.sigma_max**2), s.s2)
        t2n = jnp.where(good, c * s2n, s.t2)
        fixed = jnp.all(inl == inl0) & (t2n == s.t2)
        return _LOState(s.i + 1, Hn, d2, t2n, s2n, fixed)

    t2 = jnp.where(estimate_sigma, jnp.minimum(ctx.t2, c * st.lo_sigma**2), ctx.t2)
    start = _LOState(jnp.int32(0), Hn, d2, t2, t2 / c, jnp.asarray(False))
    if not cfg.lo_rounds:
        return start
    return jax.lax.while_loop(lambda s: (s.i < cfg.lo_rounds) & ~s.fixed, lo_round, start)


def _final_fit(ctx: _Context, st: _Settings, cfg: _Config, inl) -> _FinalFit:
    """The [`fit`][hetero_h.fit] of the final inliers (with σ where given), or without
    `with_fit` the same normalised DLT without its noise Jacobian, σ̂ and covariance."""
    if cfg.with_fit:
        sigma_given = st.sigma > 0
        kw = {} if cfg.fit_method == "normalized_dlt" else {"max_steps": 50}
        F = fit(ctx.x, ctx.xp, mask=inl, method=cfg.fit_method, **kw)
        F = _with_sigma(F, jnp.where(sigma_given, st.sigma, 1.0), sigma_given)
        return _FinalFit(F, F.H, F.info.status)
    H, ok = _inlier_dlt(ctx.x, ctx.xp, inl)
    return _FinalFit(None, H, jnp.where(ok, val.Status.OK, val.Status.DEGENERATE))


def _suspect(ctx: _Context, st: _Settings, cfg: _Config, lo: _LOState, H_fit, inl, s2, drawn):
    """`(suspect, group)`. Issue 25 item 1: a model not to trust (reported as NO_CONSENSUS, H NaN): σ̂ sits at its
    cap σ_max; or the final fit does not keep its own inliers (the inliers of `H_fit` at the
    final threshold differ from `inl` in more than half as many points as there are inliers:
    most of them beyond it, or not a self-consistent set); or the inliers do not determine a
    homography: in one view they lie within the noise (σ² = `s2`, px²) of one line or one
    point (`_within_noise_of_a_line`), or fewer than `_MIN_DISTINCT` distinct points support it
    (at most `min_inliers`), the largest group of inliers within the noise of one point in one
    view counted once (`_distinct`; docs/design.md, Status); or (the second search,
    `st.gate` finite) its consensus is one chance could give (`_log10_nfa` above the gate).
    `group` (n,): when too few distinct inliers are a reason, the group of inliers `_distinct`
    counted once, but its centre (what `_attempts` leaves out of a second search)."""
    capped = _at_cap(st, cfg, lo.s2)
    Hn_fit = _reframe(H_fit, ctx.frame)
    inl_fit = ctx.valid & (_sq_errors(Hn_fit, ctx.xn, ctx.xpn, ctx.scales, cfg.error) < lo.t2)
    flat = jnp.any(jax.vmap(_within_noise_of_a_line, (0, None, 0))(*_views(ctx, inl, s2)))
    distinct, others = _distinct(ctx, inl, s2)
    few = distinct < jnp.minimum(_MIN_DISTINCT, _min_inliers(st, jnp.sum(ctx.valid)))
    chance = _log10_nfa(ctx, cfg, Hn_fit, lo.t2, jnp.sum(inl), drawn) > st.gate
    return capped | (jnp.sum(inl ^ inl_fit) > 0.5 * jnp.sum(inl)) | flat | few | chance, few & others


def _at_cap(st: _Settings, cfg: _Config, s2):
    """Whether σ̂² = `s2` sits at its cap `σ_max²` and so refuses the model (`_suspect`; the
    pairs `_attempts` searches again): σ estimated by the local optimisation, in
    `robust_homography` (`st.cap_refuses`). Without local optimisation σ̂ is the cap's own
    value, not an estimate, and refuses nothing."""
    return st.cap_refuses & _estimates_sigma(st) & (cfg.lo_rounds > 0) & ~(s2 < st.sigma_max**2)


def _log10_nfa(ctx: _Context, cfg: _Config, Hn, t2, k, drawn):
    """log₁₀ of the number of false alarms of a consensus of `k` distinct inliers of `Hn` at
    the threshold `t2` after `drawn` hypotheses (a-contrario RANSAC, Moisan & Stival 2004):
    `drawn · P(Bin(N − 4, p) ≥ k − 4)` over the `N` distinct kept matches, `p` the rate at
    which a match that is not one falls within the threshold, measured on this model: the
    fraction of `_NFA_SHIFTS · N` mismatched pairs `(xᵢ, x'ᵢ₊ₛ)` of the distinct kept matches
    (`_NFA_SHIFTS` shifts `s` spread over `1 … N − 1`, so padding changes nothing) whose
    smaller one-sided transfer error is within it (a few operations where the search's error
    is a hundred; the Sampson error is at most it to first order, so this `p` may err low: the
    gate `NFA_LOG10_MAX` was chosen on this measure, `experiments/robust/README.md`).
    The binomial tail is its Chernoff bound `exp(−(N − 4) KL(a ‖ p))`, `a = (k − 4)/(N − 4)`
    (an upper bound: the gate it sets is conservative). Large when the inliers are as many as
    chance puts within a wide threshold (a large σ̂, a strong zoom into a cluster)."""
    n = ctx.x.shape[0]
    kept = jnp.sum(ctx.valid)
    # the r-th distinct kept match against the (r + s)-th (mod their count): the same pairs
    # whatever padding or masked-out rows surround them
    r = jnp.arange(n)
    s = 1 + (jnp.arange(_NFA_SHIFTS) * jnp.maximum(kept - 1, 1)) // _NFA_SHIFTS
    rs = (r[None, :] + s[:, None]) % jnp.maximum(kept, 1)
    i, j = ctx.order, ctx.order[rs]  # (n,), (S, n)
    l, lp = ctx.scales
    fwd, bwd = transfer_points(Hn, ctx.xn), transfer_points(adjugate(Hn), ctx.xpn)
    # the one-sided transfer errors (px²) of the pair (i, j), the smaller of the two
    d2 = jnp.minimum(lp**2 * jnp.sum((ctx.xpn[j] - fwd[i]) ** 2, -1), l**2 * jnp.sum((ctx.xn[i] - bwd[j]) ** 2, -1))
    both = (r < kept)[None, :] & (rs != r[None, :])
    hits, pairs = jnp.sum(both & (d2 < t2)), jnp.sum(both)
    dt = ctx.xn.dtype
    p = hits.astype(dt) / jnp.maximum(pairs, 1).astype(dt)
    m = jnp.maximum(kept - 4, 1).astype(dt)
    a = jnp.clip((k - 4).astype(dt) / m, 0.0, 1.0)
    pc = jnp.clip(p, 1e-300, 1.0 - 1e-16)
    kl = a * jnp.log(jnp.maximum(a, 1e-300) / pc) + (1 - a) * jnp.log(jnp.maximum(1 - a, 1e-300) / (1 - pc))
    log_tail = jnp.where(a > p, -m * kl, 0.0)
    return jnp.log10(jnp.maximum(drawn, 1).astype(dt)) + log_tail / np.log(10.0)


def _distinct(ctx: _Context, inl, s2):
    """`(count, others)`: the inlier count with the largest group of inliers within the noise
    of one point in either view counted as one point: within `2 c σ²` (c = χ²₂(0.999), σ² =
    `s2`) of one of them, the inlier rule for the difference of two noisy copies of one point;
    and that group but its centre (n,) bool. Such a group carries the information of one point
    (tight in both views: one patch) or of none (spread in the other view: only a singular map
    sends it to one point), not one per match."""
    m, others = jax.vmap(_largest_cluster, (0, None, 0))(*_views(ctx, inl, 2.0 * ctx.c * s2))
    v = jnp.argmax(m)
    return jnp.sum(inl) - jnp.maximum(m[v], 1) + 1, others[v]


def _views(ctx: _Context, inl, r2):
    """`(points, inl, r2 in each view's frame)`: the two views stacked (2, n, 2), for one `vmap`
    of a per-view check (one trace of it) over both; `r2` in px²."""
    l, lp = ctx.scales
    return jnp.stack([ctx.xn, ctx.xpn]), inl, r2 / jnp.stack([l, lp]) ** 2


def _status(ctx: _Context, st: _Settings, found, k, fit_status, suspect, drawn, need):
    """The [`Status`][hetero_h.Status] of one pair (module docstring), in order of precedence."""
    kv = jnp.sum(ctx.valid)
    return jnp.where(
        ~ctx.finite,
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


def _finish(ctx: _Context, st: _Settings, state: _SearchState, cfg: _Config):
    """From the search state of one pair: the local optimisation, the final fit, the status."""
    valid = ctx.valid
    need = state.need
    found = jnp.isfinite(state.best_score)
    lo = _local_optimization(ctx, st, cfg, state.best_H, state.best_d2)
    inl = valid & (lo.d2 < lo.t2) & found
    k = jnp.sum(inl)
    sig_used = jnp.where(st.sigma > 0, st.sigma, jnp.sqrt(jnp.where(_estimates_sigma(st), lo.s2, lo.t2 / ctx.c)))
    final = _final_fit(ctx, st, cfg, inl)
    suspect, group = _suspect(ctx, st, cfg, lo, final.H, inl, sig_used**2, state.drawn)
    status = _status(ctx, st, found, k, final.status, suspect, state.drawn, need)
    usable = (status == val.Status.OK) | (status == val.Status.MAX_STEPS)
    H = jnp.where(usable, final.H, jnp.nan)
    info = RobustInfo(status, state.drawn, state.rejected, need, k.astype(jnp.int32), sig_used, jnp.sqrt(lo.t2),
                      final.fit)
    # a copy is an inlier with its first copy (the same points: the same error)
    return (H, (inl & usable)[ctx.first], info), group


def _core(x, xp, kd, valid, st: _Settings, cfg: _Config):
    """One pair: the search and its finish on one [`_Context`][] (prepared once): `(out,
    group)`, `out = (H, inliers, info)` and `group` as [`_suspect`][] gives it."""
    ctx = _prepare(x, xp, valid, st)
    return _finish(ctx, st, _search(ctx, kd, st, cfg), cfg)


def _inlier_dlt(x, xp, inl):
    """The normalised DLT of the inliers `inl` in their own frame (eq. 12), on the moments kernel
    of [`fit`][hetero_h.fit]'s default method: `(H, ok)`, `H` the representative (pixels)."""
    xn, xpn, frame = _frame(x, xp, inl)
    Hn, ok = _refit(xn, xpn, inl)
    H = _reframe(Hn, frame, inverse=True)
    return val.representative(H), ok


def _with_sigma(F: Fit, sigma, given):
    """`F` with its covariance, σ and point noise from the known σ (eq. 24) where `given`."""
    n = F.Xi.shape[1] // 4
    Pi = jnp.broadcast_to(sigma**2 * eye(4, dtype=F.Xi.dtype), (n, 4, 4))
    Xb = F.Xi.reshape(9, n, 4)
    cov = sigma**2 * jnp.einsum("kpa,lpa->kl", Xb, Xb, precision=_HI)
    cov = jnp.where(jnp.isfinite(F.H[0, 0]), 0.5 * (cov + cov.T), jnp.nan)
    pick = lambda a, b: jnp.where(given, a, b)  # noqa: E731
    return eqx.tree_at(lambda f: (f.cov, f.sigma, f.point_cov), F,
                       (pick(cov, F.cov), pick(jnp.stack([sigma, sigma]), F.sigma), pick(Pi, F.point_cov)))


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
        return _attempts(lambda s, left_out: plain(x, xp, kd, valid & ~left_out, s), st, cfg, (), x.shape[0])

    @f.def_vmap
    def rule(axis_size, in_batched, x, xp, kd, valid, st):
        # Unbatched leaves (the settings, usually) stay unbatched: closed over, not broadcast, so
        # that `lax.switch` on the method remains one real branch (a batched index would run
        # every score branch, σ-consensus's eight levels included, for every hypothesis). The
        # attempts (`_attempts`) loop over the whole batch, with settings of the loop's count;
        # the mask is batched, since a later round leaves out points of some pairs only.
        flags = jax.tree.leaves(tuple(in_batched))
        flags[3] = True
        valid_b = valid if in_batched[3] else jnp.broadcast_to(valid, (axis_size,) + valid.shape)

        def run(st_i, left_out):
            leaves, tree = jax.tree.flatten((x, xp, kd, valid_b & ~left_out, st_i))
            bat = [a for a, b in zip(leaves, flags, strict=True) if b]

            def per_pair(fn):
                def g(b, *extra):
                    it = iter(b)
                    full = [next(it) if f_ else a for a, f_ in zip(leaves, flags, strict=True)]
                    return fn(*jax.tree.unflatten(tree, full), *extra)

                return g

            if jax.default_backend() != "cpu" or axis_size <= LANES:
                return jax.vmap(per_pair(plain))(bat)

            def step(x, xp, kd, valid, st, ctx, s):
                draw, more, _ = _search_fns(ctx, st, cfg)
                s = draw(s, cfg.batch)
                return s, more(s)

            init_all = jax.vmap(per_pair(lambda x, xp, kd, valid, st: _init_state(kd, x.shape[0], x.dtype)))(bat)
            ctx_all = jax.vmap(per_pair(lambda x, xp, kd, valid, st: _prepare(x, xp, valid, st)))(bat)
            states = _lanes(axis_size, (bat, ctx_all), lambda b, s: per_pair(step)(*b, s), init_all)
            # the prepared contexts reused (not prepared again: `_prepare`'s duplicate flags sort)
            fin = per_pair(lambda x, xp, kd, valid, st, ctx, s: _finish(ctx, st, s, cfg))
            return _chunked_map(fin, (bat, ctx_all, states), axis_size, LANES if cfg.with_fit else FINISH_CHUNK)

        out = _attempts(run, st, cfg, (axis_size,), x.shape[-2])
        return out, jax.tree.map(lambda _: True, out)

    return f


def _attempts(run, st: _Settings, cfg: _Config, batch: tuple, n: int):
    """`run(st, left_out)` (one pair of `n` points, `batch = ()`, or a batch `(B,)` of them:
    `((H, inliers, info), group)`, the points `left_out` (batch + (n,)) not kept), and another
    search for the pairs refused (NO_CONSENSUS) by the first because σ̂ reached its default cap
    (`st.retry`, [`_at_cap`][]) or, in `robust_homography` (`st.cap_refuses`), by any round but
    the last because too few distinct points support the model: a group of its inliers within
    the noise of one point in one view (a cluster of outliers at an extreme scale change can
    outnumber the plane's inliers), which the later rounds leave out but for its centre. The
    later rounds have the cap times `RETRY_CAP_FACTOR` (with `st.retry`; a cap given is kept)
    and a result of theirs is kept when it is OK and its consensus meaningful (`_log10_nfa` ≤
    `NFA_LOG10_MAX`); otherwise the first refusal stands. One `while_loop` of at most
    `_ROUNDS` rounds whose settings depend on the round only (so `run` is traced once and, in a
    batch, the settings stay unbatched); a batch runs another round when any of its pairs
    needs it, over all of them (measured: `experiments/robust/README.md`)."""
    second = eqx.tree_at(lambda s: (s.sigma_max, s.gate, s.lo_sigma), st,
                         (jnp.where(st.retry, RETRY_CAP_FACTOR, 1.0) * st.sigma_max,
                          jnp.full_like(st.gate, NFA_LOG10_MAX), jnp.where(st.retry, st.sigma_max, st.lo_sigma)))
    shape = jax.eval_shape(run, st, jnp.zeros(batch + (n,), bool))[0]

    def body(c):
        i, out, todo, left_out = c
        st_i = jax.tree.map(lambda a, b: jnp.where(i == 0, a, b), st, second)
        new, group = run(st_i, left_out)
        status, sigma = new[2].status, new[2].sigma
        take = todo & ((i == 0) | (status == val.Status.OK))
        out = jax.tree.map(lambda a, b: jnp.where(take.reshape(take.shape + (1,) * (a.ndim - take.ndim)), a, b),
                           new, out)
        refused = todo & (status == val.Status.NO_CONSENSUS)
        at_cap = (i == 0) & st_i.retry & _at_cap(st_i, cfg, sigma**2)
        cluster = st_i.cap_refuses & jnp.any(group, axis=-1)
        return i + 1, out, refused & (at_cap | cluster), left_out | (group & (refused & cluster)[..., None])

    init = (jnp.zeros((), jnp.int32), jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), shape),
            jnp.ones(batch, bool), jnp.zeros(batch + (n,), bool))
    return jax.lax.while_loop(lambda c: (c[0] < _ROUNDS) & jnp.any(c[2]), body, init)[1]


@functools.partial(jax.jit, static_argnames="cfg")
def _robust(x, xp, key, valid, st, cfg):
    return _batched(cfg)(x, xp, jax.random.key_data(key), valid, st)


def _robust_checks(x, xp, *, key=None, sigma=None, method="msac", threshold=None, confidence=0.999,
                   max_hypotheses=20_000, batch=32, local_optimization=True, mask=None, error="sampson",
                   sigma_max=None, min_inliers=None, **_):
    """The host checks of [`robust_homography`][] (`_eager`): the points, the key and the
    options (value checks its body skips under tracing)."""
    x, _ = val.point_pair(x, xp, min_points=5, mask=mask, general_position=False, host=True)
    _key_arg(key)
    _options(x.shape[0], sigma, method, threshold, confidence, max_hypotheses, batch, local_optimization,
             error, sigma_max, min_inliers, x.dtype, host=True)


def _entry_unpadded(out, n):
    return cut_leaves(out, n, _entry_point_leaves)


def _entry_point_leaves(path):
    """The per-point leaves of [`_robust_entry`][]'s `(H, inliers, info, valid, settings, at_cap)`
    ([`cut_leaves`][]): `inliers`, `valid` and the per-point leaves of `info.fit`."""
    if len(path) == 1:
        return _first_points if getattr(path[0], "idx", None) in (1, 3) else None
    return _fit_point_leaves(path[2:]) if getattr(path[1], "name", None) == "fit" else None


def _returned(out):
    """Every compiled result of [`_robust_entry`][] stands: the eager messages are made from it
    ([`_report`][]), so a refused pair is not searched again op by op."""
    return True


@compiled_when_eager(checks=_robust_checks, unpad=_entry_unpadded, accept=_returned, takes_throw=False)
def _robust_entry(x, xp, *, key, sigma, method, threshold, confidence, max_hypotheses, batch,
                  local_optimization, mask, return_info, error, sigma_max, min_inliers):
    """The traced body of [`robust_homography`][]: `(H, inliers, info, valid, settings,
    at_cap)`, everything its eager messages need (the kept points `valid`, the traced settings
    and whether σ̂ sits at its cap), so that an eager call is one compiled program also when
    the pair is refused. Called with `throw`, which only tells `_eager` whether the host checks
    run (`False`: never raise for a value): one program for every `throw`."""
    x, xp, key, valid = _inputs(x, xp, key, mask)
    cfg, settings = _options(x.shape[0], sigma, method, threshold, confidence, max_hypotheses, batch,
                             local_optimization, error, sigma_max, min_inliers, x.dtype, with_fit=return_info)
    H, inliers, info = _robust(x, xp, key, valid, settings, cfg)
    return H, inliers, info, valid, settings, _at_cap(settings, cfg, info.sigma**2)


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
    throw: bool | None = None,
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
      unknown); default `2σ` when σ is given, else 3 px, and then a model refused for σ̂ at
      that cap is searched for again with the cap at 6 px, kept when its consensus is
      meaningful (module docstring, Status). A `sigma_max` given is never exceeded.
    - `min_inliers`: below this many distinct inliers the status is `NO_CONSENSUS` (default
      `max(10, ⌈0.05 n⌉)` of the n distinct kept matches, at most n).
    - `throw`: what a status other than OK does ([`hetero_h.status`][]): `None` (default) an
      eager call raises a `ValueError` for bad input (fewer than 5 points, non-finite kept
      points) and, without `return_info`, for no consensus or a degenerate configuration (with
      `return_info` it warns for a model its inliers do not support), a traced one returns
      the status; `True` raises for every non-OK status (MAX_STEPS included: `RuntimeError`),
      also under `jit`/`vmap` (`equinox.error_if`: one failing instance fails the batch);
      `False` never raises for a value, eagerly too: H is NaN (unless MAX_STEPS) and the status
      says why (`return_info=True`).

    **Returns:** `(H, inliers)`: `H` (3, 3) the representative (SPEC §1) of the final fit, NaN
    unless the status is OK or MAX_STEPS; `inliers` (n,) bool. With `return_info`,
    `(H, inliers, info)`; under `jit`/`vmap` read `info.status`.
    """
    throw = val.throw_arg(throw)
    H, inliers, info, valid, settings, at_cap = _robust_entry(
        x, xp, key=key, sigma=sigma, method=method, threshold=threshold, confidence=confidence,
        max_hypotheses=max_hypotheses, batch=batch, local_optimization=local_optimization, mask=mask,
        return_info=return_info, error=error, sigma_max=sigma_max, min_inliers=min_inliers, throw=throw)
    if val.is_concrete(info.status) and throw is not False:
        _report(info, settings, at_cap, (x, xp, valid), return_info and throw is None, throw)
    out = (H, inliers, info) if return_info else (H, inliers)
    return val.error_if_not_ok(out, info.status, throw, "robust_homography")


def _report(info: RobustInfo, settings: _Settings, at_cap, points, lenient: bool, throw=None):
    """The eager messages of [`robust_homography`][] from a concrete `info`: a `ValueError`
    for no consistent model (a `RuntimeWarning` when `lenient`: `return_info` with the default
    `throw`) and, unless `lenient`, for no consensus and a degenerate configuration; with
    `throw=True` also for a non-finite kept point and a `RuntimeError` for MAX_STEPS. `points`:
    `(x, xp, valid)` as the program took them; their distinct matches are counted on the host,
    and only for a status other than OK. `at_cap`: whether σ̂ sits at its cap ([`_at_cap`][])."""
    st = int(info.status)
    if st == val.Status.OK:
        return
    x, xp, valid = points
    distinct = np.asarray(valid) & ~_duplicates_host(x, xp, valid)[0]
    k_min = int(_min_inliers(settings, int(np.sum(distinct))))
    instead = ("Pass throw=False and return_info=True" if throw else "Pass return_info=True") + " to get the status instead"
    if st == val.Status.NO_CONSENSUS and int(info.n_inliers) >= k_min:
        why = (f"σ̂ = {float(info.sigma):.3g} px reached its cap sigma_max = {float(settings.sigma_max):.3g}"
               if bool(at_cap) else
               "the final fit does not keep its own inliers (most beyond its threshold, or not a "
               "self-consistent set), or its inliers do not determine it (in one view within the noise of "
               "one line, or of one point for all but a few of them)")
        msg = (f"x, xp: no consistent model: {why} ({int(info.n_inliers)} inliers); the estimate is not "
               "trustworthy (status NO_CONSENSUS, H NaN): too few inliers or too much noise for this scale change")
        if not lenient:
            raise ValueError(f"{msg}. {instead}")
        warnings.warn(msg, RuntimeWarning, stacklevel=3)  # = stacklevel=2 in robust_homography
    if lenient:
        return
    if st == val.Status.NO_CONSENSUS:
        raise ValueError(
            f"x, xp: no consensus: the best model has {int(info.n_inliers)} inliers (< min_inliers = "
            f"{k_min}) after {int(info.hypotheses)} hypotheses; the matches may be "
            f"all outliers, or σ / threshold too small. {instead}"
        )
    if st == val.Status.DEGENERATE:
        raise ValueError("x, xp: degenerate configuration: no sample of 4 points in general position "
                         f"(all points collinear or coincident?). {instead}")
    if st == val.Status.NONFINITE_INPUT and throw:  # the host checks raise first otherwise
        raise ValueError(f"x, xp: a kept point is NaN or Inf. {instead}")
    if st == val.Status.MAX_STEPS and throw:
        raise RuntimeError(
            f"x, xp: the RANSAC bound ({float(info.required):.4g} hypotheses) was not reached within "
            f"max_hypotheses = {int(info.hypotheses)} (status MAX_STEPS; the estimate is kept with the default "
            "throw=None or with throw=False)")


#: names that moved to `hetero_h.planes` and `hetero_h.metrics`, still importable from here
_MOVED = {"PlanesInfo": "planes", "detect_planes": "planes", "PLANES_SIGMA_MAX": "planes",
          "match_planes": "metrics", "misclassification_error": "metrics"}


def __getattr__(name):
    if name in _MOVED:
        return getattr(importlib.import_module(f".{_MOVED[name]}", __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
