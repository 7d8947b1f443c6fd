"""Command line: `hetero-h` (or `python -m hetero_h`).

    hetero-h list                                   experiments and their one-line description
    hetero-h demo                                   simulate a scene, estimate, print the errors
    hetero-h experiment NAME [--quick] [--out DIR]  one experiment -> DIR/NAME/, DIR/NAME/report.md
    hetero-h reproduce [--quick] [--out DIR] [--only NAME ...] [--jobs N|auto]
                                                    every experiment -> DIR/report.md
    hetero-h bench [--quick] [...]                  benchmarks/run.py (the benchmark suite)
    hetero-h estimate MATCHES [--plane-column COL] [--method M] [--sigma S] [--out DIR]
                      [--images A B]                your matches -> H, covariance, σ̂, outliers
    hetero-h show RESULT_DIR [--images A B] [--out FILE.png]   a result of estimate, drawn
    hetero-h show MATCHES [--images A B] [--out FILE.png]      your matches by plane label
    hetero-h show adelaidermf NAME [--out FILE.png] one AdelaideRMF sequence with its planes

Scale-out (`experiment` and `reproduce`; README "Running on many cores, GPUs and hosts"):

    --devices N|all        split every Monte Carlo over N devices per process (CPU: N devices on
                           XLA's default threads, LAPACK-free estimators only; or N GPUs)
    --processes N          N one-thread processes on this machine under jax.distributed
                           (127.0.0.1, gloo), one CPU each: every estimator, every core
    --coordinator HOST:PORT --num-processes N --process-id I
                           the same command on every host (process 0's host is the coordinator)
    --distributed          jax.distributed with JAX's cluster detection (SLURM, Open MPI, ...)

Experiments are `experiments/*/run.py` in the repository (or `$HETERO_H_EXPERIMENTS`), see
`hetero_h.experiment`. This entry point switches on float64 (`jax_enable_x64`); the library
itself never does.
"""

import argparse
import os
import sys
import time
from pathlib import Path

from . import experiment as ex

DEFAULT_OUT = Path("results")


def _enable_x64(args=None):
    """Entry-point set-up: float64, and the one-thread CPU pool against the jax 0.10.2 deadlock,
    or the layout of the scale-out options (`hetero_h.scaleout.start`). **Returns:** the Monte
    Carlo devices (None: one device)."""
    import jax

    from . import scaleout
    from .compile_cache import enable_compilation_cache

    jax.config.update("jax_enable_x64", True)
    enable_compilation_cache()  # HETERO_H_CACHE moves it or turns it off
    return scaleout.start(getattr(args, "devices", None),
                          coordinator_address=getattr(args, "coordinator", None),
                          num_processes=getattr(args, "num_processes", None),
                          process_id=getattr(args, "process_id", None),
                          distributed=getattr(args, "distributed", False))


