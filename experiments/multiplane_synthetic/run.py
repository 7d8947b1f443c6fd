"""Several planes jointly: every route of `joint_homographies` on the SPEC §5 protocol, over m and σ.

Command: `hetero-h experiment multiplane_synthetic [--quick] [--out results]`
(or `python experiments/multiplane_synthetic/run.py [--quick] [--out DIR]`).

Scenes: `hetero_h.synthetic.SceneConfig.szpak(m, 50)` (the protocol of SPEC §5: 500×500 images
centred on the principal point, f 250–350, rotation ≤ 10°, planes at 650–1300, regions
80–240 px), one noisy draw per scene (i.i.d. σ on all four coordinates). Every route of
`hetero_h.joint_homographies` that applies to m planes is run on the same draw; the error is
the RMS symmetric transfer error on the noise-free matches (`hetero_h.joint.transfer_mse`).

- Part A, the protocol: 4 planes, σ = 1 px, many scenes. Anchors (SPEC §5): ML / independent
  ≈ 0.793 (published 0.3765 / 0.4748), "weighted" at the ML accuracy.
- Part B: m = 2 … 10 planes at σ = 1 px. Part C: σ = 0.25 … 4 px at 4 planes.

Ratios are ratios of RMS over scenes with paired (same draw) delta-method standard errors.
Times are per call of the jitted estimator after compilation (compilation reported apart).
"""

import time

import jax
import jax.numpy as jnp
import numpy as np

import hetero_h as hh
from hetero_h import experiment as ex
from hetero_h import synthetic as syn
from hetero_h.experiment import ClaimRow

NAME = "multiplane_synthetic"
SEED = 2014
METHODS = hh.estimators.joint_routes()
ANCHOR = 0.3765 / 0.4748


def settings(quick: bool) -> dict:
    if quick:
        # no timing in the quick run: the two extra whole-program compilations it needs cost more
        # than the rest of the run (the time ratio is benchmarks/bench_joint.py's part 1)
        return dict(protocol_scenes=3, m_values=[], m_scenes=0, sigmas=[0.5], sigma_scenes=2,
                    points=50, methods=list(METHODS), quick=True, timing=False)
    return dict(protocol_scenes=64, m_values=[2, 3, 6, 10], m_scenes=12,
                sigmas=[0.25, 0.5, 2.0, 4.0], sigma_scenes=12, points=50, methods=list(METHODS), quick=False)


def available(methods, m):
    return [k for k in methods if m >= hh.estimators.min_planes(k)]


_TIMED = {}


def timed_call(method, m, x, xp):
    """Seconds per call of the jitted estimator (its compilation, the first call, timed apart)."""
    if (method, m) not in _TIMED:
        mask = jnp.ones(x.shape[:2], bool)
        f = jax.jit(lambda a, b: hh.joint_homographies((a, b, mask), method=method, throw=False))
        t0 = time.perf_counter()
        jax.block_until_ready(f(x, xp))
        _TIMED[method, m] = (f, time.perf_counter() - t0)
    f = _TIMED[method, m][0]
    t0 = time.perf_counter()
    jax.block_until_ready(f(x, xp))
    return time.perf_counter() - t0


def cell(part, idx, m, sigma, cfg):
    """One scene and noisy draw: the MSE and status of every applicable route (eager calls, so a
    route's `ValueError` on a degenerate draw is recorded, not fatal), and, in part A, the time
    per call of "weighted" and "ml"."""
    key = jax.random.fold_in(jax.random.key(SEED), 100_000 * m + 1000 * int(round(4 * sigma)) + idx)
    sc = syn.random_scene(key, syn.SceneConfig.szpak(m, cfg["points"]))
    x, xp = sc.noisy(jax.random.fold_in(key, 7), sigma=sigma)
    pad = (x, xp, jnp.ones(x.shape[:2], bool))
    clean = (sc.x, sc.xp, pad[2])
    out = dict(part=part, scene=idx, m=m, sigma=sigma, visible=bool(np.all(sc.visible)))
    for method in available(cfg["methods"], m):
        try:
            Hs, info = hh.joint_homographies(pad, method=method, throw=False, return_info=True)
            out[f"{method}_mse"] = float(hh.joint.transfer_mse(Hs, clean))
            out[f"{method}_status"] = int(info.status)
        except ValueError as err:
            out[f"{method}_mse"], out[f"{method}_status"], out[f"{method}_error"] = float("nan"), -1, str(err)
    if part == "A" and cfg.get("timing", True):
        for method in ("weighted", "ml"):
            out[f"{method}_s"] = timed_call(method, m, x, xp)
    return out


