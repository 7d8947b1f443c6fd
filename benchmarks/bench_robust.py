"""Robust front end: time per pair and batched throughput of `robust_homography` against
OpenCV's `findHomography(USAC_MAGSAC)` (and `RANSAC`), same inputs, same run.

    python benchmarks/bench_robust.py [--quick] [--pairs 1000] [--ratios 0.3,0.5]

Pairs: one plane (`SceneConfig.single_plane(n=100)`), 100 matches of which a fraction are
uniform outliers in both 640-px images, σ = 1 px on the inliers. hetero_h: MSAC with σ known
(threshold χ²₂(0.999) σ²), default settings, returning `(H, inliers)` as OpenCV does; per pair
as a jitted call on one pair, batched as one `jax.vmap` over all pairs, and batched with
`return_info=True` (the `Fit` of the inliers too: noise Jacobian, σ̂ of eq. 40, covariance;
compile time: first call minus the median). OpenCV: threshold 5.26 σ on its one-sided
transfer error (the same χ²₂ quantile), `maxIters = 20000`, `confidence = 0.999`, a Python loop
over the pairs. Medians of repeated runs, interleaved (one of each implementation per round);
the load average is printed before and after.

Today's peers (issue 26; `experiments/robust/peers.py`, each left out when its package is
absent): MAGSAC++ by its authors (`pymagsac`), PoseLib's and COLMAP's LO-RANSAC (`poselib`,
`pycolmap`), with OpenCV's threshold, confidence and iteration cap, timed per call in a Python
loop over the same pairs (none has a batched entry point: their "batched" figure is that loop),
interleaved with the others; ratios against hetero_h batched and per pair and against
USAC_MAGSAC.
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from hetero_h import robust  # noqa: E402
from hetero_h import synthetic as syn  # noqa: E402

N = 100
SIGMA = 1.0


def pairs(count, ratio, seed=0):
    cfg = syn.SceneConfig.single_plane(n=N)
    sc = jax.vmap(lambda k: syn.random_scene(k, cfg))(jax.random.split(jax.random.key(seed), count))
    z = np.asarray(jax.random.normal(jax.random.key(seed + 1), (count, N, 4)))
    out = np.random.default_rng(seed + 2).uniform(0.0, 640.0, (count, N, 4))
    inl = np.arange(N) < int(round(N * (1 - ratio)))
    x = np.where(inl[None, :, None], np.asarray(sc.x[:, 0]) + SIGMA * z[..., :2], out[..., :2])
    xp = np.where(inl[None, :, None], np.asarray(sc.xp[:, 0]) + SIGMA * z[..., 2:], out[..., 2:])
    return x, xp


def one(x, xp, key):
    """`(H, inliers)`: what `cv2.findHomography` returns (no noise Jacobian, σ̂ or covariance)."""
    return robust.robust_homography(x, xp, key=key, sigma=SIGMA)


def one_info(x, xp, key):
    """`(H, inliers, info)`: also the `Fit` of the final inliers (Ξ, σ̂ of eq. 40, covariance)."""
    return robust.robust_homography(x, xp, key=key, sigma=SIGMA, return_info=True)


def _timed(f, *args):
    t0 = time.perf_counter()
    out = jax.block_until_ready(f(*args))
    return time.perf_counter() - t0, out


def load_peers():
    """`{name: wrapper}` of the installed peers of `experiments/robust/peers.py`."""
    from hetero_h.experiment import sibling_module

    mod = sibling_module(str(Path(__file__).resolve().parents[1] / "experiments" / "robust" / "run.py"), "peers")
    return {name: mod.WRAPPERS[name] for name in mod.available()}


def measure(count, ratios, reps, cv2=None, peers=None):
    """One dict per outlier ratio: hetero_h per pair (jitted, median over up to 50 pairs) and
    batched (one `jit(vmap)` over `count` pairs, median of `reps`; `(H, inliers)`, and with
    `return_info` the `Fit` too), compile times, hypotheses drawn, and with `cv2` its
    `USAC_MAGSAC` and `RANSAC` pairs/s (a loop over the same pairs). The repetitions of all
    implementations are interleaved (one of each per round), so that on a shared machine their
    ratios come from the same minutes. `peers` (`load_peers()`): each peer's pairs/s, a loop
    over the same pairs (threshold 5.26 σ, seeded per pair). Used by `main` and by the suite (`benchmarks/run.py`,
    rows `robust`)."""
    single = jax.jit(one)
    batched = jax.jit(jax.vmap(one))
    batched_info = jax.jit(jax.vmap(one_info))
    thr = np.sqrt(2 * robust.chi2_2_quantile(robust.INLIER_QUANTILE)) * SIGMA
    rows = []
    for ratio in ratios:
        x, xp = pairs(count, ratio)
        X, XP = jnp.asarray(x), jnp.asarray(xp)
        keys = jax.random.split(jax.random.key(3), count)
        c1, _ = _timed(single, X[0], XP[0], keys[0])
        per = [_timed(single, X[b], XP[b], keys[b])[0] for b in range(min(count, 50))]
        cb, _ = _timed(batched, X, XP, keys)
        cbi, out = _timed(batched_info, X, XP, keys)
        times = {"batched": [], "batched_info": []}

        def loop(name, x=x, xp=xp):
            for b in range(count):
                cv2.findHomography(x[b], xp[b], getattr(cv2, name), thr, maxIters=20000, confidence=0.999)

        for _ in range(reps):
            times["batched"].append(_timed(batched, X, XP, keys)[0])
            if cv2 is not None:
                for name in ("USAC_MAGSAC", "RANSAC"):
                    t0 = time.perf_counter()
                    loop(name)
                    times.setdefault(name, []).append(time.perf_counter() - t0)
            for name, fit in (peers or {}).items():
                t0 = time.perf_counter()
                for b in range(count):
                    fit(x[b], xp[b], thr, b)
                times.setdefault(f"peer {name}", []).append(time.perf_counter() - t0)
            t, out = _timed(batched_info, X, XP, keys)
            times["batched_info"].append(t)
        med = {k: statistics.median(v) for k, v in times.items()}
        hyp = np.asarray(out[2].hypotheses)
        row = dict(ratio=ratio, pairs=count, ours_pair_ms=1e3 * statistics.median(per),
                   ours_batched_pairs_s=count / med["batched"], ours_batched_info_pairs_s=count / med["batched_info"],
                   compile_single_s=max(c1 - statistics.median(per), 0.0),
                   compile_batched_s=max(cb - med["batched"], 0.0),
                   compile_batched_info_s=max(cbi - med["batched_info"], 0.0),
                   hypotheses_median=float(np.median(hyp)), hypotheses_max=int(hyp.max()))
        for name in ("USAC_MAGSAC", "RANSAC"):
            if name in med:
                row[f"{name}_pairs_s"] = count / med[name]
        row["peers"] = {name: count / med[f"peer {name}"] for name in (peers or {})}
        rows.append(row)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--pairs", type=int, default=1000)
    ap.add_argument("--ratios", default="0.3,0.5")
    args = ap.parse_args(argv)
    from hetero_h._jaxcompat import start_cpu_backend_single_threaded

    start_cpu_backend_single_threaded()
    count = 100 if args.quick else args.pairs
    reps = 1 if args.quick else 3
    print(f"load average before: {os.getloadavg()}; devices {jax.devices()}")
    try:
        import cv2
    except ImportError:
        cv2 = None
    peers = load_peers()
    rows = measure(count, [float(r) for r in args.ratios.split(",")], reps, cv2, peers)
    print(f"load average after: {os.getloadavg()}")
    print("\n| outliers | pairs × matches | ours per pair (ms) | ours batched (pairs/s) | with info (pairs/s) | "
          "USAC_MAGSAC (pairs/s) | RANSAC (pairs/s) | batched / USAC_MAGSAC | hypotheses median / max | "
          "compile single / batched (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        mag = r.get("USAC_MAGSAC_pairs_s", float("nan"))
        print(f"| {r['ratio']:.0%} | {r['pairs']} × {N} | {r['ours_pair_ms']:.2f} | {r['ours_batched_pairs_s']:.0f} | "
              f"{r['ours_batched_info_pairs_s']:.0f} | "
              f"{mag:.0f} | {r.get('RANSAC_pairs_s', float('nan')):.0f} | {r['ours_batched_pairs_s'] / mag:.2f} | "
              f"{r['hypotheses_median']:.0f} / {r['hypotheses_max']} | {r['compile_single_s']:.0f} / "
              f"{r['compile_batched_s']:.0f} |")
    if peers:
        print("\nPeers (issue 26): a Python loop over the same pairs, one call per pair (none is batched)\n")
        print("| outliers | pairs × matches | peer | per call (µs) | pairs/s | ours batched / peer | "
              "ours per jitted pair / peer | USAC_MAGSAC / peer |")
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            mag = r.get("USAC_MAGSAC_pairs_s", float("nan"))
            for name, pps in r["peers"].items():
                print(f"| {r['ratio']:.0%} | {r['pairs']} × {N} | {name} | {1e6 / pps:.0f} | {pps:.0f} | "
                      f"{r['ours_batched_pairs_s'] / pps:.2f} | {1e3 / r['ours_pair_ms'] / pps:.2f} | {mag / pps:.2f} |")
    return rows


if __name__ == "__main__":
    main()
