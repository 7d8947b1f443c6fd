"""hetero_h benchmark suite: the project and its peers, one run, same inputs, medians, JSON.

    python benchmarks/run.py [--quick] [--only dlt,jacobian,montecarlo,scaleout,robust,optimal,joint,limit,latency] [--dtype float64|float32]
                             [--scale K] [--json PATH] [--no-child]
    hetero-h bench [same options]

Every timing is the median of several repetitions after a warm-up call (compile time is
reported separately: first call minus the median), `block_until_ready` included. The load
average is printed before and after. Results are printed as Markdown tables and written to
JSON (`--json`, default `benchmarks/results.json`).

**Threads.** The main process runs with XLA's default CPU threads, as a user runs it. A child
process pinned to one CPU (started by this script unless `--no-child`) measures the one-core
figures and everything that still calls batched LAPACK (`solver="svd"`, NumPy's batched SVD
is unaffected): batched LAPACK on a multi-thread pool can deadlock on jax 0.10.2 (see
`hetero_h._jaxcompat`), so it is never run in the main process.

**Adding a row.** Register a function with `@bench("name")`; it receives the `Context` and
returns a list of `Row`s (and may read `ctx.inputs(...)` to share inputs). Rows of the same
`group` and `case` are compared in the ratio table against the row named by `baseline`.
Other estimators (joint, optimal) add their rows this way.
"""

import argparse
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

if "--one-core" in sys.argv and hasattr(os, "sched_setaffinity"):  # before JAX starts its pool
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_covariance import data as jacobian_data  # noqa: E402
from bench_dlt import cv_loop, make_batch, numpy_normalized_dlt  # noqa: E402
from bench_montecarlo import estimator as mc_estimator  # noqa: E402
from bench_montecarlo import scene as mc_scene  # noqa: E402

import hetero_h as hh  # noqa: E402

REGISTRY = {}


def bench(name):
    """Register a benchmark: `fn(ctx) -> list[Row]`."""

    def deco(fn):
        REGISTRY[name] = fn
        return fn

    return deco


@dataclasses.dataclass
class Row:
    group: str  # e.g. "normalized_dlt"
    case: str  # e.g. "n=20"
    impl: str  # e.g. "hetero_h moments"
    seconds: float  # median seconds per item
    items: int = 1  # items per timed call
    compile_s: float | None = None
    threads: str = "default"
    note: str = ""

    @property
    def per_second(self):
        return 1.0 / self.seconds


@dataclasses.dataclass
class Context:
    quick: bool
    dtype: np.dtype
    scale: int
    one_core: bool
    reps: int
    _cache: dict = dataclasses.field(default_factory=dict)

    @property
    def threads(self):
        return "1 core" if self.one_core else "default"

    def inputs(self, key, make):
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]


