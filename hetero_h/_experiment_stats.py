"""Statistics of an experiment's claims: standard errors of Monte Carlo statistics, verdicts
within k standard errors, and the cells, ranges and Markdown tables of the report text. Public
names are re-exported by `hetero_h.experiment`."""

import dataclasses
import math

import numpy as np


def mc_block(res, idx, reference=None):
    """The Monte Carlo result `res` (`montecarlo.MCResult`) restricted to the outputs `idx`
    (one estimator's block of a flat output): `mean`, `cov`, `m3`, `m4` (and `samples`) of
    those entries, and, with a `reference` (len(idx),), `mse` and `bias` about it. Its
    `se_mean()`, `se_cov()`, `se_trace()`, `se_mse_trace()` are then the standard errors of
    the block's statistics."""
    idx = np.asarray(idx)
    ix = np.ix_(idx, idx)
    ref = None if reference is None else np.asarray(reference, dtype=np.float64)
    mse = None
    if ref is not None:
        b = res.mean[idx] - ref
        mse = res.cov[ix] * (res.n - 1) / res.n + np.outer(b, b)
    return dataclasses.replace(
        res, mean=res.mean[idx], cov=res.cov[ix], m3=res.m3[ix], m4=res.m4[ix], reference=ref,
        mse=mse, samples=None if res.samples is None else res.samples[:, idx], unravel=None,
    )


def ratio_of_means(res, i: int, j: int) -> tuple[float, float]:
    """`mean_i / mean_j` of two outputs of the same trials (common random numbers) and its
    delta-method standard error `sqrt((C_ii − 2R C_ij + R² C_jj)/n) / mean_j`."""
    mi, mj = res.mean[i], res.mean[j]
    R = mi / mj
    var = res.cov[i, i] - 2 * R * res.cov[i, j] + R**2 * res.cov[j, j]
    return float(R), float(np.sqrt(max(var, 0.0) / res.n) / mj)


def sqrt_with_se(value: float, se: float) -> tuple[float, float]:
    """`sqrt(value)` and its delta-method standard error `se / (2 sqrt(value))` (an RMS from a
    mean square, an RMS ratio from a ratio of mean squares)."""
    r = np.sqrt(value)
    return float(r), float(0.5 * se / r)


def covariance_vs_mc(res, idx, C_pred, reference, *, whitened_rank: int | None = None) -> dict:
    """A predicted (e.g. first-order) covariance `C_pred` (d, d) of the outputs `idx` (d,) of the
    Monte Carlo `res` against their Monte Carlo statistics about `reference` (d,), the truth.

    **Returns:** a dict of floats: `tr_pred`, `tr_mc` (unbiased), `trace_ratio` = tr_mc/tr_pred
    and `trace_ratio_se`; `rms_ratio` = sqrt(E‖y − r‖²/tr C_pred) (actual error, bias included,
    against the prediction) and `rms_ratio_se` (delta method); `frob_err` = ‖C_MC − C_pred‖_F /
    ‖C_pred‖_F and its Monte Carlo noise floor `frob_floor` = sqrt(Σ se(C_ij)²)/‖C_pred‖_F;
    `bias_fraction` = ‖bias‖²/E‖y − r‖². With `whitened_rank = r` also `whitened_rms_ratio` =
    sqrt(tr(C_pred⁺ MSE)/r), with the pseudo-inverse on the r largest eigenvalues of `C_pred`
    (r = 8 for a homography's 9-vector, whose 9th direction is the null direction h); only
    meaningful where `C_pred` is well conditioned."""
    blk = mc_block(res, idx, reference=reference)
    tr_pred = float(np.trace(C_pred))
    mse = blk.mse_trace
    nrm = np.linalg.norm(C_pred)
    rms = np.sqrt(mse / tr_pred)
    out = dict(
        tr_pred=tr_pred,
        tr_mc=blk.trace,
        trace_ratio=blk.trace / tr_pred,
        trace_ratio_se=blk.se_trace() / tr_pred,
        rms_ratio=float(rms),
        rms_ratio_se=float(0.5 * rms * blk.se_mse_trace() / mse) if mse > 0 else float("nan"),
        frob_err=float(np.linalg.norm(blk.cov - C_pred) / nrm),
        frob_floor=float(np.linalg.norm(blk.se_cov()) / nrm),
        bias_fraction=float(blk.bias @ blk.bias / mse) if mse > 0 else float("nan"),
    )
    if whitened_rank is not None:
        w, V = np.linalg.eigh(C_pred)
        w, V = w[-whitened_rank:], V[:, -whitened_rank:]
        whit = float(np.trace(((V / w) @ V.T) @ blk.mse) / float(whitened_rank))
        out["whitened_rms_ratio"] = float(np.sqrt(max(whit, 0.0)))
    return out


