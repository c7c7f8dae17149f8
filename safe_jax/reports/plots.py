"""PNG plots people would rather look at than read: score curves against the CP band (also one
episode per failure mode, with its event step), ROC curves (seen / unseen), early-detection AUC vs
fraction of the task horizon, and the bal-acc vs T-det trade-off across α.

A first flag is marked under ``rule`` (:func:`safe_jax.method.conformal.flags`; default the paper's s_t > δ_t),
the rule of the CP columns the plots sit beside."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: files only
import matplotlib.pyplot as plt
import numpy as np

from safe_jax.evaluation import metrics
from safe_jax.method import conformal
from safe_jax.shared import atomic


def _finish(fig, ax, path: Path, title_note: str = "", *, xlabel: str, ylabel: str, title: str,
            legend: tuple[int, str], grid: bool = False) -> Path:
    """Label ``ax``, the figure's one axes (``legend``: font size and location; ``grid``: a light grid),
    note ``title_note`` in the figure's corner and write it to ``path``."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=legend[0], loc=legend[1])
    if grid:
        ax.grid(alpha=0.3)
    if title_note:
        fig.text(0.995, 0.005, title_note, ha="right", va="bottom", fontsize=7, color="0.4")
    fig.tight_layout()
    return save_png(fig, path)


def save_png(fig, path, *, dpi: int = 120) -> Path:
    """``fig`` as the PNG ``path``, written atomically (a reader sees the old plot or the new one; a full disk
    leaves neither a half file nor the directories made for it), and closed."""
    try:
        atomic.write_bytes(path, lambda f: fig.savefig(f, format="png", dpi=dpi))
    finally:
        plt.close(fig)
    return Path(path)


def score_curves(
    path, scores, lengths, labels, band, *, alpha: float, names=None, title="", note="", max_rollouts=8,
    rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE,
) -> Path:
    """Example rollouts' failure scores s_t with the CP threshold; a marker at the first flag."""
    scores, lengths, labels = np.asarray(scores), np.asarray(lengths), np.asarray(labels)
    rng = np.random.default_rng(0)
    fail = np.flatnonzero(labels == 1)
    succ = np.flatnonzero(labels == 0)
    k = max_rollouts // 2
    pick = np.r_[rng.permutation(succ)[:k], rng.permutation(fail)[:k]]
    fig, ax = plt.subplots(figsize=(7, 4))
    T = scores.shape[1]
    band_full = np.asarray(band)[np.minimum(np.arange(T), len(band) - 1)]
    ax.fill_between(np.arange(T), band_full, np.nanmin(scores) if scores.size else 0, color="tab:blue", alpha=0.12,
                    label=f"CP band (α={alpha:g})")
    ax.plot(np.arange(T), band_full, color="tab:blue", lw=1.5)
    for i in pick:
        L = int(lengths[i])
        c = "tab:red" if labels[i] == 1 else "tab:green"
        ax.plot(np.arange(L), scores[i, :L], color=c, lw=1, alpha=0.8)
        hit = np.flatnonzero(np.asarray(conformal.flags(scores[i, :L], band_full[:L], rule)))
        if hit.size:
            ax.plot(hit[0], scores[i, hit[0]], "x", color="k", ms=6)
    ax.plot([], [], color="tab:red", label="failed rollout")
    ax.plot([], [], color="tab:green", label="successful rollout")
    ax.plot([], [], "x", color="k", label="first flag")
    return _finish(fig, ax, Path(path), note, xlabel="policy call t", ylabel="failure score $s_t$",
                   title=title or "Failure scores vs. the CP threshold", legend=(8, "upper left"))


def roc_curves(path, curves: dict, *, title="", note="") -> Path:
    """``curves``: label -> (max-scores, labels). One line per entry, AUC in the legend."""
    fig, ax = plt.subplots(figsize=(4.8, 4.5))
    for label, (s, y) in curves.items():
        fpr, tpr = metrics.roc_curve(s, y)
        auc = float(metrics.roc_auc(s, y))
        ax.plot(fpr, tpr, lw=1.5, label=f"{label} (AUC {auc:.3f})")
    ax.plot([0, 1], [0, 1], "--", color="0.6", lw=1)
    return _finish(fig, ax, Path(path), note, xlabel="false positive rate", ylabel="true positive rate",
                   title=title or "ROC of max score up to the task horizon", legend=(8, "lower right"))


def balacc_vs_tdet(path, methods: dict, *, title="", note="") -> Path:
    """``methods``: label -> (t_det[A], bal_acc[A]); the curve traced by varying α."""
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for label, (tdet, bal) in methods.items():
        order = np.argsort(tdet)
        ax.plot(np.asarray(tdet)[order], np.asarray(bal)[order], marker=".", ms=3, lw=1.2, label=label)
    return _finish(fig, ax, Path(path), note, xlabel="T-det (relative first-flag time, failures; lower is earlier)",
                   ylabel="balanced accuracy", title=title or "Accuracy vs. detection time across α (eval-unseen)",
                   legend=(7, "lower right"), grid=True)


def failure_mode_curves(path, episodes, band, *, alpha: float, seconds_per_call: float | None = None, title="",
                        note="", rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE) -> Path:
    """``episodes``: (label, scores [L], event call or None) each; their s_t against the CP band
    δ_t, the event call as a dashed vertical line in the curve's colour and the first flag as an x."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    T = max((len(s) for _, s, _ in episodes), default=1)
    band_full = np.asarray(band)[np.minimum(np.arange(T), len(band) - 1)]
    ax.plot(np.arange(T), band_full, color="tab:blue", lw=1.8, label=f"CP band δ_t (α={alpha:g})")
    colours = ("tab:red", "tab:orange", "tab:purple", "tab:brown")
    fails = iter(colours)
    for label, scores, event in episodes:
        scores = np.asarray(scores, np.float64)
        c = "tab:green" if label.startswith("success") else next(fails, "0.3")
        ax.plot(np.arange(len(scores)), scores, color=c, lw=1.4, label=label)
        hit = np.flatnonzero(np.asarray(conformal.flags(scores, band_full[: len(scores)], rule)))
        if hit.size:
            ax.plot(hit[0], scores[hit[0]], "x", color=c, ms=9, mew=2)
        if event is not None:
            ax.axvline(int(event), color=c, ls="--", lw=1.2)
    ax.plot([], [], "x", color="k", label=f"first flag ($s_t {'>' if rule == 'above' else '≥'} δ_t$)")
    ax.plot([], [], "--", color="k", lw=1.2, label="failure event (certain from here)")
    xlabel = "policy call t" + (f" (1 call = {seconds_per_call:g} s)" if seconds_per_call else "")
    return _finish(fig, ax, Path(path), note, xlabel=xlabel, ylabel="failure score $s_t$",
                   title=title or "Failure scores by failure mode vs. the CP band", legend=(7, "upper left"))


def auc_vs_fraction(path, methods: dict, *, title="", note="") -> Path:
    """``methods``: label -> (fractions [f], mean AUC [f], std [f]); one line per method."""
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for label, (f, mean, std) in methods.items():
        f, mean, std = (np.asarray(x, np.float64) for x in (f, mean, std))
        ax.errorbar(100 * f, mean, yerr=std, marker="o", ms=3, lw=1.2, capsize=2, label=label)
    ax.axhline(0.5, color="0.6", ls=":", lw=1)
    return _finish(fig, ax, Path(path), note, xlabel="% of the task horizon T_task read",
                   ylabel="ROC-AUC of max $s_t$ so far", title=title or "ROC-AUC vs. fraction of T_task (eval-unseen)",
                   legend=(7, "lower right"), grid=True)
