"""Smoke tests of the experiments `noise_level` and `calibration` at tiny size: they run, write
their results and figures, the claim rows are there and the numbers are finite.

The two `main`s run in one subprocess with a hard timeout (`_experiment_runs.run_script`; batched
fits of this kind hung on jax 0.10.2 CPU with an earlier SVD of the library). Statistical bounds
are `K` Monte Carlo standard errors as computed by the experiment (`K = 4`: a two-sided normal
tail of 6e-5 per check).
"""

import math
import os
import textwrap

import pytest
from _experiment_runs import finite, load, run_script

from hetero_h import experiment as ex

K = 4.0  # statistical bounds: K standard errors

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
    return run_script(SCRIPT, tmp_path_factory.mktemp("experiments_b"))


def _check_report(rep, name):
    assert rep["type"] == "ExperimentReport" and rep["name"] == name
    assert rep["rows"] and all(isinstance(c, str) and m for c, m, _ in rep["rows"])
    assert rep["figures"]
    for fig in rep["figures"]:
        assert os.path.getsize(fig) > 1000
    doc = load(rep["results_path"])
    assert doc["name"] == name and "commit" in doc["code"] and doc["seed"] is not None
    return doc


def test_noise_level_tiny(runs):
    doc = _check_report(runs["noise_level"], "noise_level")
    rows = doc["results"]["rows"]
    assert len(rows) == 2 * 2  # scene types × (1 i.i.d. + 1 unequal setting)
    assert finite(rows)
    for r in rows:
        # σ̂² of eq. 40 is unbiased, so mean σ̂/σ is the Jensen factor E√(χ²ₖ/k), k = 2n − 8, within
        # K s.e. (2 scenes × 8 trials: s.e. ≈ 0.06); that s.e. is the spread of 2n − 8 dof:
        # sd(σ̂/σ) per fit ≈ 1/√(2k) = 0.25, up to a factor 2 (a variance from 16 fits has a
        # relative sd of ≈ 0.35, the sd ≈ 0.18: factor 2 is > 5 of those)
        b = r["ratio"]["eq40_sigma2"] - r["jensen"]
        se = r["ratio_se"]["eq40_sigma2"]
        assert abs(b) < K * se
        assert se < 2.0 / math.sqrt(2 * r["dof"]) / math.sqrt(r["scenes"] * r["trials_per_scene"])
        assert r["jensen"] == pytest.approx(0.9693, abs=1e-4)
    # resumable: the second call read the finished checkpoints and got the same numbers
    again = load(runs["noise_level_again"]["results_path"])
    assert again["results"]["rows"][0]["ratio"] == rows[0]["ratio"]


def test_calibration_tiny(runs):
    doc = _check_report(runs["calibration"], "calibration")
    res = doc["results"]
    (r,) = res["synthetic"]
    assert finite(r)
    assert r["nees_sigma_hat"]["reference"]["mean"] == pytest.approx(2 * 8 / 6)
    # NEES with the true σ is χ²₂ (mean 2, median 2 ln 2) and with σ̂ from the 8 fitted points
    # 2·F(2, 8) (median 8(2^{1/4} − 1)), each within K of its s.e. over whole trials (2 scenes × 8
    # trials). Not the mean of 2·F(2, 8): heavy-tailed, its s.e. from 16 trials is not reliable.
    t, h = r["nees_sigma_true"], r["nees_sigma_hat"]
    assert abs(t["mean"] - 2.0) < K * t["mean_se"]
    assert abs(t["median"] - 2 * math.log(2)) < K * t["median_se"]
    assert h["reference"]["median"] == pytest.approx(8 * (2 ** 0.25 - 1))
    assert abs(h["median"] - h["reference"]["median"]) < K * h["median_se"]
    for s in (t, h):
        _check_coverage(s)
    if "skipped" in res["real"]:
        assert "not found" in res["real"]["skipped"]
    else:
        (rr,) = res["real"]["rows"]
        assert rr["planes"] >= 1 and finite(rr["all"])
        _check_coverage(rr["all"])
    measured = " ".join(m for _, m, _ in runs["calibration"]["rows"])
    assert "coverage 90/95/99 %: " in measured


def _check_coverage(s):
    """Coverage fractions in [0, 1], ordered 90 ≤ 95 ≤ 99 (nested ellipses), quantiles too."""
    c = [s[f"coverage{p}"] for p in (90, 95, 99)]
    assert all(0.0 <= v <= 1.0 for v in c) and c[0] <= c[1] <= c[2]
    q = [s["reference"][f"q{p}"] for p in (90, 95, 99)]
    assert q[0] < q[1] < q[2]


def test_coverage_direct():
    """`coverage` against a direct count on a small case: χ²₂ quantiles 4.605 / 5.991 / 9.210
    (−2 ln(1 − p)), NEES 1, 5, 7, 10 → 1/4, 2/4, 3/4; 2·F(2, 8) has wider ellipses; and
    `summarize` pools the held-out points only."""
    import numpy as np
    from scipy import stats

    cal = ex.load_experiment("calibration")
    ref = cal.quantiles(None)
    for p in (90, 95, 99):
        assert ref[f"q{p}"] == pytest.approx(-2 * math.log(1 - p / 100))
    assert cal.coverage(np.array([1.0, 5.0, 7.0, 10.0]), ref) == {
        "coverage90": 0.25, "coverage95": 0.5, "coverage99": 0.75}
    f8 = cal.quantiles(8)
    assert f8["q99"] == pytest.approx(2 * stats.f.ppf(0.99, 2, 8)) and f8["q99"] > ref["q99"]
    nees = np.array([[1.0, 5.0, 7.0, 10.0, 50.0], [10.0, 7.0, 5.0, 1.0, 0.1]])
    held = np.array([[True] * 4 + [False]] * 2)
    s = cal.summarize(nees, held, cal.f_reference(None))
    assert (s["coverage90"], s["coverage95"], s["coverage99"]) == (0.25, 0.5, 0.75)
    assert cal.coverage_text(s) == "0.250 / 0.500 / 0.750"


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
