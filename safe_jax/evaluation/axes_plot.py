"""axes.png: ROC-AUC vs fraction of T_task on the three evaluation axes (one panel per axis, a line
per method, mean ± std over splits); SAFE and the best baseline in colour, the other baselines in gray."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from safe_jax.evaluation.axes_input import AXES
from safe_jax.evaluation.axes_markdown import auc_fraction_cells
from safe_jax.evaluation.plots import plt, save_png


def plot_axes(res: Mapping, path: Path) -> Path:
    """:func:`safe_jax.evaluation.axes.evaluate_axes`' result as a PNG at ``path``."""
    x = np.asarray(res["fractions"]) * 100
    fig, panels = plt.subplots(1, len(AXES), figsize=(5 * len(AXES), 4), sharey=True)
    for ax, (axis, title) in zip(np.atleast_1d(panels), AXES.items(), strict=True):
        for name, method in res["methods"].items():
            cells = auc_fraction_cells(method["summary"][axis], len(x))
            mean = np.asarray([c["mean"] if c["n"] else np.nan for c in cells], float)
            std = np.asarray([c["std"] if c["n"] else np.nan for c in cells], float)
            highlight = method["key"].startswith("safe_") or name == res.get("best_baseline")
            label = name + (" (best baseline)" if name == res.get("best_baseline") else "")
            style = {"marker": "o", "label": label} if highlight else {"color": "0.75", "linewidth": 0.8}
            ax.errorbar(x, mean, yerr=std if highlight else None, capsize=3, **style)
        ax.axhline(0.5, color="0.5", linestyle=":", linewidth=0.8)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("% of T_task")
        ax.grid(alpha=0.3)
    np.atleast_1d(panels)[0].set_ylabel("ROC-AUC (mean ± std over splits; gray: other baselines)")
    np.atleast_1d(panels)[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return save_png(fig, path)
