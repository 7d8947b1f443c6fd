"""The messages a new user needs (issue 8), each asserted by its text."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest
from _scenes import scene

import hetero_h as hh


@pytest.fixture(scope="module")
def pts():
    _, x, xp = scene(np.random.default_rng(21), 12, sigma=0.5)
    return x, xp


@pytest.mark.parametrize(
    "shape_of, match",
    [
        (lambda x: x.T, r"did you mean x\.T\?"),
        (lambda x: np.concatenate([x, np.ones((len(x), 1))], 1), r"divide by the last column and drop it"),
        (lambda x: x.reshape(-1, 1, 2), r"OpenCV's layout: use x\.reshape\(-1, 2\)"),
        (lambda x: np.stack([x, x]), r"batch with jax\.vmap"),
    ],
)
def test_shape_hints(pts, shape_of, match):
    x, xp = pts
    with pytest.raises(ValueError, match=match):
        hh.normalized_dlt(shape_of(x), xp)


def test_duplicates_named_and_no_useless_advice(pts):
    """A duplicated point set in float64 with normalized_dlt: the message names duplicates and
    does not tell the user to use what they already use."""
    x, xp = pts
    xd, xpd = np.repeat(x[:3], 4, axis=0), np.repeat(xp[:3], 4, axis=0)
    with pytest.raises(ValueError) as err:
        hh.normalized_dlt(xd + 1e-13, xpd)
    msg = str(err.value)
    assert "duplicated" in msg or "collinear" in msg
    assert "use normalized_dlt" not in msg and "jax_enable_x64" not in msg and ": float64" not in msg
    assert "duplicated (only 3 distinct of 12)" in msg


def test_duplicates_in_message(pts):
    x, xp = pts
    xd = np.concatenate([x[:4], x[:4], x[:4]])
    xpd = np.concatenate([xp[:4], xp[:4], xp[:4]])
    xd[3] = xd[0] + [0, 1e-9]  # 3 distinct + near-duplicate
    xd[7] = xd[0]
    xd[11] = xd[0]
    xpd[3] = xpd[7] = xpd[11] = xpd[0]
    with pytest.raises(ValueError, match=r"duplicated \(only \d+ distinct of 12\)"):
        hh.normalized_dlt(xd, xpd)


def test_sigma_accepts_noise_level_and_says_sigma(pts):
    x, xp = pts
    nl = hh.estimate_noise_level(x, xp)
    Xi = hh.normalized_dlt_noise_jacobian(x, xp)
    np.testing.assert_allclose(hh.homography_covariance(Xi, sigma=nl), hh.homography_covariance(Xi, sigma=float(nl.sigma)), rtol=1e-12)

    class Box:
        sigma = 1.0

    with pytest.raises(TypeError, match=r"\.sigma"):
        hh.homography_covariance(Xi, sigma=Box())


def test_float64_numpy_with_x64_off_warns_once():
    code = textwrap.dedent(
        """
        import warnings, numpy as np
        import hetero_h as hh
        rng = np.random.default_rng(0)
        x = rng.uniform(0, 600, (10, 2)); xp = x + 3.0
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            hh.normalized_dlt(x, xp); hh.normalized_dlt(x, xp)
        msgs = [str(m.message) for m in w if "jax_enable_x64" in str(m.message)]
        print(len(msgs)); print(msgs[0])
        """
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "1"
    assert 'jax.config.update("jax_enable_x64", True)' in lines[1]


def test_reprs(pts):
    x, xp = pts
    f = hh.fit(x, xp)
    assert repr(f.noise_level).startswith("NoiseLevel(sigma=")
    assert "status=OK" in repr(f)
    assert repr(hh.Status(2)) in ("<Status.DEGENERATE: 2>",) and str(hh.Status.DEGENERATE) == "DEGENERATE"
    _, info = hh.normalized_dlt(x, xp, return_info=True)
    assert "sv_ratio=" in repr(info) and "status=OK" in repr(info)
    rc = hh.radial_correction(f.cov, f.H.reshape(9))
    assert repr(rc).startswith("RadialCorrection(scale=")
