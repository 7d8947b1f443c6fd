"""Robust front end: hetero_h's batched MSAC / σ-consensus against OpenCV (RANSAC, LMEDS, USAC_MAGSAC), and plane detection on AdelaideRMF.

Command: `hetero-h experiment robust [--quick] [--out results]`
(or `python experiments/robust/run.py [--quick] [--out DIR]`).

- Synthetic grid: one plane (`SceneConfig.single_plane`), 100 matches per pair of which a
  fraction are uniform outliers in both 640-px images (0–80 %), σ = 0.5–4 px on the inliers,
  the same scenes and draws for every method (common random numbers). Error: RMS symmetric
  transfer error of the estimate on the noise-free inlier matches; a failed estimate counts
  as an infinite error (it enters the median). hetero_h with σ known (`msac`,
  `sigma_consensus`) and unknown (`msac`, σ̂ iterated); OpenCV with the threshold that
  corresponds to the same χ²₂(0.999) quantile on its one-sided transfer error,
  `√(2·13.8) σ = 5.26 σ` px, `maxIters = 20000`, `confidence = 0.999`.
- AdelaideRMF (`HETERO_H_DATA`): `detect_planes` (σ unknown) on all matches of each sequence,
  labels hidden; misclassification error (best one-to-one matching of planes, outliers a
  class) against sequential `cv2.findHomography(USAC_MAGSAC)` (fit, remove the inliers,
  repeat while ≥ `min_inliers`), at two global thresholds.
- Today's peers (issue 26; `peers.py`, each skipped and reported absent when its package is
  missing): MAGSAC++ by its authors (`pymagsac`), PoseLib's LO-RANSAC (`poselib`) and COLMAP's
  LO-RANSAC (`pycolmap`), with OpenCV's threshold, confidence and iteration cap, on the same
  grid pairs (a loop: none has a batched call) and in the same sequential detection.
- AdelaideRMF held-out error: per sequence a deterministic 2-fold split of all matches
  (`fold_split`: stratified by label, seeded by `SEED` and the sequence's index among all
  sequences). On fold A: (a) `detect_planes` (labels hidden) and its joint homographies;
  (b) `joint_homographies` of the labelled planes as the dataset gives them (raw labels, not
  cleaned; `"weighted"` with ≥ 2 planes of ≥ 8 points, else the per-plane normalised DLT).
  On fold B's labelled inliers (label ≥ 1): the symmetric transfer error of each point under
  the H of its own plane for (b), and for (a) under the detected plane matched to its label
  (`robust.match_planes` on fold A, the matching of the misclassification error); points of a
  label without a matched plane are counted as unmatched. The ratio (a)/(b) is that of the
  medians over the same (matched) points. Diagnostic: (b) with every labelled plane fitted
  on its own (the per-plane normalised DLT).
- Hard pairs (issue 26; `zoom_ok.py compare`): the defaults (MSAC, σ unknown) on synthetic
  pairs hard in the ways real ones are (zoom 5–8×, 30 % inliers, σ 1–4 px, a second plane, a
  cluster of outliers; few matches; duplicates; and easy pairs), against `USAC_MAGSAC` at 3 px
  and at an oracle threshold, over (pair, key), a refusal counted as infinitely wrong. Goals:
  median ≤ 1.05 ×, 95th percentile ≤ 1.5 × USAC_MAGSAC's (judged against the better of the
  two), no OK result beyond 10 σ.
"""

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import robust
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow

NAME = "robust"
SEED = 1313
N = 100
IMAGE = 640.0
OURS = ("msac", "sigma_consensus", "msac_sigma_unknown")
CV = ("RANSAC", "LMEDS", "USAC_MAGSAC")
BUCKETS = (512, 1024, 2560)
SLOTS = 8  # plane slots of the held-out evaluation (≥ detect_planes' max_planes and the labelled planes)
MIN_LABELLED = 8  # points per labelled plane in fold A for the weighted joint fit
PEERS = ex.sibling_module(__file__, "peers")
ZOOM = ex.sibling_module(__file__, "zoom_ok")
_COMPILED = False  # whether this process has called the batched program (compile time)


