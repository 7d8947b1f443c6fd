"""Calibration of the first-order transfer covariance: NEES of held-out points vs χ²₂ and F.

Command: `hetero-h experiment calibration [--quick] [--out results]`
(or `python experiments/calibration/run.py [--quick] [--out DIR]`).

Protocol (one trial): the normalised DLT (2 rows) is fitted on `n_fit` points of a plane, σ̂ is
estimated from the same points (eq. 40), `C_h(σ̂) = σ̂² Ξ Ξᵀ` (eq. 24, `Ξ` of eq. 30–35), and each
held-out point `x_k` of the plane is transferred: with `r_k = π(H x_k) − x'_k`,

    S_k = transfer_covariance(H, C_h, x_k, point_cov=σ̂² I) + σ̂² I,   NEES_k = r_kᵀ S_k⁻¹ r_k.

If the first-order covariance is right, NEES_k ~ χ²₂ with the true σ (mean 2, median 2 ln 2 =
1.386). With σ̂ from the same `n_fit` points (σ̂² has k = 2n_fit − 8 dof, independent of the
held-out residual to first order), NEES_k / 2 ~ F(2, k): mean 2k/(k − 2) = 2(2n − 8)/(2n − 10)
(2.67 for n = 8, SPEC §3), median 2 F⁻¹(½; 2, k) = k (2^{2/k} − 1).

- **Synthetic** (`hetero_h.synthetic`): scenes with `N_PAD` points per plane, i.i.d. noise σ on
  all four coordinates, a random fit subset per trial, every other point held out. NEES is
  reported with σ̂ and with the true σ (`NEES_σ = NEES_σ̂ · σ̂²/σ²`).
- **Real** (AdelaideRMF, `hetero_h.datasets.load_adelaidermf`): every plane with ≥ `MIN_POINTS`
  distinct correspondences (exact duplicates removed), random fit subsets of `n_fit` points,
  the rest held out. The labels contain a few outliers (the data README says so), so the
  **median** and a symmetric 5%-trimmed mean are the summaries, each against the same statistic of
  the reference 2·F(2, k) (the raw mean is reported too). Skipped with a message if the data
  are absent.

Coverage: the fraction of held-out points inside the 90/95/99 % ellipse of the reference
(`NEES ≤` its 90/95/99 % quantile; `coverage90/95/99`), where heavier tails than Gaussian show first.

Standard errors are taken over whole trials (all held-out points of a trial share σ̂ and `Ĥ`):
for the mean from the per-trial means, for the median and trimmed mean by batch means. The whole
run takes a few minutes at most, so it is not checkpointed.
"""

import dataclasses
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow, ExperimentReport, verdict

NAME = "calibration"
SEED = 2005
N_PAD = 464  # points per plane (padded): ≥ the largest de-duplicated AdelaideRMF plane (460)
MIN_POINTS = 30
TRIM = 0.05
QQ_PROBS = np.linspace(0.005, 0.995, 199)
HIST_EDGES = np.linspace(0.0, 16.0, 65)  # histogram of NEES (last count: ≥ 16)
COVERAGE_LEVELS = (0.90, 0.95, 0.99)  # coverage of the reference's quantile ellipses

SCENE_PRESETS = {
    "well_spread": "single_plane",
    "strong_perspective": "strong_perspective",
    "small_patch": "small_patch",
}
# Outlier-free planes: those whose all-point normalised-DLT transfer error has a maximum ≤ 3 px in
# the table of shared/data/adelaidermf/README.md (and ≥ MIN_POINTS distinct points). A property
# of the labels fixed before this experiment, not a selection on its NEES.
CLEAN_PLANES = frozenset(
    [("bonhall", k) for k in range(1, 7)] + [("unihouse", k) for k in (1, 3, 4, 5)]
    + [("oldclassicswing", 2), ("sene", 2)]
)
SEQUENCES_ALL = (
    "barrsmith", "bonhall", "bonython", "elderhalla", "elderhallb", "hartley", "ladysymon",
    "library", "napiera", "napierb", "neem", "nese", "oldclassicswing", "physics", "sene",
    "unihouse", "unionhouse",
)  # the 17 .mat sequences; johnsona/b (text, rounded, one pair) are left out


