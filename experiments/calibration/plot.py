"""Figures of the calibration experiment, re-plotted from its saved results.

Command: `python experiments/calibration/plot.py results/calibration/calibration.json`
(the JSON or its folder; figures are written next to it; `run.py` calls `plot` itself).
"""

from pathlib import Path

import numpy as np
from scipy import stats

from hetero_h._experiment_plot import pyplot, save_figure
from hetero_h.experiment import replot_main

NAME = "calibration"


def _ref(k):
    return stats.chi2(2) if k is None else stats.f(2, k, scale=2.0)


def _hist(ax, summary, edges, **kw):
    h = np.asarray(summary["hist"], float)
    total = h.sum()
    dens = h[:-1] / (total * np.diff(edges))
    ax.stairs(dens, edges, **kw)


def _qq(ax, summary, probs, dist, **kw):
    ax.plot(dist.ppf(probs), summary["quantiles"], **kw)


def _panel_pair(axh, axq, items, k, edges, probs, title):
    """`items`: [(summary, label, reference k or None)] drawn in one histogram and one QQ panel."""
    xs = np.linspace(0.01, edges[-1], 400)
    for s, label, _ in items:
        _hist(axh, s, edges, label=label)
    axh.plot(xs, _ref(None).pdf(xs), "k-", lw=1, label="χ²₂")
    if k is not None:
        axh.plot(xs, _ref(k).pdf(xs), "k--", lw=1, label=f"2·F(2, {k})")
    axh.set_yscale("log")
    axh.set_ylim(1e-4, 1)
    axh.set_xlim(0, edges[-1])
    axh.set_xlabel("NEES")
    axh.set_title(title, fontsize=10)
    axh.legend(fontsize=7)
    top = 0
    for s, label, kref in items:
        dist = _ref(kref)
        _qq(axq, s, probs, dist, marker=".", ms=3, lw=0.8,
            label=f"{label} vs {'χ²₂' if kref is None else f'2F(2,{kref})'}")
        top = max(top, dist.ppf(probs[-1]))
    axq.plot([0, top], [0, top], "k:", lw=1)
    axq.set_xlim(0, top)
    axq.set_ylim(0, 1.6 * top)
    axq.set_xlabel("reference quantile")
    axq.set_ylabel("NEES quantile")
    axq.legend(fontsize=7)