def batch_se(statistic, per_trial, *, groups: int | None = None, seed: int = 0) -> float:
    """Standard error of `statistic(pooled values)` by batch means over whole trials, for values
    that are correlated within a trial (e.g. all held-out points of one fit): the trials
    `per_trial` (a sequence of 1-D arrays, one per trial) are split at random (`seed`) into
    `groups` groups (default `min(20, max(2, T // 2))`), the statistic is evaluated on the
    pooled values of each group, and the s.e. is their sd (ddof 1) / √groups."""
    T = len(per_trial)
    G = int(min(20, max(2, T // 2))) if groups is None else int(groups)
    parts = np.array_split(np.random.default_rng(seed).permutation(T), G)
    vals = [statistic(np.concatenate([np.asarray(per_trial[i]) for i in g])) for g in parts]
    return float(np.std(vals, ddof=1) / math.sqrt(G))


# --------------------------------------------------------------------------------------------
# writing an experiment: claims


def verdict(pairs, tol: float, k: float = 2.0) -> bool | None:
    """Joint verdict on `|b| < tol` for every `(b, se)` in `pairs`: True when each holds with
    `k` s.e. to spare, False when any fails by more than `k` s.e., None (undecided, or no
    pairs) otherwise. For a value against a reference: `verdict([(value − ref, se)], tol)`."""
    pairs = list(pairs)
    if any(abs(b) - k * se > tol for b, se in pairs):
        return False
    if pairs and all(abs(b) + k * se < tol for b, se in pairs):
        return True
    return None


def consistent_verdict(pairs, tol: float, k: float = 2.0, p_min: float = 0.01) -> bool | None:
    """Verdict on "no deviation beyond `tol`" over many cells `(b, se)`: True when every
    `|b| < tol` and the deviations are consistent with zero as a whole (`Σ (b/se)²` against
    χ² with len(pairs) dof, p > `p_min`); False when any cell fails by more than `k` s.e.;
    None otherwise."""
    from scipy import stats

    pairs = list(pairs)
    if any(abs(b) - k * se > tol for b, se in pairs):
        return False
    chi2 = sum((b / se) ** 2 for b, se in pairs)
    p = float(stats.chi2.sf(chi2, len(pairs)))
    if all(abs(b) < tol for b, _ in pairs) and p > p_min:
        return True
    return None


def _matches(value, wanted) -> bool:
    if isinstance(wanted, float):
        return bool(np.isclose(value, wanted))
    return value == wanted


def select(cells, *, sort_by: str | None = None, **where) -> list[dict]:
    """The cells (dicts) whose entries equal `where` (floats compared with `np.isclose`),
    in their order or sorted by the entry `sort_by`."""
    out = [c for c in cells if all(_matches(c[k], v) for k, v in where.items())]
    return sorted(out, key=lambda c: c[sort_by]) if sort_by is not None else out


def median_of(cells, key: str) -> float:
    """Median of `cell[key]` over `cells` (NaN for none)."""
    return float(np.median([c[key] for c in cells])) if cells else float("nan")


def series(cells, x: str, y: str, se: str | None = None, **where):
    """A curve from the cells matching `where` ([`select`][]), sorted by `x`: arrays `(xs, ys)`,
    or `(xs, ys, ses)` when the entry `se` is named (NaN where a cell lacks it)."""
    c = select(cells, sort_by=x, **where)
    xs = np.array([v[x] for v in c])
    ys = np.array([v[y] for v in c])
    if se is None:
        return xs, ys
    return xs, ys, np.array([v.get(se, np.nan) for v in c])


def table_row(*cells) -> str:
    """One Markdown table row `| a | b | … |` (cells formatted with `str`)."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table_head(*columns) -> list[str]:
    """The header row and the separator `|---|---|…|` of a Markdown table."""
    return [table_row(*columns), "|" + "---|" * len(columns)]


def fmt_range(vals, fmt: str = "{:.3f}", *, word: str = "", single: bool = False) -> str:
    """`"median (word min–max)"` of `vals`, each with `fmt`; with `single`, one value alone is
    printed as itself."""
    vals = np.asarray(vals, float)
    if single and vals.size == 1:
        return fmt.format(vals[0])
    return f"{fmt.format(np.median(vals))} ({word}{fmt.format(vals.min())}–{fmt.format(vals.max())})"
