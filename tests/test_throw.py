"""`throw=` of the single-plane estimators (`hetero_h.status`): `None` (default) eager raise,
traced NaN; `True` raise also under `jit`/`vmap` (`equinox.error_if`); `False` never raise."""

import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import scene

import hetero_h as hh

FUNCS = ["dlt", "normalized_dlt", "fit", "sampson_fit"]


@pytest.fixture(scope="module")
def data():
    _, x, xp = scene(np.random.default_rng(41), 20, sigma=0.5)
    xc = np.stack([np.linspace(0, 600, 20), 2 * np.linspace(0, 600, 20) + 3], 1)  # collinear view 1
    return x, xp, xc


def _call(name, *args, **kw):
    return getattr(hh, name)(*args, **kw)


def _status(name, out):
    return int(out.info.status) if name == "fit" else int(out[1].status)


def _H(name, out):
    return out.H if name == "fit" else out


def _info_kw(name):
    return {} if name == "fit" else {"return_info": True}


@pytest.mark.parametrize("name", FUNCS + ["gold_standard", "fns", "hyper_renormalization", "hyper_least_squares"])
def test_throw_false_returns_the_status_eagerly(data, name):
    x, xp, xc = data
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = _call(name, xc, xp, throw=False, **_info_kw(name))
    assert _status(name, out) == hh.Status.DEGENERATE
    assert np.all(np.isnan(np.asarray(out.H if name == "fit" else out[0])))
    bad = x.copy()
    bad[3, 1] = np.nan
    out = _call(name, bad, xp, throw=False, **_info_kw(name))
    assert _status(name, out) == hh.Status.NONFINITE_INPUT


@pytest.mark.parametrize("name", FUNCS)
def test_throw_true_raises_under_jit_and_passes_ok_results(data, name):
    x, xp, xc = data
    f = jax.jit(lambda a, b: _H(name, _call(name, a, b, throw=True)))
    with pytest.raises(Exception, match="status is not OK"):
        jax.block_until_ready(f(jnp.asarray(xc), jnp.asarray(xp)))
    np.testing.assert_allclose(f(jnp.asarray(x), jnp.asarray(xp)), _H(name, _call(name, x, xp)), atol=1e-12)
    # the default under jit: NaN and the status, no raise
    g = jax.jit(lambda a, b: _H(name, _call(name, a, b)))
    assert np.all(np.isnan(np.asarray(g(jnp.asarray(xc), jnp.asarray(xp)))))


def test_throw_true_under_vmap_raises_if_any_instance_fails(data):
    x, xp, xc = data
    X, XP = jnp.stack([x, xc]), jnp.stack([xp, xp])
    with pytest.raises(Exception, match="status is not OK"):
        jax.block_until_ready(jax.vmap(lambda a, b: hh.normalized_dlt(a, b, throw=True))(X, XP))
    H = jax.vmap(lambda a, b: hh.normalized_dlt(a, b, throw=False))(X, XP)
    assert np.all(np.isfinite(np.asarray(H[0]))) and np.all(np.isnan(np.asarray(H[1])))


@pytest.mark.parametrize("name", ["normalized_dlt", "fit", "sampson_fit"])
def test_throw_true_eager_keeps_the_messages(data, name):
    _, xp, xc = data
    with pytest.raises(ValueError, match="collinear|degenerate"):
        _call(name, xc, xp, throw=True)


def test_max_steps_one_meaning(data):
    x, xp, _ = data
    rng = np.random.default_rng(6)
    xn, xpn = x + 2 * rng.normal(size=x.shape), xp + 2 * rng.normal(size=x.shape)
    with pytest.warns(RuntimeWarning, match="max_steps") as rec:
        H = hh.fns(xn, xpn, max_steps=1)
    assert [w.filename for w in rec if "fns:" in str(w.message)] == [__file__]  # at the caller
    assert np.all(np.isnan(np.asarray(H)))
    with pytest.raises(RuntimeError, match="MAX_STEPS"):
        hh.fns(xn, xpn, max_steps=1, throw=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        H, info = hh.fns(xn, xpn, max_steps=1, throw=False, return_info=True)
    assert int(info.status) == hh.Status.MAX_STEPS and np.all(np.isnan(np.asarray(H)))
    with pytest.raises(RuntimeError, match="MAX_STEPS"):
        hh.fit(xn, xpn, method="fns", max_steps=1, throw=True)
    # fit's default: the estimator's warning (at the caller) and a NaN Fit with the status; its
    # NaN σ̂ is not an argument to check (it raised "sigmas must be finite and > 0" before)
    for route in ("1", "0"):  # the compiled call (its report), then op by op
        os.environ["HETERO_H_EAGER_JIT"] = route
        try:
            with pytest.warns(RuntimeWarning, match="fns: max_steps reached") as rec:
                f = hh.fit(xn, xpn, method="fns", max_steps=1)
        finally:
            del os.environ["HETERO_H_EAGER_JIT"]
        if route == "1":  # (op by op, the warning points into the wrapper)
            assert [w.filename for w in rec if "fns:" in str(w.message)] == [__file__]
        assert int(f.info.status) == hh.Status.MAX_STEPS
        assert all(np.all(np.isnan(np.asarray(a))) for a in (f.H, f.cov, f.sigma, f.noise_level.sigma))


def test_throw_argument_is_checked(data):
    x, xp, _ = data
    with pytest.raises(TypeError, match="throw must be"):
        hh.normalized_dlt(x, xp, throw="yes")
    with pytest.raises(TypeError, match="throw must be"):
        hh.fit(x, xp, throw=0)  # not False: the compiled route keeps it, and the body says so


def test_status_home_and_meanings():
    from hetero_h import _validation, status

    assert hh.Status is status.Status is _validation.Status
    assert set(status.MEANING) == set(hh.Status)
    assert hh.representative is hh.normalization.representative is _validation.representative
