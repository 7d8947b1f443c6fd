"""Figures of `optimality`, re-plotted from its saved results.

Command: `python experiments/optimality/plot.py results/optimality`
(the folder holding `optimality.json`; figures are written next to it).
"""

import sys
from pathlib import Path

import numpy as np

NAME = "optimality"
STYLE = {"dlt2": ("tab:red", "-"), "dlt3": ("tab:red", "--"), "ndlt2": ("tab:blue", "-"),
         "ndlt3": ("tab:blue", "--"), "sampson": ("tab:olive", ":"), "fns": ("tab:green", "-"),
         "gold_standard": ("k", "-"), "hyper_renormalization": ("tab:purple", "-."),
         "hyper_least_squares": ("tab:cyan", "--"), "cv2": ("tab:orange", ":")}


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    from hetero_h._experiment_plot import pyplot, save_figure, style_axes

    plt = pyplot()
    cells = results["cells"]
    scenes = list(cfg["scenes"])
    ests = [e for e in STYLE if any(c["estimator"] == e for c in cells)]
    fig, axes = plt.subplots(2, len(scenes), figsize=(max(3.2 * len(scenes), 7.0), 6.4), squeeze=False, sharex=True)
    for j, sc in enumerate(scenes):
        for e in ests:
            cs = sorted((c for c in cells if c["scene"] == sc and c["estimator"] == e), key=lambda c: c["sigma"])
            s = np.array([c["sigma"] for c in cs])
            color, ls = STYLE[e]
            axes[0, j].errorbar(s, [c["rms_ratio"] for c in cs], yerr=[c["rms_ratio_se"] for c in cs], color=color,
                                ls=ls, marker="o", ms=2.5, lw=1.1, capsize=1.5, label=e if j == 0 else None)
            axes[1, j].plot(s, [c["bias"] for c in cs], color=color, ls=ls, marker="o", ms=2.5, lw=1.1)
        axes[0, j].axhline(1.0, color="k", lw=0.6)
        axes[0, j].axhline(1.01, color="gray", lw=0.5, ls=":")
        style_axes(axes[0, j], title=sc, ylabel="RMS error / √tr V_KCR" if j == 0 else None)
        style_axes(axes[1, j], xlabel="σ (px)", ylabel="‖bias‖ / √tr V_KCR" if j == 0 else None)
    title = f"Distance to the KCR bound, Hartley-normalised coordinates ({cfg['trials']} trials per point)"
    return [save_figure(fig, Path(out_dir) / f"{NAME}.png", title=title, legend_ncol=5, rect=(0, 0.07, 1, 0.96))]


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from hetero_h.experiment import replot_main

    replot_main(plot, NAME)
