"""Detection of several planes in unlabelled matches of a multi-plane scene.

[`detect_planes`][] fits planes one after the other with the single-pair search of
[`robust_homography`][hetero_h.robust_homography] (one compiled program for every fit),
re-assigns every point to its best plane and refines the planes jointly with
[`joint_homographies`][hetero_h.joint_homographies]. Eager only: the number of planes found is
data-dependent. Its design and the measurements behind its defaults are in `docs/design.md`
("Several planes").
"""

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validation as val
from ._robust_kernels import _frame, _sq_errors
from ._robust_options import _Config, _inputs, _min_inliers, _options, _Settings
from .fit import _duplicates_host
from .robust import _robust

__all__ = ["PlanesInfo", "detect_planes"]

#: default upper bound of σ (px) of [`detect_planes`][] when σ is unknown (its docstring says why)
PLANES_SIGMA_MAX = 1.0


class PlanesInfo(eqx.Module):
    """Diagnostics of [`detect_planes`][] (eager; plain arrays).

    - `sequential`: the [`RobustInfo`][] of each sequential fit, in order (the last one is the
      fit that stopped the search, unless `max_planes` were found).
    - `thresholds` (m,): the inlier threshold (px) of each detected plane; `sigmas` (m,) its σ.
    - `joint`: the route used for the final refinement (`"weighted"`, `"ml"`,
      `"independent"`, or `"none"` for fewer than one plane), and `joint_note`: why a
      fallback was taken (empty when the requested route ran).
    """

    sequential: tuple
    thresholds: Float[Array, " m"]
    sigmas: Float[Array, " m"]
    joint: str = eqx.field(static=True)
    joint_note: str = eqx.field(static=True)


class _Planes(NamedTuple):
    """Planes found so far (NumPy): `Hs` (m, 3, 3), the squared inlier thresholds `t2` (m,)
    and the σ's (m,) of their fits."""

    Hs: np.ndarray
    t2: np.ndarray
    sigmas: np.ndarray


class _Refined(NamedTuple):
    """The outcome of the joint refinement: the homographies `Hs` (m, 3, 3), the `route` taken
    and the `note` of why a fallback was (empty when the requested route ran)."""

    Hs: np.ndarray
    route: str
    note: str


@functools.partial(jax.jit, static_argnames="error")
def _plane_errors(x, xp, valid, Hs, error):
    """Squared errors (m, n) of every point to every plane, in pixels²."""
    xn, xpn, ((c, l), (cp, lp)) = _frame(x, xp, valid)

    def one(H):
        # H (pixels) → the frame: T' H T⁻¹
        T = jnp.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], x.dtype)
        Ti = T.at[:2, :2].multiply(l).at[:2, 2].set(c)
        Tp = T.at[:2, :2].multiply(1 / lp).at[:2, 2].set(-cp / lp)
        Hn = Tp @ H @ Ti
        return _sq_errors(Hn / jnp.linalg.norm(Hn), xn, xpn, (l, lp), error)

    return jax.vmap(one)(Hs)


def _padded(planes, dtype, n_max):
    """The padded form `(x, xp, mask)` of a list of planes, each padded to `n_max` points: the
    number of input points of [`detect_planes`][], so that the joint fit's shape is `(m, n)`
    whatever the planes' sizes, and a caller who pads its inputs to a few sizes (with `mask`)
    compiles one joint program per size and number of planes (a subset or re-split of the
    same matches included)."""
    m = len(planes)
    X, XP = np.zeros((m, n_max, 2)), np.zeros((m, n_max, 2))
    M = np.zeros((m, n_max), bool)
    for i, (a, b) in enumerate(planes):
        X[i, : len(a)], XP[i, : len(a)], M[i, : len(a)] = a, b, True
    return jnp.asarray(X, dtype), jnp.asarray(XP, dtype), jnp.asarray(M)


