"""docs/api.md is generated from the docstrings (scripts/gen_api.py) and must not be stale."""


from _scripts import ROOT, load_script


def test_api_reference_is_current():
    gen = load_script("gen_api")
    assert (ROOT / "docs" / "api.md").read_text() == gen.generate(), "docs/api.md is stale: run python scripts/gen_api.py"


def test_every_public_function_is_documented_with_a_docstring():
    import hetero_h as hh

    missing = [n for n in dir(hh) if not n.startswith("_") and callable(getattr(hh, n))
               and not (getattr(hh, n).__doc__ or "").strip()]
    assert not missing, f"public names without a docstring: {missing}"