def _add_scaleout(p) -> None:
    from .scaleout import devices_arg

    def devices(text):
        try:
            return devices_arg(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None

    g = p.add_argument_group("scale-out", "README: Running on many cores, GPUs and hosts")
    g.add_argument("--devices", type=devices, metavar="N|all",
                   help="split every Monte Carlo over N devices per process, or all (CPU: "
                   "LAPACK-free estimators only)")
    g.add_argument("--processes", type=int, metavar="N",
                   help="launch N one-thread processes on this machine (jax.distributed)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="jax.distributed coordinator "
                   "(process 0's host and a free port); with --num-processes and --process-id")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes over all hosts")
    g.add_argument("--process-id", type=int, metavar="I", help="this process's id, 0 … N-1")
    g.add_argument("--distributed", action="store_true",
                   help="jax.distributed with JAX's cluster detection (SLURM, Open MPI, ...)")


def _jobs_arg(text: str):
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--jobs must be a positive integer or 'auto', got {text!r}")
    return n


def _fmt(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _print_report_rows(report: ex.ExperimentReport) -> None:
    for row in report.rows:
        holds = {None: "-", True: "holds", False: "DOES NOT HOLD"}[row.holds]
        print(f"    [{holds}] {row.claim}: {row.measured}")


def _run_one(name: str, out: Path, quick: bool) -> ex.ExperimentReport:
    """One experiment in a worker process of `reproduce --jobs N` (float64, the one-thread CPU
    pool, no progress bars: the parent prints one line per finished experiment)."""
    _enable_x64()
    return ex.run_experiment(name, out, quick=quick, catch=True)


def _done_line(i: int, total: int, rep: ex.ExperimentReport) -> None:
    status = "FAILED" if rep.error else "done"
    print(f"[{i}/{total}] {rep.name}: {status} in {_fmt(rep.seconds or 0.0)}", flush=True)
    if rep.error:
        print(rep.error, file=sys.stderr)
    _print_report_rows(rep)


def _run_many(names, out: Path, quick: bool, *, title: str, report_dir: Path, jobs: int = 1) -> int:
    """Run `names` (in this process, or in `jobs` spawned worker processes, one CPU each: the
    experiments are independent and seeded, so the numbers do not depend on `jobs`) and write
    the report (in the order of `names`)."""
    reports = {}
    t0 = time.perf_counter()
    total = len(names)
    if jobs > 1 and total > 1:
        import multiprocessing
        import os
        from concurrent.futures import ProcessPoolExecutor, as_completed

        print(f"{total} experiments{' (quick)' if quick else ''} in {min(jobs, total)} worker "
              "processes ...", flush=True)
        # the workers inherit the environment at spawn: no progress bars from them (tqdm reads
        # TQDM_DISABLE when it is imported)
        saved = os.environ.get("TQDM_DISABLE")
        os.environ["TQDM_DISABLE"] = "1"
        try:
            with ProcessPoolExecutor(min(jobs, total), mp_context=multiprocessing.get_context("spawn")) as pool:
                futures = [pool.submit(_run_one, name, out, quick) for name in names]
                for i, fut in enumerate(as_completed(futures), 1):
                    rep = fut.result()
                    reports[names[futures.index(fut)]] = rep
                    _done_line(i, total, rep)
        finally:
            if saved is None:
                os.environ.pop("TQDM_DISABLE", None)
            else:
                os.environ["TQDM_DISABLE"] = saved
    else:
        for i, name in enumerate(names, 1):
            print(f"[{i}/{total}] {name}{' (quick)' if quick else ''} ...", flush=True)
            reports[name] = rep = ex.run_experiment(name, out, quick=quick, catch=True)
            _done_line(i, total, rep)
    reports = [reports[n] for n in names]
    path = ex.write_report(reports, report_dir, title=title, quick=quick, wall=time.perf_counter() - t0,
                           jobs=min(jobs, total))
    n_err = sum(r.error is not None for r in reports)
    print(f"report: {path} ({len(reports)} experiments, {n_err} failed, "
          f"{_fmt(time.perf_counter() - t0)})")
    return 1 if n_err else 0


def cmd_list(args) -> int:
    exps = ex.list_experiments()
    if not exps:
        print(f"no experiments found in {ex.experiments_dir()}")
        return 0
    width = max(len(e.name) for e in exps)
    for e in exps:
        print(f"{e.name:<{width}}  {e.description}")
    return 0


def cmd_experiment(args) -> int:
    try:
        info = ex._find(args.name)
    except KeyError as err:
        print(err.args[0], file=sys.stderr)
        return 2
    return _run_many([info.name], args.out, args.quick, title=f"hetero_h: experiment {info.name}",
                     report_dir=args.out / info.name)


def cmd_reproduce(args) -> int:
    exps = ex.list_experiments()
    names = [e.name for e in exps]
    if args.only:
        unknown = [n for n in args.only if n not in names]
        if unknown:
            print(f"unknown experiment(s): {', '.join(unknown)} (known: {', '.join(names) or 'none'})",
                  file=sys.stderr)
            return 2
        names = [n for n in names if n in args.only]
    if not names:
        print(f"no experiments found in {ex.experiments_dir()}", file=sys.stderr)
        return 2
    return _run_many(names, args.out, args.quick, title="hetero_h: reproduction report",
                     report_dir=args.out, jobs=_jobs(args))


def _jobs(args) -> int:
    """`--jobs`: an integer, or `auto` = the CPUs this process may use (at most 4: each worker
    holds its own JAX, about 1 GB), and 1 under any scale-out option (the experiments then
    share the devices or processes)."""
    import os

    scaled = any(getattr(args, k, None) for k in ("devices", "coordinator", "num_processes", "distributed"))
    if args.jobs != "auto":
        if scaled and args.jobs > 1:
            raise SystemExit("hetero-h reproduce: --jobs > 1 cannot be combined with the scale-out options")
        return args.jobs
    if scaled:
        return 1
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cpus, 4))


