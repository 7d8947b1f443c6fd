"""The options of the robust search (private; used by `hetero_h.robust` and `hetero_h.planes`):
the checks of the arguments of [`robust_homography`][hetero_h.robust_homography] and
[`detect_planes`][hetero_h.detect_planes], and the settings they become: the static ones
(`_Config`, one compilation each) and the traced ones (`_Settings`, shared by every method and
noise setting).
"""

from typing import Any, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import _validation as val

#: default upper bound of σ (px) when σ is unknown
SIGMA_MAX = 3.0
METHODS = ("ransac", "msac", "sigma_consensus")
ERRORS = ("sampson", "transfer")


class _Config(eqx.Module):
    """The static settings (one compilation each); the method, σ and thresholds are traced, so
    that every method and noise setting shares one compiled program per shape."""

    error: str = eqx.field(static=True)
    batch: int = eqx.field(static=True)
    max_hypotheses: int = eqx.field(static=True)
    lo_rounds: int = eqx.field(static=True)
    fit_method: str = eqx.field(static=True)
    with_fit: bool = eqx.field(static=True, default=True)


class _Settings(eqx.Module):
    """The traced settings: `method` index into `METHODS`, `sigma` (0 when unknown),
    `threshold` (0 when not given), `sigma_max`, `confidence`, `min_inliers`, and `cap_refuses`:
    whether σ̂ at its cap `sigma_max` refuses the model (`robust_homography`: a runaway on
    outliers; not in `detect_planes`, whose cap is a chosen search scale), and `dedupe`: whether
    exact copies of a match count once in the search (`robust_homography`; not in
    `detect_planes`, where it was measured worse on AdelaideRMF, docs/design.md); `retry`:
    whether a model refused for σ̂ at its default cap is searched for again with a larger cap
    (`robust_homography` with σ, threshold and `sigma_max` all left to it); `gate`: the largest
    log₁₀ number of false alarms of an OK result (`inf`: none; the second search's); `lo_sigma`:
    the σ at which the local optimisation's threshold starts when σ is estimated (`inf`: at the
    search's; the second search's: the first cap, so that σ̂ climbs to its smallest fixed point)."""

    method: Int[Array, ""]
    sigma: Float[Array, ""]
    threshold: Float[Array, ""]
    sigma_max: Float[Array, ""]
    confidence: Float[Array, ""]
    min_inliers: Int[Array, ""]
    cap_refuses: Bool[Array, ""]
    dedupe: Bool[Array, ""]
    retry: Bool[Array, ""]
    gate: Float[Array, ""]
    lo_sigma: Float[Array, ""]


def _key_arg(key):
    if key is None:
        raise TypeError("key must be a jax.random key (e.g. jax.random.key(0)), got None")
    if isinstance(key, (int, np.integer)):
        raise TypeError("key must be a jax.random key, got an int; use jax.random.key(seed)")
    return key


class _Inputs(NamedTuple):
    """The validated inputs of one pair: the points `x`, `xp`, the `key` and the kept points
    `valid` (all of them without a mask)."""

    x: Any
    xp: Any
    key: Any
    valid: Any


def _inputs(x, xp, key, mask) -> _Inputs:
    """The checks of the points, the mask and the key ([`robust_homography`][],
    [`detect_planes`][hetero_h.detect_planes])."""
    x, xp = val.point_pair(x, xp, min_points=5, mask=mask, general_position=False)
    mask = val.mask_arg(mask, x.shape[0])
    key = _key_arg(key)
    return _Inputs(x, xp, key, jnp.ones(x.shape[0], bool) if mask is None else mask)


def _options(n, sigma, method, threshold, confidence, max_hypotheses, batch, local_optimization,
             error, sigma_max, min_inliers, dtype, with_fit=True, host=False, cap_refuses=True,
             dedupe=True):
    """`(cfg, st)`: the static `_Config` and the traced `_Settings` of a search, every option
    checked (`ValueError` naming it). `host=True`: the checks only, on the host (no device
    array is created; returns None), for an eager call's host checks."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if error not in ERRORS:
        raise ValueError(f"error must be one of {ERRORS}, got {error!r}")
    if isinstance(confidence, bool) or not (isinstance(confidence, (float, int)) and 0 < confidence < 1):
        raise ValueError(f"confidence must be a number in (0, 1), got {confidence!r}")
    max_hypotheses = val.max_steps_arg(max_hypotheses)
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    if local_optimization not in (True, False, "gold_standard"):
        raise ValueError(f"local_optimization must be True, False or 'gold_standard', got {local_optimization!r}")
    if min_inliers is not None and (
            isinstance(min_inliers, bool) or not isinstance(min_inliers, (int, np.integer)) or min_inliers < 5):
        raise ValueError(f"min_inliers must be an integer >= 5, got {min_inliers!r}")
    if host:
        for name, v in (("sigma", sigma), ("threshold", threshold), ("sigma_max", sigma_max)):
            if v is not None:
                val.sigma_arg(name, v) if hasattr(v, "sigma1") else val.positive_host(name, v)
        return None
    sig = None if sigma is None else val.sigma_arg("sigma", sigma).astype(dtype)
    thr = None if threshold is None else val.positive("threshold", threshold).astype(dtype)
    smax = sigma_max if sigma_max is not None else (2.0 * sig if sig is not None else SIGMA_MAX)
    smax = val.positive("sigma_max", smax).astype(dtype)
    cfg = _Config(
        error=error,
        batch=int(batch),
        max_hypotheses=max_hypotheses,
        lo_rounds=4 if local_optimization else 0,
        fit_method="gold_standard" if local_optimization == "gold_standard" else "normalized_dlt",
        with_fit=bool(with_fit) or local_optimization == "gold_standard",  # its H is the Fit's
    )
    zero = jnp.zeros((), dtype)
    st = _Settings(
        method=jnp.asarray(METHODS.index(method), jnp.int32),
        sigma=zero if sig is None else sig,
        threshold=zero if thr is None else thr,
        sigma_max=smax,
        confidence=jnp.asarray(confidence, dtype),
        min_inliers=jnp.asarray(-1 if min_inliers is None else int(min_inliers), jnp.int32),
        cap_refuses=jnp.asarray(bool(cap_refuses)),
        dedupe=jnp.asarray(bool(dedupe)),
        retry=jnp.asarray(bool(cap_refuses) and sigma is None and threshold is None and sigma_max is None),
        gate=jnp.asarray(jnp.inf, dtype),
        lo_sigma=jnp.asarray(jnp.inf, dtype),
    )
    return cfg, st


def _min_inliers(st, kept, cap: bool = True):
    """The consensus bound: `min_inliers` when given, else `max(10, ⌈0.05 k⌉)` of the `kept`
    point count (traced: a padded call counts its real points); at most `kept` with `cap`."""
    k = jnp.asarray(kept, jnp.int32)
    default = jnp.maximum(10, (k * 5 + 99) // 100)  # ⌈0.05 k⌉ in integers
    bound = jnp.where(st.min_inliers > 0, st.min_inliers, default)
    return jnp.minimum(bound, k) if cap else bound