def settings(quick: bool) -> dict:
    if quick:
        return dict(ratios=[0.5], sigmas=[1.0], scenes=4, sequences=["physics"], cv_thresholds=[5.0], quick=True,
                    zoom=dict(pairs=6, keys=4, kinds=["hard"]))
    return dict(ratios=[0.0, 0.2, 0.5, 0.8], sigmas=[0.5, 1.0, 2.0, 4.0], scenes=50,
                sequences=None, cv_thresholds=[5.0, 10.0], quick=False,
                zoom=dict(pairs=40, keys=20, kinds=["hard", "few", "dup", "easy"]))


# -------------------------------------------------------------------------------------------- synthetic


def scenes(count):
    cfg = syn.SceneConfig.single_plane(n=N)
    keys = jax.random.split(jax.random.key(SEED), count)
    sc = jax.vmap(lambda k: syn.random_scene(k, cfg))(keys)
    z = np.asarray(jax.random.normal(jax.random.key(SEED + 1), (count, N, 4)))
    out = np.random.default_rng(SEED + 2).uniform(0.0, IMAGE, (count, N, 4))
    return dict(H=np.asarray(sc.Hs[:, 0]), x0=np.asarray(sc.x[:, 0]), xp0=np.asarray(sc.xp[:, 0]), z=z, out=out)


def draw(s, ratio, sigma):
    k = int(round(N * (1 - ratio)))
    inl = np.arange(N) < k
    x = np.where(inl[None, :, None], s["x0"] + sigma * s["z"][..., :2], s["out"][..., :2])
    xp = np.where(inl[None, :, None], s["xp0"] + sigma * s["z"][..., 2:], s["out"][..., 2:])
    return x, xp, k


def rms_error(H, x0, xp0):
    """RMS symmetric transfer error (px) of H on noise-free matches (numpy); inf for a failure."""
    if H is None or not np.all(np.isfinite(H)):
        return np.inf
    def tr(A, p):
        y = np.c_[p, np.ones(len(p))] @ A.T
        return y[:, :2] / y[:, 2:]
    adj = np.linalg.inv(H)
    d = np.sum((tr(H, x0) - xp0) ** 2, 1) + np.sum((tr(adj, xp0) - x0) ** 2, 1)
    return float(np.sqrt(np.mean(d / 2)))


def ours_batch(x, xp, sigma, method):
    keys = jax.random.split(jax.random.key(SEED + 3), x.shape[0])
    def one(a, b, k):
        return robust.robust_homography(a, b, key=k, sigma=sigma, method=method, return_info=True)
    t0 = time.perf_counter()
    H, inl, info = jax.block_until_ready(jax.vmap(one)(jnp.asarray(x), jnp.asarray(xp), keys))
    return np.asarray(H), np.asarray(inl), np.asarray(info.status), time.perf_counter() - t0


def cv_one(cv2, x, xp, method, thr):
    t0 = time.perf_counter()
    H, m = cv2.findHomography(x.astype(np.float64), xp.astype(np.float64), getattr(cv2, method), thr,
                              maxIters=20000, confidence=0.999)
    return H, (None if m is None else m.ravel().astype(bool)), time.perf_counter() - t0


def _cached(ck, name, compute):
    """`compute()` (a JSON-able dict), or its saved copy `ck/name.json` from an earlier,
    interrupted run of the same configuration (`ck` None: no checkpoints)."""
    path = None if ck is None else Path(ck) / f"{name}.json"
    if path is not None and path.exists():
        return json.loads(path.read_text())
    out = compute()
    if path is not None:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(out))
        tmp.replace(path)
    return out


def run_grid(cfg, cv2, bar, ck=None):
    s = scenes(cfg["scenes"])
    cells = []
    for ratio in cfg["ratios"]:
        for sigma in cfg["sigmas"]:
            bar.cell(f"outliers {ratio:.0%} σ={sigma:g}")
            cells.append(_cached(ck, f"cell_{ratio:g}_{sigma:g}", lambda r=ratio, sg=sigma: grid_cell(cfg, cv2, s, r, sg)))
            bar.done()
    compile_s = next((c["compile_seconds"] for c in cells if c.get("compile_seconds") is not None), None)
    return cells, compile_s


