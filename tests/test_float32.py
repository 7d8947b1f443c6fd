"""float32 inputs (x64 is enabled in the tests, but float32 arrays stay float32).

Measured (docs/robustness.md has the table): the normalised DLT in float32 agrees with the
float64 result to a median 3e-7 relative (Frobenius, the representative), worst 3e-5 over
the whole image and 3e-4 on an 80-px patch (an ill-determined direction of H that barely moves
the points), and its transferred points to ≤ 3e-4 px. The raw DLT on pixel coordinates has
s8/s1 ~ 5e-7, below float32's resolution: its float32 null vector is off by a median 1e-3
(worst 2e-2) and transfers points up to 9 px (whole image) or far off (patch) — so the
estimator refuses it (DEGENERATE) instead of returning that number.
"""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _scenes import apply_h, compiled, rel, scene

import hetero_h as hh
from hetero_h import Status
from hetero_h._nullspace import null_vector

_dlt = importlib.import_module("hetero_h.dlt")


def f32(a):
    return jnp.asarray(a, jnp.float32)


normalized_info = jax.jit(lambda x, xp: hh.normalized_dlt(x, xp, return_info=True))
raw_info = jax.jit(lambda x, xp: hh.dlt(x, xp, return_info=True))
# The raw DLT's null vector without the status check (to measure what it would have returned).
raw_unchecked = jax.jit(lambda x, xp: hh.representative(null_vector(_dlt.design_matrix(x, xp)).reshape(3, 3)))


def cases():
    for kind in ("image", "patch"):
        for sigma in (0.0, 0.5):
            for seed in range(10):
                rng = np.random.default_rng([seed, 10, int(10 * sigma)])
                yield kind, scene(rng, 10, sigma=sigma, kind=kind, perspective=seed % 2 == 0)


@pytest.fixture(scope="module")
def measured():
    out = {"image": [], "patch": []}
    for kind, (_, x, xp) in cases():
        E64 = compiled("normalized_dlt")(x, xp)
        E32, info = normalized_info(f32(x), f32(xp))
        assert E32.dtype == jnp.float32 and info.s8.dtype == jnp.float32 and info.s9.dtype == jnp.float32
        assert int(info.status) == Status.OK
        E32, E64 = np.asarray(E32, np.float64), np.asarray(E64)
        px = np.sqrt(np.mean(np.sum((apply_h(E32, x) - apply_h(E64, x)) ** 2, axis=1)))
        R32 = np.asarray(raw_unchecked(f32(x), f32(xp)), np.float64)
        R64 = np.asarray(compiled("dlt")(x, xp))
        raw_px = np.sqrt(np.mean(np.sum((apply_h(R32, x) - apply_h(R64, x)) ** 2, axis=1)))
        _, rinfo = raw_info(f32(x), f32(xp))
        out[kind].append((rel(E32, E64), px, rel(R32, R64), raw_px, int(rinfo.status)))
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize(("kind", "worst"), [("image", 1e-4), ("patch", 2e-3)])
def test_normalized_dlt_float32_accuracy(measured, kind, worst):
    r = measured[kind]
    assert np.median(r[:, 0]) <= 1e-5  # measured 3e-7 (image), 3e-6 (patch)
    assert r[:, 0].max() <= worst  # measured 3e-5 (image), 3e-4 (patch)
    assert r[:, 1].max() <= 1e-3  # px; measured ≤ 3e-4


@pytest.mark.parametrize("kind", ["image", "patch"])
def test_raw_dlt_float32_is_much_worse_and_refused(measured, kind):
    r = measured[kind]
    assert np.median(r[:, 2]) >= 100 * np.median(r[:, 0])  # measured ≈ 1e-3 vs ≈ 3e-7
    assert np.median(r[:, 3]) >= 100 * np.median(r[:, 1])  # px
    assert (r[:, 4] == Status.DEGENERATE).all()


def test_raw_dlt_float32_under_jit_is_nan_and_eager_raises():
    _, x, xp = scene(np.random.default_rng(1), 10)
    H, info = raw_info(f32(x), f32(xp))
    assert int(info.status) == Status.DEGENERATE and np.isnan(np.asarray(H)).all()
    with pytest.raises(ValueError, match="too ill-conditioned for float32"):
        hh.dlt(f32(x), f32(xp))


def test_raw_dlt_float32_is_fine_on_well_scaled_coordinates():
    """The refusal is about conditioning, not dtype: the same data pre-normalised by hand."""
    H, x, xp = scene(np.random.default_rng(2), 10, sigma=0.5)
    T = np.asarray(hh.normalization_transform(x))
    Tp = np.asarray(hh.normalization_transform(xp))
    y, yp = apply_h(T, x), apply_h(Tp, xp)
    E32, info = raw_info(f32(y), f32(yp))
    assert int(info.status) == Status.OK
    assert rel(E32, hh.dlt(y, yp)) <= 1e-4


def test_float32_jacobian_and_errors():
    """jacfwd in float32 is finite and within 1e-3 of float64 (measured ≤ 6e-5); the errors of
    exact data are ≤ 1e-3 px in float32 (measured ≤ 2e-4) and stay float32."""
    jac = compiled("normalized_dlt", 2, "jacfwd")  # float64 compiled once for all modules
    H, x, xp = scene(np.random.default_rng(3), 10, sigma=0.5, perspective=True)
    J64 = np.concatenate([np.asarray(j) for j in jac(x, xp)], axis=-1)
    J32 = jac(f32(x), f32(xp))
    assert J32[0].dtype == jnp.float32
    J32 = np.concatenate([np.asarray(j, np.float64) for j in J32], axis=-1)
    assert np.isfinite(J32).all() and rel(J32, J64) <= 1e-3
    H, x, xp = scene(np.random.default_rng(4), 10, perspective=True)
    for f in (hh.transfer_error, hh.symmetric_transfer_error, hh.sampson_error):
        e = f(f32(H), f32(x), f32(xp))
        assert e.dtype == jnp.float32 and float(jnp.max(e)) <= 1e-3
