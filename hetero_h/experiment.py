"""Shared machinery for the experiments in `experiments/<name>/run.py`.

**Convention.** One experiment is one folder `experiments/<name>/` whose `run.py` defines

- a module docstring whose first line is the one-line description (shown by `hetero-h list`)
  and which gives the command that runs it (`hetero-h experiment <name> [--quick]`);
- `NAME = "<name>"` (a string literal; defaults to the folder name);
- `main(out_dir: Path, quick: bool = False) -> ExperimentReport`: runs the experiment, writes
  its results with [`save_results`][] and its figures under `out_dir` (the experiment's own
  folder, created by the caller), and returns an [`ExperimentReport`][]. `quick=True` is a
  reduced run of a minute or less that exercises the same code.

Experiments are found by [`list_experiments`][] in `experiments/` next to the package
(`Path(hetero_h.__file__).resolve().parents[1] / "experiments"`), or in the folder named by the
environment variable `HETERO_H_EXPERIMENTS`, and imported by path (no package needed).
[`run_experiment`][] times `main`, and [`write_report`][] writes `report.md` with the table
"claim of the report — measured here — holds?" and the figures linked. Entry points (the CLI,
`run.py` scripts) switch on float64; this module does not.

**Writing an experiment.** A `run.py` reads: settings → compute (library calls only) → save →
claim rows → figures. The pieces every experiment needs are here, so that it holds only what
is its own (see `experiments/covariance_validity/run.py` for a complete example):

- *entry*: `out_dir = start(out_dir)` (float64, the one-thread XLA CPU pool of `_jaxcompat`,
  folder created) first in `main`; `finish(NAME, out_dir, config, SEED, results, rows, text,
  plot=plot_module(__file__).plot)` last: saves the results ([`save_results`][]), draws the
  figures from them and returns the [`ExperimentReport`][]. `script_main(main, NAME, __doc__)`
  under `if __name__ == "__main__"`; in `plot.py`, `replot_main(plot, NAME)` (a figure script
  only re-plots saved results: `plot(results, config, out_dir) -> [Path]`).
- *running cells*: `results = timed(run, out_dir, cfg)` (adds `"seconds"`),
  `checkpoint_dir(out_dir, mode)` for `montecarlo.run(..., checkpoint=)`,
  `Progress(total, NAME, enabled)` (a tqdm bar over the cells, or nothing),
  [`single_plane_scenes`][] (noise-free scenes of `synthetic.PRESETS`), [`scene_cell`][] (the
  Monte Carlo of one scene at one i.i.d. σ, checkpointed, common random numbers over σ).
- *coordinates*: [`normalized_representation`][] `rep(T′ H T⁻¹)` (9,), [`normalized_frame`][]
  → [`TruthFrame`][] (the scene's Hartley frame, the truth in pixels and normalised, `G = ∂g/∂h` at the
  noise-free data; a PyTree to hold as one field of an `eqx.Module` estimator),
  [`align_sign`][], [`estimator_of`][] / [`noise_jacobian_of`][] (`"dlt"`, `"normalized_dlt"`).
- *standard errors*: [`mc_block`][] (an `MCResult` restricted to some outputs, so that its
  `se_mean`, `se_cov`, `se_trace`, `se_mse_trace` serve one estimator's block of a flat output),
  [`ratio_of_means`][] (paired ratio with its delta-method s.e., common random numbers),
  [`sqrt_with_se`][] (an RMS from a mean square), [`covariance_vs_mc`][] (a predicted
  covariance against the Monte Carlo one: trace and RMS ratios with their s.e., relative
  Frobenius error with its noise floor, whitened RMS ratio), [`batch_se`][] (s.e. of any pooled
  statistic, e.g. a median, by batch means over whole trials).
- *claims*: [`verdict`][] (k s.e. either side of a tolerance: True / False / None),
  [`consistent_verdict`][] (many cells, χ² test as a whole), [`select`][] / [`median_of`][] /
  [`series`][] (cells of a results list), [`fmt_range`][] ("median (min–max)"),
  [`table_head`][] / [`table_row`][] (Markdown tables of the report text),
  [`runtime_note`][] (the run-time sentence of the report text).
- *figures*: `hetero_h._experiment_plot` (matplotlib imported only when called):
  `pyplot()`, `style_axes(ax, ...)`, `save_figure(fig, path, ...)`.

A skeleton (`run.py`; `plot.py` defines `plot(results, config, out_dir)` and ends with
`replot_main(plot, NAME)`):

```python
from hetero_h import experiment as ex

def run(out_dir, cfg, progress=True) -> dict:          # compute: library calls only
    ck = ex.checkpoint_dir(out_dir, "quick" if cfg["quick"] else "full")
    scenes = ex.single_plane_scenes(syn.PRESETS, cfg["scenes"], 1, jax.random.key(SEED))
    cells = []
    with ex.Progress(len(scenes) * len(cfg["sigmas"]), NAME, progress) as bar:
        for sc in scenes:
            est = MyEstimator(ex.normalized_frame(sc["x"], sc["xp"], sc["H"]))  # an eqx.Module
            for sigma in cfg["sigmas"]:
                bar.cell(f"{sc['id']} σ={sigma:g}")
                res = ex.scene_cell(est, sc, sigma, seed=SEED + 1, trials=cfg["trials"], ck_dir=ck)
                cells.append(dict(scene=sc["id"], sigma=sigma, **ex.covariance_vs_mc(res, ...)))
                bar.done()
    return dict(cells=cells)

def main(out_dir, quick=False, cfg=None):
    out_dir = ex.start(out_dir)
    cfg = cfg or settings(quick)
    results = ex.timed(run, out_dir, cfg)
    rows = [ClaimRow("claim of the report", "measured", ex.verdict([(b, se)], tol))]
    return ex.finish(NAME, out_dir, cfg, SEED, results, rows, text,
                     plot=ex.plot_module(__file__).plot)
```
"""

