"""Figures of `covariance_validity`, re-plotted from its saved results.

Command: `python experiments/covariance_validity/plot.py results/covariance_validity`
(the folder holding `covariance_validity.json`; figures are written next to it).
"""

import sys
from pathlib import Path

import numpy as np

NAME = "covariance_validity"
COLORS = {"dlt2": "tab:red", "dlt3": "tab:orange", "ndlt2": "tab:blue", "ndlt3": "tab:green"}
LABELS = {"dlt2": "DLT, 2 rows", "dlt3": "DLT, 3 rows", "ndlt2": "normalised DLT, 2 rows",
          "ndlt3": "normalised DLT, 3 rows"}


def _series(cells, scene, est, rep, stat):
    c = sorted((x for x in cells if x["scene"] == scene and x["estimator"] == est and x["rep"] == rep),
               key=lambda x: x["sigma"])
    s = np.array([x["sigma"] for x in c])
    v = np.array([x[stat] for x in c])
    e = np.array([x.get(stat + "_se", np.nan) for x in c])
    return s, v, e


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
                        s, v, e = _series(cells, sid, est, rep, stat)
                        if s.size == 0:
                            continue
                        ax.errorbar(s, v, yerr=e, color=COLORS[est], lw=1.2, marker="o", ms=2.5,
                                    capsize=1.5, ls="--" if est.endswith("3") else "-",
                                    alpha=0.9 if k == 0 else 0.5,
                                    label=LABELS[est] if (k == 0 and i == 0 and j == 0) else None)
                ax.axhline(1.0, color="k", lw=0.7)
                ax.set_xscale("log")
                ax.set_yscale(yscale)
                if i == 0:
                    ax.set_title(f"{preset} ({len(ids)} scene{'s' if len(ids) > 1 else ''})", fontsize=9)
                if i == len(stats) - 1:
                    ax.set_xlabel("σ (px)")
                if j == 0:
                    ax.set_ylabel(ylabel)
                ax.grid(True, which="both", lw=0.3, alpha=0.5)
        where = ("normalised coordinates rep(T' H T⁻¹)" if rep == "norm"
                 else "pixels, ‖H‖_F = 1 (ill-conditioned, for reference)")
        fig.suptitle(f"First-order covariance vs Monte Carlo ({cfg['trials']} trials per point), "
                     f"{where}; error bars: MC standard error", fontsize=10)
        fig.legend(loc="lower center", ncol=4, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.03, 1, 0.97))
        p = out_dir / f"{NAME}_{rep}.png"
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