@dataclasses.dataclass(frozen=True)
class Config:
    n_fits: tuple[int, ...] = (8, 20, 50)
    synthetic: tuple[tuple[str, float], ...] = (
        ("well_spread", 1.0), ("well_spread", 0.3), ("strong_perspective", 1.0), ("small_patch", 0.3),
    )
    scenes: int = 10
    trials: int = 400  # per scene and setting (a multiple of chunk)
    real_n_fits: tuple[int, ...] = (8, 20)
    sequences: tuple[str, ...] = SEQUENCES_ALL
    real_trials: int = 400  # per plane (a multiple of chunk)
    chunk: int = 200  # trials per jit(vmap) call (one compilation per n_fit)
    mode: str = "full"


FULL = Config()
QUICK = Config(n_fits=(8, 20), synthetic=(("well_spread", 1.0), ("strong_perspective", 1.0)),
               scenes=3, trials=80, real_n_fits=(8, 20), sequences=("bonhall", "nese", "sene"),
               real_trials=40, chunk=40, mode="quick")


# --------------------------------------------------------------------------------------------
# one trial


def _quad2(S, r):
    """`rᵀ S⁻¹ r` for (N, 2, 2) and (N, 2), closed form."""
    a, b, d = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    return (d * r[:, 0] ** 2 - 2 * b * r[:, 0] * r[:, 1] + a * r[:, 1] ** 2) / (a * d - b * b)


def trial(key, x, xp, valid, sigma_add, n_fit: int):
    """One fit on a random subset of `n_fit` valid points, evaluated on every point.

    Returns `q` (N,) = `NEES_k · σ̂²` (the quadratic form with unit noise), `held` (N,) (valid
    and not in the fit) and `s2` = σ̂². `sigma_add` > 0 adds i.i.d. noise first (synthetic).
    """
    N = x.shape[0]
    k_noise, k_sub = jax.random.split(key)
    e = jax.random.normal(k_noise, (N, 4), x.dtype)
    x = x + sigma_add * e[:, :2]
    xp = xp + sigma_add * e[:, 2:]
    u = jnp.where(valid, jax.random.uniform(k_sub, (N,), x.dtype), 2.0)
    idx = jnp.argsort(u)[:n_fit]
    in_fit = jnp.zeros((N,), bool).at[idx].set(True)
    xf, xpf = x[idx], xp[idx]
    H = hh.normalized_dlt(xf, xpf)
    Xi = hh.normalized_dlt_noise_jacobian(xf, xpf)
    nl = hh.estimate_noise_level(xf, xpf, H, noise_jacobian=Xi)
    eye = jnp.eye(2, dtype=x.dtype)
    C1 = hh.homography_covariance(Xi)  # unit noise: C_h(σ̂) = σ̂² C1
    S1 = hh.transfer_covariance(H, C1, x, point_cov=jnp.broadcast_to(eye, (N, 2, 2))) + eye
    r = hh.transfer(H, x) - xp
    return _quad2(S1, r), valid & ~in_fit, nl.sigma**2


_TRIALS = jax.jit(jax.vmap(trial, in_axes=(0, None, None, None, None, None)), static_argnums=5)


def run_trials(key, x, xp, valid, sigma_add, n_fit, trials, chunk):
    """`trials` trials in chunks: `(q (T, N), held (T, N), s2 (T,))` as NumPy."""
    qs, hs, ss = [], [], []
    x, xp, valid = jnp.asarray(x), jnp.asarray(xp), jnp.asarray(valid)
    for s in range(0, trials, chunk):
        m = min(chunk, trials - s)
        keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(s, s + chunk))
        q, h, s2 = _TRIALS(keys, x, xp, valid, jnp.asarray(sigma_add, x.dtype), n_fit)
        qs.append(np.asarray(q[:m]))
        hs.append(np.asarray(h[:m]))
        ss.append(np.asarray(s2[:m]))
    return np.concatenate(qs), np.concatenate(hs), np.concatenate(ss)


