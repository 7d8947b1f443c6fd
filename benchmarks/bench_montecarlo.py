"""Monte Carlo trials per second of the normalised DLT with streaming moments.

    python benchmarks/bench_montecarlo.py [--quick] [--trials T] [--chunks 1024,4096,...]

One scene (50 points uniform over a 640-px image, σ = 1 px i.i.d.), estimator
`lambda x, xp: hetero_h.normalized_dlt(x, xp).reshape(9)`, `hetero_h.montecarlo.run` with a
reference (so mean, covariance, MSE and the fourth-moment sums are all accumulated), no stored
samples, no progress bar. For each dtype (float64, float32) and chunk size: one warm-up run
(compilation), then the median wall time of repeated runs of T trials. Also times the bare
`jit(vmap(normalized_dlt))` on one pre-drawn chunk, the upper bound for the engine (noise
generation, moments and the host loop are the difference). The goal is 1e5 trials/s on the
2-core development machine; the figure is printed as measured.
"""

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hetero_h  # noqa: E402
from hetero_h import montecarlo as mc  # noqa: E402
from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402

GOAL = 1e5


def scene(n=50, seed=0, size=640.0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, size, (n, 2))
    S = np.array([[2 / size, 0, -1], [0, 2 / size, -1], [0, 0, 1]])
    G = rng.normal(scale=0.05, size=(3, 3))
    G[2, 2] = 0
    H = np.linalg.inv(S) @ (np.eye(3) + G) @ S
    y = np.c_[x, np.ones(n)] @ H.T
    H = H / np.linalg.norm(H)
    return H * np.sign(np.linalg.det(H)), x, y[:, :2] / y[:, 2:]


def estimator(x, xp):
    return hetero_h.normalized_dlt(x, xp).reshape(9)


def main(argv=None):
    jax.config.update("jax_enable_x64", True)
    start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--trials", type=int, default=None, help="trials per timed run")
    p.add_argument("--chunks", default=None, help="comma-separated chunk sizes")
    p.add_argument("--repeats", type=int, default=None)
    a = p.parse_args(argv)
    chunks = [int(c) for c in a.chunks.split(",")] if a.chunks else (
        [1024, 4096] if a.quick else [256, 1024, 2048, 4096, 8192, 16384])
    trials = a.trials or (16384 if a.quick else 65536)
    reps = a.repeats or (2 if a.quick else 3)
    H, x, xp = scene()
    h = H.reshape(9)
    print(f"jax {jax.__version__} on {jax.devices()[0]}; n = 50 points, {trials} trials per run, "
          f"median of {reps}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    print()
    print("| dtype | chunk | trials/s (montecarlo.run) | bare jit(vmap) on one chunk (H/s) | "
          "run / bare |")
    print("|---|---|---|---|---|")
    best = {}
    for dt in (np.float64, np.float32):
        xd, xpd = x.astype(dt), xp.astype(dt)
        noise = mc.iid(1.0)
        bare = jax.jit(jax.vmap(estimator))
        for c in chunks:
            kw = dict(key=jax.random.key(0), chunk_size=c, reference=h, progress=False)
            mc.run(estimator, xd, xpd, noise, trials=c, **kw)  # compile
            ts = []
            for _ in range(reps):
                r = mc.run(estimator, xd, xpd, noise, trials=trials, **kw)
                ts.append(r.seconds)
            rate = trials / statistics.median(ts)
            assert r.n_failed == 0 and np.isfinite(r.cov).all()
            keys = jax.random.split(jax.random.key(1), c)
            xn, xpn = jax.vmap(noise, in_axes=(0, None, None))(keys, jnp.asarray(xd), jnp.asarray(xpd))
            bare(xn, xpn).block_until_ready()
            tb = []
            for _ in range(reps):
                t = time.perf_counter()
                bare(xn, xpn).block_until_ready()
                tb.append(time.perf_counter() - t)
            brate = c / statistics.median(tb)
            print(f"| {np.dtype(dt).name} | {c} | {rate:,.0f} | {brate:,.0f} | {rate / brate:.2f} |",
                  flush=True)
            if rate > best.get(np.dtype(dt).name, (0, 0))[0]:
                best[np.dtype(dt).name] = (rate, c)
            if dt is np.float64:
                tr64 = np.trace(r.cov)
    r64, c64 = best["float64"]
    r32, c32 = best["float32"]
    print()
    print(f"best float64: {r64:,.0f} trials/s (chunk {c64}) = {r64 / GOAL:.2f} x the 1e5/s goal")
    print(f"best float32: {r32:,.0f} trials/s (chunk {c32}) = {r32 / GOAL:.2f} x the goal; "
          f"float32 / float64 = {r32 / r64:.2f}")
    print(f"trace of the MC covariance (float64, last run): {tr64:.4g}")
    print(f"load average (1, 5, 15 min) at the end: {os.getloadavg()}  ({os.cpu_count()} CPUs)")
    return best


if __name__ == "__main__":
    main()
