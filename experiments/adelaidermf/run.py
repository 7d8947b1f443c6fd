"""AdelaideRMF multi-plane evaluation: clean-up, σ̂ per plane, held-out errors of every route.

Command: `hetero-h experiment adelaidermf [--quick] [--out results]`
(or `python experiments/adelaidermf/run.py [--quick] [--out DIR]`).

Protocol (no setting is tuned per sequence; see README.md beside this file):

1. **Clean-up.** Exact duplicate correspondences within a plane are removed, then every
   labelled plane is trimmed by `hetero_h.estimate.trim_outliers`: iterate "normalised DLT on
   the kept points, σ̂ of eq. 40 on them, keep every point with symmetric transfer error
   ≤ k·σ̂" until the kept set repeats, k = `hetero_h.estimate.OUTLIER_K` = 5 for every plane
   of every sequence. Points lost per plane are reported.
2. **σ̂ per plane** (eq. 40, λ = 1), raw and cleaned. Transfer residuals identify only
   `σ₂² + s²σ₁²` (s the local area scale of H, `sqrt|det ∂π(Hx)/∂x|`): per sequence the
   per-point squared one-sided residuals are regressed on `[1, s²]`; the per-view split
   (σ₁, σ₂) is reported only where both coefficients are positive and determined to 30 %
   (one standard error), i.e. where the scale varies enough over the sequence's planes.
3. **Held-out errors.** Each cleaned plane with ≥ `MIN_POINTS` points is split into K folds;
   for each fold and repetition the estimators are fitted on `n` points per plane drawn from
   the other folds (the same draw for every method; nested over n) and evaluated by the
   symmetric transfer error on the held-out fold: the independent normalised DLT, the optimal
   single-plane estimators (`hetero_h.optimal`), and the joint routes of
   `joint_homographies` (svd for ≥ 4 planes, translation and wlra for ≥ 3, weighted and ml for
   ≥ 2; the joint "independent" route is the normalised DLT). `n` ∈ {6, 8, 12, 20} (the
   few-points regime: medians and quartiles) and, in the full run, "all": the largest common
   training size of the sequence's planes, at most `N_ALL_CAP`.
4. **Calibration of the joint estimate.** For the weighted and ML routes (`return_cov=True`,
   pooled σ̂ with `k = 2N − 8m` dof) and the normalised DLT (σ̂ of the plane, `k = 2n − 8`),
   NEES of the held-out transfers `rᵀ S⁻¹ r`, `S = transfer_covariance(H, C, x, σ̂² I) + σ̂² I`,
   against the median of 2·F(2, k) (the calibration experiment's reference), and the coverage
   of its 90/95/99 % ellipses (`coverage90/95/99` per cell, pooled in the summary).
5. **The calibration claim on cleaned planes.** The calibration experiment's real-data part
   (random `n_fit`-point normalised-DLT fits, NEES of the rest of the plane) rerun on the same
   planes with duplicates, deduplicated ("raw") and cleaned, with its own functions
   (`experiments/calibration/run.py`): the two simple remedies for heavy tails, measured by
   their 90/95/99 % coverage.
"""

import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import estimate as est
from hetero_h import experiment as ex
from hetero_h.experiment import ClaimRow, ExperimentReport

NAME = "adelaidermf"
SEED = 2011
MIN_POINTS = 30  # cleaned points a plane needs to be evaluated (as the calibration experiment)
N_ALL_CAP = 60
SEQUENCES_ALL = (
    "barrsmith", "bonhall", "bonython", "elderhalla", "elderhallb", "hartley", "ladysymon",
    "library", "napiera", "napierb", "neem", "nese", "oldclassicswing", "physics", "sene",
    "unihouse", "unionhouse",
)  # the 17 .mat sequences; johnsona/b (rounded text copies of one pair, no images) left out
JOINT_ROUTES = ("svd", "translation", "wlra", "weighted", "ml")
SINGLE_ALL = ("normalized_dlt", "gold_standard", "sampson", "fns", "hyper_renormalization",
              "hyper_least_squares")
COV_METHODS = ("normalized_dlt", "weighted", "ml")
IDENT_REL_SE = 0.3
COVERAGE_KEYS = ("coverage90", "coverage95", "coverage99")  # the calibration experiment's


