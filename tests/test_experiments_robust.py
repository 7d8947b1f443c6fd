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
    if _data_present():
        (seq,) = res["adelaide"]["sequences"]
        assert seq["name"] == "physics" and 0.0 <= seq["ours"] <= 1.0 and seq["found"] >= 1
    else:
        assert "skipped" in res["adelaide"]
    assert all(p.endswith(".png") for p in summary["figures"]) and summary["figures"]
    # re-plot from the saved JSON
    mod = ex.load_experiment("robust")
    (tmp_path / "replot").mkdir()
    paths = ex.plot_module(mod.__file__).plot(res, doc["config"], tmp_path / "replot")
    assert all(p.exists() for p in paths)
    json.dumps(res)  # JSON-clean
