"""Accuracy measures of estimated homographies and of detected planes.

- [`transfer_mse`][]: the mean squared symmetric transfer error of homographies on their
  planes' matches (SPEC §5's measure of the joint routes);
- [`match_planes`][] and [`misclassification_error`][]: detected planes against labelled ones
  (AdelaideRMF's convention), the usual multi-model fitting measure of [`detect_planes`][].

Kept apart from the estimators so that an evaluation (an experiment, a benchmark) imports the
measures without the estimators' machinery.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _validation as val

__all__ = ["match_planes", "misclassification_error", "transfer_mse"]


def transfer_mse(Hs: Float[Array, "m 3 3"], planes) -> Float[Array, ""]:
    """Mean squared symmetric transfer error over all matches of all planes, per point and
    direction (the measure of SPEC §5: its square root is the RMS symmetric transfer error).

    **Arguments:** `Hs` (m, 3, 3); `planes` as for [`joint_homographies`][] (usually the
    noise-free matches). **Returns:** a scalar, px².
    """
    from .geometry import symmetric_transfer_error
    from .rank4 import as_padded

    x, xp, mask = as_padded(planes, min_points=1)
    Hs = val.float_array("Hs", Hs)
    if Hs.shape != (x.shape[0], 3, 3):
        raise ValueError(f"Hs must have shape ({x.shape[0]}, 3, 3), got {tuple(Hs.shape)}")
    e2 = jax.vmap(lambda H, a, b: symmetric_transfer_error(H, a, b) ** 2)(Hs, x, xp)
    return jnp.sum(jnp.where(mask, e2, 0.0)) / jnp.sum(mask)


def _plane_overlap(labels, truth):
    """`(lab, tru, overlap, pairs)`: the labels as int arrays, `overlap[i, j]` the number of
    points detected in plane `i` and labelled plane `j + 1`, and `pairs = (rows, cols)` of the
    best one-to-one matching (Hungarian algorithm, maximal total overlap)."""
    from scipy.optimize import linear_sum_assignment

    lab = np.asarray(labels).astype(int)
    tru = np.asarray(truth).astype(int)
    if lab.shape != tru.shape or lab.ndim != 1:
        raise ValueError(f"labels and truth must be (n,) arrays of one length, got {lab.shape} and {tru.shape}")
    m = int(lab.max(initial=-1)) + 1
    K = int(tru.max(initial=0))
    overlap = np.zeros((m, K))
    for i in range(m):
        for j in range(K):
            overlap[i, j] = np.sum((lab == i) & (tru == j + 1))
    pairs = linear_sum_assignment(-overlap) if m and K else (np.zeros(0, int), np.zeros(0, int))
    return lab, tru, overlap, pairs


def match_planes(labels, truth) -> np.ndarray:
    """The best one-to-one matching of detected planes to labelled planes, the one behind
    [`misclassification_error`][] (Hungarian algorithm on the point overlaps).

    **Arguments:** `labels` (n,) int from [`detect_planes`][] (−1 outlier, planes `0..m−1`);
    `truth` (n,) int, AdelaideRMF's convention (0 outlier, planes `1..K`).

    **Returns:** (K,) int: entry `j` is the detected plane matched to labelled plane `j + 1`,
    or −1 when it has none (fewer detected than labelled planes, or a pair of the matching
    without a common point: such a pair adds nothing to the misclassification error either).
    """
    _, tru, overlap, (r, c) = _plane_overlap(labels, truth)
    out = np.full(overlap.shape[1], -1)
    common = overlap[r, c] > 0
    out[c[common]] = r[common]
    return out


def misclassification_error(labels, truth) -> float:
    """The usual multi-model fitting measure: the fraction of points whose label is wrong after
    the best one-to-one matching of the detected planes to the true ones ([`match_planes`][],
    Hungarian algorithm), outliers counted as a class of their own (matched to the true outliers).
    `labels` follows [`detect_planes`][] (−1 outlier, planes `0..m−1`), `truth` AdelaideRMF's
    convention (0 outlier, planes `1..K`).

    **Arguments:** `labels` (n,) int from [`detect_planes`][]; `truth` (n,) int, 0 = outlier.

    **Returns:** a float in [0, 1].
    """
    lab, tru, overlap, (r, c) = _plane_overlap(labels, truth)
    correct = np.sum((lab == -1) & (tru == 0)) + overlap[r, c].sum()
    return float(1.0 - correct / len(lab))