def _assign(x, xp, valid, Hs, t2, error):
    """Each point's plane: the best among those within their threshold (error relative to the
    plane's threshold `t2`); −1 otherwise (and for every point when there is no plane)."""
    if len(Hs) == 0:
        return np.full(x.shape[0], -1)
    d2 = np.asarray(_plane_errors(x, xp, valid, jnp.asarray(Hs, x.dtype), error))
    r = d2 / t2[:, None]
    best = np.argmin(r, axis=0)
    return np.where((np.min(r, axis=0) < 1.0) & np.asarray(valid), best, -1)


def _sequential(x, xp, valid, key, max_planes, mi, st: _Settings, cfg: _Config):
    """Step 1: robust fits on the points not yet explained, stopped at the first fit without
    consensus (fewer than `mi` inliers) or after `max_planes`: `(planes, infos)`, the
    [`RobustInfo`][] of every fit (the stopping one included)."""
    remaining = valid
    Hs, thresholds, sigmas, infos = [], [], [], []
    for k in jax.random.split(key, int(max_planes)):
        if int(jnp.sum(remaining)) < max(mi, 5):
            break
        H, inl, info = _robust(x, xp, k, remaining, st, cfg)
        infos.append(info)
        if int(info.status) not in (val.Status.OK, val.Status.MAX_STEPS) or int(info.n_inliers) < mi:
            break
        Hs.append(np.asarray(H))
        thresholds.append(float(info.threshold))
        sigmas.append(float(info.sigma))
        remaining = remaining & ~inl
    planes = _Planes(np.array(Hs).reshape(-1, 3, 3), np.array(thresholds) ** 2, np.array(sigmas))
    return planes, tuple(infos)


def _refine(x, xp, labels, Hs, joint, sigma) -> _Refined:
    """Step 3: the planes of `labels` refined jointly ([`joint_homographies`][hetero_h.joint_homographies],
    route `joint` for two planes or more, `"independent"` for one); the sequential estimates
    `Hs` are kept when a plane has fewer than 5 points or the route gives NaN, and the
    independent fits are used when it fails. `sigma`: the known σ, or None."""
    from .joint import joint_homographies

    m = len(Hs)
    if m == 0:
        return _Refined(Hs, "none", "")
    route = joint if m >= 2 else "independent"
    xs, xps = np.asarray(x), np.asarray(xp)
    planes = [(xs[labels == k], xps[labels == k]) for k in range(m)]
    if any(len(p[0]) < 5 for p in planes):
        return _Refined(Hs, "none", "a plane has fewer than 5 points after re-assignment: sequential estimates kept")
    try:
        kw = {} if sigma is None else {"sigma": sigma}
        Hj = np.asarray(joint_homographies(_padded(planes, x.dtype, x.shape[0]), method=route, throw=False, **kw))
        if np.all(np.isfinite(Hj)):
            return _Refined(Hj, route, "")
        return _Refined(Hs, "none", f"joint route {route!r} gave NaN (status not OK): sequential estimates kept")
    except (ValueError, RuntimeError) as err:
        note = f"joint route {route!r} failed ({err}); independent normalised DLT used"
        Hi = joint_homographies(_padded(planes, x.dtype, x.shape[0]), method="independent", throw=False)
        return _Refined(np.asarray(Hi), "independent", note)


