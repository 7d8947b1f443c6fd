"""Figures of `normalization_terms`, re-plotted from its saved results.

Command: `python experiments/normalization_terms/plot.py results/normalization_terms`
(the folder holding `normalization_terms.json`; figures are written next to it).
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main, select

NAME = "normalization_terms"
VARIANT_LABELS = {"per_axis_mad": "per axis, MAD = 1 (OpenCV)", "per_axis_rms": "per axis, RMS = 1"}


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    out_dir = Path(out_dir)
    presets = list(cfg["scenes"])
    colors = dict(zip(presets, plt.get_cmap("tab10").colors, strict=False))
    paths = []

    # Part A: T-terms vs σ
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ca = results["cells_a"]
    for preset in list(cfg.get("scenes_a", presets)):
        for sid in sorted({c["scene"] for c in ca if c["preset"] == preset}):
            c = select(ca, scene=sid, sort_by="sigma")
            s = np.array([x["sigma"] for x in c])
            first = sid.endswith("/0")
            for ax, key in zip(axes, ("tT_exact", "cov_change_exact"), strict=True):
                med = np.array([x[f"{key}_median"] for x in c])
                lo = np.array([x[f"{key}_q25"] for x in c])
                hi = np.array([x[f"{key}_q75"] for x in c])
                ax.plot(s, med, color=colors[preset], marker="o", ms=3, lw=1.2,
                        alpha=1.0 if first else 0.55, label=preset if first else None)
                ax.fill_between(s, lo, hi, color=colors[preset], alpha=0.12, lw=0)
            axes[0].plot(s, np.maximum([x["tT_approx_max"] for x in c], 1e-17), color=colors[preset],
                         ls=":", lw=0.9, alpha=0.8)
            if first and "tT_approx_r3_median" in c[0]:
                axes[0].plot(s, [x["tT_approx_r3_median"] for x in c], color=colors[preset], ls="--",
                             lw=1.0, alpha=0.9)
                axes[0].plot(s, [x["tT_exact_r3_median"] for x in c], color=colors[preset], ls="-.",
                             lw=1.0, alpha=0.9)
    axes[0].set_ylabel("‖Xi_T‖_F / ‖Xi‖_F (median, quartiles)")
    axes[0].set_title("T-terms at noisy data. 2 rows: exact inner derivative (solid), eq. 16 (max\n"
                      "over trials, dotted); 3 rows: eq. 16 (dashed), exact (dash-dot)", fontsize=9)
    axes[1].set_ylabel("‖C(Xi) − C(Xi_direct)‖_F / ‖C(Xi)‖_F")
    axes[1].set_title("Change of the covariance (normalised coordinates)\nwhen the T-terms are "
                      "dropped, exact inner derivative", fontsize=9)
    for ax in axes:
        style_axes(ax, xlabel="σ (px)")
    axes[0].legend(fontsize=8)
    paths.append(save_figure(fig, out_dir / f"{NAME}_tterms.png"))

    # Part B: per-axis / isotropic RMS ratios per scene
    cb = results["cells_b"]
    sigmas = list(cfg["sigmas_b"])
    fig, axes = plt.subplots(2, len(sigmas), figsize=(max(3.8 * len(sigmas), 9.0), 6.5), squeeze=False)
    for j, s in enumerate(sigmas):
        for i, (stat, ylab) in enumerate((("norm", "RMS error ratio, normalised coords"),
                                          ("transfer", "RMS transfer error ratio"))):
            ax = axes[i, j]
            for k, preset in enumerate(presets):
                c = select(cb, preset=preset, sigma=float(s))
                for v, (name, lab) in enumerate(VARIANT_LABELS.items()):
                    r = np.array([x[f"{name}_vs_isotropic_{stat}"] for x in c])
                    e = np.array([x[f"{name}_vs_isotropic_{stat}_se"] for x in c])
                    xs = k + (v - 0.5) * 0.3 + np.linspace(-0.08, 0.08, len(r))
                    ax.errorbar(xs, r, yerr=e, fmt="o" if v == 0 else "s", ms=3.5, lw=0.8,
                                color=f"C{v}", label=lab if (k == 0 and i == 0 and j == 0) else None)
            ax.axhline(1.0, color="k", lw=0.7)
            lo, hi = ax.get_ylim()
            if lo > 0 and hi / lo > 5:
                ax.set_yscale("log")
            ax.set_xticks(range(len(presets)))
            ax.set_xticklabels(presets, rotation=30, ha="right", fontsize=8)
            ax.grid(True, axis="y", lw=0.3, alpha=0.5)
            style_axes(ax, xlog=False, ylog=False, grid=None, title=f"σ = {s:g} px" if i == 0 else None,
                       ylabel=ylab + "\n(variant / isotropic)" if j == 0 else None)
    paths.append(save_figure(fig, out_dir / f"{NAME}_per_axis.png", legend_ncol=2, rect=(0, 0.04, 1, 0.95),
                             title="Per-axis vs isotropic normalisation, normalised DLT (2 rows), one "
                                   "point per scene (> 1: per-axis worse)"))
    return paths


if __name__ == "__main__":
    replot_main(plot, NAME)
