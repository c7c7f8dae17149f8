"""The paper's evaluation metrics (§4 "Evaluation Protocol", App. "Benchmark Details"), in jnp.

* ROC-AUC of the max-so-far score at T_task, the task's minimum rollout length: LIBERO ends a
  rollout at success, so failures are always longest and ``s_t = t`` would otherwise be a
  perfect detector. Failure = positive class.
* Under a CP band: TPR, TNR, balanced accuracy, T-det, for every α. A rollout is flagged at the
  first step that flags under ``rule`` (:func:`safe_jax.method.conformal.flags`): by default s_t > δ_t,
  the paper's rule (§4); ``"at_or_above"`` flags at s_t ≥ δ_t, the rule of the authors' ``metrics.py``
  and of the online monitor. T-det (paper: "the relative
  timestep where s_t > δ_t for the first time", 1 if never, averaged over failures) is, by
  default, (first flagged step + 1) / the rollout's own length, so a flag at a rollout's last
  step is 1, like no flag (``t_det_norm="own"``); ``"longest"`` is the authors' first flagged
  step / the longest rollout of the evaluated set (0-based, no +1).
* After a rollout ended: by default only the steps that ran are tested (``after_end="stop"``);
  the authors' "by final end" rule (``"hold_last"``) keeps testing the rollout's last score
  against the band up to the longest rollout, so a success whose last score sits under a band
  that later falls becomes a false positive. Their "by earliest stop" rule (``"task_horizon"``)
  counts only flags before T_task, the task's shortest rollout, where the AUC is read too, and
  T-det is then relative to each rollout's T_task (0-based over T_task with ``"longest"``, as the
  authors' code computes it; a miss counts 1).
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int
import numpy as np

from safe_jax.method import conformal
from safe_jax.shared.array_types import Bands, Mask, PerRollout, RolloutMask, RolloutValues, Scores

# Shapes of this module (jaxtyping; n rollouts, a CP bands, *b a vmapped batch); the shared ones are
# safe_jax.shared.array_types'.
Values = Float[ArrayLike, "*b n"]  # one score per rollout, optionally batched (vmap)
ValueLabels = Int[ArrayLike, "*b n"]
ValueMask = Bool[ArrayLike, "*b n"]
PerRolloutMax = Float[Array, " n"]
PerBand = Float[Array, " a"]
AUC = Float[Array, ""]
RocPoints = Float[np.ndarray, " k"]  # one point per distinct threshold (+ the origin)

TDetNorm = Literal["own", "longest"]
AfterEnd = Literal["stop", "hold_last", "task_horizon"]
T_DET_NORMS: tuple[str, ...] = ("own", "longest")
AFTER_END_RULES: tuple[str, ...] = ("stop", "hold_last", "task_horizon")


def roc_auc(scores: Values, labels: ValueLabels, valid: ValueMask | None = None) -> AUC:
    """Area under the ROC curve (ties count ½), = the Mann–Whitney U statistic / (P·N).

    Rank based, O(n log n), static shapes: ``valid`` excludes entries (for vmapped use).
    Returns NaN if either class is empty."""
    scores = jnp.asarray(scores, jnp.float32)
    labels = jnp.asarray(labels)
    valid = jnp.ones(scores.shape, bool) if valid is None else jnp.asarray(valid, bool)
    pos = (labels == 1) & valid
    neg = (labels == 0) & valid
    n_pos = pos.sum()
    n_neg = neg.sum()
    # Ranks among valid entries only: push invalid ones to +inf, past every valid score.
    s = jnp.where(valid, scores, jnp.inf)
    srt = jnp.sort(s)
    lo = jnp.searchsorted(srt, s, side="left")
    hi = jnp.searchsorted(srt, s, side="right")
    avg_rank = (lo + hi + 1) / 2.0  # 1-based rank, ties averaged
    r_pos = jnp.where(pos, avg_rank, 0.0).sum()
    u = r_pos - n_pos * (n_pos + 1) / 2.0
    return jnp.where((n_pos > 0) & (n_neg > 0), u / (n_pos * n_neg), jnp.nan)


def roc_curve(scores: RolloutValues, labels: PerRollout) -> tuple[RocPoints, RocPoints]:
    """(FPR, TPR) at every distinct threshold, for plotting."""
    scores = np.asarray(scores, np.float64)
    labels = np.asarray(labels).astype(bool)
    order = np.argsort(-scores, kind="mergesort")
    s, y = scores[order], labels[order]
    distinct = np.r_[np.where(np.diff(s))[0], len(s) - 1]
    tps = np.cumsum(y)[distinct]
    fps = np.cumsum(~y)[distinct]
    P, N = max(y.sum(), 1), max((~y).sum(), 1)
    return np.r_[0.0, fps / N], np.r_[0.0, tps / P]


def task_min_lengths(lengths: PerRollout, task_ids: PerRollout) -> PerRollout:
    """Per rollout: the minimum length over all rollouts of its task (the paper's T)."""
    lengths = np.asarray(lengths)
    task_ids = np.asarray(task_ids)
    out = np.empty_like(lengths)
    for t in np.unique(task_ids):
        sel = task_ids == t
        out[sel] = lengths[sel].min()
    return out


def max_score_until(scores: Scores, mask: Mask, horizon: PerRollout | None = None) -> PerRolloutMax:
    """Per rollout, max_{t < horizon} s_t over valid steps; ``horizon=None`` = whole rollout."""
    T = scores.shape[-1]
    ok = jnp.asarray(mask, bool)
    if horizon is not None:
        ok = ok & (jnp.arange(T)[None, :] < jnp.asarray(horizon)[:, None])
    return jnp.max(jnp.where(ok, scores, -jnp.inf), axis=-1)


def auc_at_task_horizon(
    scores: Scores, mask: Mask, labels: PerRollout, horizon: PerRollout, valid: RolloutMask | None = None
) -> AUC:
    """The headline: ROC-AUC of max_{t<T_task} s_t."""
    return roc_auc(max_score_until(scores, mask, horizon), labels, valid)


def _cp_one(scores, mask, lengths, labels, band, valid, horizon, *, rule, t_det_norm, after_end):
    if after_end == "hold_last":  # the authors' "by final end": last score held to the longest rollout
        longest = jnp.max(jnp.where(valid, lengths, 1))
        scores = conformal.pad_with_last(scores, lengths)
        mask = jnp.broadcast_to(jnp.arange(scores.shape[-1])[None, :] < longest, scores.shape)
    elif after_end == "task_horizon":  # the authors' "by earliest stop": flags before T_task only
        mask = mask & (jnp.arange(scores.shape[-1])[None, :] < horizon[:, None])
    first = conformal.first_flag(scores, mask, band, rule=rule)
    flagged = first >= 0
    pos = (labels == 1) & valid
    neg = (labels == 0) & valid
    tp = (flagged & pos).sum()
    tn = (~flagged & neg).sum()
    tpr = tp / jnp.maximum(pos.sum(), 1)
    tnr = tn / jnp.maximum(neg.sum(), 1)
    # The span a first flag is relative to: the rollout's own length, or the longest rollout's; under
    # "by earliest stop" every rollout is tested up to its T_task only, and that is the span (the authors' code).
    if after_end == "task_horizon":
        span = jnp.maximum(horizon, 1)
    elif t_det_norm == "longest":
        span = jnp.max(jnp.where(valid, lengths, 1))
    else:
        span = jnp.maximum(lengths, 1)
    rel_first = first / span if t_det_norm == "longest" else (first + 1) / span  # "longest": 0-based, no +1
    rel = jnp.where(flagged, jnp.minimum(rel_first, 1.0), 1.0)
    t_det = jnp.where(pos, rel, 0.0).sum() / jnp.maximum(pos.sum(), 1)
    return {"tpr": tpr, "tnr": tnr, "fpr": 1.0 - tnr, "bal_acc": 0.5 * (tpr + tnr), "t_det": t_det}


@functools.partial(jax.jit, static_argnames=("rule", "t_det_norm", "after_end"))
def cp_metrics(
    scores: Scores, mask: Mask, lengths: PerRollout, labels: PerRollout, bands: Bands, valid: RolloutMask | None = None,
    *, rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE, t_det_norm: TDetNorm = "own", after_end: AfterEnd = "stop",
    horizon: PerRollout | None = None,
) -> dict[str, PerBand]:
    """TPR / TNR / FPR / bal-acc / T-det under each row of ``bands`` (keys of results.CP_RATES).

    Defaults are the paper's (module docstring); ``rule="at_or_above"`` flags at s_t ≥ δ_t (the authors'
    and the online monitor's rule), ``t_det_norm``/``after_end`` give the authors' variants;
    ``after_end="task_horizon"`` needs ``horizon`` (T_task per rollout)."""
    if valid is None:
        valid = jnp.ones(labels.shape, bool)
    if horizon is None:
        if after_end == "task_horizon":
            raise ValueError("after_end='task_horizon' needs the rollouts' T_task as horizon")
        horizon = jnp.full(labels.shape, scores.shape[-1])
    one = functools.partial(_cp_one, rule=rule, t_det_norm=t_det_norm, after_end=after_end)
    return jax.vmap(one, in_axes=(None, None, None, None, 0, None, None))(
        scores, mask, lengths, labels, bands, valid, horizon)


def undefined_with_one_outcome(only: Literal["failures", "successes"]) -> tuple[str, ...]:
    """The CP rates that rollouts of one outcome leave undefined (ROC-AUC and bal-acc aside): failures
    only have no TNR / FPR, successes only no TPR / T-det. ``cp_metrics`` would report 0 for them."""
    return ("tnr", "fpr") if only == "failures" else ("tpr", "t_det")
