"""Analytic noise Jacobian (eq. 30–35) vs `jax.jacfwd` of the normalised DLT.

    python benchmarks/bench_covariance.py [--quick]

Both routes are jitted, run on the same inputs in the same process, timed after warm-up with
`block_until_ready` (median of repeats). Prints seconds per call and the speed ratio, for a
single instance at n = 20, 100, 1000 and for a vmapped batch of 10⁴ instances.
"""

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import jax.numpy as jnp
import numpy as np

import hetero_h as hh  # noqa: E402
from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402


def timeit(f, *args, repeats=7, min_time=0.2):
    """Median seconds per call after a warm-up (the suite's `run.timed`)."""
    from run import timed

    return timed(f, *args, reps=repeats, min_time=min_time / repeats)[0]


def data(rng, n, batch=None):
    shape = (n, 2) if batch is None else (batch, n, 2)
    x = rng.uniform(0, 640, shape)
    H = np.array([[1.0, 0.05, 12.0], [-0.03, 0.95, 7.0], [2e-5, 1e-5, 1.0]])
    y = np.concatenate([x, np.ones(shape[:-1] + (1,))], -1) @ H.T
    xp = y[..., :2] / y[..., 2:] + rng.normal(size=shape)
    return jnp.asarray(x + rng.normal(size=shape)), jnp.asarray(xp)


def main():
    jax.config.update("jax_enable_x64", True)
    start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer sizes, smaller batch")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    analytic = jax.jit(hh.normalized_dlt_noise_jacobian)
    analytic_exact = jax.jit(lambda x, xp: hh.normalized_dlt_noise_jacobian(x, xp, exact=True))
    autodiff = jax.jit(lambda x, xp: hh.autodiff_noise_jacobian(hh.normalized_dlt, x, xp))
    # the fixed cost of a jitted call with these inputs and a (9, 4n) output (≥ 1000 flops)
    floor = jax.jit(lambda x, xp: x[:9, :1] * jnp.concatenate([x, xp], 1).reshape(1, -1) + 1.0)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, float64; load average {os.getloadavg()}")
    print(f"{'case':>22} {'analytic (s)':>13} {'exact (s)':>11} {'jacfwd (s)':>11} {'ratio':>8} {'ratio exact':>12}"
          f" {'floor (s)':>10}")
    sizes = [20, 100] if args.quick else [20, 100, 1000]
    for n in sizes:
        x, xp = data(rng, n)
        ta, te, td = timeit(analytic, x, xp), timeit(analytic_exact, x, xp), timeit(autodiff, x, xp)
        tf = timeit(floor, x, xp)
        print(f"{'n=' + str(n):>22} {ta:13.2e} {te:11.2e} {td:11.2e} {td / ta:8.1f} {td / te:12.1f} {tf:10.2e}")
    batch = 1000 if args.quick else 10_000
    x, xp = data(rng, 20, batch)
    va, ve, vd = (jax.jit(jax.vmap(f)) for f in (analytic, analytic_exact, autodiff))
    ta, te, td = (timeit(f, x, xp, repeats=1, min_time=0.0) for f in (va, ve, vd))
    print(f"{'vmap ' + str(batch) + ' x n=20':>22} {ta:13.2e} {te:11.2e} {td:11.2e} {td / ta:8.1f} {td / te:12.1f}")
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