def rms_ratio(cells, a, b):
    """RMS_a / RMS_b over `cells` (paired) and its standard error (None when < 2 cells)."""
    cells = [c for c in cells if np.isfinite(c.get(f"{a}_mse", np.nan)) and np.isfinite(c.get(f"{b}_mse", np.nan))
             and c.get(f"{a}_status") in (0, 3)]
    if len(cells) < 2:
        return float("nan"), float("nan"), len(cells)
    y = np.array([[c[f"{a}_mse"], c[f"{b}_mse"]] for c in cells])
    mom = type("Moments", (), dict(mean=y.mean(0), cov=np.cov(y.T), n=len(y)))
    R, se = ex.ratio_of_means(mom, 0, 1)
    return (*ex.sqrt_with_se(R, se), len(cells))


def run(cfg):
    cells = []
    jobs = [("A", i, 4, 1.0) for i in range(cfg["protocol_scenes"])]
    jobs += [("B", i, m, 1.0) for m in cfg["m_values"] for i in range(cfg["m_scenes"])]
    jobs += [("C", i, 4, s) for s in cfg["sigmas"] for i in range(cfg["sigma_scenes"])]
    with ex.Progress(len(jobs), NAME, enabled=not cfg["quick"]) as bar:
        for job in jobs:
            bar.cell(f"{job[0]} m={job[2]} σ={job[3]}")
            cells.append(cell(*job, cfg))
            bar.done()
    return dict(cells=cells, compile_seconds=[dict(method=k, m=m, seconds=v[1]) for (k, m), v in _TIMED.items()])


