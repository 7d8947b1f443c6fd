"""Smoke test of the experiment `robust` at tiny size: it runs, writes its results (JSON) and
figure (PNG), the claim rows are there, the numbers are sane, and re-plotting works. The
AdelaideRMF part runs on one sequence when the data are found (`HETERO_H_DATA`, else
`../shared/data`), and is otherwise reported as skipped by the experiment itself."""

import json
import math
import textwrap

from _experiment_runs import load, run_script

from hetero_h import datasets
from hetero_h import experiment as ex

SCRIPT = textwrap.dedent(
    """
    import json, sys
    from pathlib import Path
    from hetero_h import experiment as ex

    out = Path(sys.argv[1])
    mod = ex.load_experiment("robust")
    cfg = dict(ratios=[0.5], sigmas=[1.0], scenes=2, sequences=["physics"], cv_thresholds=[5.0], quick=True)
    rep = mod.main(out / "robust", cfg=cfg)
    (out / "summary.json").write_text(json.dumps(dict(
        rows=[[r.claim, r.measured, r.holds] for r in rep.rows],
        figures=[str(f) for f in rep.figures], results=str(rep.results_path))))
    """
)


def _data_present() -> bool:
    try:
        datasets.adelaidermf_dir()
        return True
    except FileNotFoundError:
        return False


def _check_held_out(h):
    """The held-out fields of one sequence: finite where points were matched, the split
    re-derived, and (b) recomputed from the saved split with `joint_homographies` directly (the
    list form: other padding than the experiment's) and `symmetric_transfer_error`."""
    import numpy as np

    import hetero_h as hh

    mod = ex.load_experiment("robust")
    x, xp, truth = datasets.load_adelaidermf("physics", images=False).all_points()
    fold = np.zeros(len(x), bool)
    fold[h["fold_a"]] = True
    assert np.array_equal(fold, mod.fold_split(truth, datasets.adelaidermf_names().index("physics")))
    for lab in np.unique(truth):  # stratified halves
        assert np.sum(fold & (truth == lab)) == (np.sum(truth == lab) + 1) // 2
    B = (~fold) & (truth >= 1)
    assert h["evaluated"] == int(np.sum(B))
    assert 0.0 <= h["unmatched"] <= 1.0 and len(h["match"]) == truth.max()
    assert all(-1 <= d < h["found"] for d in h["match"])
    assert h["unmatched"] < 1.0  # physics: its plane is found on fold A
    for key in ("detected_median", "labelled_median", "labelled_median_matched", "ratio"):
        assert h[key] is not None and math.isfinite(h[key]) and h[key] > 0, key
    assert 0.5 < h["detected_median"] < 20 and 0.5 < h["labelled_median"] < 20  # px; σ̂ ≈ 2 px on physics
    for j, (m_det, d) in enumerate(zip(h["detected_plane_medians"], h["match"], strict=True)):
        assert (m_det is None) == (d < 0) and (m_det is None or math.isfinite(m_det)), j
    # (b) recomputed
    A = fold
    K = int(truth.max())
    planes = [(x[A & (truth == j + 1)], xp[A & (truth == j + 1)]) for j in range(K)]
    Hs = hh.joint_homographies(planes, method=h["labelled_route"])
    assert h["labelled_route"] == ("weighted" if K >= 2 else "independent")
    for j in range(K):
        sel = B & (truth == j + 1)
        e = np.asarray(hh.symmetric_transfer_error(Hs[j], x[sel], xp[sel]))
        assert math.isclose(h["labelled_plane_medians"][j], float(np.median(e)), rel_tol=1e-8), j
    e_all = np.concatenate([np.asarray(hh.symmetric_transfer_error(Hs[j], x[B & (truth == j + 1)],
                                                                   xp[B & (truth == j + 1)])) for j in range(K)])
    assert math.isclose(h["labelled_median"], float(np.median(e_all)), rel_tol=1e-8)
    if h["unmatched"] == 0.0:
        assert h["labelled_median_matched"] == h["labelled_median"]


