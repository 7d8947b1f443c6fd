"""The reproduction report of the experiments: the claim rows and report of one experiment
([`ClaimRow`][hetero_h.experiment.ClaimRow], [`ExperimentReport`][hetero_h.experiment.ExperimentReport])
and `report.md` over many ([`write_report`][hetero_h.experiment.write_report]). Public names are
re-exported by `hetero_h.experiment`."""

import dataclasses
import datetime as _dt
import math
import os
from pathlib import Path

from ._experiment_results import code_version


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
