"""Latency: what a person waits for, in fresh processes, with a cold and a warm compilation cache.

    python benchmarks/latency.py [--quick] [--json PATH]
    hetero-h bench --only latency

Rows (each measured in its own fresh Python process, so imports and compiles are included):

- `first fit`: `import hetero_h` + the first `hh.fit` at n = 50 — without the persistent cache
  (a library user's default), with an empty cache folder (cold), and again with it (warm);
- `12 point counts`: `hh.fit` and `hh.robust_homography` on 12 point counts from 20 to 500
  (eager calls): compiles of each public program (counted with `jax_log_compiles`) and the
  time of the first call at each new bucket;
- `estimate --detect robust`: the `hetero-h estimate` command on a 50- and a 500-match CSV
  (30 % outliers), wall time, cold and warm cache;
- `warm eager`: `hh.fit` against `cv2.findHomography(method=0)` at n = 100 per call, and
  `hh.robust_homography` against `cv2.findHomography(method=cv2.USAC_MAGSAC)` per pair
  (100 matches, 30 % outliers), in the same process, all programs compiled; then again past
  `hetero_h._eager.JIT_CUT_AFTER` calls at that n, where the outputs are cut on the device.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
COUNTS = (20, 27, 35, 48, 64, 90, 120, 170, 230, 310, 400, 500)

_PAIR = r'''
import numpy as np
def pair(n, outliers=0.3, seed=0):
    rng = np.random.default_rng(seed + n)
    x = rng.uniform(0, 640, (n, 2))
    H = np.array([[1.0, 0.1, 5.0], [0.05, 1.1, -3.0], [1e-4, 2e-4, 1.0]])
    y = np.c_[x, np.ones(n)] @ H.T
    xp = y[:, :2] / y[:, 2:] + rng.normal(0, 1.0, (n, 2))
    k = int(outliers * n)
    xp[:k] = rng.uniform(0, 640, (k, 2))
    return x, xp
'''

_FIRST_FIT = _PAIR + r'''
import time, json, sys
t0 = time.perf_counter()
import jax
jax.config.update("jax_enable_x64", True)
import hetero_h as hh
hh.enable_compilation_cache()
t1 = time.perf_counter()
x, xp = pair(50, outliers=0.0)
f = hh.fit(x, xp); jax.block_until_ready(f.cov)
t2 = time.perf_counter()
print(json.dumps(dict(import_s=t1 - t0, first_fit_s=t2 - t1, total_s=t2 - t0)))
'''

_SEQUENCE = _PAIR + r'''
import time, json, sys, logging, collections
import jax
jax.config.update("jax_enable_x64", True)
import hetero_h as hh
hh.enable_compilation_cache()
counts = collections.Counter()
class H(logging.Handler):
    def emit(self, r):
        m = r.getMessage()
        if m.startswith("Compiling "):
            counts[m.split()[1]] += 1
logging.getLogger("jax").addHandler(H())
jax.config.update("jax_log_compiles", True)
rows = []
for n in %(counts)r:
    x, xp = pair(n)
    k = int(0.3 * n)  # the outliers come first: fit the inliers
    t0 = time.perf_counter(); f = hh.fit(x[k:], xp[k:]); jax.block_until_ready(f.cov)
    t1 = time.perf_counter(); H, inl = hh.robust_homography(x, xp, key=jax.random.key(0)); jax.block_until_ready(H)
    t2 = time.perf_counter()
    rows.append(dict(n=n, fit_s=t1 - t0, robust_s=t2 - t1))
print(json.dumps(dict(rows=rows, compiles=dict(counts))))
'''

_WARM = _PAIR + r'''
import time, json, statistics
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
import hetero_h as hh
hh.enable_compilation_cache()
def med(f, reps):
    f(); ts = []
    for _ in range(reps):
        t0 = time.perf_counter(); f(); ts.append(time.perf_counter() - t0)
    return statistics.median(ts)
x, xp = pair(100, outliers=0.0)
xo, xpo = pair(100, outliers=0.3)
fit_call = lambda: jax.block_until_ready(hh.fit(x, xp).cov)
robust_call = lambda: jax.block_until_ready(hh.robust_homography(xo, xpo, key=jax.random.key(0))[0])
out = dict(fit_s=med(fit_call, %(reps)d), robust_s=med(robust_call, %(reps)d))
# steady state: past hetero_h._eager.JIT_CUT_AFTER calls at this n the outputs are cut on the device
from hetero_h import _eager
for _ in range(_eager.JIT_CUT_AFTER):
    fit_call(); robust_call()
out.update(fit_steady_s=med(fit_call, %(reps)d), robust_steady_s=med(robust_call, %(reps)d))
try:
    import cv2
    out["cv2_dlt_s"] = med(lambda: cv2.findHomography(x, xp, 0), %(reps)d)
    out["cv2_magsac_s"] = med(lambda: cv2.findHomography(xo, xpo, cv2.USAC_MAGSAC, 3.0), %(reps)d)
except ImportError:
    pass
print(json.dumps(out))
'''


def _child(code: str, cache, timeout=1800) -> dict:
    env = dict(os.environ, HETERO_H_CACHE=str(cache) if cache else "off", PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise RuntimeError(f"child failed ({out.returncode}):\n{out.stderr[-3000:]}")
    res = json.loads(out.stdout.strip().splitlines()[-1])
    res["wall_s"] = wall
    return res


def _cli(csv: Path, cache) -> float:
    env = dict(os.environ, HETERO_H_CACHE=str(cache) if cache else "off", PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "hetero_h", "estimate", str(csv), "--detect", "robust"],
                         env=env, capture_output=True, text=True, timeout=1800)
    if out.returncode != 0:
        raise RuntimeError(f"hetero-h estimate failed:\n{out.stderr[-3000:]}")
    return time.perf_counter() - t0


def _write_csv(path: Path, n: int) -> None:
    ns = {}
    exec(_PAIR, ns)
    x, xp = ns["pair"](n)
    with open(path, "w") as f:
        f.write("x,y,xp,yp\n")
        for a, b in zip(x, xp, strict=True):
            f.write(f"{a[0]:.4f},{a[1]:.4f},{b[0]:.4f},{b[1]:.4f}\n")


def measure(quick: bool = False, log=print) -> dict:
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = tmp / "cache"
        res["first_fit"] = {"no cache": _child(_FIRST_FIT, None)}
        log(f"first fit, no cache: {res['first_fit']['no cache']}")
        res["first_fit"]["cold"] = _child(_FIRST_FIT, cache)
        res["first_fit"]["warm"] = _child(_FIRST_FIT, cache)
        log(f"first fit, cold/warm cache: {res['first_fit']['cold']} / {res['first_fit']['warm']}")
        counts = COUNTS[::3] if quick else COUNTS
        seq = _SEQUENCE % dict(counts=counts)
        seq_cache = tmp / "seq-cache"
        res["sequence"] = {"cold": _child(seq, seq_cache), "warm": _child(seq, seq_cache)}
        log(f"12 point counts: {res['sequence']}")
        for n in (50,) if quick else (50, 500):
            csv = tmp / f"m{n}.csv"
            _write_csv(csv, n)
            cli_cache = tmp / f"cli-cache-{n}"
            res[f"estimate n={n}"] = {"cold": _cli(csv, cli_cache), "warm": _cli(csv, cli_cache)}
            log(f"estimate --detect robust, n={n}: {res[f'estimate n={n}']}")
        res["warm_eager"] = _child(_WARM % dict(reps=5 if quick else 30), tmp / "warm-cache")
        log(f"warm eager: {res['warm_eager']}")
    return res


def table(res: dict) -> str:
    ff = res["first_fit"]
    lines = ["| measurement | no cache | cold cache | warm cache | goal |", "|---|---|---|---|---|",
             f"| import + first `hh.fit` (n = 50), s | {ff['no cache']['total_s']:.2f} | {ff['cold']['total_s']:.2f} | "
             f"{ff['warm']['total_s']:.2f} | ≤ 3 cold, ≤ 1.5 warm |"]
    for k in sorted(k for k in res if k.startswith("estimate")):
        lines.append(f"| `hetero-h estimate --detect robust`, {k[9:]}, wall s | — | {res[k]['cold']:.1f} | "
                     f"{res[k]['warm']:.1f} | ≤ 10 cold, ≤ 3 warm (n = 50) |")
    for mode in ("cold", "warm"):
        s = res["sequence"][mode]
        comp = s["compiles"]
        new_fit = [r["fit_s"] for r in s["rows"]]
        new_rob = [r["robust_s"] for r in s["rows"]]
        lines.append(f"| {len(s['rows'])} point counts ({mode} cache): compiles of fit / robust_homography; "
                     f"slowest first call fit / robust, s | — | "
                     f"{comp.get('jit(fit)', 0)} / {comp.get('jit(_robust_entry)', 0)}; {max(new_fit):.2f} / {max(new_rob):.2f} | | "
                     "≤ 4 compiles each; ≤ 2 s / ≤ 5 s per new bucket |")
    w = res["warm_eager"]
    if "cv2_dlt_s" in w:
        for tag, suffix in (("", "_s"), (" (after 512 calls: the device cut)", "_steady_s")):
            f, r = w["fit" + suffix], w["robust" + suffix]
            lines.append(f"| warm eager `hh.fit` / `cv2.findHomography(method=0)`, n = 100{tag} | "
                         f"{f * 1e3:.3f} / {w['cv2_dlt_s'] * 1e3:.3f} ms = {f / w['cv2_dlt_s']:.1f}× | | | ≤ 3× |")
            lines.append(f"| warm eager `robust_homography` / `USAC_MAGSAC`, 100 matches{tag} | "
                         f"{r * 1e3:.3f} / {w['cv2_magsac_s'] * 1e3:.3f} ms = {r / w['cv2_magsac_s']:.1f}× | | | ≤ 2× |")
    else:
        lines.append(f"| warm eager `hh.fit` (n = 100) / `robust_homography` | {w['fit_s'] * 1e3:.3f} / "
                     f"{w['robust_s'] * 1e3:.3f} ms (OpenCV absent) | | | |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="latency.py", description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 point counts, one CSV, fewer repetitions")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    res = measure(args.quick, log=lambda m: print(m, file=sys.stderr, flush=True))
    res["load_before"] = load
    res["load_after"] = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(table(res))
    print(f"\nload average {res['load_before']:.2f} before, {res['load_after']:.2f} after")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