def detect_planes(
    x: Float[Array, "n 2"],
    xp: Float[Array, "n 2"],
    *,
    key,
    max_planes: int = 8,
    min_inliers: int | None = None,
    sigma=None,
    method: str = "msac",
    threshold=None,
    confidence: float = 0.999,
    max_hypotheses: int = 20_000,
    batch: int = 32,
    error: str = "sampson",
    sigma_max=None,
    joint: str = "weighted",
    mask=None,
    return_info: bool = False,
):
    """Planes in *unlabelled* matches of a multi-plane scene.

    1. Sequential robust fitting ([`robust_homography`][] on the points not yet explained,
       the same compiled program for every fit), stopped at the first fit without consensus
       (`min_inliers`) or after `max_planes`.
    2. Each point re-assigned to the plane of smallest error relative to that plane's
       threshold (a point within no plane's threshold is an outlier, −1); planes left with
       fewer than `min_inliers` points are dropped.
    3. The planes refined jointly with [`joint_homographies`][hetero_h.joint_homographies]
       (`joint`: `"weighted"` (default), `"ml"`, or `"independent"`; one plane: its
       normalised DLT), then step 2 once more with the refined homographies.

    Eager only (the number of planes found is data-dependent). Arguments as for
    [`robust_homography`][]; `min_inliers` default `max(10, ⌈0.05 n⌉)`; `sigma_max` (σ unknown)
    default `PLANES_SIGMA_MAX` = 1 px, not 3: in a multi-plane scene the search threshold must
    separate neighbouring planes (at 3 px the first fit merged neighbouring planes; the
    measurements are in docs/design.md, "Several planes"). A fit whose σ̂ reaches that cap is
    kept (in `robust_homography` it is refused as a runaway on outliers): here the cap is the
    chosen search scale, and a noisier plane is still found at it (AdelaideRMF `physics`, σ̂ ≈
    2 px: refused on 4 of 5 keys before). Exact copies of a match count once in the
    consensus bounds and the joint refinement and take their first copy's label, but each copy
    counts in the sequential search (unlike `robust_homography`: counted once there, the mean
    misclassification on AdelaideRMF over 5 keys was 0.124 against 0.111; docs/design.md).

    **Returns:** `(labels, Hs)`: `labels` (n,) int, −1 for outliers, `k` for plane `k` (planes
    ordered by detection); `Hs` (m, 3, 3) the representatives. With `return_info`, also a
    [`PlanesInfo`][].
    """
    x, xp, key, valid = _inputs(x, xp, key, mask)
    if isinstance(max_planes, bool) or not isinstance(max_planes, (int, np.integer)) or max_planes < 1:
        raise ValueError(f"max_planes must be a positive integer, got {max_planes!r}")
    if joint not in ("weighted", "ml", "independent"):
        raise ValueError(f"joint must be 'weighted', 'ml' or 'independent', got {joint!r}")
    if sigma_max is None and sigma is None:
        sigma_max = PLANES_SIGMA_MAX
    cfg, st = _options(x.shape[0], sigma, method, threshold, confidence, max_hypotheses, batch, True, error,
                       sigma_max, min_inliers, x.dtype, with_fit=return_info, cap_refuses=False,
                       dedupe=False)
    # exact copies of a match count in the search but once in the consensus bounds and the joint
    # refinement; they take their first copy's label (the same errors)
    copy = _duplicates_host(x, xp, np.asarray(valid))[0]
    mi = int(_min_inliers(st, int(np.sum(np.asarray(valid) & ~copy)), cap=False))
    found, infos = _sequential(x, xp, valid, key, max_planes, mi, st, cfg)
    labels = _assign(x, xp, valid, found.Hs, found.t2, error)
    keep = [k for k in range(len(found.Hs)) if np.sum((labels == k) & ~copy) >= mi]
    found = _Planes(found.Hs[keep], found.t2[keep], found.sigmas[keep])
    labels = _assign(x, xp, valid, found.Hs, found.t2, error)
    refined = _refine(x, xp, np.where(copy, -1, labels), found.Hs, joint, None if sigma is None else float(st.sigma))
    if len(found.Hs) >= 1:
        labels = _assign(x, xp, valid, refined.Hs, found.t2, error)
    labels = jnp.asarray(labels, jnp.int32)
    Hs = jnp.asarray(refined.Hs, x.dtype).reshape(-1, 3, 3)
    if return_info:
        info = PlanesInfo(infos, jnp.sqrt(jnp.asarray(found.t2, x.dtype)), jnp.asarray(found.sigmas, x.dtype),
                          refined.route, refined.note)
        return labels, Hs, info
    return labels, Hs
