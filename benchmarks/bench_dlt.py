"""Throughput of the batched normalised DLT: hetero_h vs OpenCV vs batched NumPy.

    python benchmarks/bench_dlt.py [--quick] [--batch B] [--dtype float64|float32]

For n = 20 and 100 points per homography (uniform over a 640-px image, σ = 1 px noise):

- `hetero_h`: `jax.jit(jax.vmap(hetero_h.normalized_dlt))` on a (B, n, 2) batch, timed after a
  warm-up call with `block_until_ready`, median of repeats;
- `cv2`: `cv2.findHomography(src, dst, method=0)` called once per homography in a Python loop.
  OpenCV casts to float32, normalises each axis separately, solves `eigen(LᵀL)` and then runs
  10 Levenberg–Marquardt steps on the transfer error: it does more work than a DLT (and gives
  a different, slightly better estimate); the comparison is of speed, not bits;
- `numpy`: the same normalised DLT written here with NumPy, batched: `np.linalg.svd` on the
  stacked (B, 2n, 9) design matrices.

Prints homographies per second and the ratios hetero_h / cv2 and hetero_h / numpy, and checks
that hetero_h and numpy agree. float64 unless `--dtype float32` (x64 is switched on here).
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
from hetero_h._jaxcompat import start_cpu_backend_single_threaded  # noqa: E402


def make_batch(B, n, seed=0, size=640.0, sigma=1.0):
    """B random homographies (near identity in normalised image coordinates) and noisy matches."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, size, (B, n, 2))
    S = np.array([[2 / size, 0, -1], [0, 2 / size, -1], [0, 0, 1]])
    Si = np.linalg.inv(S)
    G = rng.normal(scale=0.05, size=(B, 3, 3))
    G[:, 2, 2] = 0
    H = Si @ (np.eye(3) + G) @ S
    y = np.concatenate([x, np.ones((B, n, 1))], axis=2) @ np.swapaxes(H, 1, 2)
    xp = y[..., :2] / y[..., 2:]
    return x + sigma * rng.normal(size=x.shape), xp + sigma * rng.normal(size=xp.shape)


def numpy_normalized_dlt(x, xp):
    """Batched normalised DLT in NumPy: x, xp (B, n, 2) -> H (B, 3, 3), ‖H‖_F = 1, det H > 0."""

    def norm(p):
        c = p.mean(axis=1, keepdims=True)
        l = np.sqrt(np.sum((p - c) ** 2, axis=(1, 2)) / (2 * p.shape[1]))
        return (p - c) / l[:, None, None], c[:, 0], l

    u, c, l = norm(x)
    up, cp, lp = norm(xp)
    B, n, _ = x.shape
    xh = np.concatenate([u, np.ones((B, n, 1))], axis=2)
    z = np.zeros_like(xh)
    r1 = np.concatenate([z, -xh, up[..., 1:2] * xh], axis=2)
    r2 = np.concatenate([xh, z, -up[..., 0:1] * xh], axis=2)
    A = np.stack([r1, r2], axis=2).reshape(B, 2 * n, 9)
    Ht = np.linalg.svd(A, full_matrices=False)[2][:, -1].reshape(B, 3, 3)
    T = np.zeros((B, 3, 3))
    T[:, 0, 0] = T[:, 1, 1] = 1 / l
    T[:, :2, 2] = -c / l[:, None]
    T[:, 2, 2] = 1
    Tpi = np.zeros((B, 3, 3))
    Tpi[:, 0, 0] = Tpi[:, 1, 1] = lp
    Tpi[:, :2, 2] = cp
    Tpi[:, 2, 2] = 1
    H = Tpi @ Ht @ T
    H /= np.linalg.norm(H, axis=(1, 2), keepdims=True)
    return H * np.sign(np.linalg.det(H))[:, None, None]


def timeit(f, repeats, *args):
    """Median wall time of `f(*args)` over `repeats` calls, after one warm-up call."""
    f(*args)  # warm-up (compilation for jax)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        f(*args)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def cv_loop(src, dst):
    import cv2

    for s, d in zip(src, dst, strict=True):
        cv2.findHomography(s, d, 0)


def main(argv=None):
    jax.config.update("jax_enable_x64", True)
    start_cpu_backend_single_threaded()  # jax 0.10.2 CPU deadlock work-around (see _jaxcompat)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small batches, few repeats")
    p.add_argument("--batch", type=int, default=None, help="homographies per batch (default 4096)")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    p.add_argument("--repeats", type=int, default=None)
    a = p.parse_args(argv)
    import cv2

    B = a.batch or (512 if a.quick else 4096)
    B_cv = min(B, 500 if a.quick else 2000)
    reps = a.repeats or (3 if a.quick else 7)
    dt = np.dtype(a.dtype)
    print(f"jax {jax.__version__} on {jax.devices()[0]}, numpy {np.__version__}, cv2 {cv2.__version__}; "
          f"{dt.name}, batch {B} (cv2 loop {B_cv}), median of {reps}; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    est = jax.jit(jax.vmap(hetero_h.normalized_dlt))
    rows = []
    for n in (20, 100):
        x, xp = make_batch(B, n, seed=n)
        xj, xpj = jnp.asarray(x, dt), jnp.asarray(xp, dt)
        t_h = timeit(lambda a, b: est(a, b).block_until_ready(), reps, xj, xpj)
        t_np = timeit(numpy_normalized_dlt, reps, x, xp)
        src = [np.ascontiguousarray(x[i]) for i in range(B_cv)]
        dst = [np.ascontiguousarray(xp[i]) for i in range(B_cv)]
        t_cv = timeit(cv_loop, max(1, reps // 2), src, dst)
        Hh = np.asarray(est(xj, xpj), np.float64)
        Hn = numpy_normalized_dlt(x, xp)
        agree = np.abs(Hh - Hn).max()
        rows.append((n, B / t_h, B_cv / t_cv, B / t_np, agree))

    print()
    print("| n | hetero_h (H/s) | cv2 loop (H/s) | numpy batched (H/s) | hetero_h / cv2 | "
          "hetero_h / numpy | max abs diff hetero_h vs numpy |")
    print("|---|---|---|---|---|---|---|")
    for n, h, c, nu, agree in rows:
        print(f"| {n} | {h:,.0f} | {c:,.0f} | {nu:,.0f} | {h / c:.2f} | {h / nu:.2f} | {agree:.1e} |")
    print("\ncv2.findHomography(method=0) = DLT + 10 Levenberg–Marquardt steps, float32 inside.")
    print(f"load average (1, 5, 15 min) at the end: {os.getloadavg()}")
    return rows


if __name__ == "__main__":
    main()