def cmd_demo(args) -> int:
    try:
        module = ex.load_experiment("demo")
    except KeyError as err:
        print(f"{err.args[0]}; the demo lives in experiments/demo/run.py of the repository "
              f"(set ${ex.ENV_VAR} to its experiments folder)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    module.demo(seed=args.seed, sigma=args.sigma, trials=args.trials)
    print(f"\ndone in {_fmt(time.perf_counter() - t0)}")
    return 0


def cmd_bench(bench_args) -> int:
    """Run `benchmarks/run.py` of the checkout in a fresh process (it needs XLA's default
    threads, which this process has already fixed)."""
    import subprocess

    script = Path(__file__).resolve().parents[1] / "benchmarks" / "run.py"
    if not script.exists():
        print(f"{script} not found: the suite lives in the repository's benchmarks/ folder", file=sys.stderr)
        return 2
    env = dict(os.environ, HETERO_H_PROG="hetero-h bench")
    return subprocess.call([sys.executable, str(script), *bench_args], env=env)


def cmd_estimate(args) -> int:
    """`hetero-h estimate`: see `hetero_h.estimate.run_file`; errors in the input are printed
    (exit status 2) and leave no output behind."""
    from . import estimate as est

    try:
        result, paths = est.run_file(args.matches, plane_column=args.plane_column, method=args.method,
                                     sigma=args.sigma, out_dir=args.out, detect=args.detect,
                                     seed=args.seed, images=args.images)
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        print(f"hetero-h estimate: {err}", file=sys.stderr)
        return 2
    print(est.summary(result))
    for p in paths:
        print(f"wrote {p}")
    return 0 if result["status"] == "OK" else 1


def cmd_show(args) -> int:
    """`hetero-h show adelaidermf NAME`, `show RESULT_DIR` or `show MATCHES [--images A B]`."""
    from . import estimate as est
    from ._experiment_plot import pyplot

    try:
        if args.target == "adelaidermf" and not Path(args.target).exists():
            if args.name is None:
                raise ValueError("show adelaidermf needs a sequence name, e.g. "
                                 "`hetero-h show adelaidermf bonhall --out bonhall.png`")
            fig, default = _show_adelaidermf(args.name), Path(f"{args.name}.png")
        elif args.name is not None:
            raise ValueError(f"unexpected argument {args.name!r}: a sequence name goes with "
                             "`show adelaidermf NAME`")
        elif Path(args.target).is_dir():
            result, x, xp = est.read_result(args.target)
            saved = (result.get("config") or {}).get("images")
            images = est.read_images(args.images) if args.images else None
            if images is None and saved:
                try:
                    images = est.read_images(saved)
                except (FileNotFoundError, ValueError) as err:  # moved since: draw on the frame
                    print(f"hetero-h show: {err}; drawing on the image frame (give --images A B)",
                          file=sys.stderr)
            from .plot import result_figure

            fig = result_figure(result, x, xp, images=images, image_size=result.get("image_size"))
            default = Path(args.target) / "matches.png"
        else:
            fig = _show_matches(Path(args.target), args.plane_column, args.images)
            default = Path(args.target).with_suffix(".png")
    except (ValueError, FileNotFoundError, TypeError) as err:
        print(f"hetero-h show: {err}", file=sys.stderr)
        return 2
    out = args.out or default
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)  # both figures lay themselves out (a legend below the panels)
    pyplot().close(fig)
    print(f"wrote {out}")
    return 0


