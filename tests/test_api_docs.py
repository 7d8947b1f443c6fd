"""docs/api.md is generated from the docstrings (scripts/gen_api.py) and must not be stale."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _gen():
    spec = importlib.util.spec_from_file_location("gen_api", ROOT / "scripts" / "gen_api.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_api_reference_is_current():
    gen = _gen()
    assert (ROOT / "docs" / "api.md").read_text() == gen.generate(), "docs/api.md is stale: run python scripts/gen_api.py"


def test_every_public_function_is_documented_with_a_docstring():
    import hetero_h as hh

    missing = [n for n in dir(hh) if not n.startswith("_") and callable(getattr(hh, n))
               and not (getattr(hh, n).__doc__ or "").strip()]
    assert not missing, f"public names without a docstring: {missing}"
