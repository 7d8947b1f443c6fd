"""The notebooks are jupytext pairs: each `notebooks/NN_name.py` (py:percent, the source under
review) and its `.ipynb` (what nbmake executes in CI) hold the same cells."""

from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
NB = Path(__file__).resolve().parents[1] / "notebooks"
SOURCES = sorted(NB.glob("[0-9][0-9]_*.py"))


def test_there_are_notebooks():
    assert [p.stem for p in SOURCES][:3] == ["01_dlt_and_covariance", "02_autodiff_validation", "03_rank4_multiplane"]


@pytest.mark.parametrize("src", SOURCES, ids=lambda p: p.stem)
def test_paired_notebook_matches_its_source(src):
    ipynb = src.with_suffix(".ipynb")
    assert ipynb.exists(), f"{ipynb.name} missing: run `jupytext --to ipynb {src.name}` in notebooks/"
    cells = lambda nb: [(c.cell_type, c.source.strip()) for c in nb.cells]  # noqa: E731
    assert cells(jupytext.read(src)) == cells(jupytext.read(ipynb)), (
        f"{ipynb.name} is out of sync with {src.name}: run `jupytext --sync {src.name}`")
