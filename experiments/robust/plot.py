"""Figures of `robust`, re-plotted from its saved results.

Command: `python experiments/robust/plot.py results/robust`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main

NAME = "robust"
METHODS = ("msac", "sigma_consensus", "msac_sigma_unknown", "RANSAC", "LMEDS", "USAC_MAGSAC")


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    cells = results["cells"]
    sigmas = sorted({c["sigma"] for c in cells})
    fig, axes = plt.subplots(1, len(sigmas), figsize=(3.6 * len(sigmas), 3.6), squeeze=False)
    for ax, s in zip(axes[0], sigmas, strict=True):
        sel = sorted([c for c in cells if np.isclose(c["sigma"], s)], key=lambda c: c["ratio"])
        for m in METHODS:
            ys = [c[m]["median"] for c in sel if m in c]
            if ys:
                ax.plot([100 * c["ratio"] for c in sel if m in c], ys, marker="o", ms=3, label=m)
        style_axes(ax, xlog=False, ylog=True, xlabel=f"outliers (%), σ = {s:g} px", ylabel="median RMS transfer error (px)")
    return [save_figure(fig, Path(out_dir) / f"{NAME}.png", legend_ncol=3, rect=(0, 0.1, 1, 1))]


if __name__ == "__main__":
    replot_main(plot, NAME)
