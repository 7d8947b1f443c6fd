"""Today's robust homography peers (issue 26), one wrapper each, beside OpenCV's USAC_MAGSAC:
the home of the peer wrappers of the experiment `robust` and of `benchmarks/bench_robust.py`.

Every wrapper is `(x, xp, threshold, seed) -> (H or None, inliers)`: `x`, `xp` (n, 2) pixel
coordinates, `threshold` in pixels on the one-sided transfer error ‖x' − H x‖ (the convention
of `cv2.findHomography`; the experiment passes `√(2·χ²₂(0.999)) σ = 5.26 σ`), `seed` an int
where the peer takes one; `H` (3, 3) with `H[2, 2] = 1` or None on a failure, `inliers` (n,)
bool. Settings shared with OpenCV's call: confidence 0.999, at most 20 000 iterations; the rest
are each package's defaults (written at each wrapper). None of them has a batched entry point:
callers loop over pairs.

- `USAC_MAGSAC`: `cv2.findHomography(x, xp, cv2.USAC_MAGSAC, threshold, maxIters, confidence)`
  (the threshold is MAGSAC's maximum σ-threshold; seeded by OpenCV itself).
- `pymagsac`: MAGSAC++ by its authors, `pymagsac.findHomography(correspondences (n, 4), w1, h1,
  w2, h2, probabilities, sampler=0 (uniform), use_magsac_plus_plus=True, sigma_th=threshold,
  conf, min_iters=50, max_iters, partition_num=5)`; images taken as 640 px (the synthetic
  grid's) or the points' extent; no seed argument (its own generator). Its time is set by the
  iteration cap: at 20 000 it took 15–52 ms per pair of 100 matches at 50 % outliers, at its
  own default `max_iters = 1000` 1.6–6 ms with the same errors to ±25 % (4 pairs, 2026-12-24).
- `poselib`: LO-RANSAC with non-linear refinement on the inliers, `poselib.estimate_homography(
  x, xp, {max_reproj_error, success_prob, max_iterations, seed})` (defaults kept:
  `min_iterations = 1000`, refinement with a Cauchy loss of scale half the threshold).
- `pycolmap`: COLMAP's LO-RANSAC, `pycolmap.estimate_homography_matrix(x, xp,
  RANSACOptions(max_error, confidence, max_num_trials, random_seed))` (defaults kept:
  `min_num_trials = 1000`, one thread).

`available()` lists the peers whose package imports; `absent()` the others (the experiment
reports them as absent, the tests skip them).
"""

import importlib
import importlib.metadata

import numpy as np

CONFIDENCE = 0.999
MAX_ITERS = 20000
PACKAGES = {"USAC_MAGSAC": "cv2", "pymagsac": "pymagsac", "poselib": "poselib", "pycolmap": "pycolmap"}
DISTRIBUTIONS = {"USAC_MAGSAC": "opencv-python-headless", "pymagsac": "pymagsac", "poselib": "poselib",
                 "pycolmap": "pycolmap"}
NEW = ("pymagsac", "poselib", "pycolmap")  # issue 26's peers (USAC_MAGSAC was there before)


def _module(name):
    try:
        return importlib.import_module(PACKAGES[name])
    except ImportError:
        return None


def version(name):
    """The installed version of a peer's package, None when it does not import."""
    mod = _module(name)
    if mod is None:
        return None
    try:
        return importlib.metadata.version(DISTRIBUTIONS[name])
    except importlib.metadata.PackageNotFoundError:
        return getattr(mod, "__version__", "unknown")


def available(names=NEW):
    return [n for n in names if _module(n) is not None]


def absent(names=NEW):
    return [n for n in names if _module(n) is None]


def _result(H, inliers, n):
    mask = np.zeros(n, bool) if inliers is None else np.asarray(inliers, bool).reshape(-1)
    if H is None or mask.sum() < 4:
        return None, np.zeros(n, bool)
    H = np.asarray(H, np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(H[2, 2]) < 1e-300:
        return None, np.zeros(n, bool)
    return H / H[2, 2], mask


def usac_magsac(x, xp, threshold, seed=0):
    import cv2

    n = len(x)
    if n < 4:
        return None, np.zeros(n, bool)
    H, m = cv2.findHomography(np.asarray(x, np.float64), np.asarray(xp, np.float64), cv2.USAC_MAGSAC,
                              threshold, maxIters=MAX_ITERS, confidence=CONFIDENCE)
    return _result(H, m, n)


def pymagsac(x, xp, threshold, seed=0, size=None):
    import pymagsac as pm

    n = len(x)
    if n < 4:
        return None, np.zeros(n, bool)
    x, xp = np.asarray(x, np.float64), np.asarray(xp, np.float64)
    w1, h1 = size or (max(float(x[:, 0].max()), 1.0), max(float(x[:, 1].max()), 1.0))
    w2, h2 = size or (max(float(xp[:, 0].max()), 1.0), max(float(xp[:, 1].max()), 1.0))
    H, m = pm.findHomography(np.ascontiguousarray(np.c_[x, xp]), w1, h1, w2, h2, np.zeros(0), sampler=0,
                             use_magsac_plus_plus=True, sigma_th=float(threshold), conf=CONFIDENCE,
                             max_iters=MAX_ITERS)
    return _result(H, m, n)


def poselib(x, xp, threshold, seed=0):
    import poselib as pl

    n = len(x)
    if n < 4:
        return None, np.zeros(n, bool)
    H, info = pl.estimate_homography(np.asarray(x, np.float64), np.asarray(xp, np.float64),
                                     {"max_reproj_error": float(threshold), "success_prob": CONFIDENCE,
                                      "max_iterations": MAX_ITERS, "seed": int(seed)})
    return _result(H, info.get("inliers"), n)


def pycolmap(x, xp, threshold, seed=0):
    import pycolmap as pc

    n = len(x)
    if n < 4:
        return None, np.zeros(n, bool)
    opt = pc.RANSACOptions(max_error=float(threshold), confidence=CONFIDENCE, max_num_trials=MAX_ITERS,
                           random_seed=int(seed))
    r = pc.estimate_homography_matrix(np.asarray(x, np.float64), np.asarray(xp, np.float64), opt)
    return (None, np.zeros(n, bool)) if r is None else _result(r["H"], r["inlier_mask"], n)


WRAPPERS = {"USAC_MAGSAC": usac_magsac, "pymagsac": pymagsac, "poselib": poselib, "pycolmap": pycolmap}


def sequential(fit, x, xp, threshold, min_inliers, max_planes=8, seed=0):
    """Plane labels (n,) by sequential fitting with one peer wrapper `fit`: fit, remove its
    inliers, repeat while ≥ `min_inliers` (−1: not assigned); the plane index seeds each fit."""
    labels = np.full(len(x), -1)
    remaining = np.ones(len(x), bool)
    for p in range(max_planes):
        idx = np.flatnonzero(remaining)
        if len(idx) < max(min_inliers, 5):
            break
        H, m = fit(x[idx], xp[idx], threshold, seed + p)
        if H is None or m.sum() < min_inliers:
            break
        labels[idx[m]] = p
        remaining[idx[m]] = False
    return labels
