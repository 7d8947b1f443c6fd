"""The notebooks are jupytext pairs: each `notebooks/NN_name.py` (py:percent, the source under
review) and its `.ipynb` (what nbmake executes in CI) hold the same cells."""

import ast
import importlib
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
NB = Path(__file__).resolve().parents[1] / "notebooks"
SOURCES = sorted(NB.glob("[0-9][0-9]_*.py"))


def test_there_are_notebooks():
    assert [p.stem for p in SOURCES][:3] == ["01_dlt_and_covariance", "02_autodiff_validation", "03_rank4_multiplane"]
    assert [int(p.stem[:2]) for p in SOURCES] == list(range(1, len(SOURCES) + 1))


def _hetero_h_names(code: str) -> tuple[set[str], set[str]]:
    """Dotted names `hetero_h.a.b` that the code uses through `import hetero_h as X` or
    `from hetero_h import a` (every attribute chain rooted at such an alias), and those of them
    it calls."""
    tree = ast.parse(code)
    alias = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            alias |= {a.asname or a.name: a.name for a in node.names if a.name.split(".")[0] == "hetero_h"}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "hetero_h":
            alias |= {a.asname or a.name: f"{node.module}.{a.name}" for a in node.names}

    def dotted(node):
        parts = []
        while isinstance(node, ast.Attribute):
            parts.append(node.attr)
            node = node.value
        if isinstance(node, ast.Name) and node.id in alias:
            return ".".join([alias[node.id], *reversed(parts)])
        return None

    used = set(alias.values()) | {d for n in ast.walk(tree) if (d := dotted(n))}
    called = {d for n in ast.walk(tree) if isinstance(n, ast.Call) and (d := dotted(n.func))}
    return used, called


def _resolves(dotted: str) -> bool:
    obj = importlib.import_module("hetero_h")
    for part in dotted.split(".")[1:]:
        if not hasattr(obj, part):
            try:
                obj = importlib.import_module(f"{obj.__name__}.{part}")
                continue
            except (ImportError, AttributeError):
                return False
        obj = getattr(obj, part)
    return True


@pytest.mark.parametrize("src", SOURCES, ids=lambda p: p.stem)
def test_notebook_has_title_and_uses_the_public_api(src):
    """Without running it: the notebook opens with a markdown title `# N. …` (N its number),
    imports hetero_h, calls it in a code cell, and every `hetero_h` name it uses exists (a
    renamed or removed public name breaks it here, not only under nbmake)."""
    cells = jupytext.read(src).cells
    assert cells[0].cell_type == "markdown", f"{src.name}: the first cell is not markdown"
    assert cells[0].source.startswith(f"# {int(src.stem[:2])}. "), f"{src.name}: no title '# N. …'"
    code = "\n".join(c.source for c in cells if c.cell_type == "code")
    names, called = _hetero_h_names(code)
    assert called, f"{src.name}: no code cell calls hetero_h"
    missing = sorted(n for n in names if not _resolves(n))
    assert not missing, f"{src.name} uses names hetero_h does not have: {missing}"


@pytest.mark.parametrize("src", SOURCES, ids=lambda p: p.stem)
def test_paired_notebook_matches_its_source(src):
    ipynb = src.with_suffix(".ipynb")
    assert ipynb.exists(), f"{ipynb.name} missing: run `jupytext --to ipynb {src.name}` in notebooks/"
    cells = lambda nb: [(c.cell_type, c.source.strip()) for c in nb.cells]  # noqa: E731
    assert cells(jupytext.read(src)) == cells(jupytext.read(ipynb)), (
        f"{ipynb.name} is out of sync with {src.name}: run `jupytext --sync {src.name}`")
