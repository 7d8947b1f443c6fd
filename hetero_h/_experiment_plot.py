"""Figure styling shared by the experiments' `plot.py` scripts (matplotlib, imported only when a
function here is called: importing this module, or `hetero_h`, never imports matplotlib).

- `pyplot()`: `matplotlib.pyplot` on the non-interactive Agg backend;
- `style_axes(ax, ...)`: log scales, the light grid, title and labels of the experiments' panels;
- `save_figure(fig, path, ...)`: suptitle, one figure legend below the panels, tight layout,
  save (PNG, 110 dpi), close; returns the path.
"""

from pathlib import Path

__all__ = ["pyplot", "save_figure", "style_axes"]


def pyplot():
    """`matplotlib.pyplot` with the Agg backend (files only, no display)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def style_axes(ax, *, xlog: bool = True, ylog: bool = True, grid: str | None = "both",
               title: str | None = None, xlabel: str | None = None, ylabel: str | None = None,
               fontsize: float = 9) -> None:
    """The experiments' panel style: log x / y axes (`xlog`, `ylog`), a light grid on `grid`
    (`"both"`: major and minor ticks, `"major"`, or None), and the title (at `fontsize`) and axis
    labels given."""
    if xlog:
        ax.set_xscale("log")
    if ylog:
        ax.set_yscale("log")
    if grid is not None:
        ax.grid(True, which=grid, lw=0.3, alpha=0.5)
    if title is not None:
        ax.set_title(title, fontsize=fontsize)
    if xlabel is not None:
        ax.set_xlabel(xlabel)
    if ylabel is not None:
        ax.set_ylabel(ylabel)


def save_figure(fig, path, *, title: str | None = None, legend_ncol: int | None = None,
                rect=(0, 0.05, 1, 0.95), dpi: int = 110) -> Path:
    """Finish and write a figure: `title` as its suptitle (fontsize 10); with `legend_ncol`, one
    legend of the labelled artists below the panels (`legend_ncol` columns, fontsize 8, no
    frame); `tight_layout` within `rect` when there is a title or legend (else the whole
    figure); saved to `path` at `dpi`, then closed. **Returns:** `path` as a `Path`."""
    plt = pyplot()
    if title is not None:
        fig.suptitle(title, fontsize=10)
    if legend_ncol is not None:
        fig.legend(loc="lower center", ncol=legend_ncol, fontsize=8, frameon=False)
    if title is not None or legend_ncol is not None:
        fig.tight_layout(rect=rect)
    else:
        fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
