"""Evaluation on three axes: a detector trained on the base suite's *seen* tasks, measured on

* ``unseen_tasks`` (a): the base store's eval-unseen rollouts (the protocol's own unseen split);
* ``seen_shifted`` (b): perturbed-suite rollouts (LIBERO-PRO variants) whose *base* task is one of the
  split's seen tasks: the tasks it trained on, under a perturbation it never saw;
* ``unseen_shifted`` (c): perturbed-suite rollouts whose base task is unseen: both at once.

The shifted rollouts and their base tasks: :mod:`safe_jax.evaluation.axes_input`; one split's figures:
:mod:`safe_jax.evaluation.axes_measure`; this module: every method over the seeds, as one JSON-able
dict (axes.json); :mod:`safe_jax.reports.axes_report` writes it as axes.json, axes.md and axes.png.

T_task is taken per (suite, task_id) among the evaluated rows: a perturbed suite changes how long a
task takes, so the base suite's horizon would not fit it. An axis (or a variant within one) never
splits a (suite, task), so every T_task is taken over all of that task's rollouts there.

Per method and seed (split), on each axis and on each variant within (b) and (c): ROC-AUC at T_task,
ROC-AUC at :data:`safe_jax.evaluation.early.FRACTIONS` of T_task, and under the operating α's band TPR / TNR /
bal-acc / T-det and per failure mode the flag rate and the lead time. SAFE's band is the protocol's
(its CP options); a baseline's is calibrated as the baselines' harness does (eval-seen successes,
seed = split seed, the harness's measure options), so each row matches its row in the main table.
Over seeds: mean ± std of the finite values, with their count n.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
import math

import numpy as np

from safe_jax.evaluation import early, evaluate, splits
from safe_jax.evaluation.axes_input import AXES, SHIFTED_AXES, AxesError, ShiftedRollouts, failure_modes
from safe_jax.evaluation.axes_measure import (
    RATES,
    AxisMetrics,
    SeedAxes,
    axes_of_seed,
    baseline_seed_axes,
    safe_seed_axes,
)
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import ProtocolConfig
from safe_jax.evaluation.summaries import EarlySummary, MeanStd
from safe_jax.rollouts.store import RolloutBatch

T_TASK_RULE = ("T_task = the shortest rollout of the rollout's (suite, task_id) among the evaluated rows; "
               "shifted rollouts are matched to base tasks by base_task_id")


def summarise(per_seed: Sequence[AxisMetrics], alpha: float) -> dict:
    """Mean ± std (finite values only, with n) of every figure over the seeds; the early block as
    :class:`safe_jax.evaluation.summaries.EarlySummary` (the main table's)."""
    def mean_std(values) -> dict:
        return MeanStd.of(values).to_json()

    summary = EarlySummary.over_seeds([m.early for m in per_seed if m.early is not None], alpha)
    return {
        "n_rollouts": [m.n for m in per_seed], "n_fail": [m.n_fail for m in per_seed],
        "auc": mean_std(m.auc for m in per_seed),
        **{k: mean_std(getattr(m, k) for m in per_seed) for k in RATES},
        "early": None if summary is None else summary.to_json(),
        "notes": sorted({f"seed {i}: {m.note}" for i, m in enumerate(per_seed) if m.note}),
    }


def method_axes(name: str, key: str, group: str, seeds: Sequence[SeedAxes], base: RolloutBatch,
                shifted: ShiftedRollouts, opts: MeasureOptions) -> dict:
    """One method's JSON block: per seed and axis, and their summary (per axis, per variant)."""
    per_seed = [axes_of_seed(seed_axes, base, shifted, opts) for seed_axes in seeds]
    summary = {axis: summarise([on_axes[axis] for on_axes, _ in per_seed], opts.alpha) for axis in AXES}
    variants = {}
    for axis in SHIFTED_AXES:
        names = list(dict.fromkeys(v for _, by_variant in per_seed for v in by_variant[axis]))
        variants[axis] = {v: summarise([by_variant[axis][v] for _, by_variant in per_seed if v in by_variant[axis]],
                                       opts.alpha)
                          for v in names}
    return {
        "name": name, "key": key, "group": group,
        "summary": summary, "variants": variants,
        "per_seed": [{"seed": seed_axes.seed, **{axis: on_axes[axis].to_json() for axis in AXES},
                      "variants": {axis: {v: m.to_json() for v, m in by_variant[axis].items()}
                                   for axis in SHIFTED_AXES}}
                     for seed_axes, (on_axes, by_variant) in zip(seeds, per_seed, strict=True)],
    }


def evaluate_axes(protocol: evaluate.ProtocolResult, base: RolloutBatch, shifted: Mapping[str, ShiftedRollouts],
                  protocol_config: ProtocolConfig, *, baselines=None) -> dict:
    """SAFE's models (and, given the harness's ``BaselineRun`` of ``run_baselines(extra_evals=[shifted])``,
    every baseline that ran on the shifted rollouts) on the three axes: a JSON-able dict (NaN kept; saved
    through :func:`~safe_jax.shared.json_types.to_json_types` with ``nan_as_null``). ``shifted`` is
    {feature: ShiftedRollouts} of the same stores. Lead times in
    seconds use ``protocol_config.seconds_per_call``; a baseline is measured with the harness's own
    measure options (``baselines.measure``)."""
    first_shifted = next(iter(shifted.values()))
    modes = failure_modes(base, first_shifted)
    safe_opts = protocol_config.measure_options(modes=modes)
    methods = {}
    for name, row in protocol.methods.items():
        seeds = safe_seed_axes(protocol, name, shifted, protocol_config.alpha)
        methods[name] = method_axes(name, row.key, row.group, seeds, base,
                                    shifted[_feature_of(protocol, name, shifted)], safe_opts)
    missing, best = {}, None
    if baselines is not None:
        split_list = [splits.task_split(base.task_ids, int(seed), rule=protocol_config.split_rule)
                      for seed in baselines.seeds]
        if [split.to_json() for split in split_list] != [dict(x) for x in baselines.splits]:
            raise AxesError(f"the baselines ran on other task splits than the protocol's (rule "
                            f"{protocol_config.split_rule!r}, seeds {list(baselines.seeds)})")
        harness_opts = dataclasses.replace(baselines.measure, modes=modes)
        baseline_shifted = shifted[baselines.features[0]]
        for key, row in baselines.methods.items():
            if key not in baselines.selected:
                missing[row.name] = row.reason if not row.applies else baselines.extra_missing.get(key, "not run")
                continue
            seeds = baseline_seed_axes(baselines.selected[key], split_list)
            methods[row.name] = method_axes(row.name, key, row.group, seeds, base, baseline_shifted, harness_opts)
        # "the best baseline" is chosen on eval-seen, as every config is: never on the axes themselves
        seen_auc = {n: baselines.methods[m["key"]].summary.auc_seen.mean for n, m in methods.items()
                    if m["key"] in baselines.selected}
        ranked = [(auc, n) for n, auc in seen_auc.items() if math.isfinite(auc)]
        best = max(ranked)[1] if ranked else None
    variant_names, variant_counts = np.unique(np.asarray(first_shifted.variant), return_counts=True)
    return {
        "alpha": protocol_config.alpha, "flag_rule": protocol_config.flag_rule, "fractions": list(early.FRACTIONS),
        "axes": dict(AXES), "t_task": T_TASK_RULE,
        "seeds": list(protocol_config.seeds), "feature": str(base.feature_name), "modes": list(modes),
        "seconds_per_call": protocol_config.seconds_per_call, "best_baseline": best,
        "best_baseline_rule": "the baseline with the highest mean eval-seen ROC-AUC on the base store",
        "shifted": {"n": int(first_shifted.batch.num),
                    "variants": {v: int(c) for v, c in zip(variant_names, variant_counts, strict=True)},
                    "stores": sorted(set(first_shifted.sources))},
        "methods": methods, "not_on_axes": missing,
    }


def _feature_of(protocol: evaluate.ProtocolResult, method: str, shifted: Mapping[str, ShiftedRollouts]) -> str:
    # the shifted batches of every feature hold the same rows; any one gives masks, labels, groups
    arts = protocol.artefacts[method]
    return arts[0].fit.chosen.get("feature", next(iter(shifted))) if arts else next(iter(shifted))