@dataclasses.dataclass(frozen=True)
class Config:
    sequences: tuple[str, ...] = SEQUENCES_ALL
    folds: int = 5
    reps: int = 2
    n_grid: tuple = (6, 8, 12, 20, "all")
    single: tuple[str, ...] = SINGLE_ALL
    joint: tuple[str, ...] = JOINT_ROUTES
    k: float = est.OUTLIER_K
    calib_n_fits: tuple[int, ...] = (8, 20)
    calib_trials: int = 400
    calib_chunk: int = 200
    figure_sequences: tuple[str, ...] = ("bonhall", "elderhallb", "napierb")
    mode: str = "full"


FULL = Config(n_grid=(6, 8, 12, 20),
              single=("normalized_dlt", "gold_standard", "sampson", "hyper_renormalization"))
# two sequences with 3 evaluated planes each: every joint program is compiled once, for one
# (m, n) shape (compilation, not computation, is what a quick run costs)
QUICK = Config(sequences=("neem", "napierb"), folds=2, reps=1, n_grid=(8,),
               single=("normalized_dlt",), joint=("weighted",),
               calib_n_fits=(8,), calib_trials=40, calib_chunk=40,
               figure_sequences=("neem",), mode="quick")


# --------------------------------------------------------------------------------------------
# step 1-2: clean-up, σ̂, view identifiability


