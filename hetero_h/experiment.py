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
import datetime as _dt
import importlib.util
import json
import math
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

import numpy as np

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
    "consistent_verdict",
    "finish",
    "fmt_range",
    "mc_block",
    "median_of",
    "noise_jacobian_of",
    "normalized_frame",
    "normalized_representation",
    "plot_module",
    "ratio_of_means",
    "replot_main",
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
# report data


@dataclasses.dataclass
class ClaimRow:
    """One row of the report table: a claim of the report, what was measured, and whether it
    holds (`None`: not decided, e.g. the claim is only illustrated)."""

    claim: str
    measured: str
    holds: bool | None = None


@dataclasses.dataclass
class ExperimentReport:
    """What an experiment's `main` returns and the report writer uses.

    - `name`: the experiment's `NAME`; `rows`: its claim rows; `figures`: image files it wrote
      (absolute, or relative to its `out_dir`); `text`: Markdown shown under its section.
    - `seconds`: wall time of `main`, filled in by [`run_experiment`][];
      `results_path`: the JSON written by [`save_results`][], if any; `error`: a traceback when
      the experiment failed (set by `run_experiment(..., catch=True)`).
    """

    name: str
    rows: list[ClaimRow] = dataclasses.field(default_factory=list)
    figures: list[Path] = dataclasses.field(default_factory=list)
    text: str = ""
    seconds: float | None = None
    results_path: Path | None = None
    error: str | None = None
    out_dir: Path | None = None


# --------------------------------------------------------------------------------------------
# results files


def _repo_root() -> Path:
    import hetero_h

    return Path(hetero_h.__file__).resolve().parents[1]


def code_version() -> dict[str, Any]:
    """`{"commit": sha or None, "dirty": bool or None}` of the checkout holding the package."""
    root = _repo_root()
    try:
        commit = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
            timeout=10, check=True,
        ).stdout.strip()
        dirty = bool(
            subprocess.run(
                ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                capture_output=True, text=True, timeout=10, check=True,
            ).stdout.strip()
        )
        return {"commit": commit, "dirty": dirty}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def _environment() -> dict[str, Any]:
    import hetero_h

    env: dict[str, Any] = {
        "hetero_h": getattr(hetero_h, "__version__", None),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }
    try:
        import jax

        env["jax"] = jax.__version__
        env["jax_enable_x64"] = bool(jax.config.jax_enable_x64)
        env["devices"] = [str(d) for d in jax.devices()]
    except Exception:  # noqa: BLE001 - the metadata must never break a save
        pass
    return env


