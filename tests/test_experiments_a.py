"""Smoke tests of the experiments `covariance_validity`, `noise_free_substitution` and
`normalization_terms` at tiny size: they run, write their results (JSON) and figures (PNG), the
claim rows are there, the numbers are finite, and re-plotting from the saved JSON works.

The three `main`s run in one subprocess with a hard timeout (`_experiment_runs.run_script`).
Statistical bounds are `K` Monte Carlo standard errors of the quantity itself, as computed by the
experiment (`K = 4`: a two-sided normal tail of 6e-5 per check).
"""

import math
import os
import textwrap

import pytest
from _experiment_runs import check_claims, finite, load, number, run_script

from hetero_h import experiment as ex

K = 4.0  # statistical bounds: K standard errors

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
    return run_script(SCRIPT, tmp_path_factory.mktemp("experiments_a"))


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
    assert "|" in rep["text"]  # the markdown table(s)
    for fig in rep["figures"] + rep["replot"]:
        assert fig.endswith(".png") and os.path.getsize(fig) > 1000
    assert len(rep["replot"]) == len(rep["figures"])
    doc = load(rep["results_path"])
    assert doc["name"] == name and doc["seed"] is not None and "commit" in doc["code"]
    assert doc["config"]["quick"] is True
    res = doc["results"]
    cells = [k for k in res if k.startswith("cells")]
    assert cells and all(res[k] for k in cells)
    assert finite(res), f"{name}: non-finite numbers in the results"


def test_covariance_validity_numbers_are_sane(runs):
    res = load(runs["covariance_validity"]["results_path"])["results"]
    cells = res["cells"]
    (scene,) = res["scenes"]
    assert {c["estimator"] for c in cells} == {"dlt2", "dlt3", "ndlt2", "ndlt3"}
    assert {c["rep"] for c in cells} == {"norm", "raw"}
    for c in cells:
        assert c["n"] + c["n_failed"] == 64
        # the predicted trace is σ² times the unit-noise one recorded per scene, the ratio is MC/pred
        assert c["tr_pred"] == pytest.approx(c["sigma"] ** 2 * scene["tr_pred_unit"][c["rep"]][c["estimator"]],
                                             rel=1e-12)
        assert c["trace_ratio"] == pytest.approx(c["tr_mc"] / c["tr_pred"], rel=1e-12)
    # at σ = 0.05 px the first-order covariance of the normalised DLT is right: the trace ratio is 1
    # within K of its MC standard errors (first-order bias O(σ²) ≈ 1e-3, far below one s.e.), and
    # that s.e. is the size expected of 64 trials: ≤ sqrt(2/n) for Gaussian errors (all variance in
    # one direction), up to a factor 2 for the noise of a fourth-moment estimate from 64 trials
    small = [c for c in cells if c["sigma"] == 0.05 and c["estimator"] in ("ndlt2", "ndlt3") and c["rep"] == "norm"]
    assert len(small) == 2
    for c in small:
        assert abs(c["trace_ratio"] - 1.0) < K * c["trace_ratio_se"]
        assert c["trace_ratio_se"] < 2.0 * math.sqrt(2 / c["n"]) * c["trace_ratio"]
        assert abs(c["rms_ratio"] - 1.0) < K * c["rms_ratio_se"]


def test_noise_free_substitution_numbers_are_sane(runs):
    doc = load(runs["noise_free_substitution"]["results_path"])
    for c in doc["results"]["cells"]:
        assert len(c["m26_approx_median"]) == 8 and len(c["m26_exact_median"]) == 8
        # the median over all directions lies between the per-direction medians (equal groups)
        assert min(c["m26_approx_median"]) <= c["m26_approx_pooled_median"] <= c["m26_approx_worst_median"]
        assert max(c["m26_approx_median"]) == c["m26_approx_worst_median"]
        assert c["err_noisefree_debiased"] <= c["err_noisefree"]
        if c["sigma"] == 0.05 and c["estimator"] == "ndlt2":
            # the radial correction (eq. 27–29) predicts the along-h shrink and variance of the MC,
            # within K of their MC standard errors, in both representations
            for rep in ("norm", "raw"):
                assert abs(c[f"shrink_mc_{rep}"] - c[f"shrink_pred_{rep}"]) < K * c[f"shrink_mc_se_{rep}"]
                assert abs(c[f"var_mc_{rep}"] - c[f"var_pred_{rep}"]) < K * c[f"var_mc_se_{rep}"]


def test_normalization_terms_numbers_are_sane(runs):
    res = load(runs["normalization_terms"]["results_path"])["results"]
    for s in res["scenes_a"]:
        assert s["tT_noise_free_approx"] < 1e-10 and s["tT_noise_free_exact"] < 1e-10
    for c in res["cells_a"]:
        assert c["tT_approx_max"] < 1e-10  # eq. 16: the T-terms cancel identically
        assert c["tT_exact_median"] > 0 and c["exact_vs_autodiff_max"] < 1e-8
    for c in res["cells_b"]:
        # RMS values are the square roots of the mean squares, the ratios those of the variants
        for name in ("isotropic", "per_axis_mad", "per_axis_rms"):
            assert c[f"{name}_transfer_rms"] == pytest.approx(math.sqrt(c[f"{name}_transfer_ms"]), rel=1e-12)
            assert c[f"{name}_norm_rms"] == pytest.approx(math.sqrt(c[f"{name}_norm_mse"]), rel=1e-12)
        for name in ("per_axis_mad", "per_axis_rms"):
            ratio = c[f"{name}_vs_isotropic_norm"]
            assert ratio == pytest.approx(c[f"{name}_norm_rms"] / c["isotropic_norm_rms"], rel=1e-12)
            # the report's claim (§4.1): per-axis scaling is no more accurate than isotropic, i.e.
            # the paired RMS ratio is not below 1 by more than K of its s.e.
            assert ratio > 1.0 - K * c[f"{name}_vs_isotropic_norm_se"]