import ast
import dataclasses
import importlib.util
import os
import sys
import time
import traceback
from pathlib import Path
from types import ModuleType

from ._experiment_cells import Progress as Progress
from ._experiment_cells import TruthFrame as TruthFrame
from ._experiment_cells import align_sign as align_sign
from ._experiment_cells import checkpoint_dir as checkpoint_dir
from ._experiment_cells import estimator_of as estimator_of
from ._experiment_cells import nees as nees
from ._experiment_cells import noise_jacobian_of as noise_jacobian_of
from ._experiment_cells import normalized_frame as normalized_frame
from ._experiment_cells import normalized_representation as normalized_representation
from ._experiment_cells import pose_truth as pose_truth
from ._experiment_cells import rotation_error as rotation_error
from ._experiment_cells import scene_cell as scene_cell
from ._experiment_cells import single_plane_scenes as single_plane_scenes
from ._experiment_report import ClaimRow as ClaimRow
from ._experiment_report import ExperimentReport as ExperimentReport
from ._experiment_report import write_report as write_report
from ._experiment_results import code_version as code_version
from ._experiment_results import load_results as load_results
from ._experiment_results import repo_root
from ._experiment_results import save_results as save_results
from ._experiment_stats import batch_se as batch_se
from ._experiment_stats import consistent_verdict as consistent_verdict
from ._experiment_stats import covariance_vs_mc as covariance_vs_mc
from ._experiment_stats import fmt_range as fmt_range
from ._experiment_stats import mc_block as mc_block
from ._experiment_stats import median_of as median_of
from ._experiment_stats import ratio_of_means as ratio_of_means
from ._experiment_stats import select as select
from ._experiment_stats import series as series
from ._experiment_stats import sqrt_with_se as sqrt_with_se
from ._experiment_stats import table_head as table_head
from ._experiment_stats import table_row as table_row
from ._experiment_stats import verdict as verdict

__all__ = [
    "ClaimRow",
    "ExperimentInfo",
    "ExperimentReport",
    "code_version",
    "experiments_dir",
    "list_experiments",
    "load_experiment",
    "load_results",
    "run_experiment",
    "save_results",
    "write_report",
    # writing an experiment (see "Writing an experiment" above)
    "Progress",
    "TruthFrame",
    "align_sign",
    "batch_se",
    "covariance_vs_mc",
    "checkpoint_dir",
    "nees",
    "consistent_verdict",
    "finish",
    "fmt_range",
    "mc_block",
    "median_of",
    "noise_jacobian_of",
    "normalized_frame",
    "normalized_representation",
    "plot_module",
    "pose_truth",
    "ratio_of_means",
    "replot_main",
    "rotation_error",
    "runtime_note",
    "scene_cell",
    "select",
    "series",
    "single_plane_scenes",
    "sqrt_with_se",
    "start",
    "table_head",
    "table_row",
    "timed",
    "estimator_of",
    "verdict",
]

