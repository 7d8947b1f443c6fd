"""Figures of `pose`, re-plotted from its saved results.

Command: `python experiments/pose/plot.py results/pose`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main

NAME = "pose"


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    cells = results["cells"]
    keys = sorted({(c["m"], c["method"]) for c in cells})
    colors = dict(zip(sorted({c["m"] for c in cells}), plt.get_cmap("tab10").colors, strict=False))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    # the single planes are the same for both methods: drawn once per m, from the longer sweep
    count = {k: sum(1 for c in cells if (c["m"], c["method"]) == k) for k in keys}
    single_from = {m: max((k for k in keys if k[0] == m), key=lambda k: count[k])[1] for m, _ in keys}
    for m, meth in keys:
        sel = sorted((c for c in cells if c["m"] == m and c["method"] == meth), key=lambda c: c["sigma"])
        s = [c["sigma"] for c in sel]
        ls = "-" if meth == "ml" else "--"
        col = colors[m]
        axes[0].plot(s, [c["rms_rot_joint_deg"] for c in sel], ls, marker="o", ms=3, color=col,
                     label=f"joint m={m} {meth}")
        if meth == single_from[m]:
            axes[0].plot(s, [c["rms_rot_best_single_deg"] for c in sel], ":", marker="x", ms=4, color=col,
                         label=f"best single plane of m={m}")
        for ax, k in ((axes[1], "nees_full"), (axes[2], None)):
            if k:
                v = np.array([c[k] for c in sel])
                ax.errorbar(s, v[:, 0], yerr=2 * v[:, 1], fmt=ls, marker="o", ms=3, color=col, capsize=2,
                            label=f"m={m} {meth}")
            else:
                v = np.array([[c["mse_over_bound"]["mean"], c["mse_over_bound"]["se"]] for c in sel])
                ax.errorbar(s, v[:, 0], yerr=2 * v[:, 1], fmt=ls, marker="o", ms=3, color=col, capsize=2,
                            label=f"m={m} {meth}")
    for ax in axes[1:]:
        ax.axhline(1.0, color="k", lw=0.8)
    style_axes(axes[0], xlog=True, ylog=True, xlabel="σ (px)", ylabel="rotation error, RMS (°)")
    style_axes(axes[1], xlog=True, ylog=False, xlabel="σ (px)", ylabel="NEES of θ / (5 + 3m), ± 2 s.e.")
    style_axes(axes[2], xlog=True, ylog=False, xlabel="σ (px)", ylabel="tr MSE(θ) / tr KCR bound, ± 2 s.e.")
    sig = sorted({c["sigma"] for c in cells})
    for ax in axes:
        ax.set_xticks(sig, [f"{v:g}" for v in sig])
        ax.xaxis.set_minor_formatter(plt.NullFormatter())
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    return [save_figure(fig, Path(out_dir) / f"{NAME}.png", rect=(0, 0.02, 1, 1))]


if __name__ == "__main__":
    replot_main(plot, NAME)
