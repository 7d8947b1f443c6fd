"""Figures of `multiplane_synthetic`, re-plotted from its saved results.

Command: `python experiments/multiplane_synthetic/plot.py results/multiplane_synthetic`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main, sibling_module

NAME = "multiplane_synthetic"


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    run = sibling_module(__file__, "run")
    cells = results["cells"]
    methods = [k for k in cfg["methods"] if any(f"{k}_mse" in c for c in cells)]
    colors = dict(zip(methods, plt.get_cmap("tab10").colors, strict=False))
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    A = [c for c in cells if c["part"] == "A"]
    for j, k in enumerate(methods):
        r = np.sqrt(np.nanmean([c.get(f"{k}_mse", np.nan) for c in A]))
        axes[0].bar(j, r, color=colors[k], label=k)
    axes[0].axhline(np.sqrt(np.nanmean([c["independent_mse"] for c in A])) * run.ANCHOR, color="k", ls=":",
                    lw=1, label="independent × 0.793 (SPEC §5)")
    axes[0].set_xticks(range(len(methods)), methods, rotation=30, fontsize=8)
    style_axes(axes[0], xlog=False, ylog=False, grid="major", ylabel="RMS symmetric transfer error (px)",
               title=f"4 planes, σ = 1 px, {len(A)} scenes")
    for ax, key, xs, where in ((axes[1], "m", sorted({c["m"] for c in cells}), lambda v: dict(sigma=1.0, m=v)),
                               (axes[2], "sigma", sorted({c["sigma"] for c in cells if c["m"] == 4}),
                                lambda v: dict(m=4, sigma=v))):
        for k in methods:
            if k == "independent":
                continue
            pts = []
            for v in xs:
                sel = [c for c in cells if all(np.isclose(c[a], b) for a, b in where(v).items())]
                r, se, n = run.rms_ratio(sel, k, "independent")
                if np.isfinite(r):
                    pts.append((v, r, se))
            if pts:
                p = np.array(pts)
                ax.errorbar(p[:, 0], p[:, 1], yerr=p[:, 2], color=colors[k], marker="o", ms=3, lw=1.2, capsize=2)
        ax.axhline(1.0, color="k", lw=0.6)
        ax.axhline(run.ANCHOR, color="k", ls=":", lw=1)
        style_axes(ax, xlog=key == "sigma", ylog=True, grid="major", ylabel="RMS / independent",
                   xlabel="planes m (σ = 1 px)" if key == "m" else "σ (px), 4 planes")
    return [save_figure(fig, Path(out_dir) / f"{NAME}.png", legend_ncol=4, rect=(0, 0.08, 1, 1))]


if __name__ == "__main__":
    replot_main(plot, NAME)
