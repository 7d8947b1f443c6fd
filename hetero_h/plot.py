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


def ellipse_magnification(covs, *, k: float = 2.0, area: float, n: int) -> float:
    """The factor that makes the median k-σ semi-major axis of `covs` (q, 2, 2) about 0.4 of the
    typical spacing between `n` points spread over `area` px² (`sqrt(area / n)`), rounded to
    the nearest 1, 2 or 5 × 10ᵏ (in log scale) and never below 1: ellipses large enough to see,
    small enough to leave the points visible (500 matches on a 640 × 480 image: a median radius
    of ≈ 10 px).

    **Returns:** the factor (1.0 when `covs` is empty or the ellipses are large already)."""
    covs = np.asarray(covs, float).reshape(-1, 2, 2)
    if covs.shape[0] == 0 or n < 1:
        return 1.0
    semi = k * np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (covs + covs.transpose(0, 2, 1)))[:, -1], 0.0))
    med = float(np.median(semi[np.isfinite(semi)])) if np.isfinite(semi).any() else 0.0
    target = 0.4 * np.sqrt(area / n)
    if not med > 0 or target <= med:
        return 1.0
    raw = target / med
    e = 10.0 ** np.floor(np.log10(raw))
    nice = [m * e for m in (1, 2, 5, 10)]
    return float(max(1.0, min(nice, key=lambda f: abs(np.log(f / raw)))))


#: labels of the worst matches in [`result_figure`][]
N_WORST = 5


