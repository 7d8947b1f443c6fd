"""Figures of `noise_free_substitution`, re-plotted from its saved results.

Command: `python experiments/noise_free_substitution/plot.py results/noise_free_substitution`
(the folder holding `noise_free_substitution.json`; figures are written next to it).
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main, select

NAME = "noise_free_substitution"
LABELS = {"ndlt2": "normalised DLT", "dlt2": "DLT (pixels)"}


def _by_sigma(cells, f):
    """σ grid and the median over scenes of f(cell)."""
    sig = sorted({c["sigma"] for c in cells})
    return np.array(sig), np.array([np.median([f(c) for c in cells if c["sigma"] == s]) for s in sig])


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    plt = pyplot()
    out_dir = Path(out_dir)
    presets = list(cfg["scenes"])
    ests = list(LABELS)
    w = max(3.2 * len(presets), 10.0)
    paths = []

    # 1. eq. 26 per direction
    fig, axes = plt.subplots(len(ests), len(presets), figsize=(w, 3.0 * len(ests)), squeeze=False,
                             sharex=True, sharey=True)
    cmap = plt.get_cmap("viridis")
    for r, est in enumerate(ests):
        for j, preset in enumerate(presets):
            ax = axes[r, j]
            cells = select(results["cells"], sort_by="sigma", preset=preset, estimator=est)
            for i in range(8):
                s, v = _by_sigma(cells, lambda c, i=i: c["m26_approx_median"][i])
                ax.plot(s, v, color=cmap(i / 7), marker="o", ms=2.5, lw=1.1,
                        label=f"i = {i + 1}" if (r == 0 and j == 0) else None)
            s, v = _by_sigma(cells, lambda c: c["m26_exact_pooled_median"])
            ax.plot(s, v, "k--", lw=1.0, label="exact Jacobian, pooled" if (r == 0 and j == 0) else None)
            ax.axhline(0.01, color="r", lw=0.8, ls=":")
            style_axes(ax, title=f"{preset}, {LABELS[est]}", xlabel="σ (px)" if r == len(ests) - 1 else None,
                       ylabel="eq. 26, median over trials" if j == 0 else None)
    paths.append(save_figure(fig, out_dir / f"{NAME}_eq26.png", legend_ncol=9,
                             title="Eq. 26 per direction i < 9 (eq. 16 Jacobian; dashed: exact Jacobian, "
                                   "all directions pooled; red: the report's 0.01)"))

    # 2. covariance estimates vs Monte Carlo
    fig, axes = plt.subplots(len(ests), len(presets), figsize=(w, 3.0 * len(ests)), squeeze=False,
                             sharex=True)
    series = (("err_noisefree_debiased", "C₀ (noise-free data) vs MC", "k", "-"),
              ("err_noisy_approx_debiased", "C̃ (noisy data, eq. 16) vs MC", "tab:red", "-"),
              ("err_noisy_exact_debiased", "C̃ (noisy data, exact) vs MC", "tab:blue", "--"),
              ("subst_approx_median", "‖C̃ − C₀‖/‖C₀‖ (eq. 16)", "tab:green", "-."),
              ("mc_floor", "Monte Carlo noise floor", "0.5", ":"))
    for r, est in enumerate(ests):
        for j, preset in enumerate(presets):
            ax = axes[r, j]
            cells = select(results["cells"], sort_by="sigma", preset=preset, estimator=est)
            for key, lab, col, ls in series:
                s, v = _by_sigma(cells, lambda c, key=key: c[key])
                ax.plot(s, np.maximum(v, 1e-4), color=col, ls=ls, marker="o", ms=2.5, lw=1.1,
                        label=lab if (r == 0 and j == 0) else None)
            style_axes(ax, title=f"{preset}, {LABELS[est]}", xlabel="σ (px)" if r == len(ests) - 1 else None,
                       ylabel="relative Frobenius error" if j == 0 else None)
    paths.append(save_figure(fig, out_dir / f"{NAME}_covariance.png", legend_ncol=5,
                             title="First-order covariance at the noise-free vs the noisy data, against "
                                   "Monte Carlo with its noise removed (normalised coordinates; medians; "
                                   "floor at 1e-4)"))

    # 3. radial correction
    fig, axes = plt.subplots(2, len(presets), figsize=(w, 6.0), squeeze=False, sharex=True)
    for j, preset in enumerate(presets):
        for r, (num, den, lab) in enumerate((("shrink_mc", "shrink_pred", "MC shrink / E(c)"),
                                             ("var_mc", "var_pred", "MC var along h / var(c)"))):
            ax = axes[r, j]
            for est, col in zip(ests, ("tab:blue", "tab:red"), strict=True):
                cells = select(results["cells"], sort_by="sigma", preset=preset, estimator=est)
                for rp, ls in (("norm", "-"), ("raw", ":")):
                    s, v = _by_sigma(cells, lambda c, num=num, den=den, rp=rp: c[f"{num}_{rp}"] / c[f"{den}_{rp}"])
                    ax.plot(s, v, color=col, ls=ls, marker="o", ms=2.5, lw=1.1,
                            label=f"{LABELS[est]}, {'normalised coords' if rp == 'norm' else 'pixels'}"
                            if (r == 0 and j == 0) else None)
            ax.axhline(1.0, color="k", lw=0.7)
            style_axes(ax, title=preset if r == 0 else None, xlabel="σ (px)" if r != 0 else None,
                       ylabel=lab if j == 0 else None)
    paths.append(save_figure(fig, out_dir / f"{NAME}_radial.png", legend_ncol=4,
                             title="Radial correction of §5.1.2 (eq. 27–29) against Monte Carlo (1: "
                                   "correction exact; the uncorrected model predicts 0)"))
    return paths


if __name__ == "__main__":
    replot_main(plot, NAME)