def timed(f, *args, reps=7, min_time=0.05):
    """`(median seconds per call, compile seconds)`: first call (compile + run) excluded;
    each repetition loops until `min_time` has passed so that short calls are resolvable."""
    t0 = time.perf_counter()
    jax.block_until_ready(f(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        k, t = 0, time.perf_counter()
        while True:
            jax.block_until_ready(f(*args))
            k += 1
            if time.perf_counter() - t >= min_time:
                break
        ts.append((time.perf_counter() - t) / k)
    med = statistics.median(ts)
    return med, max(first - med, 0.0)


def _cv2():
    try:
        import cv2

        return cv2
    except ImportError:
        return None


def dlt_sizes(ctx):
    B = 1024 if ctx.quick else 8192
    return [(20, B * ctx.scale), (100, B * ctx.scale), (1000, max(B // 8, 128) * ctx.scale)]


# --------------------------------------------------------------------------- batched normalised DLT


@bench("dlt")
def bench_dlt(ctx):
    rows = []
    moments = jax.jit(jax.vmap(hh.normalized_dlt))
    svd = jax.jit(jax.vmap(lambda a, b: hh.normalized_dlt(a, b, solver="svd")))
    cv2 = _cv2()
    for n, B in dlt_sizes(ctx):
        x, xp = ctx.inputs(("dlt", n, B), lambda n=n, B=B: make_batch(B, n, seed=n))
        xj, xpj = jnp.asarray(x, ctx.dtype), jnp.asarray(xp, ctx.dtype)
        case = f"n={n}"
        t, c = timed(moments, xj, xpj, reps=ctx.reps)
        rows.append(Row("normalized_dlt", case, "hetero_h moments", t / B, B, c, ctx.threads))
        H = np.asarray(moments(xj, xpj), np.float64)
        if ctx.one_core or jax.default_backend() != "cpu":  # batched LAPACK: one thread only
            t, c = timed(svd, xj, xpj, reps=ctx.reps)
            Hs = np.asarray(svd(xj, xpj), np.float64)
            diff = float(np.nanmax(np.abs(H - Hs)))
            rows.append(Row("normalized_dlt", case, "hetero_h svd", t / B, B, c, ctx.threads,
                            f"max |H_moments - H_svd| = {diff:.1e}"))
        if jax.default_backend() == "cpu":
            Bn = min(B, 2048)
            t, _ = timed(numpy_normalized_dlt, x[:Bn], xp[:Bn], reps=max(3, ctx.reps // 2))
            diff = float(np.abs(numpy_normalized_dlt(x[:Bn], xp[:Bn]) - H[:Bn]).max())
            rows.append(Row("normalized_dlt", case, "numpy batched svd", t / Bn, Bn, None, "numpy",
                            f"max |H - H_numpy| = {diff:.1e}"))
        if cv2 is not None and not ctx.one_core:
            Bc = {20: 2000, 100: 1000, 1000: 200}[n] // (4 if ctx.quick else 1)
            src = [np.ascontiguousarray(x[i]) for i in range(Bc)]
            dst = [np.ascontiguousarray(xp[i]) for i in range(Bc)]
            t, _ = timed(cv_loop, src, dst, reps=max(3, ctx.reps // 2))
            rows.append(Row("normalized_dlt", case, "cv2.findHomography(method=0)", t / Bc, Bc, None,
                            "opencv", "per call, float32 inside, + 10 LM steps"))
    return rows


# --------------------------------------------------------------------------- noise Jacobian


@bench("jacobian")
def bench_jacobian(ctx):
    rows = []
    rng = np.random.default_rng(0)
    routes = {
        "analytic eq.16 (moments)": lambda x, xp: hh.normalized_dlt_noise_jacobian(x, xp),
        "analytic exact (moments)": lambda x, xp: hh.normalized_dlt_noise_jacobian(x, xp, exact=True),
        "analytic eq.16 (svd)": lambda x, xp: hh.normalized_dlt_noise_jacobian(x, xp, solver="svd"),
        "jacfwd(normalized_dlt)": lambda x, xp: hh.autodiff_noise_jacobian(hh.normalized_dlt, x, xp),
        "jacfwd(normalized_dlt, svd)": lambda x, xp: hh.autodiff_noise_jacobian(
            lambda a, b: hh.normalized_dlt(a, b, solver="svd"), x, xp),
        # the fixed cost of any jitted call with these inputs and a (9, 4n) output of ≥ 1000
        # flops (XLA's CPU client runs such calls on its worker thread, not inline)
        "dispatch floor (trivial jit)": lambda x, xp: x[:9, :1] * jnp.concatenate([x, xp], 1).reshape(1, -1) + 1.0,
    }
    for n in (20, 100) if ctx.quick else (20, 100, 1000):
        x, xp = ctx.inputs(("jac", n), lambda n=n: jacobian_data(rng, n))
        x, xp = jnp.asarray(x, ctx.dtype), jnp.asarray(xp, ctx.dtype)
        ref = None
        for name, f in routes.items():
            if n == 1000 and "jacfwd" in name:  # O(n²): minutes, and the ratio is known to grow
                continue
            g = jax.jit(f)
            t, c = timed(g, x, xp, reps=ctx.reps)
            Xi = np.asarray(g(x, xp))
            assert Xi.shape == (9, 4 * n)
            ref = Xi if ref is None else ref
            rows.append(Row("noise_jacobian (9, 4n)", f"n={n}", name, t, 1, c, ctx.threads))
    # batched: a user's vmap over instances (one jitted call of B instances; time per instance)
    batched = {k: routes[k] for k in ("analytic eq.16 (moments)", "analytic exact (moments)", "jacfwd(normalized_dlt)")}
    for n, B in ((20, 256), (100, 64)):
        x, xp = ctx.inputs(("jac batch", n, B), lambda n=n, B=B: jacobian_data(rng, n, B))
        x, xp = jnp.asarray(x, ctx.dtype), jnp.asarray(xp, ctx.dtype)
        for name, f in batched.items():
            g = jax.jit(jax.vmap(f))
            t, c = timed(g, x, xp, reps=max(3, ctx.reps // 2))
            rows.append(Row("noise_jacobian vmapped (B, 9, 4n)", f"n={n}", name, t / B, B, c, ctx.threads,
                            f"B = {B} instances per call"))
    return rows


# --------------------------------------------------------------------------- Monte Carlo


@bench("montecarlo")
def bench_montecarlo(ctx):
    from hetero_h import montecarlo as mc

    rows = []
    H, x, xp = mc_scene()
    h = H.reshape(9)
    trials = (16384 if ctx.quick else 65536) * ctx.scale
    noise = mc.iid(1.0)
    xd, xpd = x.astype(ctx.dtype), xp.astype(ctx.dtype)
    for chunk in (2048, 8192) if not ctx.quick else (2048,):
        kw = dict(key=jax.random.key(0), chunk_size=chunk, reference=h, progress=False)
        t0 = time.perf_counter()
        mc.run(mc_estimator, xd, xpd, noise, trials=chunk, **kw)
        comp = time.perf_counter() - t0
        ts = [mc.run(mc_estimator, xd, xpd, noise, trials=trials, **kw).seconds
              for _ in range(max(2, ctx.reps // 2))]
        rows.append(Row("montecarlo n=50", f"chunk={chunk}", "montecarlo.run (noise+estimate+moments)",
                        statistics.median(ts) / trials, trials, comp, ctx.threads))
        keys = jax.random.split(jax.random.key(1), chunk)
        draw = jax.jit(jax.vmap(noise, in_axes=(0, None, None)))
        t, c = timed(draw, keys, jnp.asarray(xd), jnp.asarray(xpd), reps=ctx.reps)
        rows.append(Row("montecarlo n=50", f"chunk={chunk}", "noise generation only", t / chunk, chunk, c,
                        ctx.threads))
        xn, xpn = draw(keys, jnp.asarray(xd), jnp.asarray(xpd))
        bare = jax.jit(jax.vmap(mc_estimator))
        t, c = timed(bare, xn, xpn, reps=ctx.reps)
        rows.append(Row("montecarlo n=50", f"chunk={chunk}", "bare jit(vmap(normalized_dlt))", t / chunk, chunk,
                        c, ctx.threads))
    return rows


# --------------------------------------------------------------------------- scale-out


@bench("scaleout")
def bench_scaleout(ctx):
    """`montecarlo.run` (n = 50 normalised DLT) in four layouts, each in its own worker
    processes, interleaved repetitions (`bench_scaleout.py`)."""
    import bench_scaleout as bs

    trials = (8192 if ctx.quick else 32768) * ctx.scale
    m = bs.measure(trials, max(ctx.reps, 5) if not ctx.quick else 3)
    rows = []
    for name, rate in m["rates"].items():
        base, goal = bs.GOALS.get(name, (None, None))
        note = f"{rate / m['rates'][base]:.2f}× {base} (goal {goal}×)" if base in m["rates"] else ""
        threads = "1 thread/process" if "one-thread" in name else "default"
        rows.append(Row("montecarlo n=50 scale-out", f"trials={trials}", name, 1.0 / rate, trials, None,
                        threads, note))
    return rows


# --------------------------------------------------------------------------- robust front end


@bench("robust")
def bench_robust(ctx):
    """`robust_homography` (MSAC, σ known) on pairs of 100 matches at 30 % and 50 % outliers:
    one `jit(vmap)` over all pairs and a jitted call per pair, against OpenCV's
    `findHomography(USAC_MAGSAC)` and `RANSAC` on the same pairs (`bench_robust.py`)."""
    import bench_robust as br

    count = (100 if ctx.quick else 1000) * ctx.scale
    cv2 = _cv2() if not ctx.one_core else None
    peers = br.load_peers() if not ctx.one_core else {}
    rows = []
    for r in br.measure(count, (0.3, 0.5), min(ctx.reps, 3), cv2, peers):
        case = f"outliers%={round(100 * r['ratio'])}"
        group = f"robust msac ({br.N} matches)"
        hyp = f"hypotheses median {r['hypotheses_median']:.0f}, max {r['hypotheses_max']}"
        rows.append(Row(group, case, "hetero_h msac vmapped", 1.0 / r["ours_batched_pairs_s"], count,
                        r["compile_batched_s"], ctx.threads, f"{count} pairs in one jit(vmap), (H, inliers); {hyp}"))
        rows.append(Row(group, case, "hetero_h msac vmapped, with info", 1.0 / r["ours_batched_info_pairs_s"], count,
                        r["compile_batched_info_s"], ctx.threads,
                        f"{count} pairs in one jit(vmap), return_info=True: also the Fit (Ξ, σ̂, covariance)"))
        rows.append(Row(group, case, "hetero_h msac per pair", 1e-3 * r["ours_pair_ms"], 1, r["compile_single_s"],
                        ctx.threads, "jitted call on one pair, median over 50 pairs"))
        for name in ("USAC_MAGSAC", "RANSAC"):
            if f"{name}_pairs_s" in r:
                rows.append(Row(group, case, f"cv2 {name}", 1.0 / r[f"{name}_pairs_s"], count, None, "opencv",
                                "loop over the same pairs, threshold 5.26 σ, maxIters 20000, confidence 0.999"))
        for name, pps in r["peers"].items():
            rows.append(Row(group, case, f"peer {name}", 1.0 / pps, count, None, "peer",
                            "loop over the same pairs (no batched call), threshold 5.26 σ, 20000 iterations, 0.999"))
    return rows


# --------------------------------------------------------------------------- optimal and joint estimators


@bench("optimal")
def bench_optimal(ctx):
    """Gold Standard and FNS per homography (n = 50), one `jit(vmap)` over a batch, against
    `cv2.findHomography(method=0)` on the same pairs and the batched normalised DLT
    (`bench_optimal.py`). Their Levenberg–Marquardt steps solve with lineax (batched LAPACK
    under `vmap`), so the row runs in the one-core child only (see Threads)."""
    if not ctx.one_core and jax.default_backend() == "cpu":
        return []
    import bench_optimal as bo

    B = (256 if ctx.quick else 2048) * ctx.scale
    r = bo.measure(B, 50, min(ctx.reps, 5), _cv2())
    rows = [Row("optimal n=50", "n=50", f"hetero_h {k}", v["seconds"], v["items"],
                max(v["first_s"] - v["seconds"] * v["items"], 0.0), ctx.threads,
                f"non-OK {v['non_ok']}/{B}, LM steps median {v['steps_median']:.0f}, max {v['steps_max']}")
            for k, v in r.items() if k in ("gold_standard", "fns")]
    rows.append(Row("optimal n=50", "n=50", "hetero_h normalized_dlt", r["normalized_dlt"]["seconds"], B, None,
                    ctx.threads))
    if "cv2" in r:
        rows.append(Row("optimal n=50", "n=50", "cv2 method=0", r["cv2"]["seconds"], r["cv2"]["items"], None,
                        ctx.threads, "Python loop over the same pairs"))
    return rows


@bench("joint")
def bench_joint(ctx):
    """`joint_homographies` "weighted" and "ml" on the SPEC §5 protocol (4 planes × 50 points,
    σ = 1 px), jitted, on `bench_joint.SCENES` scenes (5 with `--quick`), the mean over the
    scenes of each scene's median call (`bench_joint.py` part 1 interleaves the calls; "ml"
    starts from the "weighted" solution, so its time contains it). One-core child only: the
    per-plane whitening (9×9 Cholesky) is batched LAPACK under `vmap`."""
    if not ctx.one_core and jax.default_backend() == "cpu":
        return []
    import bench_joint as bj

    m, rounds = 4, 4 if ctx.quick else 20
    k = 5 if ctx.quick else bj.SCENES
    data = [bj.scene(m, seed=10 * s)[1:] for s in range(k)]
    rows = []
    for method in ("weighted", "ml"):
        f = bj.estimator(method, m)
        ts, firsts = [], []
        for x, xp in data:
            med, first = timed(f, x, xp, reps=max(rounds // 4, 1), min_time=0.02)
            ts.append(med)
            firsts.append(first)
        rows.append(Row("joint m=4 n=50", "m=4", f"hetero_h {method}", statistics.fmean(ts), 1, firsts[0],
                        ctx.threads, f"mean over {k} scenes" + (" (starts from weighted)" if method == "ml" else "")))
    return rows


# --------------------------------------------------------------------------- machine limit


def flops_per_homography(n):
    """Floating-point operations of the moments kernel (counted from the code): per point the
    centroid and scale (≈ 16), normalisation (8), monomials and weights (6) and the 24 moments
    (48); per homography the block Cholesky (≈ 150), start (≈ 200), ~3 steps of two block
    solves, Gram–Schmidt and a 2×2 Rayleigh–Ritz (≈ 450 each), denormalisation (≈ 100)."""
    return 78 * n + 150 + 200 + 3 * 450 + 100


@bench("limit")
def bench_limit(ctx):
    """Peak float64 FLOP/s (a large matmul, all cores) and memory bandwidth (a large sum),
    then the normalised DLT's bound `max(flops/peak, bytes/bandwidth)` per homography."""
    rows = []
    k = 2048 if not ctx.quick else 1024
    a = jnp.ones((k, k), ctx.dtype)
    mm = jax.jit(lambda a: a @ a)
    t, _ = timed(mm, a, reps=ctx.reps)
    peak = 2 * k**3 / t
    v = jnp.ones((64 * 2**20 // ctx.dtype.itemsize,), ctx.dtype)  # 64 MiB
    sm = jax.jit(jnp.sum)
    t, _ = timed(sm, v, reps=ctx.reps)
    bw = v.nbytes / t
    rows.append(Row("machine", "peak", f"matmul {k}² ({peak / 1e9:.1f} GFLOP/s)", 1 / peak, 1, None, ctx.threads))
    rows.append(Row("machine", "bandwidth", f"sum of 64 MiB ({bw / 1e9:.1f} GB/s)", 1 / bw, 1, None, ctx.threads))
    for n, _ in dlt_sizes(ctx):
        f = flops_per_homography(n)
        b = 4 * n * ctx.dtype.itemsize + 9 * ctx.dtype.itemsize
        bound = max(f / peak, b / bw)
        rows.append(Row("normalized_dlt", f"n={n}", "machine bound", bound, 1, None, ctx.threads,
                        f"{f} flop, {b} B per homography; {'compute' if f / peak > b / bw else 'memory'} bound"))
    return rows


@bench("latency")
def bench_latency(ctx):
    """`benchmarks/latency.py` (fresh processes, cold and warm compilation cache): import + first
    `hh.fit`, the CLI, and warm eager calls against OpenCV."""
    import latency

    res = latency.measure(ctx.quick, log=lambda m: print(m, file=sys.stderr, flush=True))
    rows = []
    for mode, r in res["first_fit"].items():
        rows.append(Row("latency", "import + first fit n=50", f"{mode}", r["total_s"], 1, None, ctx.threads))
    for k in (k for k in res if k.startswith("estimate")):
        for mode in ("cold", "warm"):
            rows.append(Row("latency", f"hetero-h estimate --detect robust, {k[9:]}", mode, res[k][mode], 1, None, ctx.threads))
    w = res["warm_eager"]
    rows.append(Row("latency eager n=100", "fit", "hetero_h eager fit", w["fit_s"], 1, None, ctx.threads))
    rows.append(Row("latency eager 100 matches", "robust", "hetero_h eager robust_homography", w["robust_s"], 1, None, ctx.threads))
    if "cv2_dlt_s" in w:
        rows.append(Row("latency eager n=100", "fit", "cv2.findHomography(method=0)", w["cv2_dlt_s"], 1, None, ctx.threads))
        rows.append(Row("latency eager 100 matches", "robust", "cv2 USAC_MAGSAC", w["cv2_magsac_s"], 1, None, ctx.threads))
    print(latency.table(res))
    return rows


# --------------------------------------------------------------------------- driver


RATIOS = {  # group: (baseline impl, [impls compared with it]) -> "baseline time / impl time"
    "normalized_dlt": ("hetero_h moments", ["cv2.findHomography(method=0)", "numpy batched svd", "hetero_h svd",
                                            "machine bound"]),
    "noise_jacobian (9, 4n)": ("analytic eq.16 (moments)", ["jacfwd(normalized_dlt)", "jacfwd(normalized_dlt, svd)",
                                                            "analytic exact (moments)", "analytic eq.16 (svd)",
                                                            "dispatch floor (trivial jit)"]),
    "noise_jacobian vmapped (B, 9, 4n)": ("analytic eq.16 (moments)", ["jacfwd(normalized_dlt)", "analytic exact (moments)"]),
    "robust msac (100 matches)": ("hetero_h msac vmapped", ["cv2 USAC_MAGSAC", "cv2 RANSAC", "hetero_h msac per pair",
                                                             "peer pymagsac", "peer poselib", "peer pycolmap"]),
    "optimal n=50": ("hetero_h gold_standard", ["cv2 method=0", "hetero_h fns", "hetero_h normalized_dlt"]),
    "joint m=4 n=50": ("hetero_h ml", ["hetero_h weighted"]),  # issue 9's goal: ≤ 0.1
    "latency eager n=100": ("hetero_h eager fit", ["cv2.findHomography(method=0)"]),  # goal: fit ≤ 3× cv2
    "latency eager 100 matches": ("hetero_h eager robust_homography", ["cv2 USAC_MAGSAC"]),  # goal: ≤ 2×
}


def table(rows):
    out = ["| group | case | impl | threads | time per item | items/s | compile (s) | note |",
           "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        comp = "" if r.compile_s is None else f"{r.compile_s:.2f}"
        out.append(f"| {r.group} | {r.case} | {r.impl} | {r.threads} | {r.seconds * 1e6:.3g} µs | "
                   f"{r.per_second:,.0f} | {comp} | {r.note} |")
    return "\n".join(out)


def ratio_table(rows):
    out = ["| group | case | threads of hetero_h | other | other time / hetero_h time |", "|---|---|---|---|---|"]
    for group, (base, others) in RATIOS.items():
        for case in sorted({r.case for r in rows if r.group == group}, key=lambda c: int(c.split("=")[1])):
            for th in ("default", "1 core"):
                b = [r for r in rows if (r.group, r.case, r.impl, r.threads) == (group, case, base, th)]
                if not b:
                    continue
                for o in others:
                    for r in rows:
                        if (r.group, r.case, r.impl) == (group, case, o) and (
                                r.threads in (th, "opencv", "numpy", "peer") or r.impl == "machine bound"):
                            out.append(f"| {group} | {case} | {th} | {o} ({r.threads}) | {r.seconds / b[0].seconds:.3g} |")
    return "\n".join(out)


def load():
    return tuple(round(v, 2) for v in os.getloadavg())


def main(argv=None):
    # `hetero-h bench` runs this script with HETERO_H_PROG set, so the usage names the command
    p = argparse.ArgumentParser(prog=os.environ.get("HETERO_H_PROG", "run.py"), description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small batches, few repetitions")
    p.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(REGISTRY)}")
    p.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    p.add_argument("--scale", type=int, default=1, help="multiply batch sizes and trials (GPU: 8)")
    p.add_argument("--reps", type=int, default=None)
    p.add_argument("--json", type=Path, default=HERE / "results.json")
    p.add_argument("--one-core", action="store_true", help="(child) pinned to one CPU")
    p.add_argument("--no-child", action="store_true", help="skip the one-core child process")
    a = p.parse_args(argv)
    names = a.only.split(",") if a.only else list(REGISTRY)
    unknown = set(names) - set(REGISTRY)
    if unknown:
        p.error(f"unknown benchmark(s) {sorted(unknown)}; known: {list(REGISTRY)}")
    ctx = Context(a.quick, np.dtype(a.dtype), a.scale, a.one_core, a.reps or (3 if a.quick else 7))
    cv2 = _cv2()
    head = {
        "jax": jax.__version__, "devices": [str(d) for d in jax.devices()], "numpy": np.__version__,
        "cv2": getattr(cv2, "__version__", None), "dtype": a.dtype, "threads": ctx.threads,
        "cpus": os.cpu_count(), "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_before": load(), "quick": a.quick, "scale": a.scale,
    }
    print(f"# hetero_h benchmarks ({ctx.threads}): jax {head['jax']} on {head['devices']}, numpy {head['numpy']}, "
          f"cv2 {head['cv2']}; {a.dtype}; load average {head['load_before']} on {head['cpus']} CPUs", flush=True)
    child = None
    child_names = [n for n in names if n not in ("montecarlo", "scaleout", "robust", "latency")]  # measured in their own ways
    use_child = (not a.one_core and not a.no_child and bool(child_names) and jax.default_backend() == "cpu"
                 and hasattr(os, "sched_setaffinity"))
    if use_child:
        cj = a.json.with_name(a.json.stem + ".one_core.json")
        cmd = [sys.executable, str(Path(__file__).resolve()), "--one-core", "--json", str(cj),
               "--dtype", a.dtype, "--scale", str(a.scale), "--only", ",".join(child_names)]
        cmd += ["--quick"] if a.quick else []
        cmd += ["--reps", str(a.reps)] if a.reps else []
    rows = []
    for name in names:
        t = time.perf_counter()
        rows += REGISTRY[name](ctx)
        print(f"  {name}: {time.perf_counter() - t:.1f} s, load {load()}", flush=True)
    if use_child:
        print("  one-core child ...", flush=True)  # after the main run: the two never overlap
        child = subprocess.run(cmd, capture_output=True, text=True)
        if child.returncode == 0:
            rows += [Row(**r) for r in json.loads(cj.read_text())["rows"]]
        else:
            print(child.stdout[-2000:], child.stderr[-4000:], file=sys.stderr)
    head["load_after"] = load()
    a.json.write_text(json.dumps({"header": head, "rows": [dataclasses.asdict(r) for r in rows]}, indent=1))
    if a.one_core:
        return rows
    print()
    print(table(rows))
    print()
    print(ratio_table(rows))
    print(f"\nload average before {head['load_before']}, after {head['load_after']}; JSON: {a.json}")
    return rows


if __name__ == "__main__":
    main()