def grid_cell(cfg, cv2, s, ratio, sigma):
    """One cell of the synthetic grid (all methods on the same scenes); `compile_seconds`:
    the batched program's first call minus its second in the first cell a process computes."""
    global _COMPILED
    compile_s = None
    x, xp, k = draw(s, ratio, sigma)
    truth = np.arange(N) < k
    cell = dict(ratio=ratio, sigma=sigma, inliers=k, scenes=cfg["scenes"])
    for name in OURS:
        method = "msac" if name.startswith("msac") else name
        sig = None if name.endswith("unknown") else sigma
        H, inl, st, sec = ours_batch(x, xp, sig, method)
        if not _COMPILED:  # the first call compiles
            _COMPILED = True
            first = sec
            H, inl, st, sec = ours_batch(x, xp, sig, method)
            compile_s = max(first - sec, 0.0)
        err = [rms_error(H[b], s["x0"][b, :k], s["xp0"][b, :k]) for b in range(len(H))]
        cell[name] = dict(errors=err, median=float(np.median(err)), pairs_per_s=len(H) / sec,
                          recall=float(np.sum(inl & truth) / max(np.sum(truth) * len(H), 1)),
                          precision=float(np.sum(inl & truth) / max(np.sum(inl), 1)),
                          failed=int(np.sum(~np.isin(st, (0, 3)))))
    if cv2 is not None:
        thr = np.sqrt(2 * robust.chi2_2_quantile(robust.INLIER_QUANTILE)) * sigma
        for name in CV:
            out = [cv_one(cv2, x[b], xp[b], name, thr) for b in range(len(x))]
            err = [rms_error(o[0], s["x0"][b, :k], s["xp0"][b, :k]) for b, o in enumerate(out)]
            cell[name] = dict(errors=err, median=float(np.median(err)),
                              pairs_per_s=len(out) / sum(o[2] for o in out),
                              failed=int(sum(o[0] is None for o in out)))
    thr = np.sqrt(2 * robust.chi2_2_quantile(robust.INLIER_QUANTILE)) * sigma
    for name in PEERS.available():
        kw = dict(size=(IMAGE, IMAGE)) if name == "pymagsac" else {}
        t0 = time.perf_counter()
        out = [PEERS.WRAPPERS[name](x[b], xp[b], thr, SEED + b, **kw) for b in range(len(x))]
        sec = time.perf_counter() - t0
        err = [rms_error(o[0], s["x0"][b, :k], s["xp0"][b, :k]) for b, o in enumerate(out)]
        cell[name] = dict(errors=err, median=float(np.median(err)), pairs_per_s=len(out) / sec,
                          failed=int(sum(o[0] is None for o in out)))
    cell["compile_seconds"] = compile_s
    return cell


# -------------------------------------------------------------------------------------------- AdelaideRMF


def sequential_cv(cv2, x, xp, thr, min_inliers, max_planes=8):
    labels = np.full(len(x), -1)
    remaining = np.ones(len(x), bool)
    for p in range(max_planes):
        idx = np.flatnonzero(remaining)
        if len(idx) < max(min_inliers, 5):
            break
        H, m = cv2.findHomography(x[idx], xp[idx], cv2.USAC_MAGSAC, thr, maxIters=20000, confidence=0.999)
        if H is None or m is None or m.sum() < min_inliers:
            break
        inl = idx[m.ravel().astype(bool)]
        labels[inl] = p
        remaining[inl] = False
    return labels


