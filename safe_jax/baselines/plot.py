"""The baselines' cp_curves.png: bal-acc vs T-det over α for every method of a
:class:`safe_jax.baselines.harness.BaselineRun`."""

from __future__ import annotations

from pathlib import Path

from safe_jax.baselines.harness import BaselineRun
from safe_jax.evaluation.plots import plt, save_png


def plot_cp_curves(results: BaselineRun, path: str | Path, title: str = "eval-unseen, functional CP over α") -> Path:
    """bal-acc vs T-det (mean over seeds, one point per α) for every method on one PNG;
    methods that need sampled chunks in gray, as in the paper."""
    fig, ax = plt.subplots(figsize=(7, 5))
    curves = {r.name: (r, c[0]) for r in results.methods.values() if (c := r.cp_unseen_curve()) is not None}
    cmap = plt.get_cmap("tab20", max(sum(not r.needs_samples for r, _ in curves.values()), 1))
    colour = 0
    for name, (row, cp) in curves.items():
        if row.needs_samples:
            style = {"color": "0.6", "linestyle": "--"}
        else:
            style = {"color": cmap(colour)}
            colour += 1
        ax.plot(cp.t_det, cp.bal_acc, marker="o", markersize=3, label=name, **style)
    ax.set_xlabel("T-det (relative detection time, lower is earlier)")
    ax.set_ylabel("balanced accuracy")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    return save_png(fig, path, dpi=130)
