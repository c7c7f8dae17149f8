"""Evaluation harness for the baselines: the paper's protocol, per seed (= task split).

Each method on each seed's split is :func:`safe_jax.baselines.selection.evaluate_selected` (grid
search on eval-seen, eval-unseen and CP curves at the selected config); :func:`run_baselines`
runs every selected method over every seed and returns a :class:`BaselineRun` of
:class:`safe_jax.evaluation.results.MethodResult` rows (the type SAFE's rows have too; ``to_json()``
for files). :mod:`safe_jax.reports.baselines_report` renders it in the layout of Table 1, draws its
CP curves and saves both.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import dataclasses
import time

from safe_jax.baselines import registry
from safe_jax.baselines.common import BaselineInputError
from safe_jax.baselines.selection import SelectedScores, as_feature_dict, evaluate_selected
from safe_jax.evaluation import metrics, splits
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import DEFAULT_ALPHAS, ProtocolConfig
from safe_jax.evaluation.results import MethodResult
from safe_jax.evaluation.summaries import fmt
from safe_jax.method import conformal
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.shared.formatting import NOT_APPLICABLE


@dataclasses.dataclass(frozen=True)
class BaselineRun:
    """Every selected baseline over every seed: one :class:`MethodResult` per method key,
    summarised at the operating ``measure.alpha`` (which is always among the calibrated ``alphas``)."""

    features: tuple[str, ...]
    seeds: tuple[int, ...]
    alphas: tuple[float, ...]
    measure: MeasureOptions  # how every row was measured (its alpha is the operating point)
    splits: tuple[Mapping, ...]  # splits.Split.to_json() per seed
    methods: Mapping[str, MethodResult]
    # with run_baselines(extra_evals=...): per method key, each seed's selected scores (arrays, not
    # in to_json); a method that runs on the store but not on an extra batch is in extra_missing
    selected: Mapping[str, tuple[SelectedScores, ...]] = dataclasses.field(default_factory=dict, compare=False)
    extra_missing: Mapping[str, str] = dataclasses.field(default_factory=dict)

    @property
    def alpha(self) -> float:
        return self.measure.alpha

    def to_json(self) -> dict:
        return {
            "features": list(self.features), "seeds": list(self.seeds), "alphas": list(self.alphas),
            "alpha": self.alpha, "splits": [dict(s) for s in self.splits],
            "methods": {k: m.to_json() for k, m in self.methods.items()},
        }


def run_baselines(
    batch: RolloutBatch | Mapping[str, RolloutBatch],
    seeds: Sequence[int] = (0, 1, 2),
    methods: str | Sequence[str] = "all",
    alphas: Sequence[float] = DEFAULT_ALPHAS,
    *,
    measure: MeasureOptions | None = None,
    options: registry.BaselineOptions | None = None,
    log: Callable[[str], None] | None = print,
    split_rule: splits.SplitRule = "paper",
    extra_evals: Sequence[RolloutBatch | Mapping[str, RolloutBatch]] | None = None,
) -> BaselineRun:
    """Every selected baseline over every seed's task split (``split_rule``: see :mod:`safe_jax.evaluation.splits`);
    see the module docstring.

    ``extra_evals`` (other rollouts, e.g. perturbed suites; each with the same features as ``batch``):
    every method is also scored on them at its selected config (:attr:`BaselineRun.selected`); a method
    that cannot run on one of them (``why_not``) still gets its row, and its reason in ``extra_missing``.

    ``measure``: the operating α of the rows' summaries (default: the protocol's,
    ``ProtocolConfig.alpha``; it is added to ``alphas`` if not already calibrated there), the CP-rate
    rules and the seconds per call that convert the early-detection lead times to seconds (SAFE's
    ``ProtocolConfig.seconds_per_call``; default LIBERO's 0.25 s); its ``modes`` are the store's own.
    A method that does not apply to the data (no token stats, samples or chunk overlap) gets a row
    with its ``reason``, shown as not applicable."""
    options = registry.BaselineOptions() if options is None else options
    alpha = ProtocolConfig.alpha if measure is None or measure.alpha is None else float(measure.alpha)
    measure = dataclasses.replace(measure or MeasureOptions(), alpha=alpha)
    alphas = conformal.with_alpha(tuple(float(a) for a in alphas), alpha)
    batches = as_feature_dict(batch)
    ref = next(iter(batches.values()))
    ref.require_both_classes("baseline evaluation")
    t_task = metrics.task_min_lengths(ref.lengths, ref.task_ids)
    split_list = [splits.task_split(ref.task_ids, int(s), rule=split_rule) for s in seeds]
    extras = [as_feature_dict(x) for x in extra_evals or ()]
    if any(set(x) != set(batches) for x in extras):
        raise ValueError(f"every extra eval batch needs the features {sorted(batches)}")
    rows, selected, extra_missing = {}, {}, {}
    for method in registry.select(methods):
        common = {"needs_samples": method.needs_samples, "search_grid": method.full_grid}
        reason = method.why_not(ref)
        if reason is not None:
            rows[method.key] = MethodResult.not_applicable(method.name, method.key, method.group, reason, alpha,
                                                           **common)
            if log:
                log(f"{method.name}: {NOT_APPLICABLE} ({reason})")
            continue
        started = time.perf_counter()
        per_seed, kept = [], []
        why_extra = next((r for x in extras if (r := method.why_not(next(iter(x.values())))) is not None), None)
        if why_extra is not None:
            extra_missing[method.key] = why_extra
        try:
            for split in split_list:
                seed_options = dataclasses.replace(options, seed=options.seed + split.seed)
                result, chosen = evaluate_selected(method, batches, split, t_task, alphas, seed_options,
                                                   extras if why_extra is None else (), measure=measure)
                per_seed.append(result)
                kept.append(chosen)
        except BaselineInputError as e:  # the store lacks what this variant needs: a "not applicable" row
            rows[method.key] = MethodResult.not_applicable(method.name, method.key, method.group, str(e), alpha,
                                                           **common)
            if log:
                log(f"{method.name}: {NOT_APPLICABLE} ({e})")
            continue
        if extra_evals is not None and why_extra is None:
            selected[method.key] = tuple(kept)
        row = MethodResult.of(method.name, method.key, method.group, per_seed, alpha,
                              seconds=time.perf_counter() - started, **common)
        rows[method.key] = row
        if log:
            log(f"{method.name}: seen {fmt(row.summary.auc_seen)}  unseen {fmt(row.summary.auc_unseen)}  "
                f"({row.seconds:.1f} s)")
    return BaselineRun(features=tuple(batches), seeds=tuple(int(s) for s in seeds), alphas=alphas, measure=measure,
                       splits=tuple(s.to_json() for s in split_list), methods=rows, selected=selected,
                       extra_missing=extra_missing)


def report_rows(results: BaselineRun, alpha: float | None = None) -> dict[str, MethodResult]:
    """The baselines as extra rows for :func:`safe_jax.reports.evaluation_report.write_report`, by method name,
    summarised at ``alpha`` (default: the run's operating ``results.alpha``; KeyError if ``alpha`` was not
    calibrated: pass it to :func:`run_baselines`)."""
    alpha = results.alpha if alpha is None else alpha
    conformal.alpha_index(results.alphas, alpha)
    return {r.name: r.at_alpha(alpha) for r in results.methods.values()}