# --------------------------------------------------------------------------------------------
# statistics


def f_reference(k: int) -> dict:
    """Statistics of NEES = 2·F(2, k) (σ̂ with k dof) and of χ²₂ (k = ∞)."""
    dist = stats.chi2(2) if k is None else stats.f(2, k, scale=2.0)
    u = np.linspace(TRIM, 1 - TRIM, 2001)
    return {
        "mean": float(dist.mean()) if k is None or k > 2 else float("inf"),
        "median": float(dist.median()),
        "trimmed_mean": float(np.trapezoid(dist.ppf(u), u) / (1 - 2 * TRIM)),
        **quantiles(k),
    }


def quantiles(k: int | None) -> dict:
    """`q90`, `q95`, `q99`: the quantiles of 2·F(2, k) (χ²₂ for k = None) bounding the 90/95/99 %
    ellipses `NEES ≤ q` (all NaN for k ≤ 0)."""
    if k is not None and k <= 0:
        return {f"q{round(100 * p)}": float("nan") for p in COVERAGE_LEVELS}
    dist = stats.chi2(2) if k is None else stats.f(2, k, scale=2.0)
    return {f"q{round(100 * p)}": float(dist.ppf(p)) for p in COVERAGE_LEVELS}


def coverage(nees: np.ndarray, ref: dict) -> dict:
    """`coverage90/95/99`: the fraction of `nees` values inside the reference's 90/95/99 %
    ellipse (`NEES ≤ q_p` of 2·F(2, k), or of χ²₂ with the true σ); a Gaussian with the right
    covariance gives p each. Heavier tails than Gaussian show first at 99 %."""
    v = np.asarray(nees, float)
    return {f"coverage{round(100 * p)}": float(np.mean(v <= ref[f"q{round(100 * p)}"]))
            for p in COVERAGE_LEVELS}


def coverage_text(s: dict) -> str:
    """`a / b / c`: the 90/95/99 % coverages of a `summarize` (or `coverage`) dict."""
    return " / ".join(f"{s[f'coverage{round(100 * p)}']:.3f}" for p in COVERAGE_LEVELS)


def summarize(nees: np.ndarray, held: np.ndarray, ref: dict) -> dict:
    """Pooled statistics of NEES over held-out points, SE of the mean over trials."""
    v = nees[held]
    per_trial = np.array([row[h].mean() for row, h in zip(nees, held, strict=True) if h.any()])
    # SE of the median and trimmed mean by batch means over whole trials (the points of a trial
    # share σ̂ and Ĥ)
    trials = [row[h] for row, h in zip(nees, held, strict=True)]
    return {
        "points": int(v.size),
        "trials": len(trials),
        "mean": float(v.mean()),
        "mean_se": float(per_trial.std(ddof=1) / math.sqrt(per_trial.size)),
        "median": float(np.median(v)),
        "median_se": ex.batch_se(np.median, trials),
        "trimmed_mean": float(_trimmed(v)),
        "trimmed_mean_se": ex.batch_se(_trimmed, trials),
        **coverage(v, ref),
        "quantiles": np.quantile(v, QQ_PROBS).tolist(),
        "hist": np.append(np.histogram(v, HIST_EDGES)[0], np.sum(v >= HIST_EDGES[-1])).tolist(),
        "reference": ref,
    }


# --------------------------------------------------------------------------------------------
# synthetic part


def draw_scenes(key, kind, count):
    cfg = getattr(syn.SceneConfig, SCENE_PRESETS[kind])(n=N_PAD)
    sc = jax.vmap(lambda k: syn.random_scene(k, cfg))(jax.random.split(key, 2 * count + 4))
    ok = np.flatnonzero(np.asarray(sc.visible.all(axis=1)))[:count]
    if ok.size < count:
        raise RuntimeError(f"could not draw {count} visible {kind} scenes")
    return np.asarray(sc.x[ok, 0]), np.asarray(sc.xp[ok, 0])


