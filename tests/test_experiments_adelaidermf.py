"""Smoke test of the experiment `adelaidermf` on two sequences at a tiny fold count: it runs, its
outputs exist and are finite, the cleaned points are a subset of the plane's distinct points,
and the clean-up is deterministic. Skipped without the AdelaideRMF data.

One subprocess with a hard timeout (`_experiment_runs.run_script`). Compile budget: one
joint shape (2 planes × 8 points, the weighted route), the normalised DLT at 8 points, one
trimming bucket (128) and the calibration experiment's trial function at n_fit = 8.
"""

import os
import textwrap

import numpy as np
import pytest
from _experiment_runs import finite, load, run_script

from hetero_h.datasets import adelaidermf_dir

SEQUENCES = ("library", "nese")  # 2 planes each, ≤ 128 points per plane

SCRIPT = textwrap.dedent(
    f"""
    import json, sys
    from pathlib import Path
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from hetero_h import experiment as ex

    out = Path(sys.argv[1])
    rmf = ex.load_experiment("adelaidermf")
    cfg = rmf.Config(sequences={SEQUENCES!r}, folds=2, reps=1, n_grid=(8,), single=("normalized_dlt",),
                     joint=("weighted",), calib_n_fits=(8,), calib_trials=8, calib_chunk=8,
                     figure_sequences=("library",), mode="test")
    rep = rmf.main(out / "adelaidermf", quick=True, config=cfg)
    again = [rmf.clean_sequence(s, cfg.k) for s in cfg.sequences]
    summary = {{
        "rows": [[c.claim, c.measured, c.holds] for c in rep.rows],
        "figures": [str(f) for f in rep.figures], "results_path": str(rep.results_path),
        "again": [[np.flatnonzero(p["keep"]).tolist() for p in s["planes"]] for s in again],
        "distinct": [[p["n_distinct"] for p in s["planes"]] for s in again],
    }}
    (out / "summary.json").write_text(json.dumps(summary))
    """
)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    try:
        adelaidermf_dir()
    except FileNotFoundError:
        pytest.skip("AdelaideRMF data not found (set HETERO_H_DATA)")
    return run_script(SCRIPT, tmp_path_factory.mktemp("adelaidermf"), timeout=900)


def test_outputs_exist_and_are_finite(run):
    assert len(run["figures"]) == 3
    for f in run["figures"]:
        assert os.path.getsize(f) > 10_000
    doc = load(run["results_path"])
    res = doc["results"]
    cells = res["heldout"]["cells"]
    # 2 sequences × 2 planes × (normalised DLT, weighted) at n = 8
    assert {(c["sequence"], c["plane"], c["method"]) for c in cells} == {
        (s, j, m) for s in SEQUENCES for j in (0, 1) for m in ("normalized_dlt", "weighted")}
    for c in cells:
        assert c["failures"] == 0 and c["evaluated"] == c["points"]  # every point held out once
        assert finite(c) and c["e_median"] > 0 and c["nees_median"] > 0
    assert finite(res["summary"]) and finite(res["noise"]) and finite(res["calibration_rerun"])
    assert res["summary"]["ratios"] and res["summary"]["calibration"]
    assert len(run["rows"]) >= 5 and all(m for _, m, _ in run["rows"])



def _coverages(d):
    return [d[f"coverage{p}"] for p in (90, 95, 99)]


def test_coverage_fields(run):
    """Coverage of the 90/95/99 % ellipses: in [0, 1] and ordered, per held-out cell (with the
    σ̂ dof of the cell), pooled in the summary, and for the three variants of the calibration
    rerun (duplicates, deduplicated, cleaned); the claim rows quote them."""
    res = load(run["results_path"])["results"]
    groups = [c for c in res["heldout"]["cells"] if c["nees_points"]] + res["summary"]["calibration"]
    groups += [r for v in ("duplicates", "raw", "cleaned") for r in res["calibration_rerun"][v]]
    for d in groups:
        c = _coverages(d)
        assert all(0.0 <= v <= 1.0 for v in c) and c[0] <= c[1] <= c[2], d
    for c in res["heldout"]["cells"]:
        assert c["nees_dof"] == (2 * c["n"] - 8 if c["method"] == "normalized_dlt" else 2 * c["m"] * (c["n"] - 4))
    (dup,), (raw,) = res["calibration_rerun"]["duplicates"], res["calibration_rerun"]["raw"]
    assert dup["points"] >= raw["points"]  # the duplicates are held out too
    measured = " ".join(m for _, m, _ in run["rows"])
    assert "coverage 90/95/99 %" in measured and "with duplicates" in measured


def test_cleanup_subset_and_deterministic(run):
    res = load(run["results_path"])["results"]
    for s, again, distinct in zip(res["cleanup"], run["again"], run["distinct"], strict=True):
        for p, keep2, nd in zip(s["planes"], again, distinct, strict=True):
            kept = np.asarray(p["kept_rows"])
            assert p["n_distinct"] == nd <= p["n_raw"]
            assert kept.size == p["n_clean"] and np.all((0 <= kept) & (kept < nd))
            assert np.all(np.diff(kept) > 0)  # a subset, in order, no repeats
            assert kept.tolist() == keep2  # the same rule on the same data: the same points
            assert p["sigma_clean"] <= p["sigma_raw"] and p["converged"]