# The verdicts the quick configurations above must give, row by row. A False is a measured
# result of that configuration, not a failure: e.g. eq. 26 is 0.074 > 0.01 at σ = 1 px, and the
# radial correction does not fit the raw DLT (variance ratio ≈ 8).
CLAIMS = {
    "covariance_validity": [
        ("First-order covariance of the normalised DLT, 2 rows agrees with Monte Carlo at σ = 1 px", True),
        ("First-order covariance of the normalised DLT, 3 rows agrees with Monte Carlo at σ = 1 px", True),
        ("§5 assumes small noise: the first-order covariance is exact as σ → 0 — normalised DLT", True),
        ("§5 assumes small noise: the first-order covariance is exact as σ → 0 — raw DLT (pixels)", True),
        ("Range of validity of the first-order analysis (illustration", None),
        ("Three rows per match (eq. 10) re-weight the equations and cost accuracy", True),
    ],
    "noise_free_substitution": [
        ("Eq. 26 < 0.01 for i < 9", False),  # normalised DLT: σ = 1 px is beyond 0.01
        ("Eq. 26 < 0.01 for i < 9", False),  # raw DLT
        ("The 9th direction is 'quite another matter'", True),
        ("Radial correction (eq. 27–29)", True),  # normalised DLT
        ("Radial correction (eq. 27–29)", False),  # raw DLT: variance along h off by a factor > 1.2
        ("The covariance from the noisy data can replace the one at the noise-free data", True),
        ("The covariance from the noisy data can replace the one at the noise-free data", False),
    ],
    "normalization_terms": [
        ("At noise-free data the data dependence of T, T' has no first-order effect", True),
        ("§5.2: T and T' depend on the measurements", False),  # the report's claim, refuted
        ("With the exact inner derivative the T-terms are zero at noise-free data and grow", True),
        ("Effect of the T-terms on the covariance at noisy data", True),
        ("Isotropic normalisation (eq. 12, §4.1) is the right choice", True),
        ("Isotropic normalisation (eq. 12, §4.1) is the right choice", True),
    ],
}


def _rows(runs, name):
    rows = runs[name]["rows"]
    check_claims(rows, CLAIMS[name])
    return [m for _, m, _ in rows]


def test_covariance_validity_claims(runs):
    meas = _rows(runs, "covariance_validity")
    cells = load(runs["covariance_validity"]["results_path"])["results"]["cells"]
    for row, est in zip(meas[:2], ("ndlt2", "ndlt3"), strict=True):
        (c,) = [c for c in cells if c["sigma"] == 1.0 and c["estimator"] == est and c["rep"] == "norm"]
        # the row reports this cell's trace ratio, and it is 1 within K of its s.e.
        assert number(row, r"tr\(C_pred\) {}") == pytest.approx(c["trace_ratio"], abs=5e-4)
        assert abs(c["trace_ratio"] - 1.0) < K * c["trace_ratio_se"]
    # three rows cost accuracy: the first-order trace grows (by ~15 % on spread20)
    assert 1.0 < number(meas[5], r"3 rows / 2 rows: {}") < 1.5


def test_noise_free_substitution_claims(runs):
    meas = _rows(runs, "noise_free_substitution")
    # eq. 26 for the normalised DLT: below 0.01 at σ = 0.05 px, above at σ = 1 px (∝ σ)
    lo, hi = number(meas[0], r"spread20: {},"), number(meas[0], r"spread20: [\d.e-]+, {}")
    assert lo < 0.01 < hi
    # the radial correction predicts the along-h shrink of the normalised DLT to 10 %
    assert abs(number(meas[3], r"normalised coordinates: shrink MC/E\(c\) {}") - 1) < 0.1
    assert number(meas[5], r"‖C̃−C₀‖/‖C₀‖ {}") < 0.1 < number(meas[6], r"‖C̃−C₀‖/‖C₀‖ {}")


def test_normalization_terms_claims(runs):
    meas = _rows(runs, "normalization_terms")
    assert number(meas[0], r"≤ {} over") < 1e-10
    # 2 rows: the T-terms are O(σ²) (slope 2), 3 rows O(σ) (slope 1), over σ = 0.1 … 1 px
    assert 1.7 < number(meas[2], r"2 rows {} \(i\.e") < 2.3
    assert 0.7 < number(meas[2], r"3 rows {} \(median") < 1.3
    assert number(meas[3], r"jacfwd‖ ≤ {} over") < 1e-10
    for row in meas[4:]:  # per-axis / isotropic RMS ≥ 0.995 (the claim's own threshold)
        assert number(row, r"σ=1: {}") >= 0.995
