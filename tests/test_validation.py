"""Table-driven bad-input tests for every public function that takes points.

Policy (`hetero_h/_validation.py`): structure (shape, dtype, count) raises at trace time,
eagerly and under `jit` (`TypeError` for a dtype, `ValueError` for a shape or count); values
(finiteness, degeneracy) raise `ValueError` naming the argument when eager; under `jit` an
estimator returns NaN and reports a `Status`. Nothing returns a finite wrong number.

The catalogue (`CATALOGUE`, one entry per (function, input) pair) is what docs/robustness.md
summarises; `python tests/test_validation.py` prints it as a markdown table.
"""

import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import apply_h, compiled, general_homography, near_collinear, points

import hetero_h as hh
from hetero_h import Status

# --------------------------------------------------------------------------- inputs

_rng = np.random.default_rng(0)
H0 = general_homography(_rng)
X = points(_rng, 10)
XP = apply_h(H0, X)


def _with(a, i, j, value):
    a = np.array(a, dtype=np.float64)
    a[i, j] = value
    return a


def _collinear(n):
    return near_collinear(np.random.default_rng(n), n, 0.0)


def _three_of_four():
    x = np.array([[10.0, 20.0], [110.0, 70.0], [310.0, 170.0], [400.0, 30.0]])  # first 3 on a line
    return x


def _four_of_five():
    return np.vstack([_collinear(4), [[100.0, 500.0]]])


# label -> (x, xp, extra keyword arguments). Two-view cases carry a consistent partner.
BAD = {
    "3 points": (X[:3], XP[:3], {}),
    "0 points": (X[:0], XP[:0], {}),
    "n mismatch (10 vs 9)": (X, XP[:9], {}),
    "x 1-D (20,)": (X.reshape(-1), XP, {}),
    "x 3-D (1, 10, 2): a batch": (X[None], XP, {}),
    "x 0-d": (np.float64(1.0), XP, {}),
    "x last dim 3": (np.c_[X, np.ones(10)], XP, {}),
    "xp last dim 1": (X, XP[:, :1], {}),
    "NaN in x": (_with(X, 3, 0, np.nan), XP, {}),
    "NaN in xp": (X, _with(XP, 5, 1, np.nan), {}),
    "+Inf in x": (_with(X, 0, 1, np.inf), XP, {}),
    "-Inf in xp": (X, _with(XP, 9, 0, -np.inf), {}),
    "x all collinear": (_collinear(10), XP, {}),
    "xp all collinear": (X, _collinear(10), {}),
    "x all coincident": (np.full((10, 2), 321.5), XP, {}),
    "xp all coincident": (X, np.full((10, 2), 17.0), {}),
    "3 of 4 collinear in x": (_three_of_four(), XP[:4], {}),
    "3 of 4 collinear in xp": (X[:4], _three_of_four(), {}),
    "4 of 5 collinear in x": (_four_of_five(), XP[:5], {}),
    "x int dtype": (np.round(X).astype(np.int64), XP, {}),
    "xp int32 dtype": (X, np.round(XP).astype(np.int32), {}),
    "x bool dtype": (X > 300, XP, {}),
    "x list of ints": (np.round(X).astype(int).tolist(), XP, {}),
    "x None": (None, XP, {}),
    "xp None": (X, None, {}),
    "x str": ("x", XP, {}),
    "x dict": ({}, XP, {}),
    "x complex dtype": (X.astype(np.complex128), XP, {}),
    "x float16": (X.astype(np.float16), XP, {}),
    "x bfloat16": (jnp.asarray(X, jnp.bfloat16), XP, {}),
    # valid inputs, accepted everywhere:
    "x list of floats (valid)": (X.tolist(), XP, {}),
    "x float32 with xp float64 (valid)": (X.astype(np.float32), XP, {}),
    # the DLT row count
    "rows=4": (X, XP, {"rows": 4}),
    "rows=True": (X, XP, {"rows": True}),
    "rows=2.5": (X, XP, {"rows": 2.5}),
    "rows='2'": (X, XP, {"rows": "2"}),
    # the homography argument of the geometry functions
    "H shape (3, 4)": (X, XP, {"H": np.ones((3, 4))}),
    "H NaN": (X, XP, {"H": _with(H0, 2, 2, np.nan)}),
    "H int dtype": (X, XP, {"H": np.eye(3, dtype=int)}),
    "H None": (X, XP, {"H": None}),
}