def _bucket(n: int, step: int = 64) -> int:
    return max(step, -(-n // step) * step)


def _pad(a, size):
    return np.concatenate([a, np.repeat(a[:1], size - len(a), 0)]) if len(a) < size else a


def distinct(x, xp):
    """The distinct correspondences of a plane, in file order (exact duplicates removed)."""
    _, first = np.unique(np.c_[x, xp], axis=0, return_index=True)
    order = np.sort(first)
    return x[order], xp[order]


_ARRAYS = ("x", "xp", "keep", "x_raw", "xp_raw")  # clean_sequence's arrays (not saved)


def clean_sequence(name: str, k: float) -> dict:
    """Deduplicate and trim every labelled plane of one sequence (protocol step 1)."""
    from hetero_h.datasets import load_adelaidermf

    seq = load_adelaidermf(name, images=False)
    planes = []
    for i, (x, xp) in enumerate(seq.planes):
        xd, xpd = distinct(x, xp)
        P = _bucket(len(xd), 128)
        valid = np.arange(P) < len(xd)
        keep, info = est.trim_outliers(_pad(xd, P), _pad(xpd, P), k=k, valid=valid)
        planes.append(dict(label=i + 1, n_raw=len(x), n_distinct=len(xd), x=xd, xp=xpd, x_raw=x, xp_raw=xp,
                           keep=keep[:len(xd)], n_clean=int(keep.sum()), rounds=info["rounds"],
                           converged=info["converged"], sigma_raw=info["sigma_raw"], H=info["H"],
                           sigma_clean=info["sigma"]))
    return dict(name=name, planes=planes)


def _eval_one(H, C, s2, x, xp):
    """Held-out statistics of one plane (padded points): symmetric transfer error, NEES
    `rᵀ S⁻¹ r` (S = G C Gᵀ + s2 (D Dᵀ + I)), squared one-sided residual and the local area
    scale `sqrt|det D|`."""
    e = hh.symmetric_transfer_error(H, x, xp)
    r = hh.transfer(H, x) - xp
    eye = jnp.broadcast_to(s2 * jnp.eye(2, dtype=x.dtype), (x.shape[0], 2, 2))
    Cf = jnp.where(jnp.all(jnp.isfinite(C)), C, jnp.zeros_like(C))
    S = hh.transfer_covariance(H, Cf, x, point_cov=eye) + eye
    nees = jnp.einsum("pa,pab,pb->p", r, jnp.linalg.inv(S), r)
    nees = jnp.where(jnp.all(jnp.isfinite(C)), nees, jnp.nan)
    _, D = hh.transfer_jacobians(H, x)
    scale = jnp.sqrt(jnp.abs(jnp.linalg.det(D)))
    return e, nees, jnp.sum(r**2, axis=1), scale


_EVAL = jax.jit(_eval_one)


def evaluate(H, C, s2, x, xp):
    """`_eval_one` on the points padded to a bucket size (one compilation per bucket);
    NumPy arrays of the real points."""
    n = len(x)
    P = _bucket(n, 32)
    out = _EVAL(jnp.asarray(H), jnp.asarray(C), jnp.asarray(s2, jnp.float64),
                jnp.asarray(_pad(x, P)), jnp.asarray(_pad(xp, P)))
    return [np.asarray(o)[:n] for o in out]


def noise_levels(seq: dict) -> dict:
    """σ̂ per plane and the per-view split where the data identify it (protocol step 2)."""
    rows, A, y = [], [], []
    for p in seq["planes"]:
        x, xp = p["x"][p["keep"]], p["xp"][p["keep"]]
        _, _, r2, s = evaluate(p["H"], np.full((9, 9), np.nan), 0.0, x, xp)  # H: the clean-up's fit
        n = len(x)
        corr = 2 * n / (2 * n - 8)  # fitted points: E‖r‖² shrinks by the fit's 8 dof
        A.append(np.c_[np.ones(n), s**2])
        y.append(0.5 * corr * r2)
        rows.append(dict(label=p["label"], n=n, sigma_raw=p["sigma_raw"], sigma_clean=p["sigma_clean"],
                         scale_median=float(np.median(s)), scale_min=float(s.min()),
                         scale_max=float(s.max())))
    A, y = np.concatenate(A), np.concatenate(y)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = y - A @ coef
    dof = max(len(y) - 2, 1)
    cov = np.linalg.pinv(A.T @ A) * (resid @ resid) / dof
    se = np.sqrt(np.diag(cov))
    ok = bool(np.all(coef > 0) and np.all(se < IDENT_REL_SE * np.abs(coef)))
    split = dict(identifiable=ok, sigma2_sq=float(coef[0]), sigma1_sq=float(coef[1]),
                 se=se.tolist(), scale_range=[float(A[:, 1].min() ** 0.5), float(A[:, 1].max() ** 0.5)])
    if ok:
        split |= dict(sigma1=float(np.sqrt(coef[1])), sigma2=float(np.sqrt(coef[0])))
    return dict(planes=rows, views=split)


def plane_separation(planes, Hs) -> float:
    """The smallest distance between two planes' homographies `Hs` (pixels) in the joint
    normalised frame of `planes` (representatives, sign aligned): near 0 for near-parallel
    planes or a tiny baseline."""
    if len(planes) < 2:
        return float("nan")
    T, Tp = hh.joint.joint_normalization([(jnp.asarray(a), jnp.asarray(b)) for a, b in planes])
    hs = [np.asarray(hh.representative(Tp @ jnp.asarray(H) @ jnp.linalg.inv(T))).ravel() for H in Hs]
    d = [min(np.linalg.norm(hs[i] - hs[j]), np.linalg.norm(hs[i] + hs[j]))
         for i in range(len(hs)) for j in range(i + 1, len(hs))]
    return float(min(d))


# --------------------------------------------------------------------------------------------
# step 3-4: held-out evaluation


def _splits(seq_index, planes, cfg):
    """Per plane: K folds (index arrays) and, per (fold, rep), a permutation of the training
    pool (the first n of it are the n-point training set: nested over n)."""
    out = []
    for j, p in enumerate(planes):
        rng = np.random.default_rng([SEED, seq_index, j])
        folds = np.array_split(rng.permutation(len(p["x"])), cfg.folds)
        pools = {}
        for f in range(cfg.folds):
            pool = np.concatenate([folds[g] for g in range(cfg.folds) if g != f])
            for r in range(cfg.reps):
                pools[f, r] = rng.permutation(pool)
        out.append(dict(folds=folds, pools=pools))
    return out


def _n_values(cfg, planes, splits):
    """`[(regime, n)]`: the grid values every plane's training pool holds, and ("all", the
    largest common training size ≤ N_ALL_CAP) when the grid has "all"."""
    pool = min(len(s["pools"][0, 0]) for s in splits)
    ns = [(n, n) for n in cfg.n_grid if n != "all" and n <= pool]
    if "all" in cfg.n_grid:
        ns.append(("all", min(pool, N_ALL_CAP)))
    return ns


def _single_fit(method):
    """`jit(vmap)` of `hh.fit(method)` → `(H, cov (σ̂ of eq. 40 with the estimator's Ξ), σ̂²)`."""
    def f(x, xp):
        r = hh.fit(x, xp, method=method)
        return r.H, r.cov, r.noise_level.sigma ** 2
    return jax.jit(jax.vmap(f))


def run_heldout(cleaned, cfg, progress=True) -> dict:
    """Held-out errors of every method (protocol step 3-4)."""
    cells = []  # one per (sequence, plane, n, method)
    per_point = {}  # figure sequences: per-point held-out errors at the largest n
    batches = {}  # n -> list of (seq i, plane j, fold, rep, x_train, xp_train)
    seqs = []
    for si, seq in enumerate(cleaned):
        planes = [dict(label=p["label"], x=p["x"][p["keep"]], xp=p["xp"][p["keep"]])
                  for p in seq["planes"] if p["n_clean"] >= MIN_POINTS]
        if not planes:
            continue
        splits = _splits(si, planes, cfg)
        ns = _n_values(cfg, planes, splits)
        seqs.append((si, seq["name"], planes, splits, ns))
    # accumulate held-out values per (seq, plane, n, method)
    acc = {}

    def add(si, j, n, method, e, nees):
        a = acc.setdefault((si, j, n, method), dict(e=[], nees=[], fails=0))
        if e is None:
            a["fails"] += 1
        else:
            a["e"].append(e)
            a["nees"].append(nees)

    t0 = time.perf_counter()
    total = sum(len(ns) for *_, ns in seqs)
    with ex.Progress(total, NAME + " joint", progress) as bar:
        for si, name, planes, splits, ns in seqs:
            m = len(planes)
            routes = [r for r in cfg.joint if m >= hh.estimators.min_planes(r)]
            for regime, n in ns:
                bar.cell(f"{name} n={n}")
                for f in range(cfg.folds):
                    for r in range(cfg.reps):
                        tr = [(p["x"][s["pools"][f, r][:n]], p["xp"][s["pools"][f, r][:n]])
                              for p, s in zip(planes, splits, strict=True)]
                        for j in range(m):
                            batches.setdefault(n, []).append((si, j, f, r, regime, *tr[j]))
                        for route in routes:
                            try:
                                Hs, C, info = hh.joint_homographies(
                                    tr, method=route, return_cov=True, return_info=True, throw=False)
                                ok = int(info.status) == hh.Status.OK
                            except ValueError:
                                ok = False
                            for j, (p, s) in enumerate(zip(planes, splits, strict=True)):
                                if not ok:
                                    add(si, j, regime, route, None, None)
                                    continue
                                ho = s["folds"][f]
                                e, nees, *_ = evaluate(Hs[j], C[j], info.sigma**2, p["x"][ho], p["xp"][ho])
                                add(si, j, regime, route, e, nees)
                                if name in cfg.figure_sequences and regime == ns[-1][0] and route == "weighted":
                                    per_point.setdefault(name, {}).setdefault(j, np.full((cfg.reps, len(p["x"])), np.nan))[r, ho] = e
                bar.done()
    t_joint = time.perf_counter() - t0
    t0 = time.perf_counter()
    for method in cfg.single:
        fn = _single_fit(method)
        for items in batches.values():
            X = jnp.asarray(np.stack([it[5] for it in items]))
            XP = jnp.asarray(np.stack([it[6] for it in items]))
            H, C, s2 = (np.asarray(a) for a in fn(X, XP))
            for b, (si, j, f, _r, regime, *_) in enumerate(items):
                planes, splits = next((p, s) for i, _, p, s, _ in seqs if i == si)
                if not np.all(np.isfinite(H[b])):
                    add(si, j, regime, method, None, None)
                    continue
                ho = splits[j]["folds"][f]
                e, nees, *_ = evaluate(H[b], C[b], s2[b], planes[j]["x"][ho], planes[j]["xp"][ho])
                add(si, j, regime, method, e, nees)
    t_single = time.perf_counter() - t0
    names = {si: name for si, name, *_ in seqs}
    sizes = {(si, j): len(p["x"]) for si, _, planes, _, _ in seqs for j, p in enumerate(planes)}
    msizes = {si: len(planes) for si, _, planes, _, _ in seqs}
    n_of = {(si, regime): n for si, _, _, _, ns in seqs for regime, n in ns}
    cal = ex.load_experiment("calibration")
    for (si, j, regime, method), a in sorted(acc.items(), key=lambda kv: tuple(map(str, kv[0]))):
        e = np.concatenate(a["e"]) if a["e"] else np.array([])
        v = np.concatenate(a["nees"]) if a["nees"] else np.array([])
        v = v[np.isfinite(v)]
        n, m = n_of[si, regime], msizes[si]
        k = 2 * m * n - 8 * m if method in cfg.joint else 2 * n - 8  # σ̂'s dof: pooled or the plane's
        cov = cal.coverage(v, cal.quantiles(k)) if v.size else {c: float("nan") for c in COVERAGE_KEYS}
        cells.append(dict(
            sequence=names[si], plane=j, m=msizes[si], regime=regime, n=n_of[si, regime], method=method,
            points=sizes[si, j],
            evaluated=int(e.size), failures=a["fails"],
            e_median=float(np.median(e)) if e.size else float("nan"),
            e_q25=float(np.quantile(e, 0.25)) if e.size else float("nan"),
            e_q75=float(np.quantile(e, 0.75)) if e.size else float("nan"),
            e_rms=float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
            nees_median=float(np.median(v)) if v.size else float("nan"),
            nees_mean=float(np.mean(v)) if v.size else float("nan"),
            nees_points=int(v.size), nees_dof=k, **cov,
        ))
    pp = {name: {str(j): np.nanmean(a, axis=0).tolist() for j, a in d.items()} for name, d in per_point.items()}
    return dict(cells=cells, per_point=pp, seconds_joint=t_joint, seconds_single=t_single,
                n_values={name: [list(v) for v in ns] for _, name, _, _, ns in seqs},
                labels={name: [p["label"] for p in planes] for _, name, planes, _, _ in seqs})


# --------------------------------------------------------------------------------------------
# step 5: the calibration claim on cleaned planes


def calibration_rerun(cleaned, cfg) -> dict:
    """The calibration experiment's real-data protocol on the same planes: `duplicates` (the
    labelled points as the files give them, exact duplicates included), `raw` (deduplicated)
    and `cleaned` (deduplicated and trimmed at k·σ̂): the two simple remedies for heavy tails
    measured side by side (NEES quantiles and the 90/95/99 % coverage)."""
    cal = ex.load_experiment("calibration")
    key = jax.random.key(SEED + 5)
    out = {}
    planes = [(seq["name"], p) for seq in cleaned for p in seq["planes"] if p["n_distinct"] >= cal.MIN_POINTS]
    for variant in ("duplicates", "raw", "cleaned"):
        rows = []
        for n_fit in cfg.calib_n_fits:
            q_all, h_all = [], []
            for j, (_, p) in enumerate(planes):
                x, xp = (p["x_raw"], p["xp_raw"]) if variant == "duplicates" else (p["x"], p["xp"])
                valid = p["keep"] if variant == "cleaned" else np.ones(len(x), bool)
                if valid.sum() < max(cal.MIN_POINTS, n_fit + 1):
                    continue
                P = cal.N_PAD
                x, xp = x[:P], xp[:P]
                v = np.zeros(P, bool)
                v[:len(x)] = valid[:P]
                q, held, s2 = cal.run_trials(jax.random.fold_in(key, 1000 * n_fit + j), _pad(x, P),
                                             _pad(xp, P), v, 0.0, n_fit, cfg.calib_trials, cfg.calib_chunk)
                q_all.append(q / s2[:, None])
                h_all.append(held)
            k = 2 * n_fit - 8
            ref = cal.f_reference(k)
            s = cal.summarize(np.concatenate(q_all), np.concatenate(h_all), ref)
            rows.append(dict(n_fit=n_fit, dof=k, planes=len(q_all), **{kk: s[kk] for kk in (
                "points", "median", "median_se", "mean", "mean_se", "trimmed_mean", "trimmed_mean_se",
                *COVERAGE_KEYS)}, reference=ref))
        out[variant] = rows
    return out


# --------------------------------------------------------------------------------------------
# claims, text


def _ratio_table(cells, regime, method, base="normalized_dlt", min_m=2):
    """Per plane (sequences with ≥ min_m planes): e_median(method) / e_median(base), paired."""
    b = {(c["sequence"], c["plane"]): c for c in cells
         if c["regime"] == regime and c["method"] == base and c["m"] >= min_m}
    out = []
    for c in cells:
        if c["regime"] == regime and c["method"] == method and (c["sequence"], c["plane"]) in b and c["evaluated"]:
            out.append(c["e_median"] / b[c["sequence"], c["plane"]]["e_median"])
    return np.asarray(out)


def summarize(res, cfg) -> dict:
    cells = res["heldout"]["cells"]
    ns = [g for g in cfg.n_grid if any(c["regime"] == g for c in cells)]
    methods = list(cfg.single) + list(cfg.joint)
    table = []
    for n in ns:
        for meth in methods:
            r = _ratio_table(cells, n, meth)
            if r.size:
                table.append(dict(n=n, method=meth, planes=int(r.size), ratio_median=float(np.median(r)),
                                  ratio_q25=float(np.quantile(r, 0.25)), ratio_q75=float(np.quantile(r, 0.75)),
                                  helps=int(np.sum(r < 1))))
    calib = []
    for n in ns:
        for meth in COV_METHODS:
            sel = [c for c in cells if c["regime"] == n and c["method"] == meth and c["m"] >= 2 and c["nees_points"]]
            if not sel:
                continue
            med = float(np.median([c["nees_median"] for c in sel]))
            ks = [2 * c["m"] * c["n"] - 8 * c["m"] if meth != "normalized_dlt" else 2 * c["n"] - 8 for c in sel]
            from scipy import stats

            refs = [float(stats.f(2, k, scale=2.0).median()) if k > 0 else float("nan") for k in ks]
            w = np.array([c["nees_points"] for c in sel], float)
            pooled = {kk: float(np.sum(w * np.array([c[kk] for c in sel])) / w.sum()) for kk in COVERAGE_KEYS}
            calib.append(dict(n=n, method=meth, planes=len(sel), nees_median=med, **pooled,
                              reference_median=float(np.median(refs)),
                              ratio=float(np.median(np.array([c["nees_median"] for c in sel]) / np.array(refs)))))
    return dict(ratios=table, calibration=calib)


def claims(res, cfg) -> list[ClaimRow]:
    cal = ex.load_experiment("calibration")
    rows = []
    cl = res["cleanup"]
    lost = [p["n_distinct"] - p["n_clean"] for s in cl for p in s["planes"]]
    n_planes = len(lost)
    rows.append(ClaimRow(
        f"clean-up (one rule for all sequences): iterative trimming at k·σ̂ of the symmetric transfer "
        f"error, k = {cfg.k:g}",
        f"{n_planes} planes: points lost per plane median {np.median(lost):.0f} (range {min(lost)}–{max(lost)}), "
        f"{sum(lost)} of {sum(p['n_distinct'] for s in cl for p in s['planes'])} distinct points in all; "
        f"σ̂ raw → cleaned median {np.median([p['sigma_raw'] for s in cl for p in s['planes']]):.2f} → "
        f"{np.median([p['sigma_clean'] for s in cl for p in s['planes']]):.2f} px", None))
    views = res["noise"]
    ident = [s for s, v in views.items() if v["views"]["identifiable"]]
    rows.append(ClaimRow(
        "eq. 40 needs λ = σ₁/σ₂ known: residuals identify σ₂² + s²σ₁² only; the per-view split is "
        "reported only where the local scale s varies enough",
        f"split identified in {len(ident)} of {len(views)} sequences" + (f" ({', '.join(ident)})" if ident else ""),
        None))
    summ = res["summary"]
    for n in cfg.n_grid:
        parts = [f"{r['method']} {r['ratio_median']:.3f} [{r['ratio_q25']:.2f}, {r['ratio_q75']:.2f}] "
                 f"(< 1 on {r['helps']}/{r['planes']})" for r in summ["ratios"] if r["n"] == n
                 and r["method"] != "normalized_dlt"]
        if parts:
            rows.append(ClaimRow(
                f"SPEC §5: joint estimation lowers the held-out error of each plane (real data, "
                f"n = {n} points per plane, ratio of held-out median symmetric transfer error to the "
                f"independent normalised DLT, median [quartiles] over planes of ≥ 2-plane sequences)",
                "; ".join(parts), None))
    for c in summ["calibration"]:
        rows.append(ClaimRow(
            f"the first-order covariance of {c['method']} is calibrated on held-out transfers "
            f"(n = {c['n']}; median NEES vs median of 2·F(2, k))",
            f"{c['planes']} planes: median of per-plane median NEES {c['nees_median']:.3f} (reference "
            f"{c['reference_median']:.3f}); median ratio {c['ratio']:.3f}; held-out coverage 90/95/99 % "
            f"(pooled): {cal.coverage_text(c)}",
            ex.verdict([(c["ratio"] - 1.0, 0.0)], 0.15)))
    cr = res["calibration_rerun"]
    for dup, raw, cln in zip(cr["duplicates"], cr["raw"], cr["cleaned"], strict=True):
        rows.append(ClaimRow(
            f"heavier tails than Gaussian: held-out coverage of the 90/95/99 % ellipses of the "
            f"transfer covariance (NEES ≤ quantile of 2·F(2, {raw['dof']}), n_fit = {raw['n_fit']}, "
            f"{raw['planes']} planes); remedies: deduplication, trimming at k·σ̂",
            f"with duplicates {cal.coverage_text(dup)}; deduplicated {cal.coverage_text(raw)}; "
            f"deduplicated and trimmed {cal.coverage_text(cln)}", None))
        ref = raw["reference"]["median"]
        rows.append(ClaimRow(
            f"calibration experiment: label outliers inflate σ̂ and push the real-data median NEES "
            f"below its reference (n_fit = {raw['n_fit']}, 2·F(2, {raw['dof']}) median {ref:.3f}); "
            f"on cleaned planes it is within 10 %",
            f"raw {raw['planes']} planes: {raw['median']:.3f} ± {raw['median_se']:.3f} "
            f"({100 * (raw['median'] / ref - 1):+.0f}%); cleaned: {cln['median']:.3f} ± {cln['median_se']:.3f} "
            f"({100 * (cln['median'] / ref - 1):+.0f}%), mean {cln['mean']:.3f} (ref {raw['reference']['mean']:.3f}); "
            f"coverage 90/95/99 %: raw {cal.coverage_text(raw)}, cleaned {cal.coverage_text(cln)}",
            ex.verdict([(cln["median"] - ref, cln["median_se"])], 0.10 * ref)))
    return rows


def sequence_table(res) -> list[str]:
    """The per-sequence Markdown table of the report text."""
    cells = res["heldout"]["cells"]
    lines = ex.table_head("sequence", "planes (eval.)", "points lost per plane", "σ̂ raw → cleaned (px)",
                          "views split", "separation", "weighted / DLT (n=8)", "ml / DLT (n=8)",
                          "weighted / DLT (largest n)", "ml / DLT (largest n)")
    for s in res["cleanup"]:
        name = s["name"]
        nv = res["noise"][name]["views"]
        split = (f"σ₁ {nv['sigma1']:.2f}, σ₂ {nv['sigma2']:.2f}" if nv["identifiable"] else "not identified")
        sel = [c for c in cells if c["sequence"] == name]
        m_eval = sel[0]["m"] if sel else 0
        regimes = [c["regime"] for c in sel]
        big = "all" if "all" in regimes else max((r for r in regimes if r != "all"), default=None)

        def ratio(meth, n, sel=sel):
            a = {c["plane"]: c["e_median"] for c in sel if c["method"] == meth and c["regime"] == n}
            b = {c["plane"]: c["e_median"] for c in sel if c["method"] == "normalized_dlt" and c["regime"] == n}
            r = [a[j] / b[j] for j in a if j in b and np.isfinite(a[j])]
            return f"{np.median(r):.2f}" if r else "–"

        lines.append(ex.table_row(
            name, f"{len(s['planes'])} ({m_eval})",
            ", ".join(str(p["n_distinct"] - p["n_clean"]) for p in s["planes"]),
            ", ".join(f"{p['sigma_raw']:.2f}→{p['sigma_clean']:.2f}" for p in s["planes"]),
            split, f"{res['separation'].get(name, float('nan')):.3f}",
            ratio("weighted", 8), ratio("ml", 8), ratio("weighted", big) if big else "–",
            ratio("ml", big) if big else "–"))
    return lines


# --------------------------------------------------------------------------------------------
# entry point


def run(cfg: Config, progress=True) -> dict:
    t0 = time.perf_counter()
    cleaned = [clean_sequence(name, cfg.k) for name in cfg.sequences]
    t_clean = time.perf_counter() - t0
    noise = {s["name"]: noise_levels(s) for s in cleaned}
    sep = {}
    for s in cleaned:
        ev = [p for p in s["planes"] if p["n_clean"] >= MIN_POINTS]
        if len(ev) >= 2:
            sep[s["name"]] = plane_separation([(p["x"][p["keep"]], p["xp"][p["keep"]]) for p in ev],
                                              [p["H"] for p in ev])
    heldout = run_heldout(cleaned, cfg, progress)
    t0 = time.perf_counter()
    rerun = calibration_rerun(cleaned, cfg)
    t_cal = time.perf_counter() - t0
    cleanup = [dict(name=s["name"], planes=[{k: v for k, v in p.items() if k not in _ARRAYS}
                                            | {"kept_rows": np.flatnonzero(p["keep"]).tolist()}
                                            for p in s["planes"]]) for s in cleaned]
    res = dict(cleanup=cleanup, noise=noise, separation=sep, heldout=heldout, calibration_rerun=rerun,
               seconds_cleanup=t_clean, seconds_calibration=t_cal)
    res["summary"] = summarize(res, cfg)
    return res


def main(out_dir: Path, quick: bool = False, config: Config | None = None) -> ExperimentReport:
    out_dir = ex.start(out_dir)
    cfg = config or (QUICK if quick else FULL)
    try:
        from hetero_h.datasets import adelaidermf_dir

        adelaidermf_dir()
    except FileNotFoundError as err:
        msg = f"AdelaideRMF data not found: experiment skipped ({str(err).splitlines()[0]})"
        return ex.finish(NAME, out_dir, dataclasses.asdict(cfg), SEED, {"skipped": msg},
                         [ClaimRow("AdelaideRMF multi-plane evaluation", msg, None)], msg)
    res = ex.timed(run, cfg)
    rows = claims(res, cfg)
    h = res["heldout"]
    text = "\n".join([
        f"{len(cfg.sequences)} sequences, k = {cfg.k:g}, {cfg.folds} folds × {cfg.reps} repetitions, "
        f"n per plane ∈ {list(cfg.n_grid)} (\"all\": the largest common training size, ≤ {N_ALL_CAP}), "
        f"planes with ≥ {MIN_POINTS} cleaned points evaluated. Time: clean-up {res['seconds_cleanup']:.0f} s, "
        f"joint routes {h['seconds_joint']:.0f} s, single-plane estimators {h['seconds_single']:.0f} s, "
        f"calibration rerun {res['seconds_calibration']:.0f} s, total {res['seconds']:.0f} s.",
        "", *sequence_table(res),
        "", "Ratios < 1: the method's held-out median error is below the independent normalised DLT's "
        "on the same training points. 'separation': the smallest distance between two planes' "
        "homographies in the joint normalised frame (small: near-parallel planes or a short baseline, "
        "where the shared translation is poorly determined and joint estimation cannot help much).",
    ])
    conf = dataclasses.asdict(cfg) | {"quick": quick, "min_points": MIN_POINTS, "n_all_cap": N_ALL_CAP,
                                      "ident_rel_se": IDENT_REL_SE}
    return ex.finish(NAME, out_dir, conf, SEED, res, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
