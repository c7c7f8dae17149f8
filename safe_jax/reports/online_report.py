"""The online replay's report (:mod:`safe_jax.evaluation.online_replay`): its table.md (FPR / TPR / T-det per
α and method, mean ± std over streams) and running_fpr.png."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from safe_jax.evaluation.online_replay import STATIC, StreamResult
from safe_jax.reports.plots import plt, save_png
from safe_jax.shared.formatting import NOT_APPLICABLE, mean_std


def table(combined: Mapping[str, Mapping[str, np.ndarray]], alphas: Sequence[float], *, note: str = "") -> str:
    """Markdown: one row per (α, method), FPR / TPR (×100) / T-det, mean ± std over streams."""
    lines = ["| α | method | FPR on successes | abs(FPR − α) | TPR | T-det |", "|---|---|---|---|---|---|"]
    for i, a in enumerate(alphas):
        for m, d in combined.items():
            f, t, td = (np.asarray(d[k][i], np.float64) for k in ("fpr", "tpr", "t_det"))
            lines.append(f"| {a:g} | {m} | {_pm(100 * f)} | {100 * np.nanmean(np.abs(f - a)):.1f} | {_pm(100 * t)} "
                         f"| {_pm(td, 2)} |")
    return "\n".join(lines) + (f"\n\n{note}\n" if note else "\n")


def _pm(x: np.ndarray, digits: int = 1) -> str:
    """Mean ± std over the streams of the finite values of ``x`` (already in the table's unit)."""
    x = x[np.isfinite(x)]
    return NOT_APPLICABLE if x.size == 0 else mean_std(x.mean(), x.std(), scale=1.0, digits=digits)


def plot_running_fpr(path, per_split: Sequence[Mapping[str, StreamResult]], alphas: Sequence[float],
                     methods: Sequence[str], *, title: str = "", note: str = ""):
    """Running FPR on successes vs the number of successes seen, mean over streams, one panel per α,
    with the target α dashed."""
    fig, axes = plt.subplots(1, len(alphas), figsize=(3.2 * len(alphas), 3.2), sharey=True, squeeze=False)
    for i, (a, ax) in enumerate(zip(alphas, axes[0], strict=True)):
        for m in methods:
            curves = []
            for r in per_split:
                for o in range(r[m].running_fpr.shape[1]):
                    # one point per success: the running FPR right after it
                    curves.append(r[m].running_fpr[i, o][r[m].success[o] == 1])
            k = min(len(c) for c in curves)
            mean = np.mean([c[:k] for c in curves], axis=0)
            ax.plot(np.arange(1, k + 1), mean, label=m, lw=1.6 if m == STATIC else 1.2)
        ax.axhline(a, color="k", ls="--", lw=1, label="target α")
        ax.set_title(f"α = {a:g}")
        ax.set_xlabel("successful episodes seen")
    axes[0][0].set_ylabel("running FPR on successes")
    axes[0][-1].legend(fontsize=7, loc="upper right")
    if title:
        fig.suptitle(title, fontsize=9)
    if note:
        fig.text(0.995, 0.005, note, ha="right", va="bottom", fontsize=7, color="0.4")
    fig.tight_layout()
    return save_png(fig, path)