def fold_split(truth, index):
    """Fold A of the deterministic 2-fold split of one sequence (n,) bool: per label (outliers
    included) a random half, rounded up, seeded by `SEED` and the sequence `index`."""
    rng = np.random.default_rng([SEED, index])
    a = np.zeros(len(truth), bool)
    for lab in np.unique(truth):
        idx = np.flatnonzero(truth == lab)
        a[rng.permutation(idx)[: (len(idx) + 1) // 2]] = True
    return a


def padded_points(x, xp, size):
    X, XP = np.zeros((size, 2)), np.zeros((size, 2))
    X[: len(x)], XP[: len(x)] = x, xp
    return jnp.asarray(X), jnp.asarray(XP), jnp.asarray(np.arange(size) < len(x))


@jax.jit
def _transfer_errors(Hs, x, xp):
    """Symmetric transfer error (SLOTS, size) of every (padded) point under every plane slot."""
    return jax.vmap(hh.symmetric_transfer_error, in_axes=(0, None, None))(Hs, x, xp)


def _slot_errors(Hs, x, xp, size):
    """Errors (SLOTS, n) of the n points under the planes `Hs` (m ≤ SLOTS); NaN rows for
    planes that are not finite (a plane not fitted) and for the empty slots."""
    Hs = np.asarray(Hs).reshape(-1, 3, 3)
    ok = np.all(np.isfinite(Hs), axis=(1, 2))
    S = np.tile(np.eye(3), (SLOTS, 1, 1))
    S[: len(Hs)][ok] = Hs[ok]
    X, XP, _ = padded_points(x, xp, size)
    e = np.array(_transfer_errors(jnp.asarray(S), X, XP))[:, : len(x)]
    e[np.r_[~ok, np.ones(SLOTS - len(Hs), bool)]] = np.nan
    return e


def labelled_homographies(x, xp, truth, size, joint=True):
    """(b): the joint homographies of the labelled planes (raw labels) of one fold, each plane
    padded to `size` points as `detect_planes` pads them (the same compiled programs):
    `(Hs (K, 3, 3) with NaN for a plane too small to fit, route, note)`; `joint=False`: the
    per-plane normalised DLT of every plane with 5 points."""
    K = int(truth.max(initial=0))
    sizes = np.array([np.sum(truth == j + 1) for j in range(K)])
    if joint and np.sum(sizes >= MIN_LABELLED) >= 2:  # smaller planes (none on AdelaideRMF) are not fitted
        fitted, route = np.flatnonzero(sizes >= MIN_LABELLED), "weighted"
    else:
        fitted, route = np.flatnonzero(sizes >= 5), "independent"
    Hs, note = np.full((K, 3, 3), np.nan), ""
    if len(fitted) == 0:
        return Hs, "none", "no labelled plane with 5 points"
    planes = hh.planes._padded([(x[truth == j + 1], xp[truth == j + 1]) for j in fitted], jnp.float64, size)
    try:
        H = np.asarray(hh.joint_homographies(planes, method=route, throw=False))
        if not np.all(np.isfinite(H)):
            raise RuntimeError("NaN (status not OK)")
    except (ValueError, RuntimeError) as err:
        note = f"{route} failed ({err}); independent normalised DLT used"
        route = "independent"
        H = np.asarray(hh.joint_homographies(planes, method=route, throw=False))
    Hs[fitted] = H
    return Hs, route, note


def held_out(index, x, xp, truth, size):
    """Held-out error of the detected (a) and labelled (b) planes' joint homographies (module
    docstring) for one sequence."""
    fold = fold_split(truth, index)
    A, B = np.flatnonzero(fold), np.flatnonzero(~fold)
    nA = len(A)
    XA, XPA, MA = padded_points(x[A], xp[A], size)  # the bucket of the whole sequence: compiled programs shared
    lab_a, H_det, info = robust.detect_planes(XA, XPA, key=jax.random.key(SEED + 1 + index), mask=MA,
                                              return_info=True, min_inliers=max(10, int(np.ceil(0.05 * nA))))
    lab_a = np.asarray(lab_a)[:nA]
    match = robust.match_planes(lab_a, truth[A])  # labelled plane j+1 -> detected plane or -1
    H_lab, route, note = labelled_homographies(x[A], xp[A], truth[A], size)
    # diagnostic: the labelled planes fitted separately (the per-plane normalised DLT)
    H_ind = H_lab if route == "independent" else labelled_homographies(x[A], xp[A], truth[A], size, joint=False)[0]
    Bi = B[truth[B] >= 1]
    j = truth[Bi] - 1
    e_lab = _slot_errors(H_lab, x[Bi], xp[Bi], size)[j, np.arange(len(Bi))]
    e_ind = _slot_errors(H_ind, x[Bi], xp[Bi], size)[j, np.arange(len(Bi))]
    e_det = _slot_errors(np.asarray(H_det), x[Bi], xp[Bi], size)[np.maximum(match[j], 0), np.arange(len(Bi))]
    matched = match[j] >= 0
    e_det = np.where(matched, e_det, np.nan)

    def med(e):
        e = e[np.isfinite(e)]
        return float(np.median(e)) if len(e) else None

    det, lab_same = med(e_det), med(np.where(matched, e_lab, np.nan))
    K = int(truth.max(initial=0))
    return dict(
        fold_a=A.tolist(), evaluated=int(len(Bi)), found=int(H_det.shape[0]), match=match.tolist(),
        detected_median=det, labelled_median=med(e_lab), labelled_median_matched=lab_same,
        ratio=None if det is None or not lab_same else det / lab_same,
        unmatched=float(np.mean(~matched)) if len(Bi) else None,
        misclassification_fold_a=robust.misclassification_error(lab_a, truth[A]),
        labelled_route=route, labelled_note=note, detected_joint=info.joint,
        labelled_plane_medians=[med(e_lab[j == k]) for k in range(K)],
        labelled_independent_median=med(e_ind), labelled_independent_plane_medians=[med(e_ind[j == k]) for k in range(K)],
        detected_plane_medians=[med(e_det[j == k]) for k in range(K)],
    )


def run_adelaide(cfg, cv2, bar, ck=None):
    from hetero_h import datasets

    try:
        everything = datasets.adelaidermf_names()
        names = cfg["sequences"] or everything
        seqs = [datasets.load_adelaidermf(n, images=False) for n in names]
    except FileNotFoundError as err:
        return dict(skipped=str(err))
    rows = []
    for seq in seqs:
        bar.cell(seq.name)
        rows.append(_cached(ck, f"adelaide_{seq.name}", lambda seq=seq: adelaide_row(cfg, cv2, seq, everything)))
        bar.done()
    return dict(sequences=rows)


def adelaide_row(cfg, cv2, seq, everything):
    """Misclassification and held-out error of one AdelaideRMF sequence."""
    x, xp, truth = seq.all_points()
    n = len(x)
    size = next(b for b in BUCKETS if b >= n)
    X, XP, mask = padded_points(x, xp, size)
    t0 = time.perf_counter()
    labels, Hs, info = robust.detect_planes(X, XP, key=jax.random.key(SEED), mask=mask, return_info=True,
                                            min_inliers=max(10, int(np.ceil(0.05 * n))))
    sec = time.perf_counter() - t0
    lab = np.asarray(labels)[:n]
    row = dict(name=seq.name, n=n, planes=seq.n_planes, outliers=seq.n_outliers, found=int(Hs.shape[0]),
               ours=robust.misclassification_error(lab, truth), seconds=sec, joint=info.joint,
               joint_note=info.joint_note, sigmas=np.asarray(info.sigmas).tolist())
    if cv2 is not None:
        for thr in cfg["cv_thresholds"]:
            lab_cv = sequential_cv(cv2, x, xp, thr, max(10, int(np.ceil(0.05 * n))))
            row[f"cv_{thr:g}"] = robust.misclassification_error(lab_cv, truth)
            row[f"cv_{thr:g}_found"] = int(lab_cv.max() + 1)
    for name in PEERS.available():
        for thr in cfg["cv_thresholds"]:
            lab_p = PEERS.sequential(PEERS.WRAPPERS[name], x, xp, thr, max(10, int(np.ceil(0.05 * n))), seed=SEED)
            row[f"{name}_{thr:g}"] = robust.misclassification_error(lab_p, truth)
            row[f"{name}_{thr:g}_found"] = int(lab_p.max() + 1)
    t0 = time.perf_counter()
    row["held_out"] = held_out(everything.index(seq.name), x, xp, truth, size)
    row["held_out"]["seconds"] = time.perf_counter() - t0
    return row


def run(cfg, ck=None):
    """The grid and the AdelaideRMF part; with `ck` (a folder) every grid cell and sequence is
    saved there when done and read back by a later run (an interrupted run resumes)."""
    try:
        import cv2
    except ImportError:
        cv2 = None
    zoom = cfg.get("zoom") or dict(kinds=[])
    total = len(cfg["ratios"]) * len(cfg["sigmas"]) + (len(cfg["sequences"]) if cfg["sequences"] else 19)
    with ex.Progress(total + len(zoom["kinds"]), NAME, enabled=not cfg["quick"]) as bar:
        cells, compile_s = run_grid(cfg, cv2, bar, ck)
        adelaide = run_adelaide(cfg, cv2, bar, ck)
        hard = run_zoom(zoom, cv2, bar, ck)
    return dict(cells=cells, compile_seconds=compile_s, adelaide=adelaide, opencv=None if cv2 is None else cv2.__version__,
                peers={name: PEERS.version(name) for name in PEERS.NEW}, zoom=hard)


def run_zoom(zoom, cv2, bar, ck=None):
    """`zoom_ok.compare` per kind of hard pair (saved per kind with `ck`); {} without OpenCV or
    without `zoom` in the configuration."""
    out = {}
    if cv2 is None:
        return out
    for kind in zoom["kinds"]:
        bar.cell(f"hard pairs: {kind}")
        out[kind] = _cached(ck, f"zoom_{kind}", lambda kind=kind: ZOOM.compare(zoom["pairs"], zoom["keys"], (kind,))[kind])
        bar.done()
    return out


def zoom_claim(zoom: dict, cfg) -> ClaimRow | None:
    """Issue 26's goals on the hard pairs: per kind, the defaults' median and 95th percentile
    over those of the better `USAC_MAGSAC` (3 px or the oracle threshold), and the OK results
    beyond 10 σ (None without results)."""
    if not zoom:
        return None
    z = cfg["zoom"]
    parts, holds = [], True
    for kind, r in zoom.items():
        ref = {m: min(r["usac_3px"][m], r["usac_oracle"][m]) for m in ("median", "p95")}
        med, p95 = r["ours"]["median"] / ref["median"], r["ours"]["p95"] / ref["p95"]
        holds &= bool(med <= 1.05 and p95 <= 1.5 and r["wrong_ok"] == 0)
        n_ok = round(r["ok_fraction"] * z["pairs"] * z["keys"])
        parts.append(f"{kind}: OK {r['ok_fraction']:.1%}, median {r['ours']['median']:.2f} σ ({med:.2f} ×), "
                     f"p95 {r['ours']['p95']:.2f} σ ({p95:.3f} ×), OK beyond 10 σ {r['wrong_ok']} of {n_ok}")
    return ClaimRow("issue 26 goals on hard synthetic pairs (defaults, σ unknown): median ≤ 1.05 ×, 95th percentile "
                    "≤ 1.5 × the better USAC_MAGSAC's (3 px or oracle threshold), no OK result beyond 10 σ",
                    f"{z['pairs']} pairs × {z['keys']} keys per kind, a refusal counted as ∞: " + "; ".join(parts),
                    holds if not cfg["quick"] else None)


def claims(results, cfg):
    rows, lines = [], []
    cells = results["cells"]
    if results["opencv"] is None:
        rows.append(ClaimRow("comparison with OpenCV", "cv2 not installed (the `peers` extra): not run", None))
    else:
        lines += ["| outliers | σ | " + " | ".join(OURS + CV) + " | best ours / MAGSAC |",
                  "|---|---|" + "---|" * (len(OURS) + len(CV) + 1)]
        worst = 0.0
        for c in cells:
            med = [c[k]["median"] for k in OURS + CV]
            r = min(c["msac"]["median"], c["sigma_consensus"]["median"]) / c["USAC_MAGSAC"]["median"]
            worst = max(worst, r)
            lines.append(f"| {c['ratio']:.0%} | {c['sigma']:g} | " + " | ".join(f"{v:.3f}" for v in med)
                         + f" | {r:.3f} |")
        rows.append(ClaimRow(
            "issue 13 goal: median error within 5% of USAC_MAGSAC's, or better, on every cell (σ known)",
            f"worst cell ratio (best of msac / σ-consensus to USAC_MAGSAC) {worst:.3f} over {len(cells)} cells "
            f"of {cfg['scenes']} scenes", bool(worst <= 1.05) if not cfg["quick"] else None))
        ours_pps = np.median([c["msac"]["pairs_per_s"] for c in cells if c["ratio"] <= 0.5] or [np.nan])
        cv_pps = np.median([c["USAC_MAGSAC"]["pairs_per_s"] for c in cells if c["ratio"] <= 0.5] or [np.nan])
        rows.append(ClaimRow(  # a measurement: the goal's configuration is benchmarks/bench_robust.py's
            "batched throughput of a grid cell's pairs with return_info=True (the Fit too; not issue 13's "
            "throughput goal, which benchmarks/bench_robust.py measures on 1000 pairs returning (H, inliers))",
            f"msac vmapped over {cfg['scenes']} pairs × {N} matches: {ours_pps:.0f} pairs/s; USAC_MAGSAC "
            f"{cv_pps:.0f} pairs/s (ratio {ours_pps / cv_pps:.2f})", None))
    ad = results["adelaide"]
    if "skipped" in ad:
        rows.append(ClaimRow("AdelaideRMF plane detection", f"skipped: {ad['skipped']}", None))
    elif results["opencv"] is not None:
        seqs = ad["sequences"]
        ours = np.mean([r["ours"] for r in seqs])
        best = min(cfg["cv_thresholds"], key=lambda t: np.mean([r[f"cv_{t:g}"] for r in seqs]))
        cv = np.mean([r[f"cv_{best:g}"] for r in seqs])
        wins = sum(r["ours"] < r[f"cv_{best:g}"] for r in seqs)
        rows.append(ClaimRow(
            "issue 13 goal: lower misclassification than sequential USAC_MAGSAC on AdelaideRMF",
            f"mean over {len(seqs)} sequences: detect_planes {ours:.3f}, sequential USAC_MAGSAC (best global "
            f"threshold {best:g} px) {cv:.3f}; lower on {wins}/{len(seqs)}", bool(ours < cv) if not cfg["quick"] else None))
        lines += ["", "| sequence | n | planes | found | ours | " + " | ".join(f"cv {t:g} px" for t in cfg["cv_thresholds"])
                  + " | joint | held-out detected (px) | held-out labelled (px) | ratio | unmatched "
                  "| labelled, per-plane DLT (px) |", "|---|---|---|---|---|" + "---|" * (len(cfg["cv_thresholds"]) + 6)]
        for r in seqs:
            lines.append(f"| {r['name']} | {r['n']} | {r['planes']} | {r['found']} | {r['ours']:.3f} | "
                         + " | ".join(f"{r[f'cv_{t:g}']:.3f} ({r[f'cv_{t:g}_found']})" for t in cfg["cv_thresholds"])
                         + f" | {r['joint']} | " + held_out_cells(r["held_out"]) + " |")
    if "skipped" not in ad:
        rows.append(held_out_claim([r["held_out"] for r in ad["sequences"]]))
    zrow = zoom_claim(results.get("zoom") or {}, cfg)
    rows += [zrow] if zrow else []
    peer_rows, peer_lines = peer_claims(results, cfg)
    return rows + peer_rows, "\n".join(lines + peer_lines)


def peer_claims(results, cfg):
    """Issue 26: one row per peer (where it is ahead of hetero_h's best σ-known method and of
    USAC_MAGSAC: grid cells by median error, AdelaideRMF by mean misclassification), "absent"
    for a missing package; a table of median / 95th-percentile errors per cell."""
    cells, rows = results["cells"], []
    ad = results["adelaide"].get("sequences")
    names = [m for m in PEERS.NEW if (results.get("peers") or {}).get(m) is not None and all(m in c for c in cells)]
    for m in PEERS.NEW:
        if m not in names:
            rows.append(ClaimRow(f"peer {m} (issue 26)", f"absent: {PEERS.PACKAGES[m]} not installed (the `peers` extra); not run", None))
    cols = ["msac", "sigma_consensus", "USAC_MAGSAC", *names]
    lines = ["", "Median / 95th-percentile RMS transfer error (px), same pairs:", "",
             "| outliers | σ | " + " | ".join(c for c in cols if all(c in x for x in cells)) + " |",
             "|---|---|" + "---|" * sum(all(c in x for x in cells) for c in cols)]
    for c in cells:
        lines.append(f"| {c['ratio']:.0%} | {c['sigma']:g} | " + " | ".join(
            f"{c[k]['median']:.3f} / {np.percentile(c[k]['errors'], 95):.3f}" for k in cols if all(k in x for x in cells)) + " |")
    for m in names:
        ours = [min(c["msac"]["median"], c["sigma_consensus"]["median"]) for c in cells]
        r_ours = [c[m]["median"] / o for c, o in zip(cells, ours, strict=True)]
        where = [f"{c['ratio']:.0%}/σ={c['sigma']:g}" for c, r in zip(cells, r_ours, strict=True) if r < 1]
        text = (f"grid ({len(cells)} cells of {cfg['scenes']} pairs × {N} matches): median error / best of msac, σ-consensus "
                f"{min(r_ours):.3f}–{max(r_ours):.3f}, ahead on {len(where)}/{len(cells)} cells ({', '.join(where) or 'none'})")
        if "USAC_MAGSAC" in cells[0]:
            r_cv = [c[m]["median"] / c["USAC_MAGSAC"]["median"] for c in cells]
            text += f"; / USAC_MAGSAC {min(r_cv):.3f}–{max(r_cv):.3f}, ahead on {sum(r < 1 for r in r_cv)}/{len(cells)}"
        pps = np.median([c[m]["pairs_per_s"] for c in cells])
        text += f"; {pps:.0f} pairs/s (a loop); failures {sum(c[m]['failed'] for c in cells)}"
        if ad and all(f"{m}_{t:g}" in r for r in ad for t in cfg["cv_thresholds"]):
            best = min(cfg["cv_thresholds"], key=lambda t: np.mean([r[f"{m}_{t:g}"] for r in ad]))
            mis = np.mean([r[f"{m}_{best:g}"] for r in ad])
            text += (f"; AdelaideRMF sequential (best threshold {best:g} px) mean misclassification {mis:.3f} over "
                     f"{len(ad)} sequences vs detect_planes {np.mean([r['ours'] for r in ad]):.3f}, detect_planes lower on "
                     f"{sum(r['ours'] < r[f'{m}_{best:g}'] for r in ad)}/{len(ad)}")
        rows.append(ClaimRow(f"peer {m} {results['peers'][m]} (issue 26): where it is ahead of hetero_h and USAC_MAGSAC "
                             "(a measurement)", text, None))
    return rows, lines if names else []


def _fmt(v, spec=".3f"):
    return "–" if v is None else format(v, spec)


def held_out_cells(h):
    return " | ".join([_fmt(h["detected_median"], ".2f"), _fmt(h["labelled_median"], ".2f"), _fmt(h["ratio"]),
                       _fmt(h["unmatched"], ".2f"), _fmt(h["labelled_independent_median"], ".2f")])


def held_out_claim(ho):
    ratios = [h["ratio"] for h in ho if h["ratio"] is not None]
    q1, q2, q3 = np.percentile(ratios, [25, 50, 75]) if ratios else (np.nan,) * 3
    det = [h["detected_median"] for h in ho if h["detected_median"] is not None]
    lab = [h["labelled_median"] for h in ho if h["labelled_median"] is not None]
    um = [h["unmatched"] for h in ho if h["unmatched"] is not None]
    return ClaimRow(
        "AdelaideRMF: held-out symmetric transfer error of the joint homographies of the detected planes vs "
        "those of the labelled planes (raw labels), 2-fold split (a measurement)",
        f"median over {len(ratios)} sequences of the ratio detected / labelled {q2:.3f} (quartiles {q1:.3f}–{q3:.3f}); "
        f"median held-out error detected {np.median(det) if det else np.nan:.2f} px, labelled "
        f"{np.median(lab) if lab else np.nan:.2f} px; unmatched fraction median {np.median(um) if um else np.nan:.2f} "
        f"(max {max(um) if um else np.nan:.2f})", None)


def main(out_dir, quick: bool = False, cfg=None):
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    ck = None if cfg["quick"] else ex.checkpoint_dir(out_dir, "full")
    results = ex.timed(run, cfg, ck)
    rows, text = claims(results, cfg)
    comp = results["compile_seconds"]
    text += (f"\n\nCompilation of the batched program (first call): {'–' if comp is None else f'{comp:.1f}'} s; "
             f"run time {results['seconds']:.0f} s (cells read from `checkpoints/full` not recomputed).")
    return ex.finish(NAME, out_dir, cfg, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
