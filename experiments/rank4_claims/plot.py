"""Figures of `rank4_claims`, re-plotted from its saved results.

Command: `python experiments/rank4_claims/plot.py results/rank4_claims`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main

NAME = "rank4_claims"
ROUTES = ("independent", "svd", "true_subspace", "true_t", "translation", "weighted")


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for c in results["noise_free"]:
        axes[0].semilogy(range(1, len(c["sv"]) + 1), np.maximum(c["sv"], 1e-18), color="C0", marker="o", ms=3, lw=0.8)
    style_axes(axes[0], xlog=False, ylog=True, ylabel="σ_k / σ_1", xlabel="k",
               title="homography matrix, noise-free, joint frame (rank 4)")
    for j, m in enumerate(cfg["m_values"]):
        sel = [c for c in results["cells"] if c["m"] == m]
        base = np.mean([c["independent_mse"] for c in sel])
        r = [np.sqrt(np.mean([c[f"{k}_mse"] for c in sel]) / base) for k in ROUTES]
        axes[1].bar(np.arange(len(ROUTES)) + 0.4 * j, r, width=0.4, label=f"m = {m}")
    axes[1].axhline(1.0, color="k", lw=0.6)
    axes[1].set_xticks(np.arange(len(ROUTES)) + 0.2, ROUTES, rotation=30, fontsize=8)
    style_axes(axes[1], xlog=False, ylog=True, grid="major", ylabel="RMS / independent",
               title=f"σ = {cfg['sigma']} px")
    return [save_figure(fig, Path(out_dir) / f"{NAME}.png", legend_ncol=2, rect=(0, 0.08, 1, 1))]


if __name__ == "__main__":
    replot_main(plot, NAME)
