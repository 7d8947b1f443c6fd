"""Smoke tests of the experiments `multiplane_synthetic`, `translation_direction` and
`rank4_claims` at tiny size: they run, write their results (JSON) and figures (PNG), the claim
rows are there, the numbers are sane, and re-plotting from the saved JSON works.

The three `main`s run in one subprocess with a hard timeout (the one-thread XLA pool must be
chosen before JAX's backend starts; see `tests/test_experiments_a.py`). Every configuration
uses 4 planes of 20 points, so the estimators compile once for all three.
"""

import json
import math
import os
import textwrap

import pytest
from _experiment_runs import check_claims, number, run_script

from hetero_h import experiment as ex

NAMES = ("multiplane_synthetic", "translation_direction", "rank4_claims")

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import jax
    jax.config.update("jax_enable_x64", True)
    from hetero_h import experiment as ex

    out = Path(sys.argv[1])
    cfgs = {
        "multiplane_synthetic": dict(protocol_scenes=2, m_values=[], m_scenes=0, sigmas=[0.5], sigma_scenes=1,
                                     points=20, methods=["independent", "svd", "translation", "weighted", "ml"],
                                     timing=False, quick=True),
        "translation_direction": dict(m_values=[4], sigmas=[0.3], scenes=1, points=20, quick=True),
        "rank4_claims": dict(noise_free_scenes=1, scenes=2, m_values=[4], sigma=1.0, points=20, quick=True),
    }
    summary = {}
    for name, cfg in cfgs.items():
        mod = ex.load_experiment(name)
        rep = mod.main(out / name, quick=True, cfg=cfg)
        doc = ex.load_results(rep.results_path)
        rdir = out / name / "replot"
        rdir.mkdir(parents=True)
        replot = mod.ex.plot_module(mod.__file__).plot(doc["results"], doc["config"], rdir)
        summary[name] = {
            "type": type(rep).__name__, "name": rep.name, "text": rep.text,
            "rows": [[c.claim, c.measured, c.holds] for c in rep.rows],
            "figures": [str(f) for f in rep.figures], "replot": [str(f) for f in replot],
            "results_path": str(rep.results_path),
        }
    (out / "summary.json").write_text(json.dumps(summary))
    """
)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return run_script(SCRIPT, tmp_path_factory.mktemp("experiments_rank4"))


def _finite(v) -> bool:
    if isinstance(v, dict):
        return all(_finite(x) for k, x in v.items() if not k.endswith("_error"))
    if isinstance(v, (list, tuple)):
        return all(_finite(x) for x in v)
    if isinstance(v, float):
        return math.isfinite(v)
    return True


def test_discovered_with_docstring_and_command():
    found = {e.name: e for e in ex.list_experiments()}
    for name in NAMES:
        assert name in found and found[name].description
        assert f"hetero-h experiment {name}" in found[name].doc


@pytest.mark.parametrize("name", NAMES)
def test_outputs_exist(runs, name):
    rep = runs[name]
    assert rep["type"] == "ExperimentReport" and rep["name"] == name
    assert rep["rows"] and all(isinstance(c, str) and c and m for c, m, _ in rep["rows"])
    assert "|" in rep["text"]
    for fig in rep["figures"] + rep["replot"]:
        assert fig.endswith(".png") and os.path.getsize(fig) > 1000
    assert len(rep["replot"]) == len(rep["figures"])
    doc = json.loads(open(rep["results_path"], encoding="utf-8").read())
    assert doc["name"] == name and doc["seed"] is not None and doc["config"]["quick"] is True
    assert doc["results"]["cells"]


def test_multiplane_numbers_are_sane(runs):
    doc = json.loads(open(runs["multiplane_synthetic"]["results_path"], encoding="utf-8").read())
    for c in doc["results"]["cells"]:
        for k in ("independent", "weighted", "ml"):
            assert c[f"{k}_status"] == 0 and 0 < c[f"{k}_mse"] < 10 * c["sigma"] ** 2
        # the consistent fits beat the independent DLT on these draws only on average; they
        # must at least be within the same order
        assert c["weighted_mse"] < 3 * c["independent_mse"]


def test_translation_and_claims_numbers_are_sane(runs):
    doc = json.loads(open(runs["translation_direction"]["results_path"], encoding="utf-8").read())
    assert _finite(doc["results"])
    for c in doc["results"]["cells"]:
        assert all(0 <= c[f"{k}_deg"] <= 90 for k in ("plain", "wlra", "weighted", "ml"))
    doc = json.loads(open(runs["rank4_claims"]["results_path"], encoding="utf-8").read())
    assert _finite(doc["results"])
    for c in doc["results"]["noise_free"]:
        assert c["sv"][4] < 1e-12 and c["t_deg"] < 1e-6


#: a verdict the quick run's 1–2 scenes cannot settle (its number is checked instead)
EITHER = (True, False)

# The verdicts the quick configurations above must give, row by row (None: an illustration, or
# too few scenes for the experiment to give one).
CLAIMS = {
    "multiplane_synthetic": [
        ("SPEC §5: joint ML removes about 21% of the independent error", None),  # s.e. > 0.01
        ("SPEC §5: \"weighted\" (report covariances only) reaches the joint ML accuracy", True),
        ("\"weighted\" at ≤ 1/10 of the time of ML", None),  # timing=False
        ("§1, §3.1: no gain from the plain rank-4 projection with 4 planes", True),
        ("SPEC §5: the unweighted translation route is worse than independent DLT", EITHER),
        ("§1: the more planes, the more consistency helps", None),  # one m only
        ("first-order regime: the ML / independent ratio does not depend on σ", None),  # 1 scene at σ = 0.5
    ],
    "translation_direction": [
        ("§3.2.1 / SPEC §5: t from M by plain SVD is very noise-sensitive", EITHER),  # one scene
        ("SPEC §5: weighting is essential for t", True),
        ("§3.2.1, App. A: the weighted rank-3 approximation of M improves t over plain SVD", True),
        ("the weighted (η-space) fit gives the ML direction", True),
    ],
    "rank4_claims": [
        ("§2: the homographies of m planes span 4 dimensions (noise-free, m = 6)", True),
        ("§3.2, eq. 9: M has rank 3 and its null space gives t exactly (noise-free)", True),
        ("§3.1: the SVD subspace contains every h_i (noise-free)", True),
        ("SPEC §5: joint-frame singular values of the homography matrix", None),
        ("§1, §3.1: no gain from the plain rank-4 projection with 4 planes", True),
        ("§4.2 / SPEC §5: the constrained DLT gains with the true subspace", True),
        ("SPEC §5: weighting is the whole point", True),
    ],
}


def test_multiplane_claims(runs):
    meas = check_claims(runs["multiplane_synthetic"]["rows"], CLAIMS["multiplane_synthetic"])
    # joint ML gains on the independent DLT (SPEC §5: 0.793; 2 scenes here, s.e. ≈ 0.03)
    assert 0.6 < number(meas[0], r"^{} ±") < 0.95
    assert abs(number(meas[1], r"m=4: {} ±") - 1) < 0.01  # weighted ≈ ML
    assert number(meas[3], r"svd / independent {} ±") == 1.0  # 4 planes: the projection is the identity
    assert number(meas[4], r"translation / independent {} ±") > 1.0  # the unweighted route loses


def test_translation_direction_claims(runs):
    meas = check_claims(runs["translation_direction"]["rows"], CLAIMS["translation_direction"])
    # at σ = 1 px the plain SVD's t is off by about 17.5° (SPEC §5), the weighted fit's by far less
    plain = number(meas[0], r"σ=1: {}°")
    assert 0.5 * 17.5 < plain < 2 * 17.5
    assert number(meas[1], r"σ=1: [\d.]+° → {}°") < 0.5 * plain
    w, ml = number(meas[3], r"σ=1: {}° vs"), number(meas[3], r"σ=1: [\d.]+° vs {}°")
    assert abs(w - ml) <= 0.1 * ml + 0.05


def test_rank4_claims(runs):
    meas = check_claims(runs["rank4_claims"]["rows"], CLAIMS["rank4_claims"])
    assert number(meas[0], r"σ5/σ1 ≤ {},") < 1e-12 < number(meas[0], r"σ4/σ1 ≥ {} over")
    assert number(meas[2], r"residual ≤ {}") < 1e-12
    assert abs(number(meas[4], r"= {}") - 1) < 1e-6
    # SPEC §5: true subspace < 1 < true t; plain translation route ≫ 1 > weighted
    assert number(meas[5], r"true subspace {} ±") < 1 < number(meas[5], r"true t {} ±")
    assert number(meas[6], r"^{} ±") > 2 and number(meas[6], r"vs {} ±") < 1