def synthetic(cfg: Config) -> list[dict]:
    print("calibration: synthetic scenes", flush=True)
    key = jax.random.key(SEED)
    out = []
    valid = np.ones(N_PAD, bool)
    for si, (kind, sigma) in enumerate(cfg.synthetic):
        Xs, XPs = draw_scenes(jax.random.fold_in(key, 100 + list(SCENE_PRESETS).index(kind)), kind,
                              cfg.scenes)
        for n_fit in cfg.n_fits:
            t0 = time.perf_counter()
            Q, Hd, S2 = [], [], []
            for s in range(cfg.scenes):
                q, h, s2 = run_trials(jax.random.fold_in(key, 10_000 * si + 100 * n_fit + s),
                                      Xs[s], XPs[s], valid, sigma, n_fit, cfg.trials, cfg.chunk)
                Q.append(q)
                Hd.append(h)
                S2.append(s2)
            q, held, s2 = np.concatenate(Q), np.concatenate(Hd), np.concatenate(S2)
            k = 2 * n_fit - 8
            nees_hat = q / s2[:, None]
            nees_true = q / sigma**2
            row = {
                "scene": kind, "sigma": sigma, "n_fit": n_fit, "dof": k, "scenes": cfg.scenes,
                "sigma2_ratio": float(np.mean(s2) / sigma**2),
                "nees_sigma_hat": summarize(nees_hat, held, f_reference(k)),
                "nees_sigma_true": summarize(nees_true, held, f_reference(None)),
                "seconds": time.perf_counter() - t0,
            }
            out.append(row)
            print(f"  synthetic {kind} σ={sigma:g} n_fit={n_fit}: mean NEES(σ̂) "
                  f"{row['nees_sigma_hat']['mean']:.3f} (ref {row['nees_sigma_hat']['reference']['mean']:.3f}), "
                  f"NEES(σ) {row['nees_sigma_true']['mean']:.3f} [{row['seconds']:.1f} s]", flush=True)
    return out


# --------------------------------------------------------------------------------------------
# real part


def real_planes(cfg: Config):
    """`[(sequence, plane label, x, xp)]` for planes with ≥ MIN_POINTS distinct
    correspondences (exact duplicates removed); FileNotFoundError if the data are absent."""
    from hetero_h.datasets import load_adelaidermf

    out = []
    for name in cfg.sequences:
        seq = load_adelaidermf(name, images=False)
        for i, (x, xp) in enumerate(seq.planes):
            u = np.unique(np.c_[x, xp], axis=0)
            if len(u) < MIN_POINTS:
                continue
            if len(u) > N_PAD:
                u = np.random.default_rng(i).permutation(u)[:N_PAD]
            out.append((name, i + 1, u[:, :2], u[:, 2:]))
    return out


