"""Time per homography of the Gold Standard and FNS (batched under `vmap`) vs `cv2.findHomography(method=0)`.

    python benchmarks/bench_optimal.py [--quick] [--batch B] [--n N]

n = 50 points per homography (uniform over a 640-px image, σ = 1 px i.i.d. noise), float64:

- `gold_standard`, `fns` (with `--all` also `sampson_fit`, `hyper_renormalization`) and
  `normalized_dlt` (for reference): `jax.jit(jax.vmap(f))` on a (B, n, 2) batch, timed after a warm-up call (compile)
  with `block_until_ready`, median of repeats; under `vmap` an iterative solver runs until the
  slowest instance of the batch has converged;
- `cv2.findHomography(src, dst, method=0)` in a Python loop, same inputs (OpenCV: float32, DLT
  plus 10 LM steps on the one-sided transfer error, i.e. a different and cheaper estimator);

in the same run. Prints µs per homography, the ratios to cv2, the failures (non-OK status) and the
agreement of FNS with the Gold Standard (the same problem to first order).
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

from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402

start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import hetero_h  # noqa: E402
from hetero_h import optimal  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_dlt import cv_loop, make_batch  # noqa: E402


def _median_time(f, repeats):
    f()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def measure(B, n, reps, cv2, methods=("gold_standard", "fns")):
    """Seconds per homography of each `optimal` method (`jit(vmap)` over a (B, n, 2) batch,
    compile apart), of the batched `normalized_dlt` and of `cv2.findHomography(method=0)` in a
    loop over min(B, 1000) of the same pairs (when `cv2` is given); with the first call's
    time, the non-OK count and the LM steps. Returns a dict name -> dict."""
    x, xp = make_batch(B, n, seed=1)
    X, Xp = jnp.asarray(x), jnp.asarray(xp)
    out = {}
    for name in methods:
        f = getattr(optimal, name)
        g = jax.jit(jax.vmap(lambda a_, b_, f=f: f(a_, b_, return_info=True)))
        t0 = time.perf_counter()
        H, info = jax.block_until_ready(g(X, Xp))
        first = time.perf_counter() - t0
        t = _median_time(lambda g=g: jax.block_until_ready(g(X, Xp)), reps)
        steps = np.asarray(info.steps)
        out[name] = dict(seconds=t / B, items=B, first_s=first, H=np.asarray(H),
                         non_ok=int((np.asarray(info.status) != 0).sum()),
                         steps_median=float(np.median(steps)), steps_max=int(steps.max()))
    g = jax.jit(jax.vmap(hetero_h.normalized_dlt))
    out["normalized_dlt"] = dict(seconds=_median_time(lambda: jax.block_until_ready(g(X, Xp)), reps) / B, items=B)
    if cv2 is not None:
        Bc = min(B, 1000)
        out["cv2"] = dict(seconds=_median_time(lambda: cv_loop(x[:Bc], xp[:Bc]), reps) / Bc, items=Bc)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--n", type=int, default=50)
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--all", action="store_true", help="also Sampson LM and hyper-renormalisation")
    a = p.parse_args(argv)
    B = a.batch or (256 if a.quick else 2048)
    reps = a.repeats or (2 if a.quick else 5)
    try:
        import cv2

        cvv = cv2.__version__
    except ImportError:
        cv2, cvv = None, "absent"
    print(f"jax {jax.__version__} on {jax.devices()[0]}, cv2 {cvv}; float64, batch {B}, n = {a.n}, "
          f"median of {reps}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    methods = ("gold_standard", "fns") + (("sampson_fit", "hyper_renormalization") if a.all else ())
    r = measure(B, a.n, reps, cv2, methods)
    for name in methods:
        m = r[name]
        print(f"{name:24s} {1e6 * m['seconds']:9.1f} µs/homography  (first call incl. compile {m['first_s']:.1f} s; "
              f"non-OK {m['non_ok']}/{B}; steps median {m['steps_median']:.0f}, max {m['steps_max']})")
    print(f"{'normalized_dlt':24s} {1e6 * r['normalized_dlt']['seconds']:9.1f} µs/homography")
    if "cv2" in r:
        print(f"{'cv2 (method=0)':24s} {1e6 * r['cv2']['seconds']:9.1f} µs/homography  (Python loop over "
              f"{r['cv2']['items']})")
        for name in [*methods, "normalized_dlt"]:
            print(f"  {name} / cv2 = {r[name]['seconds'] / r['cv2']['seconds']:.2f}")
    d = np.abs(r["fns"]["H"] - r["gold_standard"]["H"]).max(axis=(1, 2))
    print(f"FNS vs Gold Standard: max |ΔH| median {np.median(d):.1e} (the two estimates differ at second order)")
    return {k: v["seconds"] for k, v in r.items()}


if __name__ == "__main__":
    main()
