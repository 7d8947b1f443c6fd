"""Command line: `hetero-h` (or `python -m hetero_h`).

    hetero-h list                                   experiments and their one-line description
    hetero-h demo                                   simulate a scene, estimate, print the errors
    hetero-h experiment NAME [--quick] [--out DIR]  one experiment -> DIR/NAME/, DIR/NAME/report.md
    hetero-h reproduce [--quick] [--out DIR] [--only NAME ...]
                                                    every experiment -> DIR/report.md
    hetero-h bench [--quick] [...]                  benchmarks/run.py (the benchmark suite)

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

    jax.config.update("jax_enable_x64", True)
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


def _fmt(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _print_report_rows(report: ex.ExperimentReport) -> None:
    for row in report.rows:
        holds = {None: "-", True: "holds", False: "DOES NOT HOLD"}[row.holds]
        print(f"    [{holds}] {row.claim}: {row.measured}")


def _run_many(names, out: Path, quick: bool, *, title: str, report_dir: Path) -> int:
    reports = []
    t0 = time.perf_counter()
    for i, name in enumerate(names, 1):
        print(f"[{i}/{len(names)}] {name}{' (quick)' if quick else ''} ...", flush=True)
        rep = ex.run_experiment(name, out, quick=quick, catch=True)
        reports.append(rep)
        status = "FAILED" if rep.error else "done"
        print(f"[{i}/{len(names)}] {name}: {status} in {_fmt(rep.seconds or 0.0)}", flush=True)
        if rep.error:
            print(rep.error, file=sys.stderr)
        _print_report_rows(rep)
    path = ex.write_report(reports, report_dir, title=title, quick=quick)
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
                     report_dir=args.out)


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
    return subprocess.call([sys.executable, str(script), *bench_args])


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
