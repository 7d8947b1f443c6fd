"""scripts/readme_claims.py pastes the claims table of a reproduce report into the README."""


import pytest
from _scripts import ROOT, load_script

from hetero_h.experiment import ClaimRow, ExperimentReport, write_report


def test_paste_replaces_only_the_marked_block(tmp_path):
    rc = load_script("readme_claims")
    reports = [ExperimentReport("alpha", [ClaimRow("claim A", "1.23 ± 0.01", True), ClaimRow("claim B", "7", False)]),
               ExperimentReport("beta", [ClaimRow("claim C", "n/a", None)])]
    report = write_report(reports, tmp_path, quick=True).read_text()
    block = rc.claims_block(report)
    for s in ("claim A", "1.23 ± 0.01", "claim B", "claim C", "- mode: quick"):
        assert s in block
    assert "## alpha" not in block                       # the per-experiment sections stay out
    readme = f"intro\n{rc.START}\nold table 0.999\n{rc.END}\ntail\n"
    new = rc.paste(readme, block)
    assert new.startswith("intro\n") and new.endswith(f"{rc.END}\ntail\n")
    assert "old table" not in new and "claim C" in new
    assert rc.paste(new, block) == new                   # idempotent


def test_missing_markers_or_claims_are_errors():
    rc = load_script("readme_claims")
    with pytest.raises(ValueError, match="markers"):
        rc.paste("no markers here", "x")
    with pytest.raises(ValueError, match="Claims"):
        rc.claims_block("# a report without claims\n")


def test_readme_has_the_markers_and_a_pasted_table():
    rc = load_script("readme_claims")
    text = (ROOT / "README.md").read_text()
    i, j = text.find(rc.START), text.find(rc.END)
    assert 0 <= i < j, "README.md lacks the claims markers"
    assert "Measured by `hetero-h reproduce`" in text[i:j] and "| holds? |" in text[i:j]