def claims(results, cfg):
    cells = results["cells"]
    A = [c for c in cells if c["part"] == "A"]
    at = lambda m, s: [c for c in cells if c["m"] == m and np.isclose(c["sigma"], s)]  # noqa: E731
    rows, lines = [], ["| route | RMS (px), 4 planes, σ = 1 | / independent | failed |", "|---|---|---|---|"]
    for k in available(cfg["methods"], 4):
        mse = np.array([c[f"{k}_mse"] for c in A])
        r, se, _ = rms_ratio(A, k, "independent")
        lines.append(f"| {k} | {np.sqrt(np.nanmean(mse)):.4f} | {r:.4f} ± {se:.4f} | "
                     f"{sum(c[f'{k}_status'] not in (0, 3) for c in A)} |")
    r, se, n = rms_ratio(A, "ml", "independent")
    rows.append(ClaimRow(
        "SPEC §5: joint ML removes about 21% of the independent error (ML / independent ≈ 0.793)",
        f"{r:.4f} ± {se:.4f} over {n} scenes (4 planes, σ = 1 px)",
        ex.verdict([(r - ANCHOR, se)], 0.02 * ANCHOR) if se < 0.01 else None))
    worst, pairs = [], []
    for m in sorted({c["m"] for c in cells if c["m"] >= 3}):
        rw, sw, n = rms_ratio(at(m, 1.0), "weighted", "ml")
        if np.isfinite(rw):
            worst.append(f"m={m}: {rw:.4f} ± {sw:.4f}")
            pairs.append((rw - 1.0, sw))
    rows.append(ClaimRow("SPEC §5: \"weighted\" (report covariances only) reaches the joint ML accuracy "
                         "(within 1%, ≥ 3 planes, σ = 1 px)", "weighted / ML RMS: " + "; ".join(worst),
                         ex.verdict(pairs, 0.01)))
    if not cfg.get("timing", True):
        rows.append(ClaimRow("\"weighted\" at ≤ 1/10 of the time of ML (issue 9 goal, 4 planes × 50 points)",
                             "not timed in the quick run (benchmarks/bench_joint.py times it)", None))
    elif all("weighted_s" in c for c in A):
        tw = np.median([c["weighted_s"] for c in A])
        tm = np.median([c["ml_s"] for c in A])
        rows.append(ClaimRow("\"weighted\" at ≤ 1/10 of the time of ML (issue 9 goal, 4 planes × 50 points)",
                             f"median per jitted call {1e3 * tw:.1f} ms vs {1e3 * tm:.1f} ms: ratio {tw / tm:.3f}",
                             bool(tw / tm <= 0.1)))
    if "svd" in available(cfg["methods"], 4):
        r, se, n = rms_ratio(A, "svd", "independent")
        rows.append(ClaimRow("§1, §3.1: no gain from the plain rank-4 projection with 4 planes",
                             f"svd / independent {r:.4f} ± {se:.4f}", ex.verdict([(r - 1.0, se)], 0.03)))
    if "translation" in available(cfg["methods"], 4):
        r, se, n = rms_ratio(A, "translation", "independent")
        rows.append(ClaimRow("SPEC §5: the unweighted translation route is worse than independent DLT",
                             f"translation / independent {r:.3f} ± {se:.3f}", bool(r - 2 * se > 1.0)))
    if "wlra" in available(cfg["methods"], 4):
        r, se, n = rms_ratio(A, "wlra", "independent")
        r2, se2, _ = rms_ratio(A, "wlra", "ml")
        rows.append(ClaimRow("§3–4: the report's route (weighted rank-3 M, subspace, constrained DLT) "
                             "improves on independent DLT", f"wlra / independent {r:.3f} ± {se:.3f}; "
                             f"wlra / ML {r2:.3f} ± {se2:.3f}", bool(r + 2 * se < 1.0) if r - 2 * se > 1 or r + 2 * se < 1 else None))
    ms = sorted({c["m"] for c in cells})
    gain = [(m, *rms_ratio(at(m, 1.0), "ml", "independent")[:2]) for m in ms]
    rows.append(ClaimRow("§1: the more planes, the more consistency helps (ML / independent vs m, σ = 1)",
                         "; ".join(f"m={m}: {r:.3f}" for m, r, _ in gain if np.isfinite(r)),
                         bool(all(np.diff([r for _, r, _ in gain if np.isfinite(r)]) < 0.02)) if len(gain) > 2 else None))
    sig = sorted({c["sigma"] for c in cells if c["m"] == 4})
    gs = [(s, *rms_ratio(at(4, s), "ml", "independent")[:2]) for s in sig]
    rows.append(ClaimRow("first-order regime: the ML / independent ratio does not depend on σ (4 planes)",
                         "; ".join(f"σ={s:g}: {r:.3f} ± {e:.3f}" for s, r, e in gs),
                         ex.consistent_verdict([(r - gs[0][1], np.hypot(e, gs[0][2])) for s, r, e in gs[1:]], 0.05)
                         if len(gs) > 1 else None))
    return rows, "\n".join(lines)


def main(out_dir, quick: bool = False, cfg: dict | None = None):
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, cfg)
    rows, table = claims(results, cfg)
    comp = ", ".join(f"{c['method']} {c['seconds']:.1f} s" for c in results["compile_seconds"])
    errors = sum(1 for c in results["cells"] for k in c if k.endswith("_error"))
    text = (f"{len(results['cells'])} scenes, one noisy draw each, seed {SEED}; every applicable route on "
            f"the same draw ({errors} route calls refused the draw with a ValueError, counted as failed). "
            f"Compilation of the timed estimators (first call, not in the times): {comp or '—'}.\n\n{table}")
    return ex.finish(NAME, out_dir, cfg, SEED, results, rows, text, plot=ex.plot_module(__file__).plot)


if __name__ == "__main__":
    ex.script_main(main, NAME, __doc__)