def real(cfg: Config) -> dict:
    print("calibration: AdelaideRMF", flush=True)
    try:
        planes = real_planes(cfg)
    except FileNotFoundError as err:
        msg = f"AdelaideRMF data not found: real-data part skipped ({str(err).splitlines()[0]})"
        print("  " + msg, flush=True)
        return {"skipped": msg}
    key = jax.random.key(SEED + 1)
    runs = {}  # (n_fit, plane j) -> (nees (T, N), held (T, N), s2 (T,))
    for n_fit in cfg.real_n_fits:
        t0 = time.perf_counter()
        for j, (_, _, x, xp) in enumerate(planes):
            m = len(x)
            xpad = np.concatenate([x, np.repeat(x[:1], N_PAD - m, 0)])
            xppad = np.concatenate([xp, np.repeat(xp[:1], N_PAD - m, 0)])
            valid = np.arange(N_PAD) < m
            q, held, s2 = run_trials(jax.random.fold_in(key, 1000 * n_fit + j), xpad, xppad, valid,
                                     0.0, n_fit, cfg.real_trials, cfg.chunk)
            runs[n_fit, j] = (q / s2[:, None], held, s2)
        print(f"  real n_fit={n_fit}: {len(planes)} planes [{time.perf_counter() - t0:.1f} s]",
              flush=True)
    n_big = max(cfg.real_n_fits)
    sig_med = [float(np.median(np.sqrt(runs[n_big, j][2]))) for j in range(len(planes))]
    clean = [(p[0], p[1]) in CLEAN_PLANES for p in planes]
    rows = []
    for n_fit in cfg.real_n_fits:
        k = 2 * n_fit - 8
        ref = f_reference(k)
        per_plane = []
        for j, (name, label, x, _) in enumerate(planes):
            nees, held, s2 = runs[n_fit, j]
            v = nees[held]
            per_plane.append({
                "sequence": name, "plane": label, "points": len(x), "clean": clean[j],
                "median_sigma_hat_px": float(np.median(np.sqrt(s2))),
                "median_nees": float(np.median(v)), "mean_nees": float(v.mean()),
                "trimmed_mean_nees": float(_trimmed(v)),
            })
        nees = np.concatenate([runs[n_fit, j][0] for j in range(len(planes))])
        held = np.concatenate([runs[n_fit, j][1] for j in range(len(planes))])
        row = {"n_fit": n_fit, "dof": k, "planes": len(planes),
               "all": summarize(nees, held, ref), "per_plane": per_plane}
        cj = [j for j in range(len(planes)) if clean[j]]
        if cj:
            cq = np.concatenate([runs[n_fit, j][0] for j in cj])
            ch = np.concatenate([runs[n_fit, j][1] for j in cj])
            row["clean"] = summarize(cq, ch, ref) | {"planes": len(cj)}
        rows.append(row)
        print(f"  real n_fit={n_fit}: median NEES {row['all']['median']:.3f} (ref "
              f"{ref['median']:.3f}), trimmed mean {row['all']['trimmed_mean']:.3f} (ref "
              f"{ref['trimmed_mean']:.3f}), mean {row['all']['mean']:.3f} (ref {ref['mean']:.3f})",
              flush=True)
    return {"sequences": list(cfg.sequences), "min_points": MIN_POINTS, "rows": rows,
            "planes": [{"sequence": p[0], "plane": p[1], "points": len(p[2]),
                        f"median_sigma_hat_px_n{n_big}": sig_med[j], "clean": clean[j]}
                       for j, p in enumerate(planes)]}


def _trimmed(v):
    lo, hi = np.quantile(v, [TRIM, 1 - TRIM])
    return v[(v >= lo) & (v <= hi)].mean()


# --------------------------------------------------------------------------------------------
# claims


def _within(value, se, ref, rel_tol):
    """True / False when `value` is decidedly within / outside `rel_tol` of `ref` (2 s.e.)."""
    return verdict([(value - ref, se)], rel_tol * ref)


