"""Figures: uncertainty ellipses of transferred points (matplotlib, imported lazily)."""

import numpy as np


def ellipse_path(mean, cov, k: float = 2.0, num: int = 64) -> np.ndarray:
    """Points (num, 2) of the ellipse `{m + k L u : ‖u‖ = 1}`, `L Lᵀ = cov` (2, 2): the
    k-standard-deviation contour (probability 1 − exp(−k²/2) for a Gaussian in 2-D)."""
    mean = np.asarray(mean, float).reshape(2)
    cov = np.asarray(cov, float).reshape(2, 2)
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    if np.any(~np.isfinite(w)) or w.min() < -1e-12 * max(w.max(), 1e-300):
        raise ValueError(f"covs: not a covariance (eigenvalues {w.tolist()})")
    t = np.linspace(0.0, 2 * np.pi, num)
    circle = np.stack([np.cos(t), np.sin(t)])
    return mean + (k * V @ (np.sqrt(np.maximum(w, 0.0))[:, None] * circle)).T


def uncertainty_ellipses(ax, means, covs, *, k: float = 2.0, scale: float = 1.0, **style):
    """Draw the k-σ ellipse of each point on a matplotlib axis.

    **Arguments:**
    - `ax`: a matplotlib `Axes`.
    - `means` (q, 2), `covs` (q, 2, 2): e.g. `fit.transfer(x)` and `fit.transfer_covariance(x)`.
    - `k`: standard deviations (2: 86.5% of a 2-D Gaussian); `scale`: magnify the ellipses
      (say so in the caption) when they are too small to see at image scale.
    - `style`: passed to `matplotlib.collections.LineCollection` (default thin red lines).

    **Returns:** the `LineCollection` added.
    """
    from matplotlib.collections import LineCollection

    means = np.asarray(means, float)
    covs = np.asarray(covs, float)
    if means.ndim != 2 or means.shape[1] != 2 or covs.shape != (means.shape[0], 2, 2):
        raise ValueError(
            f"means must be (q, 2) and covs (q, 2, 2), got {means.shape} and {covs.shape}"
        )
    paths = [ellipse_path(m, c * scale**2, k) for m, c in zip(means, covs)]
    style = {"colors": "tab:red", "linewidths": 0.8, **style}
    coll = LineCollection(paths, **style)
    ax.add_collection(coll)
    ax.autoscale_view()
    return coll


__all__ = ["uncertainty_ellipses", "ellipse_path"]
