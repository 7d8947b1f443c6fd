"""Figures of the noise_level experiment, re-plotted from its saved results.

Command: `python experiments/noise_level/plot.py results/noise_level/noise_level.json`
(the JSON or its folder; figures are written next to it; `run.py` calls `plot` itself).
"""

import math
from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure
from hetero_h.experiment import replot_main, select

NAME = "noise_level"


def _series(rows, **kw):
    return select(rows, sort_by="n", **kw)


def _jensen(n):
    k = 2 * np.asarray(n, float) - 8
    return np.exp(0.5 * np.log(2 / k) + np.vectorize(math.lgamma)((k + 1) / 2)
                  - np.vectorize(math.lgamma)(k / 2))


def plot(res: dict, cfg, out_dir) -> list[Path]:
    """The two figures from the results `res` (the configuration is not needed)."""
    plt = pyplot()
    out_dir = Path(out_dir)
    rows = res["rows"]
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    iid = [s for s in res["settings"] if s.startswith("iid")]
    ns = sorted({r["n"] for r in rows})
    nn = np.geomspace(min(ns), max(ns), 100)
    paths = []

    # 1: σ̂/σ vs n per scene type, one line per σ
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.6 * len(scenes), 3.8), sharey=True,
                             squeeze=False)
    for ax, kind in zip(axes[0], scenes, strict=True):
        for j, label in enumerate(iid):
            sr = _series(rows, scene=kind, setting=label)
            n = np.array([r["n"] for r in sr]) * (1 + 0.025 * (j - len(iid) / 2))
            y = [r["ratio"]["eq40_sigma2"] for r in sr]
            e = [r["ratio_se"]["eq40_sigma2"] for r in sr]
            ax.errorbar(n, y, yerr=e, marker="o", ms=3.5, capsize=2.5, lw=1,
                        label=f"σ = {label.split()[1]} px")
        ax.plot(nn, _jensen(nn), "k--", lw=1, label="E√(χ²ₖ/k), k = 2n−8")
        ax.axhline(1.0, color="0.5", lw=0.8)
        ax.axhspan(0.995, 1.005, color="0.85", zorder=0, label="±0.5%")
        ax.set_xscale("log")
        ax.set_xticks(ns)
        ax.set_xticklabels([str(v) for v in ns])
        ax.set_xlabel("n (points)")
        ax.set_title(kind.replace("_", " "))
    axes[0, 0].set_ylabel("mean σ̂/σ (eq. 40) ± MC s.e.")
    axes[0, -1].legend(fontsize=8, loc="lower right")
    fig.suptitle("Noise level of eq. 40 vs truth (i.i.d. noise, normalised DLT)")
    paths.append(save_figure(fig, out_dir / "noise_level_vs_n.png"))

    # 2: estimators compared, unequal views, and σ̂²
    kind = scenes[0]
    ref = "iid 1" if "iid 1" in iid else iid[len(iid) // 2]
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.9))
    ax = axes[0]
    sr = _series(rows, scene=kind, setting=ref)
    n = np.array([r["n"] for r in sr])
    for key, lab, f in (("eq40_sigma2", "eq. 40", 1.0), ("sampson", "Sampson √(RSS/(2n−8))", 1.0),
                        ("transfer", "transfer √(RSS/(2n−8)) / √2", 1 / math.sqrt(2))):
        ax.errorbar(n, [f * r["ratio"][key] for r in sr], yerr=[f * r["ratio_se"][key] for r in sr],
                    marker="o", ms=3.5, capsize=2.5, lw=1, label=lab)
    ax.plot(nn, _jensen(nn), "k--", lw=1, label="Jensen reference")
    ax.axhline(1.0, color="0.5", lw=0.8)
    raw = np.mean([r["ratio"]["transfer"] for r in sr])
    ax.set_title(f"{kind.replace('_', ' ')}, {ref} px (raw transfer: ≈ {raw:.2f})", fontsize=10)
    ax.set_xscale("log")
    ax.set_xlabel("n")
    ax.set_ylabel("mean σ̂/σ")
    ax.legend(fontsize=8)

    ax = axes[1]
    handles = []
    for label in [s for s in res["settings"] if not s.startswith("iid")]:
        sr = _series(rows, scene=kind, setting=label)
        n = np.array([r["n"] for r in sr])
        a, b = sr[0]["sigma1"], sr[0]["sigma2"]
        h = ax.errorbar(n, [r["ratio"]["eq40_sigma2"] for r in sr],
                        yerr=[r["ratio_se"]["eq40_sigma2"] for r in sr], marker="o", ms=3.5,
                        capsize=2, lw=1, label=f"σ1={a:g}, σ2={b:g}; λ={a / b:g}: σ̂1/σ1 = σ̂2/σ2")
        c = h[0].get_color()
        (w2,) = ax.plot(n, [r["ratio"]["eq40_lambda1"] for r in sr], marker="x", color=c, ls="--",
                        lw=1, label="    wrong λ = 1: σ̂/σ2")
        (w1,) = ax.plot(n, [r["ratio"]["eq40_lambda1"] * b / a for r in sr], marker="+", color=c,
                        ls="-.", lw=1, label="    wrong λ = 1: σ̂/σ1")
        handles += [h, w2, w1]
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xscale("log")
    ax.set_ylim(0.65, 1.75)
    ax.set_xlabel("n")
    ax.set_ylabel("mean estimate / truth")
    ax.set_title(f"unequal view noise ({kind.replace('_', ' ')})", fontsize=10)
    ax.legend(handles=handles, fontsize=7, loc="center left", bbox_to_anchor=(0.0, 0.62))

    ax = axes[2]
    for kind2 in scenes:
        sr = _series(rows, scene=kind2, setting=ref)
        ax.errorbar([r["n"] for r in sr], [r["ratio_sq"]["eq40_sigma2"] for r in sr],
                    yerr=[r["ratio_sq_se"]["eq40_sigma2"] for r in sr], marker="o", ms=3.5,
                    capsize=2.5, lw=1, label=kind2.replace("_", " "))
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xscale("log")
    ax.set_xlabel("n")
    ax.set_ylabel("mean σ̂²/σ²")
    ax.set_title(f"σ̂² (eq. 40 squared), {ref} px", fontsize=10)
    ax.legend(fontsize=8)
    for a in axes:
        a.set_xticks(ns)
        a.set_xticklabels([str(v) for v in ns])
    paths.append(save_figure(fig, out_dir / "noise_level_compare.png"))
    return paths


if __name__ == "__main__":
    replot_main(plot, NAME)
