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
    paths = [ellipse_path(m, c * scale**2, k) for m, c in zip(means, covs, strict=True)]
    style = {"colors": "tab:red", "linewidths": 0.8, **style}
    coll = LineCollection(paths, **style)
    ax.add_collection(coll)
    ax.autoscale_view()
    return coll


def matches_figure(x, xp, labels, *, images=None, image_size=None, errors=None, title=None):
    """The two views side by side with the matches coloured by plane label.

    **Arguments:**
    - `x`, `xp` (N, 2) pixels; `labels` (N,) int: planes ≥ 1 (or ≥ 0) in colours, negative
      labels (and AdelaideRMF's 0 when `images` come from it: pass −1) in grey.
    - `images`: `(img1, img2)` arrays drawn under the points, or None: the points alone on
      the image frame `image_size` = (H, W) (default: the points' bounding box).
    - `errors` (N,) optional, e.g. held-out symmetric transfer errors in px: drawn as the
      marker size (NaN: not evaluated, a small dot) with a size legend.
    - `title`: the figure title.

    **Returns:** the matplotlib figure (save and close it, e.g. with
    `hetero_h._experiment_plot.save_figure`).
    """
    from ._experiment_plot import pyplot

    plt = pyplot()
    x, xp, labels = np.asarray(x, float), np.asarray(xp, float), np.asarray(labels)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    if images is None:
        if image_size is None:
            hi = np.ceil(np.r_[x, xp].max(axis=0)) + 1
            image_size = (hi[1], hi[0])
    else:
        image_size = images[0].shape[:2]
    h, w = image_size
    size = np.full(len(x), 6.0)
    if errors is not None:
        e = np.asarray(errors, float)
        size = np.where(np.isfinite(e), 4.0 + 12.0 * np.clip(e, 0, 10), 2.0)
    planes = [k for k in np.unique(labels) if k >= 0]
    for v, (ax, pts) in enumerate(zip(axes, (x, xp), strict=True)):
        if images is not None:
            ax.imshow(images[v])
        else:
            from matplotlib.patches import Rectangle

            ax.add_patch(Rectangle((0, 0), w, h, fill=False, lw=0.8, color="0.4"))
        out = labels < 0
        ax.scatter(pts[out, 0], pts[out, 1], s=3, color="0.6", label="no plane" if v == 0 else None)
        for i, k in enumerate(planes):
            sel = labels == k
            ax.scatter(pts[sel, 0], pts[sel, 1], s=size[sel], color=f"C{i % 10}",
                       edgecolors="k", linewidths=0.2, label=f"plane {k} ({int(sel.sum())})" if v == 0 else None)
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.set_title(f"view {v + 1}", fontsize=9)
        ax.tick_params(labelsize=7)
    if errors is not None:
        for e in (0.5, 2, 5):
            axes[1].scatter([], [], s=4.0 + 12.0 * e, color="0.5", label=f"{e:g} px")
    fig.legend(loc="lower center", ncol=min(8, len(planes) + 4), fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 0.95))
    return fig


__all__ = ["uncertainty_ellipses", "ellipse_path", "matches_figure"]