ENV_VAR = "HETERO_H_EXPERIMENTS"


# --------------------------------------------------------------------------------------------
# discovery


@dataclasses.dataclass(frozen=True)
class ExperimentInfo:
    """A discovered experiment: `name`, the `path` of its `run.py`, and its one-line
    `description` (first line of the module docstring), read without importing it."""

    name: str
    path: Path
    description: str
    doc: str


def experiments_dir() -> Path:
    """`$HETERO_H_EXPERIMENTS` if set, else `experiments/` in the package's repository root."""
    env = os.environ.get(ENV_VAR)
    return Path(env).expanduser().resolve() if env else repo_root() / "experiments"


def _inspect(path: Path) -> ExperimentInfo:
    name, doc = path.parent.name, ""
    try:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        doc = ast.get_docstring(tree) or ""
        for node in tree.body:
            if isinstance(node, ast.Assign) and any(
                isinstance(t, ast.Name) and t.id == "NAME" for t in node.targets
            ):
                if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                    name = node.value.value
    except (OSError, SyntaxError, UnicodeDecodeError) as err:
        doc = f"(cannot read: {err})"
    first = doc.strip().splitlines()[0].strip() if doc.strip() else ""
    return ExperimentInfo(name=name, path=path, description=first, doc=doc)


def list_experiments(root=None) -> list[ExperimentInfo]:
    """Every `<root>/*/run.py`, sorted by name (`root` defaults to [`experiments_dir`][])."""
    root = Path(root) if root is not None else experiments_dir()
    if not root.is_dir():
        return []
    found = [_inspect(p) for p in sorted(root.glob("*/run.py")) if not p.parent.name.startswith((".", "_"))]
    return sorted(found, key=lambda e: e.name)


def _find(name: str, root=None) -> ExperimentInfo:
    exps = list_experiments(root)
    for e in exps:
        if e.name == name or e.path.parent.name == name:
            return e
    where = Path(root) if root is not None else experiments_dir()
    known = ", ".join(e.name for e in exps) or "none"
    raise KeyError(f"no experiment named {name!r} in {where} (known: {known})")