def claims(res: dict, cfg: Config) -> list[ClaimRow]:
    out = []
    syn_rows = res["synthetic"]
    for n_fit in cfg.n_fits:
        sel = [r for r in syn_rows if r["n_fit"] == n_fit and r["scene"] == "well_spread"]
        if not sel:
            continue
        k = 2 * n_fit - 8
        pred = 2 * k / (k - 2)
        a = [r["nees_sigma_hat"] for r in sel]
        parts = [f"σ={r['sigma']:g}: {x['mean']:.3f} ± {x['mean_se']:.3f}" for r, x in zip(sel, a, strict=True)]
        ok = verdict([(x["mean"] - pred, x["mean_se"]) for x in a], 0.05 * pred)
        out.append(ClaimRow(
            f"SPEC §3: with σ̂ from the same n = {n_fit} points, mean NEES = 2(2n−8)/(2n−10) = "
            f"{pred:.3f} (well-spread scenes)",
            "mean NEES(σ̂): " + "; ".join(parts) + f" (within 5%?); {sel[0]['scenes']} scenes × "
            f"{cfg.trials} trials",
            ok,
        ))
    for n_fit in cfg.n_fits:
        sel = [r for r in syn_rows if r["n_fit"] == n_fit]
        parts = [f"{r['scene']} σ={r['sigma']:g}: {r['nees_sigma_true']['mean']:.3f} ± "
                 f"{r['nees_sigma_true']['mean_se']:.3f} (coverage 90/95/99 %: {coverage_text(r['nees_sigma_true'])})"
                 for r in sel]
        ok = verdict([(r["nees_sigma_true"]["mean"] - 2.0, r["nees_sigma_true"]["mean_se"])
                      for r in sel if r["scene"] == "well_spread"], 0.05 * 2.0)
        out.append(ClaimRow(
            f"with the true σ the first-order transfer covariance is calibrated: mean NEES = 2 "
            f"(n = {n_fit}; holds? judged on well-spread scenes, 5%)",
            "; ".join(parts),
            ok,
        ))

    real_res = res["real"]
    if "skipped" in real_res:
        out.append(ClaimRow("SPEC §3: on real image pairs (fits on 8 points, held-out transfer) "
                            "mean NEES = 2(2n−8)/(2n−10)", real_res["skipped"], None))
        return out
    for r in real_res["rows"]:
        n_fit, k = r["n_fit"], r["dof"]
        a = r["all"]
        ref = a["reference"]
        out.append(ClaimRow(
            f"AdelaideRMF, all planes, fits on {n_fit} points, held-out transfer: median NEES = "
            f"median of 2·F(2, {k}) = {ref['median']:.3f} (labels with outliers: robust summaries; "
            f"holds? on the median, 10%)",
            f"{r['planes']} planes: median {a['median']:.3f} ± {a['median_se']:.3f}; "
            f"{int(100 * TRIM)}%-trimmed mean {a['trimmed_mean']:.3f} ± {a['trimmed_mean_se']:.3f} "
            f"(reference {ref['trimmed_mean']:.3f}); raw mean {a['mean']:.2f} (reference "
            f"{ref['mean']:.3f}; outliers included); coverage 90/95/99 %: {coverage_text(a)}",
            _within(a["median"], a["median_se"], ref["median"], 0.10),
        ))
        c = r.get("clean")
        if c:
            out.append(ClaimRow(
                f"SPEC §3: on real image pairs (fits on {n_fit} points, held-out transfer) the mean "
                f"NEES with σ̂ is 2(2n−8)/(2n−10) = {ref['mean']:.3f} (AdelaideRMF outlier-free "
                f"planes; holds? 10%)",
                f"{c['planes']} planes (bonhall, unihouse, …): mean {c['mean']:.3f} ± "
                f"{c['mean_se']:.3f}, median {c['median']:.3f} ± {c['median_se']:.3f} (reference "
                f"{ref['median']:.3f}), trimmed mean {c['trimmed_mean']:.3f} (reference "
                f"{ref['trimmed_mean']:.3f}), coverage 90/95/99 %: {coverage_text(c)}",
                _within(c["mean"], c["mean_se"], ref["mean"], 0.10),
            ))
    return out


# --------------------------------------------------------------------------------------------
# entry point


def main(out_dir: Path, quick: bool = False, config: Config | None = None) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    cfg = config or (QUICK if quick else FULL)
    res = ex.timed(lambda: {"synthetic": synthetic(cfg), "real": real(cfg)})
    res["qq_probs"], res["hist_edges"] = QQ_PROBS.tolist(), HIST_EDGES.tolist()
    conf = dataclasses.asdict(cfg) | {
        "n_pad": N_PAD, "min_points": MIN_POINTS, "trim": TRIM, "quick": quick,
        "estimator": "normalized_dlt (2 rows); C_h = sigma_hat^2 Xi Xi^T with "
                     "normalized_dlt_noise_jacobian (eq. 16); sigma_hat of eq. 40",
    }
    rows = claims(res, cfg)
    text = (
        f"Held-out NEES of the first-order transfer covariance. Synthetic: {cfg.scenes} scenes per "
        f"setting, {cfg.trials} trials per scene, n_fit ∈ {list(cfg.n_fits)}, all other of the "
        f"{N_PAD} points held out. Real: AdelaideRMF planes with ≥ {MIN_POINTS} distinct points "
        f"from {len(cfg.sequences)} sequences, {cfg.real_trials} random fit subsets per plane. "
        f"Total time {res['seconds']:.0f} s."
    )
    return ex.finish(NAME, out_dir, conf, SEED, res, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
