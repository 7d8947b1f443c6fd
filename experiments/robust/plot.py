"""Figures of `robust`, re-plotted from its saved results.

Command: `python experiments/robust/plot.py results/robust`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main

NAME = "robust"
METHODS = ("msac", "sigma_consensus", "msac_sigma_unknown", "RANSAC", "LMEDS", "USAC_MAGSAC", "pymagsac", "poselib", "pycolmap")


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
    paths = [save_figure(fig, Path(out_dir) / f"{NAME}.png", legend_ncol=3, rect=(0, 0.1, 1, 1))]
    seqs = [r for r in results.get("adelaide", {}).get("sequences", []) if "held_out" in r]
    if seqs:
        paths.append(plot_held_out(plt, seqs, out_dir))
    return paths


def plot_held_out(plt, seqs, out_dir) -> Path:
    """Median held-out symmetric transfer error per AdelaideRMF sequence: the joint homographies
    of the detected planes (matched points) against those of the labelled planes (the same points)."""
    fig, ax = plt.subplots(figsize=(max(4.0, 0.45 * len(seqs) + 1.5), 3.6))
    pos = np.arange(len(seqs))
    nan = float("nan")
    det = [r["held_out"]["detected_median"] or nan for r in seqs]
    lab = [r["held_out"]["labelled_median_matched"] or nan for r in seqs]
    ax.plot(pos, lab, "o", ms=5, label="labelled planes (raw labels)")
    ax.plot(pos, det, "x", ms=6, label="detected planes (detect_planes)")
    ax.set_xticks(pos, [r["name"] for r in seqs], rotation=60, ha="right")
    style_axes(ax, xlog=False, ylog=True, ylabel="median held-out transfer error (px)")
    ax.legend(fontsize=8, frameon=False)
    return save_figure(fig, Path(out_dir) / f"{NAME}_held_out.png")


if __name__ == "__main__":
    replot_main(plot, NAME)
