"""Figures of `normalization_terms`, re-plotted from its saved results.

Command: `python experiments/normalization_terms/plot.py results/normalization_terms`
(the folder holding `normalization_terms.json`; figures are written next to it).
"""

import sys
from pathlib import Path

import numpy as np

NAME = "normalization_terms"
VARIANT_LABELS = {"per_axis_mad": "per axis, MAD = 1 (OpenCV)", "per_axis_rms": "per axis, RMS = 1"}


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    presets = list(cfg["scenes"])
    colors = dict(zip(presets, plt.get_cmap("tab10").colors, strict=False))
    paths = []

    # Part A: T-terms vs σ
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ca = results["cells_a"]
    for preset in presets:
        for sid in sorted({c["scene"] for c in ca if c["preset"] == preset}):
            c = sorted((x for x in ca if x["scene"] == sid), key=lambda x: x["sigma"])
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
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("σ (px)")
        ax.grid(True, which="both", lw=0.3, alpha=0.5)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    p = out_dir / f"{NAME}_tterms.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # Part B: per-axis / isotropic RMS ratios per scene
    cb = results["cells_b"]
    sigmas = list(cfg["sigmas_b"])
    fig, axes = plt.subplots(2, len(sigmas), figsize=(max(3.8 * len(sigmas), 9.0), 6.5), squeeze=False)
    for j, s in enumerate(sigmas):
        for i, (stat, ylab) in enumerate((("norm", "RMS error ratio, normalised coords"),
                                          ("transfer", "RMS transfer error ratio"))):
            ax = axes[i, j]
            for k, preset in enumerate(presets):
                c = [x for x in cb if x["preset"] == preset and np.isclose(x["sigma"], s)]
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
            if i == 0:
                ax.set_title(f"σ = {s:g} px", fontsize=9)
            if j == 0:
                ax.set_ylabel(ylab + "\n(variant / isotropic)")
    fig.suptitle("Per-axis vs isotropic normalisation, normalised DLT (2 rows), one point per "
                 "scene (> 1: per-axis worse)", fontsize=10)
    fig.legend(loc="lower center", ncol=2, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 0.95))
    p = out_dir / f"{NAME}_per_axis.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


if __name__ == "__main__":
    from hetero_h.experiment import load_results

    folder = Path(sys.argv[1] if len(sys.argv) > 1 else Path("results") / NAME)
    doc = load_results(folder, NAME)
    for p in plot(doc["results"], doc["config"], folder):
        print(p)
