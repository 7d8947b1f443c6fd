"""Figures of `adelaidermf`, re-plotted from its saved results (the image pairs are read from
the data again).

Command: `python experiments/adelaidermf/plot.py results/adelaidermf`.
"""

from pathlib import Path

import numpy as np

from hetero_h._experiment_plot import pyplot, save_figure, style_axes
from hetero_h.experiment import replot_main, sibling_module

NAME = "adelaidermf"


def _pairs(results, cfg, out_dir) -> list[Path]:
    from hetero_h.datasets import load_adelaidermf
    from hetero_h.plot import matches_figure

    run = sibling_module(__file__, "run")
    paths = []
    h = results["heldout"]
    for name, per_plane in h["per_point"].items():
        seq = load_adelaidermf(name)
        clean = next(s for s in results["cleanup"] if s["name"] == name)
        xs, xps, labs, errs = [], [], [], []
        evaluated = h["labels"][name]
        for (x, xp), p in zip(seq.planes, clean["planes"], strict=True):
            xd, xpd = run.distinct(x, xp)
            keep = np.zeros(len(xd), bool)
            keep[p["kept_rows"]] = True
            e = np.full(len(xd), np.nan)
            if p["label"] in evaluated:
                j = evaluated.index(p["label"])
                e[keep] = per_plane[str(j)]
            xs.append(xd)
            xps.append(xpd)
            labs.append(np.where(keep, p["label"], -1))
            errs.append(e)
        regime = dict(map(tuple, h["n_values"][name]))
        last = list(regime)[-1]
        fig = matches_figure(np.concatenate(xs), np.concatenate(xps), np.concatenate(labs),
                             images=seq.images, image_size=seq.image_size, errors=np.concatenate(errs),
                             title=f"{name}: cleaned planes (grey: removed by the {cfg['k']:g}·σ̂ rule); "
                             f"marker size: held-out symmetric transfer error of the joint weighted fit "
                             f"on n = {regime[last]} points per plane")
        paths.append(save_figure(fig, Path(out_dir) / f"adelaidermf_pair_{name}.png"))
    return paths


def _curves(results, cfg, out_dir) -> Path:
    plt = pyplot()
    summ = results["summary"]
    regimes = [g for g in cfg["n_grid"] if any(r["n"] == g for r in summ["ratios"])]
    xs = {g: (g if g != "all" else (max([v for v in regimes if v != "all"], default=20) * 1.6)) for g in regimes}
    methods = list(dict.fromkeys(r["method"] for r in summ["ratios"]))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.3))
    cells = results["heldout"]["cells"]
    for i, meth in enumerate(methods):
        c = f"C{i % 10}"
        pts = [(xs[r["n"]], r["ratio_median"], r["ratio_q25"], r["ratio_q75"]) for r in summ["ratios"]
               if r["method"] == meth]
        if pts:
            x, y, lo, hi = map(np.array, zip(*pts, strict=True))
            axes[0].errorbar(x * (1 + 0.015 * (i - len(methods) / 2)), y, yerr=[y - lo, hi - y], color=c, marker="o", ms=3,
                             lw=1, capsize=2, label=meth)
        med = []
        for g in regimes:
            v = [cc["e_median"] for cc in cells if cc["regime"] == g and cc["method"] == meth and cc["m"] >= 2]
            med.append(np.nanmedian(v) if v else np.nan)
        axes[1].plot([xs[g] for g in regimes], med, color=c, marker="o", ms=3, lw=1)
    axes[0].axhline(1.0, color="k", lw=0.8, ls=":")
    style_axes(axes[0], ylog=False, xlabel="training points per plane n", title="held-out median error / "
               "normalised DLT\n(median, quartiles over planes)")
    style_axes(axes[1], xlabel="training points per plane n", ylabel="px",
               title="held-out median symmetric transfer error\n(median over planes)")
    from matplotlib.ticker import NullFormatter

    for ax in axes:
        ax.set_xticks([xs[g] for g in regimes], [str(g) for g in regimes])
        ax.xaxis.set_minor_formatter(NullFormatter())
    axes[0].legend(fontsize=7)
    cal = summ["calibration"]
    for meth in dict.fromkeys(c["method"] for c in cal):
        pts = [(xs[c["n"]], c["ratio"]) for c in cal if c["method"] == meth]
        x, y = map(np.array, zip(*pts, strict=True))
        axes[2].plot(x, y, marker="o", ms=3, lw=1, label=f"NEES {meth}")
    cr = results["calibration_rerun"]
    for variant, mk in (("raw", "x"), ("cleaned", "s")):
        axes[2].plot([r["n_fit"] for r in cr[variant]], [r["median"] / r["reference"]["median"] for r in cr[variant]],
                     mk, color="k", label=f"calibration protocol, {variant} planes")
    axes[2].axhline(1.0, color="k", lw=0.8, ls=":")
    style_axes(axes[2], ylog=False, xlabel="training points per plane n",
               title="median NEES / median of 2·F(2, k)\n(held-out transfers)")
    axes[2].legend(fontsize=7)
    return save_figure(fig, Path(out_dir) / "adelaidermf_error_vs_n.png",
                       title="AdelaideRMF, cleaned planes, K-fold held-out evaluation")


def _table(results, cfg, out_dir) -> Path:
    plt = pyplot()
    cells = results["heldout"]["cells"]
    regime = next((g for g in (8, 12, 20, 6, "all") if any(c["regime"] == g for c in cells)), None)
    seqs = list(dict.fromkeys(c["sequence"] for c in cells if c["m"] >= 2))
    methods = [m for m in list(cfg["single"]) + list(cfg["joint"]) if m != "normalized_dlt"]
    R = np.full((len(seqs), len(methods)), np.nan)
    for a, s in enumerate(seqs):
        base = {c["plane"]: c["e_median"] for c in cells if c["sequence"] == s and c["regime"] == regime
                and c["method"] == "normalized_dlt"}
        for b, meth in enumerate(methods):
            r = [c["e_median"] / base[c["plane"]] for c in cells if c["sequence"] == s and c["regime"] == regime
                 and c["method"] == meth and c["plane"] in base and np.isfinite(c["e_median"])]
            if r:
                R[a, b] = np.median(r)
    fig, ax = plt.subplots(figsize=(max(7.0, 1.2 * len(methods) + 3), 0.38 * len(seqs) + 2.2))
    im = ax.imshow(np.log2(R), cmap="RdBu_r", vmin=-1, vmax=1, aspect="auto")
    for a in range(len(seqs)):
        for b in range(len(methods)):
            if np.isfinite(R[a, b]):
                ax.text(b, a, f"{R[a, b]:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(methods)), methods, rotation=30, fontsize=8)
    ax.set_yticks(range(len(seqs)), seqs, fontsize=8)
    fig.colorbar(im, ax=ax, label="log₂ ratio")
    return save_figure(fig, Path(out_dir) / "adelaidermf_table.png",
                       title=f"held-out median error / normalised DLT, n = {regime} points per plane\n"
                       "(per sequence: median over its planes; blue: better than the normalised DLT)")


def plot(results: dict, cfg: dict, out_dir) -> list[Path]:
    if "skipped" in results:
        return []
    return [*_pairs(results, cfg, out_dir), _curves(results, cfg, out_dir), _table(results, cfg, out_dir)]


if __name__ == "__main__":
    replot_main(plot, NAME)