# --------------------------------------------------------------------------- functions

# name -> (group, call(x, xp, **kw)). Groups decide which inputs apply and what is expected.
FUNCTIONS = {
    "dlt": ("estimator", lambda x, xp, **kw: hh.dlt(x, xp, **kw)),
    "normalized_dlt": ("estimator", lambda x, xp, **kw: hh.normalized_dlt(x, xp, **kw)),
    "design_matrix": ("matrix", lambda x, xp, **kw: hh.design_matrix(x, xp, **kw)),
    "normalization_transform": ("one_view", lambda x, xp: hh.normalization_transform(x)),
    "normalization_inverse": ("one_view", lambda x, xp: hh.normalization_inverse(x)),
    "transfer": ("transfer", lambda x, xp, H=H0: hh.transfer(H, x)),
    "transfer_error": ("error", lambda x, xp, H=H0: hh.transfer_error(H, x, xp)),
    "symmetric_transfer_error": ("error", lambda x, xp, H=H0: hh.symmetric_transfer_error(H, x, xp)),
    "sampson_error": ("error", lambda x, xp, H=H0: hh.sampson_error(H, x, xp)),
}

TWO_VIEWS = {"estimator", "matrix", "error"}
TAKES_ROWS = {"estimator", "matrix"}
TAKES_H = {"transfer", "error"}

VE, TE = ValueError, TypeError
OK = None  # accepted: a valid input for this function


def expected(group, label):
    """`None` (accepted), `(exception type, message fragment)`, or `"n/a"` (not applicable)."""
    kw = BAD[label][2]
    if "rows" in kw and group not in TAKES_ROWS:
        return "n/a"
    if "H" in kw and group not in TAKES_H:
        return "n/a"
    if (label.startswith("xp") or "in xp" in label or "mismatch" in label) and group not in TWO_VIEWS:
        return "n/a"
    estimator = group == "estimator"
    table = {
        "3 points": (VE, "x has 3 points; at least 4") if estimator else OK,
        "0 points": (VE, "x has 0 points"),
        "n mismatch (10 vs 9)": (VE, "x and xp must hold the same number of points"),
        "x 1-D (20,)": (VE, "x must have shape (n, 2)"),
        "x 3-D (1, 10, 2): a batch": (VE, "batch with jax.vmap"),
        "x 0-d": (VE, "x must have shape (n, 2)"),
        "x last dim 3": (VE, "x must have shape (n, 2)"),
        "xp last dim 1": (VE, "xp must have shape (n, 2)"),
        "NaN in x": (VE, "x contains NaN or Inf"),
        "NaN in xp": (VE, "xp contains NaN or Inf"),
        "+Inf in x": (VE, "x contains NaN or Inf"),
        "-Inf in xp": (VE, "xp contains NaN or Inf"),
        "x all collinear": (VE, "x: all points are collinear") if estimator else OK,
        "xp all collinear": (VE, "xp: all points are collinear") if estimator else OK,
        "x all coincident": (VE, "x: all points coincide") if group in ("estimator", "one_view") else OK,
        "xp all coincident": (VE, "xp: all points coincide") if estimator else OK,
        "3 of 4 collinear in x": (VE, "x, xp: degenerate configuration") if estimator else OK,
        "3 of 4 collinear in xp": (VE, "x, xp: degenerate configuration") if estimator else OK,
        "4 of 5 collinear in x": (VE, "x, xp: degenerate configuration") if estimator else OK,
        "x int dtype": (TE, "x must have a floating-point dtype"),
        "xp int32 dtype": (TE, "xp must have a floating-point dtype"),
        "x bool dtype": (TE, "x must have a floating-point dtype"),
        "x list of ints": (TE, "x must have a floating-point dtype"),
        "x None": (TE, "x must be a floating-point array"),
        "xp None": (TE, "xp must be a floating-point array"),
        "x str": (TE, "x must be a floating-point array"),
        "x dict": (TE, "x must have a floating-point dtype"),
        "x complex dtype": (TE, "x must have a floating-point dtype"),
        "x float16": (TE, "x must be float32 or float64"),
        "x bfloat16": (TE, "x must be float32 or float64"),
        "x list of floats (valid)": OK,
        "x float32 with xp float64 (valid)": OK,
        "rows=4": (VE, "rows must be 2 or 3"),
        "rows=True": (VE, "rows must be 2 or 3"),
        "rows=2.5": (VE, "rows must be 2 or 3"),
        "rows='2'": (VE, "rows must be 2 or 3"),
        "H shape (3, 4)": (VE, "H must have shape (3, 3)"),
        "H NaN": (VE, "H contains NaN or Inf"),
        "H int dtype": (TE, "H must have a floating-point dtype"),
        "H None": (TE, "H must be a floating-point array"),
    }
    return table[label]