def _jsonable(v):
    """Convert NumPy/JAX arrays and scalars, Paths, dataclasses, tuples and sets for JSON."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return _jsonable(dataclasses.asdict(v))
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, set)):
        return [_jsonable(x) for x in v]
    if isinstance(v, Path):
        return str(v)
    if isinstance(v, (np.generic,)):
        return v.item()
    if hasattr(v, "__array__") and not isinstance(v, (str, bytes)):
        return np.asarray(v).tolist()
    return v


def save_results(out_dir, name: str, config: dict, seed, results: dict) -> Path:
    """Write `out_dir/<name>.json` and return its path.

    The file holds `name`, `config`, `seed`, `results` (arrays become nested lists; NaN and
    Inf are written as the JSON extensions `NaN`/`Infinity`, which Python reads back), and the
    provenance: `code` (git commit of the package's checkout and whether tracked files were
    modified), `timestamp` (UTC, ISO 8601), `version` (package), `environment` (Python, NumPy,
    JAX, x64 flag, devices, platform).
    """
    import hetero_h

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "name": name,
        "config": _jsonable(config),
        "seed": _jsonable(seed),
        "results": _jsonable(results),
        "code": code_version(),
        "timestamp": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "version": getattr(hetero_h, "__version__", None),
        "environment": _environment(),
    }
    path = out_dir / f"{name}.json"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def load_results(path, name: str | None = None) -> dict:
    """Read a results file: `load_results(file)` or `load_results(out_dir, name)`."""
    path = Path(path)
    if name is not None:
        path = path / f"{name}.json"
    elif path.is_dir():
        files = sorted(path.glob("*.json"))
        if len(files) != 1:
            raise ValueError(f"{path} holds {len(files)} JSON files; pass the name")
        path = files[0]
    return json.loads(path.read_text(encoding="utf-8"))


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
    return Path(env).expanduser().resolve() if env else _repo_root() / "experiments"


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


# --------------------------------------------------------------------------------------------
# report


def _cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def _holds(h) -> str:
    return "—" if h is None else ("yes" if h else "**no**")


def _fmt_seconds(s) -> str:
    if s is None or not math.isfinite(s):
        return "—"
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def write_report(reports: list[ExperimentReport], out_dir, *, title: str = "hetero_h: reproduction report",
                 quick: bool | None = None, wall: float | None = None, jobs: int = 1) -> Path:
    """Write `out_dir/report.md` and return its path (`wall`: the run's wall time, when the
    experiments ran side by side in `jobs` processes; the total is then that, not the sum).

    The report has the provenance (commit, date, version, quick or full), a table of the
    experiments with their run time, the table "claim of the report — measured here — holds?"
    over all experiments, and one section per experiment with its text, figures (linked
    relative to `out_dir`), results file and, for a failed run, the traceback.
    """
    import hetero_h

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    code = code_version()
    commit = code["commit"] or "unknown"
    if code["dirty"]:
        commit += " (with uncommitted changes)"
    lines = [f"# {title}", ""]
    lines += [
        f"- code: `{commit}`, hetero_h {getattr(hetero_h, '__version__', '?')}",
        f"- written: {_dt.datetime.now(_dt.timezone.utc).isoformat(timespec='seconds')}",
    ]
    if quick is not None:
        lines.append(f"- mode: {'quick (reduced sizes)' if quick else 'full'}")
    total = sum(r.seconds or 0.0 for r in reports)
    if wall is not None and jobs > 1:
        lines += [f"- total time: {_fmt_seconds(wall)} wall, {jobs} experiments at a time "
                  f"(the experiments' times below add up to {_fmt_seconds(total)})", ""]
    else:
        lines += [f"- total time: {_fmt_seconds(total)}", ""]

    lines += ["## Experiments", "", "| experiment | time | claims | hold | fail | status |",
              "|---|---|---|---|---|---|"]
    for r in reports:
        n_yes = sum(row.holds is True for row in r.rows)
        n_no = sum(row.holds is False for row in r.rows)
        status = "error" if r.error else "ok"
        lines.append(f"| [{_cell(r.name)}](#{_anchor(r.name)}) | {_fmt_seconds(r.seconds)} | "
                     f"{len(r.rows)} | {n_yes} | {n_no} | {status} |")
    lines += ["", "## Claims", "", "| experiment | claim of the report | measured here | holds? |",
              "|---|---|---|---|"]
    for r in reports:
        for row in r.rows:
            lines.append(f"| {_cell(r.name)} | {_cell(row.claim)} | {_cell(row.measured)} | "
                         f"{_holds(row.holds)} |")
    lines.append("")

    for r in reports:
        lines += [f"## {r.name}", "", f"Time: {_fmt_seconds(r.seconds)}.", ""]
        if r.results_path is not None:
            lines += [f"Results: [{Path(r.results_path).name}]({_rel(r.results_path, out_dir)})", ""]
        if r.text:
            lines += [r.text.rstrip(), ""]
        for fig in r.figures:
            fig = Path(fig)
            if not fig.is_absolute() and r.out_dir is not None:
                fig = Path(r.out_dir) / fig
            lines += [f"![{fig.stem}]({_rel(fig, out_dir)})", ""]
        if r.error:
            lines += ["```text", r.error.rstrip(), "```", ""]
    path = out_dir / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def _anchor(name: str) -> str:
    return "".join(c for c in name.lower().replace(" ", "-") if c.isalnum() or c in "-_")


def _rel(p, base: Path) -> str:
    try:
        return Path(os.path.relpath(Path(p).resolve(), base.resolve())).as_posix()
    except ValueError:  # different drives
        return Path(p).as_posix()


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


def single_plane_scenes(catalogue: dict, presets, per_preset: int, base_key, *, stride: int = 100) -> list[dict]:
    """Noise-free single-plane scenes for an experiment: for each preset name (a key of
    `catalogue`, name -> (description, `SceneConfig` factory), e.g. `synthetic.PRESETS`) and
    `i < per_preset`, the scene of key `fold_in(base_key, stride · position_in_catalogue + i)`.

    **Returns:** dicts with `id`, `preset`, `index`, `fold_in`, `x`, `xp`, `H` (plane 0).
    """
    import jax

    from . import synthetic as syn

    names = list(catalogue)
    scenes = []
    for preset in presets:
        scfg = catalogue[preset][1]()
        for i in range(per_preset):
            k = stride * names.index(preset) + i
            sc = syn.random_scene(jax.random.fold_in(base_key, k), scfg)
            if not bool(np.all(sc.visible)):
                raise RuntimeError(f"scene {preset}/{i}: no visible placement found")
            x, xp = sc.plane(0)
            scenes.append(dict(id=f"{preset}/{i}", preset=preset, index=i, fold_in=k, x=x, xp=xp, H=sc.Hs[0]))
    return scenes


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


# --------------------------------------------------------------------------------------------
# writing an experiment: running cells


def checkpoint_dir(out_dir, mode: str) -> Path:
    """`out_dir/checkpoints/<mode>` (created): where the Monte Carlo checkpoints of one run
    size (`"quick"`, `"full"`, ...) live, so that quick and full runs never share one."""
    d = Path(out_dir) / "checkpoints" / mode
    d.mkdir(parents=True, exist_ok=True)
    return d


class Progress:
    """A progress bar over the cells of a run (`tqdm`), or nothing when `enabled` is False.

    `cell(label)` names the cell being computed, `done()` counts it; a context manager (closes
    the bar on exit)."""

    def __init__(self, total: int, desc: str, enabled: bool = True):
        self._bar = None
        if enabled:
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="cell", dynamic_ncols=True)

    def cell(self, label: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(label, refresh=True)

    def done(self) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def scene_cell(estimator, scene: dict, sigma: float, *, seed: int, trials: int, ck_dir,
               name: str = "{stem}", chunk_size: int | None = None, **kwargs):
    """The Monte Carlo of `estimator` on one scene of [`single_plane_scenes`][] at i.i.d. noise
    `sigma` (all four coordinates): `montecarlo.run` with the key
    `fold_in(key(seed), scene["fold_in"])` (the same standard-normal draws at every σ of a
    scene: common random numbers) and the checkpoint `ck_dir / (name + ".npz")`, where `{stem}`
    in `name` stands for `"<preset>_<index>_s<σ>"`. No progress bar (the caller's [`Progress`][]
    counts cells); further keywords go to `montecarlo.run` (`store_samples`, ...).
    **Returns:** its `MCResult`."""
    import jax

    from . import montecarlo as mc

    key = jax.random.fold_in(jax.random.key(seed), scene["fold_in"])
    stem = f"{scene['preset']}_{scene['index']}_s{sigma:g}"
    ck = Path(ck_dir) / (name.format(stem=stem) + ".npz")
    return mc.run(estimator, scene["x"], scene["xp"], mc.iid(sigma), trials=trials, key=key,
                  chunk_size=chunk_size, progress=False, checkpoint=ck, **kwargs)


# --------------------------------------------------------------------------------------------
# writing an experiment: coordinates and estimators


def normalized_representation(H, Tp, Ti):
    """`rep(T′ H T⁻¹)` as a 9-vector (SPEC §1, §4): `H` (3, 3) or (9,) in the coordinates fixed by
    `Tp = T′` and `Ti = T⁻¹` (typically the Hartley normalisation of the noise-free data)."""
    import hetero_h as hh

    return hh.representative(Tp @ H.reshape(3, 3) @ Ti).reshape(9)


def align_sign(y, ref):
    """`y` or `−y`, whichever has a non-negative inner product with `ref` (the sign of a
    homography is not identifiable; Monte Carlo outputs are aligned with the truth)."""
    import jax.numpy as jnp

    return jnp.where(y @ ref < 0, -y, y)


class TruthFrame(NamedTuple):
    """The fixed coordinate change of an experiment scene with its truth (a PyTree, so it can be
    a field of an `eqx.Module` estimator or pass through `jit`): `frame`, the Hartley
    [`Frame`][hetero_h.normalization.Frame] of eq. 12 at the noise-free data (`Tp = T′`,
    `Ti = T⁻¹` its properties here too), the truth `h0` (9,) in pixels and `g0` (9,) in
    normalised coordinates, and `G = ∂g/∂h` (9, 9) at `h0`. Made by [`normalized_frame`][]."""

    frame: Any
    h0: Any
    g0: Any
    G: Any

    @property
    def Tp(self):
        return self.frame.Tp

    @property
    def Ti(self):
        return self.frame.Ti

    def normalized(self, H):
        """[`normalized_representation`][] of `H` in this frame, (9,)."""
        return normalized_representation(H, self.Tp, self.Ti)

    def jacobian(self, h):
        """`∂g/∂h` (9, 9) at `h` (9,), `g` = [`normalized`][TruthFrame.normalized] (`jax.jacfwd`)."""
        import jax

        return jax.jacfwd(self.normalized)(h)


def normalized_frame(x, xp, H0) -> TruthFrame:
    """The [`TruthFrame`][] of a scene with noise-free data `x`, `xp` (n, 2) and truth `H0`
    (3, 3): Hartley's frame (eq. 12), `h0` = `H0` flat, `g0` = `rep(T′ H0 T⁻¹)` flat and
    `G = ∂g/∂h` at `h0`. Jit-compatible."""
    from .normalization import Frame

    fr = Frame.of(x, xp)
    h0 = H0.reshape(9)
    g0 = normalized_representation(H0, fr.Tp, fr.Ti)
    frame = TruthFrame(fr, h0, g0, None)
    return frame._replace(G=frame.jacobian(h0))


def estimator_of(kind: str):
    """The public estimator of the registry name `kind` (`"dlt"` → `hetero_h.dlt`,
    `"normalized_dlt"`, `"gold_standard"`, ...; [`hetero_h.estimators`][])."""
    from . import estimators

    if kind not in estimators.SINGLE_PLANE:
        raise ValueError(f"estimator kind must be one of {sorted(estimators.SINGLE_PLANE)}, got {kind!r}")
    return estimators.get(kind).estimator()


def noise_jacobian_of(kind: str):
    """The public noise Jacobian `Ξ` of the estimator `kind` (eq. 16–25 or eq. 30–35):
    `hetero_h.dlt_noise_jacobian` or `hetero_h.normalized_dlt_noise_jacobian`."""
    import hetero_h as hh

    from . import estimators

    table = {k: e.noise_jacobian for k, e in estimators.SINGLE_PLANE.items() if e.noise_jacobian}
    if kind not in table:
        raise ValueError(f"estimator kind must be one of {sorted(table)}, got {kind!r}")
    return getattr(hh, table[kind])


# --------------------------------------------------------------------------------------------
# writing an experiment: standard errors


def mc_block(res, idx, reference=None):
    """The Monte Carlo result `res` (`montecarlo.MCResult`) restricted to the outputs `idx`
    (one estimator's block of a flat output): `mean`, `cov`, `m3`, `m4` (and `samples`) of
    those entries, and, with a `reference` (len(idx),), `mse` and `bias` about it. Its
    `se_mean()`, `se_cov()`, `se_trace()`, `se_mse_trace()` are then the standard errors of
    the block's statistics."""
    idx = np.asarray(idx)
    ix = np.ix_(idx, idx)
    ref = None if reference is None else np.asarray(reference, dtype=np.float64)
    mse = None
    if ref is not None:
        b = res.mean[idx] - ref
        mse = res.cov[ix] * (res.n - 1) / res.n + np.outer(b, b)
    return dataclasses.replace(
        res, mean=res.mean[idx], cov=res.cov[ix], m3=res.m3[ix], m4=res.m4[ix], reference=ref,
        mse=mse, samples=None if res.samples is None else res.samples[:, idx], unravel=None,
    )


def ratio_of_means(res, i: int, j: int) -> tuple[float, float]:
    """`mean_i / mean_j` of two outputs of the same trials (common random numbers) and its
    delta-method standard error `sqrt((C_ii − 2R C_ij + R² C_jj)/n) / mean_j`."""
    mi, mj = res.mean[i], res.mean[j]
    R = mi / mj
    var = res.cov[i, i] - 2 * R * res.cov[i, j] + R**2 * res.cov[j, j]
    return float(R), float(np.sqrt(max(var, 0.0) / res.n) / mj)


def sqrt_with_se(value: float, se: float) -> tuple[float, float]:
    """`sqrt(value)` and its delta-method standard error `se / (2 sqrt(value))` (an RMS from a
    mean square, an RMS ratio from a ratio of mean squares)."""
    r = np.sqrt(value)
    return float(r), float(0.5 * se / r)


def covariance_vs_mc(res, idx, C_pred, reference, *, whitened_rank: int | None = None) -> dict:
    """A predicted (e.g. first-order) covariance `C_pred` (d, d) of the outputs `idx` (d,) of the
    Monte Carlo `res` against their Monte Carlo statistics about `reference` (d,), the truth.

    **Returns:** a dict of floats: `tr_pred`, `tr_mc` (unbiased), `trace_ratio` = tr_mc/tr_pred
    and `trace_ratio_se`; `rms_ratio` = sqrt(E‖y − r‖²/tr C_pred) (actual error, bias included,
    against the prediction) and `rms_ratio_se` (delta method); `frob_err` = ‖C_MC − C_pred‖_F /
    ‖C_pred‖_F and its Monte Carlo noise floor `frob_floor` = sqrt(Σ se(C_ij)²)/‖C_pred‖_F;
    `bias_fraction` = ‖bias‖²/E‖y − r‖². With `whitened_rank = r` also `whitened_rms_ratio` =
    sqrt(tr(C_pred⁺ MSE)/r), with the pseudo-inverse on the r largest eigenvalues of `C_pred`
    (r = 8 for a homography's 9-vector, whose 9th direction is the null direction h); only
    meaningful where `C_pred` is well conditioned."""
    blk = mc_block(res, idx, reference=reference)
    tr_pred = float(np.trace(C_pred))
    mse = blk.mse_trace
    nrm = np.linalg.norm(C_pred)
    rms = np.sqrt(mse / tr_pred)
    out = dict(
        tr_pred=tr_pred,
        tr_mc=blk.trace,
        trace_ratio=blk.trace / tr_pred,
        trace_ratio_se=blk.se_trace() / tr_pred,
        rms_ratio=float(rms),
        rms_ratio_se=float(0.5 * rms * blk.se_mse_trace() / mse) if mse > 0 else float("nan"),
        frob_err=float(np.linalg.norm(blk.cov - C_pred) / nrm),
        frob_floor=float(np.linalg.norm(blk.se_cov()) / nrm),
        bias_fraction=float(blk.bias @ blk.bias / mse) if mse > 0 else float("nan"),
    )
    if whitened_rank is not None:
        w, V = np.linalg.eigh(C_pred)
        w, V = w[-whitened_rank:], V[:, -whitened_rank:]
        whit = float(np.trace(((V / w) @ V.T) @ blk.mse) / float(whitened_rank))
        out["whitened_rms_ratio"] = float(np.sqrt(max(whit, 0.0)))
    return out


def batch_se(statistic, per_trial, *, groups: int | None = None, seed: int = 0) -> float:
    """Standard error of `statistic(pooled values)` by batch means over whole trials, for values
    that are correlated within a trial (e.g. all held-out points of one fit): the trials
    `per_trial` (a sequence of 1-D arrays, one per trial) are split at random (`seed`) into
    `groups` groups (default `min(20, max(2, T // 2))`), the statistic is evaluated on the
    pooled values of each group, and the s.e. is their sd (ddof 1) / √groups."""
    T = len(per_trial)
    G = int(min(20, max(2, T // 2))) if groups is None else int(groups)
    parts = np.array_split(np.random.default_rng(seed).permutation(T), G)
    vals = [statistic(np.concatenate([np.asarray(per_trial[i]) for i in g])) for g in parts]
    return float(np.std(vals, ddof=1) / math.sqrt(G))


# --------------------------------------------------------------------------------------------
# writing an experiment: claims


def verdict(pairs, tol: float, k: float = 2.0) -> bool | None:
    """Joint verdict on `|b| < tol` for every `(b, se)` in `pairs`: True when each holds with
    `k` s.e. to spare, False when any fails by more than `k` s.e., None (undecided, or no
    pairs) otherwise. For a value against a reference: `verdict([(value − ref, se)], tol)`."""
    pairs = list(pairs)
    if any(abs(b) - k * se > tol for b, se in pairs):
        return False
    if pairs and all(abs(b) + k * se < tol for b, se in pairs):
        return True
    return None


def consistent_verdict(pairs, tol: float, k: float = 2.0, p_min: float = 0.01) -> bool | None:
    """Verdict on "no deviation beyond `tol`" over many cells `(b, se)`: True when every
    `|b| < tol` and the deviations are consistent with zero as a whole (`Σ (b/se)²` against
    χ² with len(pairs) dof, p > `p_min`); False when any cell fails by more than `k` s.e.;
    None otherwise."""
    from scipy import stats

    pairs = list(pairs)
    if any(abs(b) - k * se > tol for b, se in pairs):
        return False
    chi2 = sum((b / se) ** 2 for b, se in pairs)
    p = float(stats.chi2.sf(chi2, len(pairs)))
    if all(abs(b) < tol for b, _ in pairs) and p > p_min:
        return True
    return None


def _matches(value, wanted) -> bool:
    if isinstance(wanted, float):
        return bool(np.isclose(value, wanted))
    return value == wanted


def select(cells, *, sort_by: str | None = None, **where) -> list[dict]:
    """The cells (dicts) whose entries equal `where` (floats compared with `np.isclose`),
    in their order or sorted by the entry `sort_by`."""
    out = [c for c in cells if all(_matches(c[k], v) for k, v in where.items())]
    return sorted(out, key=lambda c: c[sort_by]) if sort_by is not None else out


def median_of(cells, key: str) -> float:
    """Median of `cell[key]` over `cells` (NaN for none)."""
    return float(np.median([c[key] for c in cells])) if cells else float("nan")


def series(cells, x: str, y: str, se: str | None = None, **where):
    """A curve from the cells matching `where` ([`select`][]), sorted by `x`: arrays `(xs, ys)`,
    or `(xs, ys, ses)` when the entry `se` is named (NaN where a cell lacks it)."""
    c = select(cells, sort_by=x, **where)
    xs = np.array([v[x] for v in c])
    ys = np.array([v[y] for v in c])
    if se is None:
        return xs, ys
    return xs, ys, np.array([v.get(se, np.nan) for v in c])


def table_row(*cells) -> str:
    """One Markdown table row `| a | b | … |` (cells formatted with `str`)."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def table_head(*columns) -> list[str]:
    """The header row and the separator `|---|---|…|` of a Markdown table."""
    return [table_row(*columns), "|" + "---|" * len(columns)]


def fmt_range(vals, fmt: str = "{:.3f}", *, word: str = "", single: bool = False) -> str:
    """`"median (word min–max)"` of `vals`, each with `fmt`; with `single`, one value alone is
    printed as itself."""
    vals = np.asarray(vals, float)
    if single and vals.size == 1:
        return fmt.format(vals[0])
    return f"{fmt.format(np.median(vals))} ({word}{fmt.format(vals.min())}–{fmt.format(vals.max())})"
