"""Figures of `translation_direction`, re-plotted from its saved results.

Command: `python experiments/translation_direction/plot.py results/translation_direction`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main

NAME = "translation_direction"
ROUTES = ("plain", "wlra", "weighted", "ml")


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    cells = results["cells"]
    colors = dict(zip(ROUTES, plt.get_cmap("tab10").colors, strict=False))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, key, fixed in ((axes[0], "m", ("sigma", 1.0)), (axes[1], "sigma", ("m", 4))):
        sel = [c for c in cells if np.isclose(c[fixed[0]], fixed[1])]
        xs = sorted({c[key] for c in sel})
        for k in ROUTES:
            q = np.array([np.percentile([c[f"{k}_deg"] for c in sel if np.isclose(c[key], v)], [25, 50, 75])
                          for v in xs]) if xs else np.zeros((0, 3))
            if len(q):
                ax.plot(xs, q[:, 1], marker="o", ms=3, color=colors[k], label=k if key == "m" else None)
                ax.fill_between(xs, q[:, 0], q[:, 2], color=colors[k], alpha=0.15, lw=0)
        style_axes(ax, xlog=key == "sigma", ylog=True, ylabel="angular error of t (°), median and quartiles",
                   xlabel="planes m (σ = 1 px)" if key == "m" else "σ (px), 4 planes")
    return [save_figure(fig, Path(out_dir) / f"{NAME}.png", legend_ncol=4, rect=(0, 0.08, 1, 1))]


if __name__ == "__main__":
    replot_main(plot, NAME)
