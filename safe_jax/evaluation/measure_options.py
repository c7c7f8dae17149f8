"""How a detector's scores are measured once its CP band is known: the settings SAFE's protocol,
the baselines' harness and the three axes share, passed as one value rather than repeated as
keyword arguments."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from safe_jax.evaluation import early, metrics
from safe_jax.method import conformal
from safe_jax.shared.array_types import Bands, Mask, PerRollout, Scores


@dataclasses.dataclass(frozen=True, kw_only=True)
class MeasureOptions:
    """The operating α (the band the per-mode block uses; None: no operating point, so no per-mode
    block), the CP-rate rules of :func:`safe_jax.evaluation.metrics.cp_metrics` (``flag_rule``, one of
    :func:`safe_jax.method.conformal.flags`' rules: the paper's s_t > δ_t by default; the per-mode block
    and the baselines flag by the same rule), the wall time of one policy call (lead times in seconds)
    and the failure modes to report (empty: none)."""

    alpha: float | None = None
    flag_rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE
    t_det_norm: metrics.TDetNorm = "own"
    after_end: metrics.AfterEnd = "stop"
    seconds_per_call: float = early.SECONDS_PER_CALL
    modes: tuple[str, ...] = ()

    def cp_rates(self, scores: Scores, mask: Mask, lengths: PerRollout, labels: PerRollout, bands: Bands,
                 task_horizon: PerRollout) -> dict:
        """:func:`~safe_jax.evaluation.metrics.cp_metrics` under these rules; ``task_horizon`` is
        T_task per rollout (what ``after_end="task_horizon"`` reads up to)."""
        return metrics.cp_metrics(jnp.asarray(scores), jnp.asarray(mask), jnp.asarray(lengths), jnp.asarray(labels),
                                  jnp.asarray(bands), rule=self.flag_rule, t_det_norm=self.t_det_norm,
                                  after_end=self.after_end, horizon=jnp.asarray(task_horizon))
