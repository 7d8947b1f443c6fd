"""Joint estimation of m plane homographies: "weighted" over m, "ml" against it, and the
range-constrained vec(M) formulation against the η formulation.

    python benchmarks/bench_joint.py [--quick]

Scenes of the SPEC §5 protocol (`SceneConfig.szpak(m, 50)`, σ = 1 px), one noisy draw. Every
estimator is `jax.jit(lambda x, xp: joint_homographies((x, xp, mask), method=..., throw=False))`
(so the covariance, not returned, is dropped by XLA), compiled by a first call that is timed
apart, then timed with `block_until_ready`.

Part 1, the protocol (4 planes × 50 points): "weighted" and "ml" called in turn on `SCENES`
scenes, many rounds (so machine load hits both alike); per scene the least-disturbed call, their
mean over the scenes, the solver steps, and the ratio. Note that "ml" is started from the
"weighted" solution, so its time contains it.
Part 2, scale: "weighted" at m = 3, 10, 50, 200 planes, each m in its own subprocess: compile
time, median time per call, and peak memory (the process's maximum resident set size after
the calls, and its growth over compile + calls; JAX's start-up is excluded from the growth).

That the range-constrained vec(M) formulation and the η formulation agree to first order is a
test, not a benchmark: `tests/test_joint.py::test_range_constrained_agrees_with_eta_to_first_order`
(with the reason an earlier version of that check saw a difference of order σ).
"""

import argparse
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402

start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)

import hetero_h as hh  # noqa: E402
from hetero_h import synthetic as syn  # noqa: E402


