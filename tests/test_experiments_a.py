"""Smoke tests of the experiments `covariance_validity`, `noise_free_substitution` and
`normalization_terms` at tiny size: they run, write their results (JSON) and figures (PNG), the
claim rows are there, the numbers are finite, and re-plotting from the saved JSON works.

The three `main`s run in one subprocess with a hard timeout: XLA's multi-threaded Eigen pool on
CPU intermittently wedged on jax 0.10.2 (a `jit(vmap)` call never returned), the experiments
choose the single-threaded pool, and that flag only acts before JAX's backend starts, which in
this pytest process has already happened.
"""

import json
import math
import os
import subprocess
import sys
import textwrap

import pytest

from hetero_h import experiment as ex

NAMES = ("covariance_validity", "noise_free_substitution", "normalization_terms")

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    import jax
    jax.config.update("jax_enable_x64", True)
    from hetero_h import experiment as ex

    out = Path(sys.argv[1])
    cfgs = {
        "covariance_validity": dict(scenes=["spread20"], scenes_per_preset=1, sigmas=[0.05, 1.0],
                                    trials=64, chunk_size=64, quick=True),
        "noise_free_substitution": dict(scenes=["spread20"], scenes_per_preset=1, sigmas=[0.05, 1.0],
                                        trials_diag=8, trials_mc=64, chunk_size=64, quick=True),
        "normalization_terms": dict(scenes=["spread20"], scenes_per_preset_a=1, sigmas_a=[0.1, 1.0],
                                    trials_a=4, scenes_per_preset_b=2, sigmas_b=[1.0], trials_b=32,
                                    chunk_size=32, quick=True),
    }
    summary = {}
    for name, cfg in cfgs.items():
        mod = ex.load_experiment(name)
        rep = mod.main(out / name, quick=True, cfg=cfg)
        doc = ex.load_results(rep.results_path)
        rdir = out / name / "replot"
        rdir.mkdir(parents=True)
        replot = ex.plot_module(mod.__file__).plot(doc["results"], doc["config"], rdir)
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
    out = tmp_path_factory.mktemp("experiments_a")
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(out)], env=env, capture_output=True,
                          text=True, timeout=240)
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


def test_discovered_with_docstring_and_command():
    found = {e.name: e for e in ex.list_experiments()}
    for name in NAMES:
        assert name in found
        assert found[name].description
        assert f"hetero-h experiment {name}" in found[name].doc


@pytest.mark.parametrize("name", NAMES)
def test_outputs_exist_and_are_finite(runs, name):
    rep = runs[name]
    assert rep["type"] == "ExperimentReport" and rep["name"] == name
    assert rep["rows"] and all(isinstance(c, str) and c and m for c, m, _ in rep["rows"])
    assert all(h in (True, False, None) for _, _, h in rep["rows"])
    assert "|" in rep["text"]  # the markdown table(s)
    for fig in rep["figures"] + rep["replot"]:
        assert fig.endswith(".png") and os.path.getsize(fig) > 1000
    assert len(rep["replot"]) == len(rep["figures"])
    doc = json.loads(open(rep["results_path"], encoding="utf-8").read())
    assert doc["name"] == name and doc["seed"] is not None and "commit" in doc["code"]
    assert doc["config"]["quick"] is True
    res = doc["results"]
    cells = [k for k in res if k.startswith("cells")]
    assert cells and all(res[k] for k in cells)
    assert _finite(res), f"{name}: non-finite numbers in the results"


def test_covariance_validity_numbers_are_sane(runs):
    doc = json.loads(open(runs["covariance_validity"]["results_path"], encoding="utf-8").read())
    cells = doc["results"]["cells"]
    assert {c["estimator"] for c in cells} == {"dlt2", "dlt3", "ndlt2", "ndlt3"}
    assert {c["rep"] for c in cells} == {"norm", "raw"}
    for c in cells:
        assert c["n"] + c["n_failed"] == 64
        assert c["tr_pred"] > 0 and c["trace_ratio"] > 0 and c["trace_ratio_se"] > 0
    # at σ = 0.05 px the first-order covariance of the normalised DLT is right (64 trials: ±35 %)
    for c in cells:
        if c["sigma"] == 0.05 and c["estimator"] == "ndlt2" and c["rep"] == "norm":
            assert 0.65 < c["trace_ratio"] < 1.35


def test_noise_free_substitution_numbers_are_sane(runs):
    doc = json.loads(open(runs["noise_free_substitution"]["results_path"], encoding="utf-8").read())
    for c in doc["results"]["cells"]:
        assert len(c["m26_approx_median"]) == 8 and len(c["m26_exact_median"]) == 8
        assert all(v >= 0 for v in c["m26_approx_median"])
        for rep in ("norm", "raw"):
            assert c[f"shrink_pred_{rep}"] > 0 and c[f"var_pred_{rep}"] > 0
        assert c["mc_floor"] > 0 and c["subst_approx_median"] >= 0


def test_normalization_terms_numbers_are_sane(runs):
    doc = json.loads(open(runs["normalization_terms"]["results_path"], encoding="utf-8").read())
    res = doc["results"]
    for s in res["scenes_a"]:
        assert s["tT_noise_free_approx"] < 1e-10 and s["tT_noise_free_exact"] < 1e-10
    for c in res["cells_a"]:
        assert c["tT_approx_max"] < 1e-10  # eq. 16: the T-terms cancel identically
        assert c["tT_exact_median"] > 0 and c["exact_vs_autodiff_max"] < 1e-8
    for c in res["cells_b"]:
        assert c["isotropic_transfer_rms"] > 0 and c["per_axis_mad_vs_isotropic_norm"] > 0
