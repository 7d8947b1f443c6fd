"""The one registry of estimators (`hetero_h.estimators`): fit, estimate, the CLI and the
experiments read it, and every registered method works through `hh.fit`."""

import importlib

import numpy as np
import pytest
from _scenes import scene

import hetero_h as hh
from hetero_h import cli, estimators
from hetero_h import experiment as ex

fit_module = importlib.import_module("hetero_h.fit")  # (hh.fit is the function)


@pytest.fixture(scope="module")
def pts():
    _, x, xp = scene(np.random.default_rng(31), 20, sigma=0.5)
    return x, xp


def test_every_module_entry_is_registered_and_back():
    import hetero_h.optimal as opt

    entries = {**fit_module.FIT_METHODS, **opt.FIT_METHODS}
    assert set(entries) == set(estimators.names())
    assert fit_module.methods() == {k: entries[k] for k in estimators.names()}
    for e in estimators.SINGLE_PLANE.values():
        assert e.estimator() is getattr(hh, e.function)
        assert ex.estimator_of(e.name) is getattr(hh, e.function)


def test_joint_routes_are_those_of_joint():
    assert estimators.JOINT_ROUTES == hh.joint.METHODS


def test_estimate_methods_derive_from_the_registry():
    assert hh.estimate.METHODS == ("auto",) + estimators.joint_routes() + estimators.names()


@pytest.mark.parametrize("method", estimators.names())
def test_every_registered_method_works_through_fit(pts, method):
    x, xp = pts
    f = hh.fit(x, xp, method=method)
    assert int(f.info.status) == hh.Status.OK
    ref = np.asarray(hh.fit(x, xp).H)
    H = np.asarray(f.H)
    assert np.abs(H - np.sign(np.sum(H * ref)) * ref).max() < 1e-2  # all near the same H at σ = 0.5
    assert np.isfinite(float(f.noise_level.sigma))


def test_unknown_method_lists_the_registry(pts):
    with pytest.raises(ValueError, match="method must be one of") as err:
        hh.fit(*pts, method="ransac")
    for name in estimators.names():
        assert repr(name) in str(err.value)


def test_cli_lists_every_method(capsys):
    with pytest.raises(SystemExit):
        cli.main(["estimate", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    for name in estimators.names() + estimators.joint_routes():
        assert name in out
