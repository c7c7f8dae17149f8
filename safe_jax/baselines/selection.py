"""One baseline on one task split, the paper's protocol: fit on the train split, score eval-seen and
eval-unseen for every config of the method's grid (× cumsum × feature), select the config with the
best eval-seen ROC-AUC of ``max_{t<T_task} s_t``, and report eval-unseen at that config. With the
selected scores, a functional CP band is calibrated on the eval-seen successes for every α and
evaluated on eval-unseen (TPR / TNR / bal-acc / T-det), as in the paper's Fig. 3, and the
early-detection metrics are measured as SAFE's rows are (:func:`safe_jax.evaluation.early.measure`).
The newer detectors' metrics follow on eval-unseen: the time-weighted accuracy of the first flag under
the operating α's band, for every method, and the Brier score and ECE of a score that is a per-call
failure probability (:mod:`safe_jax.evaluation.calibration_metrics`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike
from jaxtyping import Float
import numpy as np

from safe_jax.baselines import registry
from safe_jax.baselines.common import cumsum_scores
from safe_jax.evaluation import calibration_metrics, early, metrics, splits
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.seed_results import CPMetrics, GridPoint, SeedResult
from safe_jax.method import conformal
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.shared.array_types import Band, PerRollout, Scores


def as_feature_dict(batch: RolloutBatch | Mapping[str, RolloutBatch]) -> dict[str, RolloutBatch]:
    """One batch, or several batches of the same rollouts with different features (the
    feature/aggregation axis of the paper's grids)."""
    if isinstance(batch, RolloutBatch):
        return {batch.feature_name: batch}
    batches = dict(batch)
    if not batches:
        raise ValueError("run_baselines needs at least one RolloutBatch")
    ref = next(iter(batches.values()))
    for name, b in batches.items():
        same = (
            b.num == ref.num
            and np.array_equal(b.labels, ref.labels)
            and np.array_equal(b.task_ids, ref.task_ids)
            and np.array_equal(b.lengths, ref.lengths)
            and (not b.keys or not ref.keys or b.keys == ref.keys)
        )
        if not same:
            raise ValueError(
                f"feature batch {name!r} does not hold the same rollouts (keys/labels/tasks/lengths) as the first")
    return batches


@jax.jit
def _aucs(scores, mask, labels, horizon):
    """ROC-AUC at the task horizon for a stack of candidate scores ``[G, N, T]`` -> ``[G]``."""
    return jax.vmap(lambda s: metrics.auc_at_task_horizon(s, mask, labels, horizon))(scores)


def _cp(seen: RolloutBatch, seen_scores: Float[ArrayLike, "n_seen t_seen"], unseen: RolloutBatch,
        unseen_scores: Float[ArrayLike, "n t"], unseen_horizon,
        alphas, seed: int, measure: MeasureOptions) -> tuple[CPMetrics | None, conformal.Bands | None]:
    """Calibrate on eval-seen successes, evaluate on eval-unseen: (rates, bands); (None, None) if too
    few successes."""
    if np.sum(seen.labels == 0) < 4:
        return None, None
    bands = conformal.calibrate_successes(seen, np.arange(seen.num), seen_scores, alphas, seed=seed,
                                          length=np.shape(seen_scores)[1])
    rates = measure.cp_rates(unseen_scores, unseen.mask, unseen.lengths, unseen.labels, bands.upper, unseen_horizon)
    return CPMetrics.from_arrays(bands.alphas, rates), bands


def _newer_metrics(unseen: RolloutBatch, scores: Scores, band: Band | None, *, probabilities: bool,
                   rule: conformal.FlagRule) -> dict[str, float]:
    """The SeedResult's ``brier_unseen`` / ``ece_unseen`` (``probabilities``: the score is a per-call
    failure probability) and ``twa_unseen`` (a band, and both outcomes among the rollouts to weigh)."""
    out = {}
    if probabilities:
        out["brier_unseen"] = calibration_metrics.brier_score(scores, unseen.labels, unseen.mask)
        out["ece_unseen"] = calibration_metrics.expected_calibration_error(scores, unseen.labels, unseen.mask)
    if band is not None and 0 < int(np.sum(unseen.labels)) < unseen.num:
        # the flags the CP columns count (under the same rule), so bal-acc and TWA judge the same alarms
        first = conformal.first_flag(jnp.asarray(scores, jnp.float32), jnp.asarray(unseen.mask, bool),
                                     jnp.asarray(band, jnp.float32), rule=rule)
        out["twa_unseen"] = calibration_metrics.time_weighted_accuracy(np.asarray(first), unseen.labels,
                                                                       unseen.lengths)
    return out


@dataclasses.dataclass(frozen=True)
class SelectedScores:
    """One split's selected config and its per-step scores ``[n, T]`` (each batch's own T) on
    eval-seen, eval-unseen and every extra eval batch, in the order given: what another evaluation
    (:mod:`safe_jax.evaluation.axes`) needs to measure the baseline on rollouts outside the store."""

    seed: int
    config: dict
    seen: Scores
    unseen: Scores
    extra: tuple[Scores, ...]
    band: Band | None = None  # the operating α's band its CP columns use (None: too few successes)


def evaluate_selected(
    method: registry.Baseline,
    batches: Mapping[str, RolloutBatch],
    split: splits.Split,
    t_task: PerRollout,
    alphas: Sequence[float],
    opts: registry.BaselineOptions,
    extra_evals: Sequence[Mapping[str, RolloutBatch]] = (),
    *,
    measure: MeasureOptions | None = None,
) -> tuple[SeedResult, SelectedScores]:
    """One method on one split (see the module docstring), and the selected config's scores.
    ``extra_evals`` (each {feature: batch}, the same features as ``batches``) are scored in the same
    ``score_grid`` call as eval-seen/unseen (one fit) and never take part in the selection.
    ``measure``: the operating α whose band the per-mode block and :attr:`SelectedScores.band` use
    (none without it), the CP-rate rules and the seconds per call (None: the defaults)."""
    measure = MeasureOptions() if measure is None else measure
    ref = next(iter(batches.values()))
    feature_batches = batches if method.uses_features else {ref.feature_name: ref}
    seen_ref, unseen_ref = ref.subset(split.eval_seen), ref.subset(split.eval_unseen)
    configs, seen_scores, unseen_scores, extra_scores = [], [], [], []
    for feature, batch in feature_batches.items():
        evals = [batch.subset(split.eval_seen), batch.subset(split.eval_unseen)]
        extra = [x[feature] if method.uses_features else next(iter(x.values())) for x in extra_evals]
        scored = method.score_grid(batch.subset(split.train), evals + extra, opts)
        for grid_config, (raw_seen, raw_unseen, *raw_extra) in scored:
            for cumsum in (False, True) if method.cumsum else (None,):
                config = dict(grid_config)
                if len(batches) > 1 and method.uses_features:
                    config["feature"] = feature
                if cumsum is None:
                    seen, unseen, extras = raw_seen, raw_unseen, raw_extra
                else:
                    config["cumsum"] = cumsum
                    running_mean = opts.baselines_as == "official"  # the authors' "cumsum" is a running mean
                    seen = cumsum_scores(raw_seen, seen_ref.mask, running_mean=running_mean) if cumsum else raw_seen
                    unseen = (cumsum_scores(raw_unseen, unseen_ref.mask, running_mean=running_mean) if cumsum
                              else raw_unseen)
                    extras = [cumsum_scores(v, e.mask, running_mean=running_mean) if cumsum else v
                              for v, e in zip(raw_extra, extra, strict=True)]
                if not (np.isfinite(seen).all() and np.isfinite(unseen).all()):
                    raise FloatingPointError(f"{method.key} {config}: non-finite scores")
                configs.append(config)
                seen_scores.append(seen)
                unseen_scores.append(unseen)
                extra_scores.append(tuple(extras))
    horizon_seen, horizon_unseen = t_task[split.eval_seen], t_task[split.eval_unseen]
    seen_auc = np.asarray(_aucs(jnp.asarray(np.stack(seen_scores)), seen_ref.mask, seen_ref.labels, horizon_seen))
    best = int(np.argmax(np.where(np.isfinite(seen_auc), seen_auc, -np.inf)))
    unseen_auc = float(metrics.auc_at_task_horizon(jnp.asarray(unseen_scores[best]), unseen_ref.mask,
                                                   unseen_ref.labels, horizon_unseen))
    cp_unseen, bands = _cp(seen_ref, seen_scores[best], unseen_ref, unseen_scores[best], horizon_unseen, alphas,
                           split.seed, measure)
    alpha = measure.alpha
    band = None if bands is None or alpha is None else bands.at(alpha)
    modes = early.mode_names(ref.meta)  # the whole store's, so every seed lists the same modes
    early_seen, early_unseen = (
        early.measure(scores, part, horizon, band, alpha=alpha, modes=modes, seconds_per_call=measure.seconds_per_call,
                      rule=measure.flag_rule)
        for scores, part, horizon in ((seen_scores[best], seen_ref, horizon_seen),
                                      (unseen_scores[best], unseen_ref, horizon_unseen)))
    result = SeedResult(
        seed=split.seed,
        config=configs[best],
        auc_seen=float(seen_auc[best]),
        auc_unseen=unseen_auc,
        grid_auc_seen=tuple(GridPoint(c, float(v)) for c, v in zip(configs, seen_auc, strict=False)),
        cp_unseen=cp_unseen,
        split=split.to_json(),
        early_seen=early_seen,
        early_unseen=early_unseen,
        **_newer_metrics(unseen_ref, unseen_scores[best], band, probabilities=method.scores_are_probabilities,
                         rule=measure.flag_rule),
    )
    return result, SelectedScores(split.seed, configs[best], seen_scores[best], unseen_scores[best],
                                  extra_scores[best], band)
