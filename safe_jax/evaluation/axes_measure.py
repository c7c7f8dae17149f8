"""One detector on one split of the three evaluation axes (:mod:`safe_jax.evaluation.axes`): the figures
of each axis, and of each variant within the shifted axes.

T_task (the horizon of the headline ROC-AUC, :func:`safe_jax.evaluation.metrics.auc_at_task_horizon`) is, per
rollout, the shortest rollout of its (suite, task_id) among the evaluated rows. Under the band:
TPR / TNR / bal-acc / T-det (:func:`safe_jax.evaluation.metrics.cp_metrics`, strict s_t > δ_t), and the early
block of :func:`safe_jax.evaluation.early.measure`, as in the main table. A cell that cannot be measured
(an axis with one outcome only, no rollouts) is NaN with the reason in ``note``.

Everything is measured on the full padded score array of a batch with a row-validity mask (static
shapes: one compile per batch, not per axis).
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses

import jax.numpy as jnp
import numpy as np

from safe_jax.evaluation import early, evaluate, metrics
from safe_jax.evaluation.axes_input import AxesError, ShiftedRollouts
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.seed_results import CP_RATES, EarlyMetrics
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.shared.array_types import Band, PerRollout, RolloutMask, Scores

RATES = tuple(rate for rate in CP_RATES if rate != "fpr")
"""the CP rates an axis reports (its FPR is 1 − TNR)"""


@dataclasses.dataclass(frozen=True)
class AxisMetrics:
    """One detector, one split, one axis (or one variant within it)."""

    n: int
    n_fail: int
    auc: float  # ROC-AUC at T_task
    tpr: float
    tnr: float
    bal_acc: float
    t_det: float
    early: EarlyMetrics | None = None  # early.measure: AUC at fractions of T_task / calls, per-mode rates
    note: str | None = None  # why some cells are NaN

    def to_json(self) -> dict:
        return {"n": self.n, "n_fail": self.n_fail, "auc": self.auc, **{k: getattr(self, k) for k in RATES},
                "early": None if self.early is None else self.early.to_json(), "note": self.note}


def measure(scores: Scores, batch: RolloutBatch, group: PerRollout, valid: RolloutMask, band: Band | None,
            opts: MeasureOptions) -> AxisMetrics:
    """Every figure of one axis: ``scores`` [n, T] of ``batch``'s rows, measured on the ``valid`` rows;
    T_task per ``group`` among them. The early block is :func:`safe_jax.evaluation.early.measure`, as in the
    main table."""
    rows = np.flatnonzero(np.asarray(valid, bool))
    nan = float("nan")
    if rows.size == 0:
        return AxisMetrics(0, 0, nan, nan, nan, nan, nan, note="no rollouts")
    part, part_scores = batch.subset(rows), np.asarray(scores)[rows]
    n, n_fail = part.num, int(part.labels.sum())
    if not np.isfinite(np.where(part.mask, part_scores, 0.0)).all():
        return AxisMetrics(n, n_fail, nan, nan, nan, nan, nan, note="non-finite scores")
    horizon = metrics.task_min_lengths(part.lengths, np.asarray(group)[rows])
    auc = float(metrics.auc_at_task_horizon(jnp.asarray(part_scores), part.mask, part.labels, horizon))
    rates = dict.fromkeys(RATES, nan)
    if band is not None:
        cp = opts.cp_rates(part_scores, part.mask, part.lengths, part.labels, np.asarray(band)[None], horizon)
        rates = {k: float(cp[k][0]) for k in RATES}
    early_metrics = early.measure(part_scores, part, horizon, band, alpha=opts.alpha, modes=opts.modes,
                                  seconds_per_call=opts.seconds_per_call, rule=opts.flag_rule)
    note = None
    if (only := part.only_outcome()) is not None:
        # ROC-AUC, bal-acc and the missing class's rates are undefined; the per-mode flag rates still hold
        missing = tuple(r for r in metrics.undefined_with_one_outcome(only) if r in RATES)
        rates.update(dict.fromkeys(("bal_acc", *missing), nan))
        note = f"only {only} ({n} rollouts): ROC-AUC, bal-acc, {'/'.join(missing)} undefined"
    return AxisMetrics(n, n_fail, auc, **rates, early=early_metrics, note=note)


@dataclasses.dataclass(frozen=True)
class SeedAxes:
    """One method's scores for one split: the base eval-unseen rows and every shifted row, and its band."""

    seed: int
    seen_tasks: tuple[int, ...]
    unseen_tasks: tuple[int, ...]
    base_unseen: Scores  # rows = base_rows
    base_rows: PerRollout
    shifted: Scores  # every row of ShiftedRollouts.batch
    band: Band | None


def axes_of_seed(seed_axes: SeedAxes, base: RolloutBatch, shifted: ShiftedRollouts, opts: MeasureOptions
                 ) -> tuple[dict[str, AxisMetrics], dict[str, dict[str, AxisMetrics]]]:
    """({axis: metrics}, {shifted axis: {variant: metrics}}) of one method and split."""
    unseen = base.subset(seed_axes.base_rows)
    out = {"unseen_tasks": measure(seed_axes.base_unseen, unseen, unseen.task_ids, np.ones(unseen.num, bool),
                                   seed_axes.band, opts)}
    on_axis = {"seen_shifted": np.isin(shifted.base_task, seed_axes.seen_tasks),
               "unseen_shifted": np.isin(shifted.base_task, seed_axes.unseen_tasks)}
    variants = np.asarray(shifted.variant)
    per_variant = {}
    for axis, rows in on_axis.items():
        out[axis] = measure(seed_axes.shifted, shifted.batch, shifted.group, rows, seed_axes.band, opts)
        per_variant[axis] = {
            str(v): measure(seed_axes.shifted, shifted.batch, shifted.group, rows & (variants == v), seed_axes.band,
                            opts)
            for v in dict.fromkeys(shifted.variant) if (rows & (variants == v)).any()}
    return out, per_variant


def safe_seed_axes(protocol: evaluate.ProtocolResult, method: str, shifted: Mapping[str, ShiftedRollouts],
                   alpha: float) -> list[SeedAxes]:
    """SAFE's artefacts (split, fitted params, band) scored on the shifted rollouts of the selected feature."""
    out = []
    for art in protocol.artefacts[method]:
        feature = art.fit.chosen.get("feature", next(iter(shifted)))
        if feature not in shifted:
            raise AxesError(f"{method} seed {art.split.seed} selected feature {feature!r}; the shifted stores were "
                            f"loaded with {sorted(shifted)}")
        batch = shifted[feature].batch
        scores = evaluate.detector_scores(art.fit.config, art.fit.params, batch, np.arange(batch.num))
        out.append(SeedAxes(art.split.seed, art.split.seen_tasks, art.split.unseen_tasks, art.scores["unseen"],
                            art.split.eval_unseen, scores, art.bands.at(alpha)))
    return out


def baseline_seed_axes(selected, split_list) -> list[SeedAxes]:
    """A baseline's selected scores and band (the harness's ``SelectedScores`` per seed) as :class:`SeedAxes`."""
    return [SeedAxes(split.seed, split.seen_tasks, split.unseen_tasks, chosen.unseen, split.eval_unseen,
                     chosen.extra[0], chosen.band)
            for chosen, split in zip(selected, split_list, strict=True)]
