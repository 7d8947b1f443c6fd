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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
        axes[0, j].set_yscale("log")
        axes[0, j].set_title(sc, fontsize=9)
        axes[1, j].set_yscale("log")
        axes[1, j].set_xlabel("σ (px)")
        for i in range(2):
            axes[i, j].set_xscale("log")
            axes[i, j].grid(True, which="both", lw=0.3, alpha=0.5)
    axes[0, 0].set_ylabel("RMS error / √tr V_KCR")
    axes[1, 0].set_ylabel("‖bias‖ / √tr V_KCR")
    fig.suptitle(f"Distance to the KCR bound, Hartley-normalised coordinates ({cfg['trials']} trials per point)",
                 fontsize=10)
    fig.legend(loc="lower center", ncol=5, fontsize=7.5, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 0.96))
    p = Path(out_dir) / f"{NAME}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return [p]


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from hetero_h.experiment import load_results

    d = Path(sys.argv[1])
    doc = load_results(d / f"{NAME}.json")
    print(plot(doc["results"], doc["config"], d))