CATALOGUE = [
    (fn, label, expected(FUNCTIONS[fn][0], label))
    for fn in FUNCTIONS
    for label in BAD
    if expected(FUNCTIONS[fn][0], label) != "n/a"
]


@pytest.mark.parametrize(("fn", "label", "expect"), CATALOGUE, ids=[f"{f}-{lab}" for f, lab, _ in CATALOGUE])
def test_bad_input(fn, label, expect):
    call = FUNCTIONS[fn][1]
    x, xp, kw = BAD[label]
    if expect is OK:
        out = np.asarray(call(x, xp, **kw))
        assert np.isfinite(out).all()
        return
    exc, fragment = expect
    with pytest.raises(exc) as info:
        call(x, xp, **kw)
    assert type(info.value) is exc  # not merely a subclass
    assert fragment in str(info.value), str(info.value)


def test_catalogue_size():
    """Keep docs/robustness.md in step: update it when this count changes."""
    assert len(CATALOGUE) == 289
    assert sum(e is OK for _, _, e in CATALOGUE) == 63


# --------------------------------------------------------------------------- under jit

VALUE_CASES = {
    "NaN in x": Status.NONFINITE_INPUT,
    "NaN in xp": Status.NONFINITE_INPUT,
    "+Inf in x": Status.NONFINITE_INPUT,
    "-Inf in xp": Status.NONFINITE_INPUT,
    "x all collinear": Status.DEGENERATE,
    "xp all collinear": Status.DEGENERATE,
    "x all coincident": Status.DEGENERATE,
    "xp all coincident": Status.DEGENERATE,
    "3 of 4 collinear in x": Status.DEGENERATE,
    "3 of 4 collinear in xp": Status.DEGENERATE,
    "4 of 5 collinear in x": Status.DEGENERATE,
}


def jitted(name, rows):
    return compiled(name, rows, "info")


@pytest.mark.parametrize("rows", [2, 3])
@pytest.mark.parametrize("name", ["dlt", "normalized_dlt"])
@pytest.mark.parametrize("label", list(VALUE_CASES))
def test_under_jit_bad_values_give_nan_and_status(label, name, rows):
    x, xp, _ = BAD[label]
    H, info = jitted(name, rows)(x, xp)
    assert int(info.status) == VALUE_CASES[label]
    assert np.isnan(np.asarray(H)).all()


def test_under_vmap_status_is_per_instance():
    x_bad = np.stack([X, BAD["NaN in x"][0], BAD["x all collinear"][0], X])
    xp_bad = np.stack([XP, XP, XP, XP + 1.0])
    for f in (hh.dlt, hh.normalized_dlt):
        H, info = jax.jit(jax.vmap(functools.partial(f, return_info=True)))(x_bad, xp_bad)
        assert np.asarray(info.status).tolist() == [Status.OK, Status.NONFINITE_INPUT, Status.DEGENERATE, Status.OK]
        H = np.asarray(H)
        np.testing.assert_allclose(H[0], f(X, XP), atol=1e-13)
        np.testing.assert_allclose(H[3], f(X, XP + 1.0), atol=1e-13)
        assert np.isnan(H[1:3]).all()


