"""Smoke tests of the experiments `noise_level` and `calibration` at tiny size: they run, write
their results and figures, the claim rows are there and the numbers are finite.

The two `main`s run in one subprocess with a hard timeout: a hang inside XLA cannot be interrupted
from Python (batched fits of this kind hung on jax 0.10.2 CPU with an earlier SVD of the library).
"""

import json
import math
import os
import subprocess
import sys
import textwrap

import pytest

from hetero_h import experiment as ex

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import jax
    jax.config.update("jax_enable_x64", True)
    from hetero_h import experiment as ex

    out = Path(sys.argv[1])
    nl = ex.load_experiment("noise_level")
    cal = ex.load_experiment("calibration")
    cfg_nl = nl.Config(ns=(8,), sigmas=(1.0,), unequal=((0.5, 1.0),),
                       scene_types=("well_spread", "strong_perspective"), scenes=2,
                       trials=((8, 8),), mode="test")
    cfg_cal = cal.Config(n_fits=(8,), synthetic=(("well_spread", 1.0),), scenes=2, trials=8,
                         real_n_fits=(8,), sequences=("nese",), real_trials=8, chunk=8,
                         mode="test")
    reps = {
        "noise_level": nl.main(out / "noise_level", quick=True, config=cfg_nl),
        "noise_level_again": nl.main(out / "noise_level", quick=True, config=cfg_nl),
        "calibration": cal.main(out / "calibration", quick=True, config=cfg_cal),
    }
    summary = {
        k: {"type": type(r).__name__, "name": r.name, "rows": [[c.claim, c.measured, c.holds]
            for c in r.rows], "figures": [str(f) for f in r.figures],
            "results_path": str(r.results_path)}
        for k, r in reps.items()
    }
    (out / "summary.json").write_text(json.dumps(summary))
    """
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments_b")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return json.loads((out / "summary.json").read_text())


def _finite(v) -> bool:
    if isinstance(v, dict):
        return all(_finite(x) for x in v.values())
    if isinstance(v, (list, tuple)):
        return all(_finite(x) for x in v)
    if isinstance(v, float):
        return math.isfinite(v)
    return True


def _check_report(rep, name):
    assert rep["type"] == "ExperimentReport" and rep["name"] == name
    assert rep["rows"] and all(isinstance(c, str) and m for c, m, _ in rep["rows"])
    assert rep["figures"]
    for fig in rep["figures"]:
        assert os.path.getsize(fig) > 1000
    doc = json.loads(open(rep["results_path"], encoding="utf-8").read())
    assert doc["name"] == name and "commit" in doc["code"] and doc["seed"] is not None
    return doc


def test_noise_level_tiny(runs):
    doc = _check_report(runs["noise_level"], "noise_level")
    rows = doc["results"]["rows"]
    assert len(rows) == 2 * 2  # scene types × (1 i.i.d. + 1 unequal setting)
    assert _finite(rows)
    for r in rows:
        assert 0.5 < r["ratio"]["eq40_sigma2"] < 1.5  # σ̂/σ of eq. 40, even with 8 trials
    # resumable: the second call read the finished checkpoints and got the same numbers
    again = json.loads(open(runs["noise_level_again"]["results_path"], encoding="utf-8").read())
    assert again["results"]["rows"][0]["ratio"] == rows[0]["ratio"]


def test_calibration_tiny(runs):
    doc = _check_report(runs["calibration"], "calibration")
    res = doc["results"]
    (r,) = res["synthetic"]
    assert _finite(r)
    assert r["nees_sigma_hat"]["reference"]["mean"] == pytest.approx(2 * 8 / 6)
    assert 0.5 < r["nees_sigma_true"]["mean"] < 5.0
    if "skipped" in res["real"]:
        assert "not found" in res["real"]["skipped"]
    else:
        (rr,) = res["real"]["rows"]
        assert rr["planes"] >= 1 and _finite(rr["all"])


def test_references():
    cal = ex.load_experiment("calibration")
    ref = cal.f_reference(8)
    assert ref["mean"] == pytest.approx(2 * 8 / 6)
    assert ref["median"] == pytest.approx(8 * (2 ** (2 / 8) - 1))  # k (2^{2/k} − 1)
    chi = cal.f_reference(None)
    assert chi["mean"] == pytest.approx(2.0) and chi["median"] == pytest.approx(2 * math.log(2))
    nl = ex.load_experiment("noise_level")
    assert nl.jensen_factor(8) == pytest.approx(0.9693, abs=1e-4)  # E sqrt(χ²_k / k)
    assert nl.jensen_factor(400) == pytest.approx(1 - 1 / 1600, abs=1e-5)