def _show_adelaidermf(name):
    from .datasets import load_adelaidermf
    from .plot import matches_figure

    seq = load_adelaidermf(name)
    x, xp, labels = seq.all_points()
    labels = labels.astype(int)
    labels[labels == 0] = -1  # AdelaideRMF's gross outliers
    what = "images" if seq.images is not None else "no images: points on the image frame"
    return matches_figure(x, xp, labels, images=seq.images, image_size=seq.image_size,
                          title=f"AdelaideRMF {seq.name}: {seq.n_planes} labelled planes, "
                          f"{seq.n_outliers} outliers (grey) ({what})")


def _show_matches(path, plane_column, image_paths):
    import numpy as np

    from .estimate import read_images
    from .io import read_matches
    from .plot import matches_figure

    x, xp, labels = read_matches(path, plane_column=plane_column)
    images = read_images(image_paths) if image_paths else None
    planes = np.unique(labels[labels >= 0]).size
    return matches_figure(x, xp, labels, images=images,
                          title=f"{path}: {len(x)} matches, {planes} plane label(s), "
                          f"{int(np.sum(labels < 0))} on no plane (grey)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hetero-h",
        description="Homography estimation under heteroscedastic noise (Chen & Suter, "
        "MECSE-32-2005): experiments, reproduction report and demo.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    r = sub.add_parser("reproduce", help="run every experiment and write DIR/report.md",
                       description="Run every discovered experiment and write DIR/report.md with "
                       "the table 'claim of the report - measured here - holds?'.")
    r.add_argument("--quick", action="store_true", help="reduced sizes (minutes, not hours)")
    r.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"output folder (default: {DEFAULT_OUT}/)")
    r.add_argument("--only", nargs="+", metavar="NAME", help="run only these experiments")
    r.add_argument("--jobs", type=_jobs_arg, default="auto", metavar="N|auto",
                   help="experiments run at once, each in its own one-CPU process (default auto: "
                   "the CPUs available, at most 4; 1 with the scale-out options)")
    _add_scaleout(r)
    r.set_defaults(func=cmd_reproduce)

    e = sub.add_parser("experiment", help="run one experiment",
                       description="Run one experiment; results in DIR/NAME/, report in "
                       "DIR/NAME/report.md.")
    e.add_argument("name", metavar="NAME", help="experiment name (see `hetero-h list`)")
    e.add_argument("--quick", action="store_true", help="reduced sizes")
    e.add_argument("--out", type=Path, default=DEFAULT_OUT, metavar="DIR",
                   help=f"output folder (default: {DEFAULT_OUT}/)")
    _add_scaleout(e)
    e.set_defaults(func=cmd_experiment)

    ls = sub.add_parser("list", help="list the experiments", description="List the discovered "
                        "experiments with their one-line description.")
    ls.set_defaults(func=cmd_list)

    d = sub.add_parser("demo", help="short demo: simulate a scene, estimate, print the error",
                       description="Simulate one scene (random H, 50 points over a 640-px image), "
                       "estimate with the DLT and the normalised DLT, print the estimates, their "
                       "RMS transfer errors and a short Monte Carlo.")
    d.add_argument("--seed", type=int, default=0, help="scene and noise seed (default 0)")
    d.add_argument("--sigma", type=float, default=1.0, help="noise level in px (default 1)")
    d.add_argument("--trials", type=int, default=2000, help="Monte Carlo trials (default 2000)")
    d.set_defaults(func=cmd_demo)

    es = sub.add_parser("estimate", help="homographies with uncertainty from your own matches",
                        description="Read matches (CSV/TSV/txt: x, y, x', y'[, plane label]; .npy, "
                        ".npz, .mat), estimate each plane's homography (jointly when there are several), "
                        "sigma-hat (eq. 40), the 9x9 covariance, residuals and outliers (symmetric "
                        "transfer error > 5 sigma-hat); print a summary and, with --out, write "
                        "DIR/result.json (with the matches, the configuration, seed and versions) "
                        "and DIR/matches.png (on --images A B if given; `hetero-h show DIR` draws "
                        "it again).")
    es.add_argument("matches", type=Path, metavar="MATCHES", help="the file of matches")
    es.add_argument("--plane-column", metavar="COL", default=None,
                    help="the plane-label column: a header name or a 0-based index (default: the "
                    "5th column when there are 5); negative labels: on no plane; 'none': no labels "
                    "(the first 4 columns are the coordinates, any others are ignored)")
    from .estimate import METHODS as _EST_METHODS

    es.add_argument("--method", default="auto", choices=_EST_METHODS,
                    help="estimator (default auto: joint 'weighted' for >= 2 planes, else the "
                    "normalised DLT)")
    es.add_argument("--sigma", type=float, default=None, metavar="S",
                    help="noise level in px if known (default: sigma-hat of eq. 40)")
    es.add_argument("--out", type=Path, default=None, metavar="DIR",
                    help="write DIR/result.json and DIR/matches.png (atomically)")
    es.add_argument("--detect", choices=("robust", "detect-planes"), default=None,
                    help="unlabelled matches with outliers: one plane by robust_homography, or "
                    "several by detect_planes (needs hetero_h.robust)")
    es.add_argument("--seed", type=int, default=0, help="random seed of --detect (default 0)")
    es.add_argument("--images", nargs=2, metavar=("A", "B"), default=None,
                    help="draw DIR/matches.png on these two images (view 1, view 2; PNG or JPEG): "
                    "inliers by plane, rejected matches as crosses, the transferred points with "
                    "their magnified 2-sigma ellipses, the worst residuals labelled")
    es.set_defaults(func=cmd_estimate)

    sh = sub.add_parser("show", help="draw a result, your matches or an AdelaideRMF sequence",
                        description="Draw a result directory written by `hetero-h estimate --out "
                        "DIR` (its figure again, on other --images if given), a file of matches "
                        "(coloured by plane label, on --images A B if given), or one AdelaideRMF "
                        "sequence with its labelled planes (`show adelaidermf NAME`; the points "
                        "alone on the image frame for johnsona/johnsonb, which ship no images).")
    sh.add_argument("target", metavar="RESULT_DIR|MATCHES|adelaidermf",
                    help="a directory written by estimate, a file of matches, or 'adelaidermf'")
    sh.add_argument("name", metavar="NAME", nargs="?", default=None,
                    help="with adelaidermf: the sequence name (e.g. bonhall)")
    sh.add_argument("--images", nargs=2, metavar=("A", "B"), default=None,
                    help="the two images (view 1, view 2) to draw on")
    sh.add_argument("--plane-column", metavar="COL", default=None,
                    help="MATCHES: the plane-label column, as for estimate")
    sh.add_argument("--out", type=Path, default=None, metavar="FILE.png",
                    help="the figure file (default: RESULT_DIR/matches.png, MATCHES with .png, "
                    "NAME.png)")
    sh.set_defaults(func=cmd_show)

    b = sub.add_parser("bench", help="benchmark suite (benchmarks/run.py)", add_help=False,
                       description="Run benchmarks/run.py; arguments are passed on (--help there).")
    b.set_defaults(func=lambda args: cmd_bench([]))  # with arguments: handled in main()
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of `hetero-h`; returns the exit status (argparse exits on `--help`)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["bench"]:  # every further argument belongs to benchmarks/run.py
        return cmd_bench(argv[1:])
    args = build_parser().parse_args(argv)
    if getattr(args, "processes", None):  # the launcher itself starts no JAX
        from .scaleout import launch

        return launch(argv, args.processes)
    devices = _enable_x64(args)
    from . import montecarlo
    from .scaleout import output_folder

    with montecarlo.use_devices(devices), output_folder(getattr(args, "out", DEFAULT_OUT)) as out:
        if hasattr(args, "out"):
            args.out = out
        return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
