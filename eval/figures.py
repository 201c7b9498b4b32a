"""Figure helpers of the evaluation: atomic PNG writes and the paper's success boxplot style."""
from __future__ import annotations

import io
import pathlib

import numpy as np

from gtrl_common.atomic import write_atomic


def save_figure(fig, path, dpi: int = 110) -> pathlib.Path:
    """Write a matplotlib figure as PNG atomically (a killed study never leaves half a file)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    write_atomic(path, lambda f: f.write(buffer.getvalue()))
    return pathlib.Path(path)


def boxplot(groups: dict, path, ylabel: str, title: str) -> pathlib.Path:
    """The paper's success boxplot: one box per group (values: per-seed rates), the median as a
    black line, the mean as a star, outliers as hollow circles."""
    import matplotlib  # start-up: matplotlib only when plotting
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # start-up: matplotlib only when plotting

    names = list(groups)
    data = [np.asarray(groups[n], float)[np.isfinite(groups[n])] for n in names]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(names) + 1.5), 3.8))
    ax.boxplot(data, showmeans=True, widths=0.55,
               medianprops={"color": "black", "linewidth": 1.8},
               meanprops={"marker": "*", "markerfacecolor": "gold", "markeredgecolor": "black",
                          "markersize": 11},
               flierprops={"marker": "o", "markerfacecolor": "none", "markeredgecolor": "0.3"})
    ax.set_xticks(range(1, len(names) + 1), names, rotation=15, fontsize=8)
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.03, 1.03)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    out = save_figure(fig, path)
    plt.close(fig)
    return out