def load_experiment(name_or_path, root=None) -> ModuleType:
    """Import an experiment's `run.py` by path (a name, or a path to the file or its folder)."""
    p = Path(name_or_path)
    if p.suffix == ".py" and p.is_file():
        path = p
    elif p.is_dir() and (p / "run.py").is_file():
        path = p / "run.py"
    else:
        path = _find(str(name_or_path), root).path
    mod_name = f"hetero_h_experiments.{path.parent.name}"
    spec = importlib.util.spec_from_file_location(mod_name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[mod_name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(mod_name, None)
        raise
    if not callable(getattr(module, "main", None)):
        raise AttributeError(f"{path} defines no main(out_dir, quick=False)")
    return module


def run_experiment(name_or_path, out_dir, *, quick: bool = False, catch: bool = False,
                   root=None) -> ExperimentReport:
    """Import the experiment, call `main(out_dir / NAME, quick)` and time it.

    With `catch=True` an exception becomes a report with one failing row and the traceback
    in `error` (so `reproduce` can go on with the others); otherwise it propagates.
    """
    t0 = time.perf_counter()
    name = str(name_or_path)
    try:
        module = load_experiment(name_or_path, root)
        name = getattr(module, "NAME", Path(module.__file__).parent.name)
        exp_dir = Path(out_dir) / name
        exp_dir.mkdir(parents=True, exist_ok=True)
        report = module.main(exp_dir, quick=quick)
        if not isinstance(report, ExperimentReport):
            raise TypeError(f"{name}: main() returned {type(report).__name__}, not ExperimentReport")
        report.out_dir = exp_dir
        if report.results_path is None and (exp_dir / f"{name}.json").exists():
            report.results_path = exp_dir / f"{name}.json"
    except Exception:  # noqa: BLE001 - reported, not swallowed
        if not catch:
            raise
        tb = traceback.format_exc()
        report = ExperimentReport(
            name=name,
            rows=[ClaimRow("experiment runs to completion", tb.strip().splitlines()[-1], False)],
            error=tb,
            out_dir=Path(out_dir) / name,
        )
    report.seconds = time.perf_counter() - t0
    return report


def script_main(main, name: str, doc: str | None = None, argv=None) -> ExperimentReport:
    """The command-line entry of an experiment script (`python experiments/NAME/run.py`):
    parses `--quick` and `--out DIR` (default `results/NAME`), enables float64, runs
    `main(out, quick)` and prints its claim rows. Same as `hetero-h experiment NAME`."""
    import argparse

    import jax

    from ._jaxcompat import start_cpu_backend_single_threaded
    from .compile_cache import enable_compilation_cache

    jax.config.update("jax_enable_x64", True)
    start_cpu_backend_single_threaded()
    enable_compilation_cache()
    p = argparse.ArgumentParser(description=(doc or name).strip().splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small sizes (seconds)")
    p.add_argument("--out", type=Path, default=Path("results") / name, help="output folder")
    a = p.parse_args(argv)
    rep = main(a.out, a.quick)
    for row in rep.rows:
        print(f"- {row.claim}: {row.measured} (holds: {row.holds})")
    return rep


def sibling_module(script: str, name: str) -> ModuleType:
    """Import `name.py` from the folder of `script` (an experiment's `plot.py`, say) by path."""
    path = Path(script).with_name(f"{name}.py")
    spec = importlib.util.spec_from_file_location(f"{Path(script).parent.name}_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------------------------
# writing an experiment: entry and exit


def start(out_dir) -> Path:
    """First call of an experiment's `main`: float64 on, the one-thread XLA CPU pool
    (`_jaxcompat.start_cpu_backend_single_threaded`; a no-op once JAX's backend runs), and
    `out_dir` created. **Returns:** `out_dir` as a `Path`."""
    import jax

    from ._jaxcompat import start_cpu_backend_single_threaded
    from .compile_cache import enable_compilation_cache

    jax.config.update("jax_enable_x64", True)
    start_cpu_backend_single_threaded()
    enable_compilation_cache()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


def plot_module(script: str) -> ModuleType:
    """The `plot.py` beside an experiment's `run.py` (pass `__file__`)."""
    return sibling_module(script, "plot")


def finish(name: str, out_dir, config, seed, results: dict, rows: list[ClaimRow], text: str = "",
           *, plot=None) -> ExperimentReport:
    """Last call of an experiment's `main`: [`save_results`][], then the figures
    `plot(results, config, out_dir)` (from what was saved: the same call re-plots the JSON),
    then the [`ExperimentReport`][] with `rows` and `text`. `config` may be a dict or a
    dataclass (saved as a dict either way)."""
    out_dir = Path(out_dir)
    path = save_results(out_dir, name, config, seed, results)
    figures = list(plot(results, config, out_dir)) if plot is not None else []
    return ExperimentReport(name, rows, figures, text, results_path=path)


def replot_main(plot, name: str, argv=None) -> list[Path]:
    """Command line of an experiment's `plot.py`: `python plot.py [FOLDER | FILE.json]` (default
    `results/NAME`) re-draws the figures from the saved results, next to them, and prints the
    paths."""
    argv = sys.argv[1:] if argv is None else argv
    where = Path(argv[0]) if argv else Path("results") / name
    doc = load_results(where, name) if where.is_dir() else load_results(where)
    folder = where if where.is_dir() else where.parent
    paths = list(plot(doc["results"], doc["config"], folder))
    for p in paths:
        print(p)
    return paths


def timed(run, *args, **kwargs) -> dict:
    """`run(*args, **kwargs)` (an experiment's compute step, returning its results dict) with its
    wall time added to the results as `"seconds"`."""
    t0 = time.perf_counter()
    results = run(*args, **kwargs)
    results["seconds"] = time.perf_counter() - t0
    return results


def runtime_note(mc_seconds: float, runtime: dict) -> str:
    """The run-time sentence of a checkpointed experiment's report text; `runtime` holds the
    measured `"quick"` and `"full"` run times (strings)."""
    return (f"Monte Carlo time of this run {mc_seconds:.0f} s (cells "
            f"already in its checkpoints are not recomputed); measured run time: quick "
            f"{runtime['quick']}, full {runtime['full']} (2 shared CPU cores).")
