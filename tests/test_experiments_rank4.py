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
from _experiment_runs import run_script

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
    assert all(h in (True, False, None) for _, _, h in rep["rows"])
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
    rows = {r[0]: r[2] for r in runs["rank4_claims"]["rows"]}
    assert rows["§1, §3.1: no gain from the plain rank-4 projection with 4 planes"] is True