def result_figure(result, x, xp, *, images=None, image_size=None, k: float = 2.0,
                  n_worst: int = N_WORST, title=None):
    """Draw a result of `hetero_h.estimate.estimate_matches` on the two views, side by side.

    View 1: the matches, inliers coloured by plane, rejected matches as crosses: black for
    those flagged by the outlier rule, grey for those on no plane (negative label, or left out
    by `--detect`). View 2: the same (smaller dots), the transferred points `π(H x)`
    of every inlier with its k-σ ellipse (the covariance of `π(H x)` from `H`'s and `x`'s
    noise, `hetero_h.estimate`), magnified by [`ellipse_magnification`][] (the factor is
    written on the figure), a line from `π(H x)` to `x'`; the `n_worst` largest symmetric
    transfer errors are labelled `#row: e px` in both views.

    **Arguments:**
    - `result`: the dict of `estimate_matches` (or `result.json` read back).
    - `x`, `xp` (N, 2): the matches of the result, in file order.
    - `images`: `(img1, img2)` arrays drawn under the points, or None: the frame
      `image_size` = (H, W) (default: the points' bounding box).
    - `k`: ellipse size in standard deviations; `n_worst`; `title` (default: a summary).

    **Returns:** the matplotlib figure. Its artists carry `gid`s for tests and scripts:
    `"inliers"`, `"flagged"` and `"unassigned"` (one scatter of each per view), `"ellipses"`,
    `"worst"` (the labels of view 2).
    """
    import jax.numpy as jnp
    from matplotlib import patheffects

    import hetero_h as hh

    from ._experiment_plot import pyplot

    plt = pyplot()
    x, xp = np.asarray(x, float), np.asarray(xp, float)
    N = len(x)
    if images is not None:
        image_size = images[0].shape[:2]
    elif image_size is None:
        hi = np.ceil(np.r_[x, xp].max(axis=0)) + 1
        image_size = (hi[1], hi[0])
    h, w = (float(v) for v in image_size[:2])
    plane_of = np.full(N, -1)
    err = np.full(N, np.nan)
    mean2, obs, covs, ecolor = [], [], [], []
    for i, p in enumerate(result["planes"]):
        r = np.asarray(p["rows"], int)
        plane_of[r] = i
        err[r] = p["symmetric_transfer_error"]
    unassigned = plane_of < 0
    flagged = np.zeros(N, bool)
    for p in result["planes"]:
        if p["outliers"]:
            flagged[np.asarray(p["outliers"], int)] = True
    rejected = unassigned | flagged
    for i, p in enumerate(result["planes"]):
        r = np.asarray(p["rows"], int)
        r = r[~rejected[r]]
        if p["covariance"] is None or not r.size:
            continue
        H, C = jnp.asarray(p["H"]), jnp.asarray(p["covariance"])
        s2 = float(p["sigma_used"]) ** 2
        eye = jnp.broadcast_to(s2 * jnp.eye(2), (r.size, 2, 2))
        mean2.append(np.asarray(hh.transfer(H, jnp.asarray(x[r]))))
        obs.append(xp[r])
        covs.append(np.asarray(hh.transfer_covariance(H, C, jnp.asarray(x[r]), point_cov=eye)))
        ecolor += [f"C{i % 10}"] * r.size
    n_in = int((~rejected).sum())
    size = float(np.clip(5000.0 / max(N, 1), 9.0, 30.0))
    outline = [patheffects.withStroke(linewidth=2.0, foreground="white")]
    thin = [patheffects.withStroke(linewidth=1.6, foreground="0.9")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2))
    scale = ellipse_magnification(np.concatenate(covs) if covs else np.zeros((0, 2, 2)), k=k,
                                  area=h * w, n=N)
    worst = [int(j) for j in np.argsort(np.where(np.isfinite(err), -err, np.inf))[:n_worst]
             if np.isfinite(err[j])]
    colors = np.array([f"C{plane_of[j] % 10}" if plane_of[j] >= 0 else "0.5" for j in range(N)])
    for v, (ax, pts) in enumerate(zip(axes, (x, xp), strict=True)):
        if images is not None:
            ax.imshow(images[v])
        else:
            from matplotlib.patches import Rectangle

            ax.add_patch(Rectangle((0, 0), w, h, fill=False, lw=0.8, color="0.4"))
        if v == 1 and covs:
            from matplotlib.collections import LineCollection

            m2 = np.concatenate(mean2)
            ax.add_collection(LineCollection(np.stack([m2, np.concatenate(obs)], axis=1),
                                             colors=ecolor, linewidths=0.6, alpha=0.8))
            uncertainty_ellipses(ax, m2, np.concatenate(covs), k=k, scale=scale, colors=ecolor,
                                 linewidths=0.7, gid="ellipses")
        ax.scatter(pts[~rejected, 0], pts[~rejected, 1], s=size if v == 0 else 0.5 * size,
                   c=colors[~rejected], edgecolors="white", linewidths=0.6 if v == 0 else 0.3,
                   gid="inliers", zorder=3)
        ax.scatter(pts[unassigned, 0], pts[unassigned, 1], s=1.2 * size, c="0.45", marker="x",
                   linewidths=0.9, gid="unassigned", zorder=4, path_effects=thin)
        ax.scatter(pts[flagged, 0], pts[flagged, 1], s=1.6 * size, c="k", marker="x",
                   linewidths=1.1, gid="flagged", zorder=4, path_effects=outline)
        for j in worst:
            left = pts[j, 0] > 0.75 * w  # keep the label inside the frame
            t = ax.annotate(f"#{j}: {err[j]:.1f} px", pts[j], xytext=(-4 if left else 4, 4),
                            textcoords="offset points", ha="right" if left else "left", fontsize=7,
                            color="k", zorder=5, path_effects=outline)
            t.set_gid("worst" if v == 1 else "worst-view1")
        ax.set_xlim(0, w)
        ax.set_ylim(h, 0)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=7)
    axes[0].set_title(f"view 1: {n_in} inliers (coloured by plane), {int(flagged.sum())} flagged, "
                      f"{int(unassigned.sum())} on no plane", fontsize=9)
    axes[1].set_title(f"view 2: x' and π(Hx) with {k:g}σ ellipses, magnified {scale:g}×", fontsize=9)
    for i, p in enumerate(result["planes"]):
        axes[0].scatter([], [], s=20, color=f"C{i % 10}",
                        label=f"plane {p['label']}: {p['n']} matches, σ̂ {p['sigma_hat']:.2f} px")
    rule = f"> {result.get('outlier_k', 5):g}σ" if "outlier_k" in result else "outlier rule"
    axes[0].scatter([], [], s=20, c="k", marker="x", label=f"flagged (sym. transfer error {rule})")
    axes[0].scatter([], [], s=20, c="0.55", marker="x", label="on no plane (label < 0, or --detect)",
                    path_effects=thin)
    fig.legend(loc="lower center", bbox_to_anchor=(0.5, 0.025), ncol=min(4, len(result["planes"]) + 2),
               fontsize=7, frameon=False)
    fig.text(0.5, 0.005, f"ellipses: {k:g}σ of π(Hx) (H and x noise), magnified {scale:g}× · labels: the "
             f"{len(worst)} largest symmetric transfer errors of the matches on a plane (#row in the "
             "file, 0-based)", ha="center", va="bottom", fontsize=7, color="0.25")
    if title is None:
        title = (f"{result.get('file', 'matches')}: {N} matches, {len(result['planes'])} plane(s), "
                 f"method {result['method']}, status {result['status']}")
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.04, right=0.99, bottom=0.15, top=0.88, wspace=0.1)
    return fig


__all__ = ["uncertainty_ellipses", "ellipse_path", "ellipse_magnification", "matches_figure", "result_figure"]
