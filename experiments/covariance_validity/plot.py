"""Figures of `covariance_validity`, re-plotted from its saved results.

Command: `python experiments/covariance_validity/plot.py results/covariance_validity`
(the folder holding `covariance_validity.json`; figures are written next to it).
"""

from pathlib import Path

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main, series

NAME = "covariance_validity"
COLORS = {"dlt2": "tab:red", "dlt3": "tab:orange", "ndlt2": "tab:blue", "ndlt3": "tab:green"}
LABELS = {"dlt2": "DLT, 2 rows", "dlt3": "DLT, 3 rows", "ndlt2": "normalised DLT, 2 rows",
          "ndlt3": "normalised DLT, 3 rows"}


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    out_dir = Path(out_dir)
    cells = results["cells"]
    presets = list(cfg["scenes"])
    scenes = results["scenes"]
    paths = []
    stats = (("trace_ratio", "tr(C_MC) / tr(C_pred)", list(COLORS), "log"),
             ("rms_ratio", "RMS error / first-order RMS", list(COLORS), "log"),
             ("trace_ratio", "normalised DLT only:\ntr(C_MC) / tr(C_pred)", ["ndlt2", "ndlt3"], "linear"))
    for rep in ("norm", "raw"):
        fig, axes = plt.subplots(3, len(presets), figsize=(max(3.3 * len(presets), 10.0), 8.8),
                                 squeeze=False, sharex=True)
        for j, preset in enumerate(presets):
            ids = [s["id"] for s in scenes if s["preset"] == preset]
            for i, (stat, ylabel, ests, yscale) in enumerate(stats):
                ax = axes[i, j]
                for est in ests:
                    for k, sid in enumerate(ids):
                        s, v, e = series(cells, "sigma", stat, stat + "_se", scene=sid, estimator=est, rep=rep)
                        if s.size == 0:
                            continue
                        ax.errorbar(s, v, yerr=e, color=COLORS[est], lw=1.2, marker="o", ms=2.5,
                                    capsize=1.5, ls="--" if est.endswith("3") else "-",
                                    alpha=0.9 if k == 0 else 0.5,
                                    label=LABELS[est] if (k == 0 and i == 0 and j == 0) else None)
                ax.axhline(1.0, color="k", lw=0.7)
                ax.set_yscale(yscale)
                style_axes(ax, ylog=False,
                           title=f"{preset} ({len(ids)} scene{'s' if len(ids) > 1 else ''})" if i == 0 else None,
                           xlabel="σ (px)" if i == len(stats) - 1 else None, ylabel=ylabel if j == 0 else None)
        where = ("normalised coordinates rep(T' H T⁻¹)" if rep == "norm"
                 else "pixels, ‖H‖_F = 1 (ill-conditioned, for reference)")
        paths.append(save_figure(
            fig, out_dir / f"{NAME}_{rep}.png", legend_ncol=4, rect=(0, 0.03, 1, 0.97),
            title=f"First-order covariance vs Monte Carlo ({cfg['trials']} trials per point), "
                  f"{where}; error bars: MC standard error"))
    return paths


if __name__ == "__main__":
    replot_main(plot, NAME)