def plot(res: dict, cfg, out_dir) -> list[Path]:
    """The three figures from the results `res` (the configuration is not needed)."""
    plt = pyplot()
    out_dir = Path(out_dir)
    edges = np.asarray(res["hist_edges"])
    probs = np.asarray(res["qq_probs"])
    paths = []
    syn = res["synthetic"]

    # 1: synthetic, reference setting: histogram + QQ per n_fit
    ref_setting = (syn[0]["scene"], syn[0]["sigma"])
    sel = [r for r in syn if (r["scene"], r["sigma"]) == ref_setting]
    fig, axes = plt.subplots(2, len(sel), figsize=(4.5 * len(sel), 7.5), squeeze=False)
    for j, r in enumerate(sel):
        k = r["dof"]
        _panel_pair(axes[0, j], axes[1, j],
                    [(r["nees_sigma_hat"], "NEES with σ̂", k), (r["nees_sigma_true"], "NEES with true σ", None)],
                    k, edges, probs,
                    f"{ref_setting[0].replace('_', ' ')}, σ = {ref_setting[1]:g} px, n_fit = {r['n_fit']}\n"
                    f"mean σ̂: {r['nees_sigma_hat']['mean']:.2f} (pred {2 * k / (k - 2):.2f}), "
                    f"σ: {r['nees_sigma_true']['mean']:.2f}")
    paths.append(save_figure(fig, out_dir / "calibration_synthetic.png", dpi=100))

    # 2: mean and median NEES vs n_fit, every synthetic setting (+ real data)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    nf = np.array(sorted({r["n_fit"] for r in syn} | {r["n_fit"] for r in res["real"].get("rows", [])}))
    nn = np.linspace(nf.min(), nf.max(), 200)
    kk = 2 * nn - 8
    axes[0].plot(nn, 2 * kk / (kk - 2), "k--", lw=1, label="2(2n−8)/(2n−10)")
    axes[0].axhline(2.0, color="k", lw=1, label="χ²₂: 2")
    axes[1].plot(nn, kk * (2 ** (2 / kk) - 1), "k--", lw=1, label="median 2F(2, 2n−8)")
    axes[1].axhline(2 * np.log(2), color="k", lw=1, label="χ²₂: 2 ln 2")
    settings = list(dict.fromkeys((r["scene"], r["sigma"]) for r in syn))
    for i, st in enumerate(settings):
        rr = sorted([r for r in syn if (r["scene"], r["sigma"]) == st], key=lambda r: r["n_fit"])
        n = np.array([r["n_fit"] for r in rr]) + 0.3 * (i - len(settings) / 2)
        lab = f"{st[0].replace('_', ' ')}, σ={st[1]:g}"
        h = axes[0].errorbar(n, [r["nees_sigma_hat"]["mean"] for r in rr],
                             yerr=[r["nees_sigma_hat"]["mean_se"] for r in rr], marker="o", ms=4,
                             capsize=2, ls="none", label=f"{lab} (σ̂)")
        c = h[0].get_color()
        axes[0].errorbar(n, [r["nees_sigma_true"]["mean"] for r in rr],
                         yerr=[r["nees_sigma_true"]["mean_se"] for r in rr], marker="s", ms=4,
                         capsize=2, ls="none", color=c, mfc="none", label=f"{lab} (true σ)")
        axes[1].errorbar(n, [r["nees_sigma_hat"]["median"] for r in rr],
                         yerr=[r["nees_sigma_hat"]["median_se"] for r in rr], marker="o", ms=4,
                         capsize=2, ls="none", color=c, label=f"{lab} (σ̂)")
        axes[1].errorbar(n, [r["nees_sigma_true"]["median"] for r in rr],
                         yerr=[r["nees_sigma_true"]["median_se"] for r in rr], marker="s", ms=4,
                         capsize=2, ls="none", color=c, mfc="none")
    for key, mk, lab in (("all", "D", "AdelaideRMF, all planes"),
                         ("clean", "P", "AdelaideRMF, outlier-free planes")):
        rr = [r for r in res["real"].get("rows", []) if key in r]
        if rr:
            n = [r["n_fit"] for r in rr]
            stat = "trimmed_mean" if key == "all" else "mean"
            axes[0].plot(n, [r[key][stat] for r in rr], marker=mk, color="k", ls="none",
                         ms=6, mfc="none", label=f"{lab} ({stat.replace('_', ' ')})")
            if key == "all":
                ng = np.arange(max(nf.min(), 6), nf.max() + 1)
                axes[0].plot(ng, [_trim_ref(2 * v - 8) for v in ng], color="0.6", lw=1)
            axes[1].errorbar(n, [r[key]["median"] for r in rr],
                             yerr=[r[key]["median_se"] for r in rr], marker=mk, color="k",
                             ls="none", ms=6, mfc="none", label=lab)
    axes[0].set_ylabel("mean NEES (± MC s.e.)")
    axes[1].set_ylabel("median NEES")
    for ax in axes:
        ax.set_xlabel("n_fit")
        ax.legend(fontsize=6.5, ncol=1)
    if res["real"].get("rows"):
        axes[0].text(0.98, 0.02, "grey: 5%-trimmed mean of 2F(2, 2n−8)", transform=axes[0].transAxes,
                     ha="right", fontsize=7, color="0.4")
    paths.append(save_figure(fig, out_dir / "calibration_summary.png", dpi=100))

    # 3: real data
    rows = res["real"].get("rows", [])
    if rows:
        fig, axes = plt.subplots(2, len(rows), figsize=(4.5 * len(rows), 7.5), squeeze=False)
        for j, r in enumerate(rows):
            k = r["dof"]
            items = [(r["all"], f"all {r['planes']} planes", k)]
            if "clean" in r:
                items.append((r["clean"], f"outlier-free ({r['clean']['planes']})", k))
            _panel_pair(axes[0, j], axes[1, j], items, k, edges, probs,
                        f"AdelaideRMF, n_fit = {r['n_fit']}: median {r['all']['median']:.2f} "
                        f"(ref {r['all']['reference']['median']:.2f})")
        paths.append(save_figure(fig, out_dir / "calibration_real.png", dpi=100))
    return paths


def _trim_ref(k, trim=0.05):
    u = np.linspace(trim, 1 - trim, 801)
    return float(np.trapezoid(_ref(k).ppf(u), u) / (1 - 2 * trim))


if __name__ == "__main__":
    replot_main(plot, NAME)
