"""Smoke test of the experiment `optimality` at tiny size: it runs (in a subprocess with a hard
timeout and the single-threaded XLA pool, like tests/test_experiments_a.py), writes its results
and figure, the claim rows are there, the numbers are finite and sane, and re-plotting works."""

import json
import math
import os
import textwrap

import pytest

from hetero_h import experiment as ex
from tests._experiment_runs import check_claims, finite, number, run_script

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import jax
    jax.config.update("jax_enable_x64", True)
    from hetero_h import experiment as ex

    out = Path(sys.argv[1])
    cfg = dict(scenes=["wide", "hetero_points"], sigmas=[1.0], trials=64, estimators=["dlt2", "fns"],
               gn_sigmas=[1.0], gn_samples=1, gn_estimators=["fns"], quick=True)
    mod = ex.load_experiment("optimality")
    rep = mod.main(out / "optimality", quick=True, cfg=cfg)
    doc = ex.load_results(rep.results_path)
    rdir = out / "replot"
    rdir.mkdir(parents=True)
    replot = mod.plot_module(mod.__file__).plot(doc["results"], doc["config"], rdir)
    (out / "summary.json").write_text(json.dumps(dict(
        name=rep.name, text=rep.text, rows=[[c.claim, c.measured, c.holds] for c in rep.rows],
        figures=[str(f) for f in rep.figures], replot=[str(f) for f in replot], results_path=str(rep.results_path))))
    """
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return run_script(SCRIPT, tmp_path_factory.mktemp("optimality"))


def test_discovered_with_docstring_and_command():
    found = {e.name: e for e in ex.list_experiments()}
    assert "optimality" in found and found["optimality"].description
    assert "hetero-h experiment optimality" in found["optimality"].doc


def test_outputs_and_numbers(run):
    assert run["name"] == "optimality" and "|" in run["text"]
    for fig in run["figures"] + run["replot"]:
        assert fig.endswith(".png") and os.path.getsize(fig) > 1000
    doc = json.loads(open(run["results_path"], encoding="utf-8").read())
    assert doc["config"]["quick"] is True and doc["seed"] is not None
    res = doc["results"]
    assert finite(res)
    ests = {c["estimator"] for c in res["cells"]}
    assert {"dlt2", "fns"} <= ests and ests <= {"dlt2", "fns", "cv2"}
    for c in res["cells"]:
        assert c["failed"] == 0 and math.isfinite(c["rms_ratio"]) and c["rms_ratio_se"] > 0
        assert c["bias"] >= 0
    # FNS with the true weights: at the bound within the 64-trial noise (s.e. ≈ 0.06, 4 s.e.)
    for c in res["cells"]:
        if c["estimator"] == "fns":
            assert abs(c["rms_ratio"] - 1) < 4 * c["rms_ratio_se"] + 0.02
    # heteroscedastic scene: the unweighted DLT is clearly worse than FNS
    cell = {(c["scene"], c["estimator"]): c["rms_ratio"] for c in res["cells"]}
    assert cell[("hetero_points", "dlt2")] > 1.15 * cell[("hetero_points", "fns")]
    (gn,) = res["gn_vs_exact"][:1]
    assert 0 < gn["rel_diff"][0] < 0.1  # GN and exact derivative differ at noisy data, but little


def test_claims(run):
    """The claim rows of the quick run: the goal holds (FNS at the KCR bound on both scenes at
    σ = 1 px), the Gauss–Newton/exact comparison is an illustration, and a cv2 row appears only
    as "skipped" when OpenCV is absent."""
    rows = [r for r in run["rows"] if not r[0].startswith("cv2.findHomography")]
    assert len(run["rows"]) - len(rows) in (0, 1)
    meas = check_claims(rows, [("Goal (SPEC §4): the best estimator within 1 % of the KCR bound", True),
                               ("FNS: Gauss–Newton covariance (what FIT_METHODS / hh.fit return) vs the exact", None)])
    for scene in ("wide", "hetero_points"):
        # the best estimator's RMS / √tr V_KCR is 1 within 4 of its MC s.e. (≈ 0.04 at 64 trials)
        r, se = number(meas[0], rf"{scene}: {{}} ±"), number(meas[0], rf"{scene}: [\d.]+ ± {{}}")
        assert 0 < se < 0.1 and abs(r - 1) < 4 * se
        assert 0 < number(meas[1], rf"{scene} σ=1: {{}}") < 0.1