@pytest.mark.parametrize("label", ["3 points", "n mismatch (10 vs 9)", "x last dim 3", "x int dtype", "x float16"])
def test_structure_errors_raise_under_jit_too(label):
    x, xp, _ = BAD[label]
    exc, fragment = expected("estimator", label)
    for f in (hh.dlt, hh.normalized_dlt):
        with pytest.raises(exc, match=re.escape(fragment)):
            jax.jit(f)(x, xp)
    with pytest.raises(ValueError, match="rows must be 2 or 3"):
        jax.jit(functools.partial(hh.dlt, rows=4))(X, XP)


@pytest.mark.parametrize("label", ["NaN in x", "NaN in xp", "+Inf in x", "-Inf in xp"])
def test_under_jit_errors_are_nan_only_at_the_bad_point(label):
    x, xp, _ = BAD[label]
    bad = ~(np.isfinite(np.asarray(x)).all(axis=1) & np.isfinite(np.asarray(xp)).all(axis=1))
    for f in (hh.transfer_error, hh.symmetric_transfer_error, hh.sampson_error):
        e = np.asarray(jax.jit(f)(H0, x, xp))
        assert not np.isfinite(e[bad]).any()
        np.testing.assert_allclose(e[~bad], f(H0, np.asarray(x)[~bad], np.asarray(xp)[~bad]), atol=1e-12)
    A = np.asarray(jax.jit(hh.design_matrix)(x, xp)).reshape(10, 2, 9)
    assert (~np.isfinite(A[bad])).any(axis=(1, 2)).all() and np.isfinite(A[~bad]).all()


@pytest.mark.parametrize("label", ["NaN in x", "+Inf in x", "x all coincident"])
def test_under_jit_normalization_is_nonfinite(label):
    """Regression (coincident points): T⁻¹ was the finite, singular [[0, 0, c1], [0, 0, c2],
    [0, 0, 1]] under jit; now both transforms hold NaN/Inf when the spread l is 0."""
    x = BAD[label][0]
    for f in (hh.normalization_transform, hh.normalization_inverse):
        assert not np.isfinite(np.asarray(jax.jit(f)(x))).all()


def test_design_matrix_rows_was_silently_accepted():
    """Regression: `design_matrix(x, xp, rows=4)` (or `rows=True`) gave the 3-row matrix, and
    integer points gave an integer matrix; it now validates like the estimators."""
    assert hh.design_matrix(X, XP, 3).shape == (30, 9)
    for rows in (4, True, 1):
        with pytest.raises(ValueError, match="rows must be 2 or 3"):
            hh.design_matrix(X, XP, rows)


def test_float32_raw_dlt_refuses_with_a_useful_message():
    """Raw pixels in float32: s8/s1 ~ 5e-7 is below what float32 can resolve; the estimate is
    refused as degenerate (not returned wrong), and the message says what to do."""
    with pytest.raises(ValueError, match="use normalized_dlt or float64"):
        hh.dlt(X.astype(np.float32), XP.astype(np.float32))


def markdown():
    """The catalogue as a markdown table (for docs/robustness.md)."""
    labels = list(BAD)
    lines = ["| input | " + " | ".join(f"`{f}`" for f in FUNCTIONS) + " |", "|---" * (len(FUNCTIONS) + 1) + "|"]
    for label in labels:
        cells = []
        for fn in FUNCTIONS:
            e = expected(FUNCTIONS[fn][0], label)
            cells.append("–" if e == "n/a" else "ok" if e is OK else e[0].__name__.replace("Error", ""))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    jax.config.update("jax_enable_x64", True)
    print(markdown())
    print(f"\n{len(CATALOGUE)} cases, {sum(e is OK for _, _, e in CATALOGUE)} accepted")