def maxrss_mb():
    """Peak resident set size of this process, MB: `VmHWM` of `/proc/self/status` (Linux), the
    high-water mark of this process image. Not `getrusage(...).ru_maxrss`: Linux keeps that
    across `execve`, so a child started by `subprocess` reports its parent's peak when larger
    (the 1027 MB this benchmark printed for m = 200 before was the parent's, after Part 1)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(f, *args, repeats=5):
    r0 = maxrss_mb()
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, statistics.median(times), maxrss_mb() - r0


def scene(m, n=50, sigma=1.0, seed=0):
    sc = syn.random_scene(jax.random.key(seed), syn.SceneConfig.szpak(m, n))
    x, xp = sc.noisy(jax.random.key(seed + 1), sigma=sigma)
    return sc, x, xp


SCENES = 20
"""Scenes of Part 1. "ml"'s own Levenberg–Marquardt takes 6–19 steps per scene at the default
tolerances (steps on rounding noise near the minimum, see `joint_homographies`' `rtol`), and
that count moves with rounding-level changes of its start, so a ratio over 5 scenes moved by
±30% between versions that agree to 1e-11; 20 scenes average it out."""


def estimator(method, m, n=50, steps=False):
    """The jitted call timed (`steps=True`: also return `info.steps`, which costs nothing)."""
    mask = jnp.ones((m, n), bool)

    def f(x, xp):
        Hs, info = hh.joint_homographies((x, xp, mask), method=method, throw=False, return_info=True)
        return (Hs, info.steps) if steps else Hs

    return jax.jit(f)


def protocol(rounds, scenes=SCENES):
    """Part 1: interleaved calls of "weighted" and "ml", 4 planes × 50 points, `scenes` scenes."""
    m = 4
    data = [scene(m, seed=10 * s)[1:] for s in range(scenes)]
    fs = {k: estimator(k, m, steps=True) for k in ("weighted", "ml")}
    comp = {}
    for k, f in fs.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*data[0]))
        comp[k] = time.perf_counter() - t0
    steps = {k: [int(f(x, xp)[1]) for x, xp in data] for k, f in fs.items()}
    ts = {k: [[] for _ in data] for k in fs}
    for _ in range(rounds):
        for i, (x, xp) in enumerate(data):
            for k, f in fs.items():
                t0 = time.perf_counter()
                jax.block_until_ready(f(x, xp))
                ts[k][i].append(time.perf_counter() - t0)
    per_scene = {k: [min(v) for v in ts[k]] for k in fs}  # the least-disturbed call of each scene
    mean = {k: statistics.fmean(per_scene[k]) for k in fs}
    print(f"\nPart 1: SPEC §5 protocol, 4 planes × 50 points, σ = 1 px, {rounds} rounds × {scenes} scenes\n")
    print("| method | compile (s) | mean over scenes of the per-scene min (ms) | median call (ms) | solver steps, mean (range) |\n"
          "|---|---|---|---|---|")
    for k in fs:
        allt = [t for v in ts[k] for t in v]
        st = steps[k]
        print(f"| {k} | {comp[k]:.1f} | {1e3 * mean[k]:.2f} | {1e3 * statistics.median(allt):.2f} | "
              f"{statistics.fmean(st):.1f} ({min(st)}–{max(st)}) |")
    own = [b - a for a, b in zip(steps["weighted"], steps["ml"], strict=True)]
    print(f"\n\"ml\"'s own LM steps (after the weighted start): mean {statistics.fmean(own):.1f}, range {min(own)}–{max(own)}")
    r = [a / b for a, b in zip(per_scene["weighted"], per_scene["ml"], strict=True)]
    print(f"weighted / ml time: {mean['weighted'] / mean['ml']:.3f} (ratio of the means over scenes); per scene "
          f"median {statistics.median(r):.3f}, range {min(r):.3f}–{max(r):.3f}")
    return dict(mean_s=mean, steps=steps, ratio=mean["weighted"] / mean["ml"])


def one_m(m, repeats):
    """Part 2 child: "weighted" at m planes, printed as one JSON line."""
    import json

    _, x, xp = scene(m)
    r0 = maxrss_mb()
    c, t, _ = timed(estimator("weighted", m), x, xp, repeats=repeats)
    print(json.dumps(dict(m=m, compile_s=c, time_s=t, maxrss_mb=maxrss_mb(), growth_mb=maxrss_mb() - r0)))


def scale(ms, repeats):
    import json
    import os
    import subprocess
    import sys

    print("\nPart 2: \"weighted\", 50 points per plane, σ = 1 px, one subprocess per m\n")
    print("| m | compile (s) | time (ms) | peak RSS (MB) | RSS growth (MB) |\n|---|---|---|---|---|")
    out = {}
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")]))
    for m in ms:
        p = subprocess.run([sys.executable, __file__, "--one-m", str(m), "--repeats", str(repeats)],
                           capture_output=True, text=True, env=env, check=True)
        r = json.loads(p.stdout.strip().splitlines()[-1])
        out[m] = r
        print(f"| {m} | {r['compile_s']:.1f} | {1e3 * r['time_s']:.1f} | {r['maxrss_mb']:.0f} | {r['growth_mb']:.0f} |")
    ks = sorted(out)
    for a, b in zip(ks, ks[1:], strict=False):
        g = np.log(out[b]["time_s"] / out[a]["time_s"]) / np.log(b / a)
        print(f"m {a} → {b}: time ×{out[b]['time_s'] / out[a]['time_s']:.2f} for ×{b / a:.1f} planes (exponent {g:.2f})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds, m = 3, 10 only")
    ap.add_argument("--one-m", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--repeats", type=int, default=5, help=argparse.SUPPRESS)
    ap.add_argument("--part", type=int, action="append", help="run only these parts (1, 2)")
    args = ap.parse_args()
    if args.one_m is not None:
        return one_m(args.one_m, args.repeats)
    parts = set(args.part or [1, 2])
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, float64")
    if 1 in parts:
        protocol(4 if args.quick else 20, 5 if args.quick else SCENES)
    if 2 in parts:
        scale([3, 10] if args.quick else [3, 10, 50, 200], args.repeats)


if __name__ == "__main__":
    main()