def test_robust_experiment_smoke(tmp_path):
    summary = run_script(SCRIPT, tmp_path, timeout=1200)
    doc = load(summary["results"])
    res = doc["results"]
    (cell,) = res["cells"]
    for name in ("msac", "sigma_consensus", "msac_sigma_unknown"):
        assert math.isfinite(cell[name]["median"]) and 0 < cell[name]["median"] < 2.0  # σ = 1 px, 50 inliers
        assert cell[name]["recall"] >= 0.95 and cell[name]["precision"] >= 0.95
    claims = " ".join(r[0] for r in summary["rows"])
    assert "USAC_MAGSAC" in claims or "cv2 not installed" in " ".join(r[1] for r in summary["rows"])
    for name, version in res["peers"].items():  # issue 26: a row per peer, run or absent
        (row,) = [r for r in summary["rows"] if r[0].startswith(f"peer {name} ")]
        if version is None:
            assert row[1].startswith("absent") and name not in cell
        else:
            assert 0 < cell[name]["median"] < 2.0 and cell[name]["failed"] == 0 and "ahead on" in row[1]
            if _data_present():
                assert 0.0 <= res["adelaide"]["sequences"][0][f"{name}_5"] <= 1.0
    if _data_present():
        (seq,) = res["adelaide"]["sequences"]
        assert seq["name"] == "physics" and 0.0 <= seq["ours"] <= 1.0 and seq["found"] >= 1
        _check_held_out(seq["held_out"])
    else:
        assert "skipped" in res["adelaide"]
    assert all(p.endswith(".png") for p in summary["figures"]) and summary["figures"]
    assert any(p.endswith("robust_held_out.png") for p in summary["figures"]) == _data_present()
    # re-plot from the saved JSON
    mod = ex.load_experiment("robust")
    (tmp_path / "replot").mkdir()
    paths = ex.plot_module(mod.__file__).plot(res, doc["config"], tmp_path / "replot")
    assert all(p.exists() for p in paths)
    json.dumps(res)  # JSON-clean


def test_full_run_checkpoints_its_cells(tmp_path):
    """A full run saves every grid cell / sequence when done and a rerun reads it back instead
    of recomputing it (an interrupted run resumes); no folder, no checkpoint."""
    mod = ex.load_experiment("robust")
    calls = []

    def cell():
        calls.append(1)
        return dict(median=1.5, errors=[0.5, math.inf])

    first = mod._cached(tmp_path, "cell_0.5_1", cell)
    again = mod._cached(tmp_path, "cell_0.5_1", cell)
    assert first == again == cell() and len(calls) == 2  # the second call read the file
    assert (tmp_path / "cell_0.5_1.json").exists() and not list(tmp_path.glob("*.tmp"))
    mod._cached(None, "cell_0.5_1", cell)
    assert len(calls) == 3


def test_zoom_claim_judges_every_kind_against_the_better_usac():
    """Issue 26's row on hard pairs: it holds when on every kind the median is ≤ 1.05 × and
    the 95th percentile ≤ 1.5 × the better of the two USAC_MAGSAC thresholds, and no OK result
    is beyond 10 σ; one kind failing any of the three fails the row; quick runs judge nothing."""
    mod = ex.load_experiment("robust")
    cfg = dict(quick=False, zoom=dict(pairs=2, keys=5, kinds=["hard", "few"]))

    def kind(median, p95, wrong_ok=0, usac=(2.0, 100.0), oracle=(1.0, 50.0)):
        return dict(ours=dict(median=median, p95=p95), ok_fraction=0.9, wrong_ok=wrong_ok,
                    usac_3px=dict(median=usac[0], p95=usac[1]), usac_oracle=dict(median=oracle[0], p95=oracle[1]))

    good = dict(hard=kind(1.05, 75.0), few=kind(0.5, 1.0))
    row = mod.zoom_claim(good, cfg)
    assert row.holds is True and "hard: OK 90.0%" in row.measured and "of 9" in row.measured
    assert "(1.05 ×)" in row.measured and "(1.500 ×)" in row.measured  # against the oracle, the better
    for bad in (kind(1.06, 1.0), kind(0.5, 75.1), kind(0.5, 1.0, wrong_ok=1), kind(0.5, math.inf)):
        assert mod.zoom_claim(dict(good, few=bad), cfg).holds is False
    assert mod.zoom_claim(good, dict(cfg, quick=True)).holds is None
    assert mod.zoom_claim({}, cfg) is None
