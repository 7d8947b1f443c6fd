"""Soak test for the jax 0.10.2 CPU deadlock: fresh processes on XLA's DEFAULT thread pool (no
`start_cpu_backend_single_threaded`), each running a `jit(vmap(...))` of every public
single-plane estimator and of the joint fits with per-point covariances, under a watchdog.

    python benchmarks/soak.py [--runs 200] [--batch 250] [--timeout 300] [--repeats 1] [--only NAMES]

A run that does not finish within `--timeout` seconds is counted as a hang (its process is
killed). The compilation cache is on (one folder for all runs), so after the first run each
process spends its time executing, which is where the deadlock happens. Prints runs, hangs and
failures per estimator and in all.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ESTIMATORS = ("normalized_dlt", "dlt", "fit", "gold_standard", "sampson_fit", "fns",
              "hyper_renormalization", "hyper_least_squares", "joint_weighted", "joint_ml")

_CHILD = r'''
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import hetero_h as hh
hh.enable_compilation_cache()
B, n, names, seed, repeats = %(batch)d, 30, %(names)r, %(seed)d, %(repeats)d
rng = np.random.default_rng(seed)
x = rng.uniform(0, 640, (B, n, 2))
H = np.array([[1.0, 0.1, 5.0], [0.05, 1.1, -3.0], [1e-4, 2e-4, 1.0]])
y = np.einsum("ij,bnj->bni", H, np.concatenate([x, np.ones((B, n, 1))], -1))
xp = y[..., :2] / y[..., 2:] + rng.normal(0, 1.0, (B, n, 2))
s = rng.uniform(0.5, 2.0, (B, n, 1, 1))
P = s * np.eye(4)
fns = dict(
    normalized_dlt=lambda a, b, p: hh.normalized_dlt(a, b),
    dlt=lambda a, b, p: hh.dlt(a, b),
    fit=lambda a, b, p: hh.fit(a, b, point_cov=p).cov,
    gold_standard=lambda a, b, p: hh.gold_standard(a, b, point_cov=p),
    sampson_fit=lambda a, b, p: hh.sampson_fit(a, b, point_cov=p),
    fns=lambda a, b, p: hh.fns(a, b, point_cov=p),
    hyper_renormalization=lambda a, b, p: hh.hyper_renormalization(a, b, point_cov=p),
    hyper_least_squares=lambda a, b, p: hh.hyper_least_squares(a, b, point_cov=p),
)
cfg = hh.synthetic.SceneConfig(n_planes=3, points_per_plane=20)
sc = jax.vmap(lambda k: hh.synthetic.random_scene(k, cfg))(jax.random.split(jax.random.key(seed), B))
X, XP = np.asarray(sc.x), np.asarray(sc.xp) + rng.normal(0, 1.0, sc.xp.shape)
Pj = rng.uniform(0.5, 2.0, X.shape[:3] + (1, 1)) * np.eye(4)
joint = lambda m: lambda a, b, p: hh.joint_homographies((a, b, np.ones(a.shape[:2], bool)), method=m, point_cov=p, throw=False)
fns.update(joint_weighted=joint("weighted"), joint_ml=joint("ml"))
out = {}
for name in names:
    f = jax.jit(jax.vmap(fns[name]))
    for i in range(repeats):  # the same program on fresh data: each execution can deadlock
        args = (X, XP, Pj) if name.startswith("joint") else (x, xp, P)
        args = tuple(a + 1e-3 * i for a in args[:2]) + args[2:]
        r = jax.block_until_ready(f(*args))
    leaves = jax.tree_util.tree_leaves(r)
    out[name] = bool(all(np.isfinite(np.asarray(l)).any() for l in leaves if np.asarray(l).dtype.kind == "f"))
print(json.dumps(out))
'''


def run_once(names, batch, seed, timeout, cache, repeats=1):
    code = _CHILD % dict(batch=batch, names=tuple(names), seed=seed, repeats=repeats)
    env = dict(os.environ, HETERO_H_CACHE=str(cache), PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    try:
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return "hang", time.perf_counter() - t0, ""
    if out.returncode != 0:
        return "error", time.perf_counter() - t0, out.stderr[-2000:]
    return "ok", time.perf_counter() - t0, out.stdout.strip().splitlines()[-1]


def main(argv=None):
    ap = argparse.ArgumentParser(prog="soak.py", description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--batch", type=int, default=250)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--repeats", type=int, default=1, help="executions of each program per process")
    ap.add_argument("--only", default=",".join(ESTIMATORS))
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n]
    unknown = set(names) - set(ESTIMATORS)
    if unknown:
        ap.error(f"unknown estimators {sorted(unknown)}; choose from {ESTIMATORS}")
    counts = {"ok": 0, "hang": 0, "error": 0}
    times, errors = [], []
    with tempfile.TemporaryDirectory() as cache:
        for i in range(args.runs):
            status, dt, detail = run_once(names, args.batch, i, args.timeout, cache, args.repeats)
            counts[status] += 1
            times.append(dt)
            if status == "error":
                errors.append(detail)
            print(f"run {i + 1}/{args.runs}: {status} in {dt:.1f} s  (so far {counts})", file=sys.stderr, flush=True)
    res = dict(estimators=names, batch=args.batch, timeout_s=args.timeout, repeats=args.repeats,
               executions_per_estimator=counts["ok"] * args.repeats, counts=counts,
               median_s=sorted(times)[len(times) // 2] if times else None, first_errors=errors[:3])
    print(json.dumps(res, indent=1))
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
