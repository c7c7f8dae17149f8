"""The paper's protocol for SAFE, end to end, on one rollout store:

for each seed (= one seen/unseen task split, ``splits.task_split``'s paper rule by default) and
each searched feature (one aggregation; a preset searches several):
  train every (lr, λ) config of the grid at once on *train* (one vmapped program per feature
  shape) and score it on eval-seen (ROC-AUC at T_task);
select one configuration (feature, lr, λ, init) by eval-seen ROC-AUC *averaged over the seeds*,
as the authors do (``select="per_seed"``: the best per seed), never by eval-unseen; then, per seed,
calibrate functional CP on eval-seen *successes* and report ROC-AUC on eval-seen and eval-unseen
and TPR/TNR/bal-acc/T-det for every α, plus the empirical coverage (1 − FPR on successes) at the
operating α under both CP quantile rules, and the early-detection metrics (:func:`safe_jax.evaluation.early.measure`:
AUC at fractions of T_task and fixed calls; per failure mode, TPR and lead time at the operating α's
band). Across seeds: mean ± std.

``run_protocol`` runs a :class:`safe_jax.evaluation.protocol_config.ProtocolConfig` and returns a
:class:`ProtocolResult`: one :class:`safe_jax.evaluation.results.MethodResult`
per model (the same row type the baselines produce) plus each seed's arrays for the plots.
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
import functools
from pathlib import Path
from typing import Any
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from safe_jax.evaluation import early, halving, metrics, presets, search_units, splits
from safe_jax.evaluation.grid_fit import (
    MODEL_NAMES,
    GridAUCs,
    GridFit,
    ProtocolError,
    fit_grid,
    fit_units,
    task_horizon,
)
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid, protocol_alphas
from safe_jax.evaluation.results import MethodResult
from safe_jax.evaluation.seed_results import CPMetrics, GridPoint, SeedResult
from safe_jax.method import conformal, training
from safe_jax.method import detectors as det_lib
from safe_jax.method.detectors import ModelKind
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.shared.array_types import GridLosses, PerRollout, Rows, Scores

SAFE_GROUP = "SAFE (Ours)"  # the row group of the paper's Table 1


@dataclasses.dataclass(frozen=True)
class FitResult:
    config: det_lib.DetectorConfig
    params: Any  # the selected config's nnx.State
    chosen: dict  # lr / l2 / seed (and feature, when several were searched)
    grid_auc_seen: GridAUCs
    losses: GridLosses
    grid: training.Grid


@functools.lru_cache(maxsize=32)
def _scorer(config: det_lib.DetectorConfig):
    graphdef = det_lib.abstract_graphdef(config)
    return jax.jit(lambda p, x, m: det_lib.offline_scores(graphdef, p, x, m))


def detector_scores(config: det_lib.DetectorConfig, params: Any, batch: RolloutBatch, rows: Rows) -> Scores:
    """Offline scores of ``batch``'s ``rows`` (padded like the batch)."""
    rows = np.asarray(rows)
    return np.asarray(_scorer(config)(params, jnp.asarray(batch.features[rows]), jnp.asarray(batch.mask[rows])))


def _fit_result(gf: GridFit, i: int, *, with_feature: bool) -> FitResult:
    chosen = gf.trained.grid.config(i)
    if with_feature:
        chosen = {"feature": gf.feature, **chosen}
    return FitResult(gf.config, training.index_params(gf.trained.params, i), chosen, gf.auc_raw, gf.trained.losses,
                     gf.trained.grid)


def fit_and_select(
    batch: RolloutBatch,
    split: splits.Split,
    kind: ModelKind,
    pcfg: ProtocolConfig,
    *,
    labels_override: PerRollout | None = None,
    progress: bool = True,
) -> FitResult:
    """Train the grid on ``split.train``; select by eval-seen ROC-AUC at the task horizon (one split)."""
    gf = fit_grid(batch, split, kind, pcfg, labels_override=labels_override, progress=progress)
    return _fit_result(gf, int(np.argmax(gf.auc_seen)), with_feature=False)


def _cp_for(scores: Scores, sub: RolloutBatch, task_horizon: PerRollout, bands: conformal.Bands,
            pcfg: ProtocolConfig) -> CPMetrics:
    out = pcfg.measure_options().cp_rates(scores, sub.mask, sub.lengths, sub.labels, bands.upper, task_horizon)
    return CPMetrics.from_arrays(bands.alphas, out)


@dataclasses.dataclass(frozen=True)
class SeedArtefacts:
    """What one seed's plots need and JSON cannot hold: the split, the fit, the band, the scores."""

    split: splits.Split
    fit: FitResult
    bands: conformal.Bands
    scores: Mapping[str, Scores]  # "seen" / "unseen": eval rows' scores [n, T]


def _finish_seed(
    batch: RolloutBatch, split: splits.Split, fit: FitResult, pcfg: ProtocolConfig,
    grid_aucs: tuple[GridPoint, ...],
) -> tuple[SeedResult, SeedArtefacts]:
    """Score the selected config on eval-seen / eval-unseen, calibrate CP on eval-seen successes
    (both quantile rules: the table reports each one's coverage), and measure."""
    seed = split.seed
    horizon = task_horizon(batch)
    parts = {"seen": split.eval_seen, "unseen": split.eval_unseen}
    scores, auc, auc_full = {}, {}, {}
    for name, rows in parts.items():
        sub = batch.subset(rows)
        s = detector_scores(fit.config, fit.params, batch, rows)
        scores[name] = s
        auc[name] = float(metrics.auc_at_task_horizon(s, sub.mask, sub.labels, horizon[rows]))
        auc_full[name] = float(metrics.roc_auc(metrics.max_score_until(s, sub.mask), sub.labels))
    n_succ = int(np.sum(batch.labels[split.eval_seen] == 0))
    if n_succ < 4:
        raise ProtocolError(f"seed {seed}: only {n_succ} successful eval-seen rollouts; CP needs >= 4")
    by_rule = {
        rule: conformal.calibrate_successes(batch, split.eval_seen, scores["seen"], protocol_alphas(pcfg),
                                            seed=pcfg.cp_seed, quantile=rule)
        for rule in conformal.QUANTILE_RULES
    }
    cps = {rule: {name: _cp_for(scores[name], batch.subset(rows), horizon[rows], b, pcfg)
                  for name, rows in parts.items()}
           for rule, b in by_rule.items()}
    coverage = {rule: {part: 1.0 - c.rate("fpr", pcfg.alpha) for part, c in cp.items()} for rule, cp in cps.items()}
    cp = cps[pcfg.cp_quantile]
    # early detection under the band the CP columns use (quantile rule, operating α, flag rule)
    band, modes = by_rule[pcfg.cp_quantile].at(pcfg.alpha), early.mode_names(batch.meta)
    early_by = {name: early.measure(scores[name], batch.subset(rows), horizon[rows], band, alpha=pcfg.alpha,
                                    modes=modes, seconds_per_call=pcfg.seconds_per_call,
                                    rule=pcfg.flag_rule)
                for name, rows in parts.items()}
    result = SeedResult(
        seed=seed, config=fit.chosen, auc_seen=auc["seen"], auc_unseen=auc["unseen"], grid_auc_seen=grid_aucs,
        cp_seen=cp["seen"], cp_unseen=cp["unseen"], auc_seen_full=auc_full["seen"],
        auc_unseen_full=auc_full["unseen"], split=split.to_json(), coverage=coverage,
        early_seen=early_by["seen"], early_unseen=early_by["unseen"],
    )
    return result, SeedArtefacts(split=split, fit=fit, bands=by_rule[pcfg.cp_quantile], scores=scores)


def search_space(batches: Mapping[str, RolloutBatch], kind: ModelKind, pcfg: ProtocolConfig
                 ) -> tuple[tuple[str, ...], SafeGrid, tuple[str, ...]]:
    """(features searched, lr × λ grid, preset features the store lacks) for ``kind``."""
    if pcfg.preset is None:
        return tuple(batches), pcfg.grid, ()
    space = presets.get(pcfg.preset).space(kind)
    have = tuple(f for f in space.features if f in batches)
    missing = tuple(f for f in space.features if f not in batches)
    if not have:
        raise ProtocolError(f"preset {pcfg.preset}: the store has none of its features {list(space.features)}; "
                         f"it has {list(batches)}")
    return have, SafeGrid(lrs=space.lrs, l2s=space.l2s, init_seeds=pcfg.grid.init_seeds), missing


def _select(table: np.ndarray, how: str) -> np.ndarray:
    """Per seed, the chosen candidate of ``table`` [seeds, candidates] (eval-seen AUCs, -inf = diverged)."""
    if how == "per_seed":
        return np.argmax(table, axis=1)
    mean = np.where(np.isfinite(table).all(0), table.mean(0), -np.inf)  # diverged on any seed: never chosen
    return np.full(table.shape[0], int(np.argmax(mean)))


def _mean_over_seeds(raw: np.ndarray) -> list[float]:
    """Per candidate, its raw eval-seen AUC averaged over the seeds that have one (NaN where none has)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # "mean of empty slice": halving's candidates cut early
        return [float(x) for x in np.nanmean(raw, 0)]


def run_model(batches: Mapping[str, RolloutBatch], kind: ModelKind, pcfg: ProtocolConfig, *, progress: bool = True,
              units: search_units.SearchUnits | None = None, run=None
              ) -> tuple[MethodResult, tuple[SeedArtefacts, ...]]:
    """One SAFE model over every seed: search (features × grid, each unit loaded from ``units`` when
    finished there, the others trained on ``run``'s backend, default this process), select, report."""
    features, grid, missing = search_space(batches, kind, pcfg)
    ref = batches[features[0]]
    split_list = [splits.task_split(ref.task_ids, s, rule=pcfg.split_rule) for s in pcfg.seeds]
    halving_info = None
    if pcfg.search == "halving":
        fits, halving_info = halving.search(batches, features, split_list, kind, pcfg, grid, units, run,
                                            progress=progress)
    else:
        flat = fit_units([(batches[f], sp, kind, pcfg, grid) for sp in split_list for f in features], units, run,
                         progress=progress)
        fits = [flat[i * len(features):(i + 1) * len(features)] for i in range(len(split_list))]
    n_grid = len(fits[0][0].auc_seen)
    table = np.stack([np.concatenate([gf.auc_seen for gf in row]) for row in fits])  # [seeds, features * grid]
    raw = np.stack([np.concatenate([gf.auc_raw for gf in row]) for row in fits])
    chosen = _select(table, pcfg.select)
    several = len(features) > 1 or pcfg.preset is not None
    runs = []
    for si, sp in enumerate(split_list):
        fi, gi = divmod(int(chosen[si]), n_grid)
        gf = fits[si][fi]
        fit = _fit_result(gf, gi, with_feature=several)
        points = tuple(
            GridPoint({**({"feature": fits[si][c // n_grid].feature} if several else {}),
                       **fits[si][c // n_grid].trained.grid.config(c % n_grid)}, float(raw[si, c]))
            for c in range(table.shape[1]))
        runs.append(_finish_seed(batches[gf.feature], sp, fit, pcfg, points))
    name = MODEL_NAMES[kind]
    search = {"features": list(features), "features_not_in_store": list(missing), "lrs": list(grid.lrs),
              "l2s": list(grid.l2s), "init_seeds": list(grid.init_seeds), "select": pcfg.select,
              "mean_auc_seen": _mean_over_seeds(raw), "search": pcfg.search}
    if halving_info is not None:
        search["halving"] = halving_info
    row = MethodResult.of(name, f"safe_{kind}", SAFE_GROUP, [r for r, _ in runs], pcfg.alpha, search=search)
    return row, tuple(a for _, a in runs)


@dataclasses.dataclass(frozen=True)
class ProtocolResult:
    """SAFE under the paper's protocol: one :class:`MethodResult` per model (the JSON part) and,
    separately, each seed's :class:`SeedArtefacts` (arrays, params, bands) for plots."""

    protocol: Mapping[str, Any]  # dataclasses.asdict(ProtocolConfig)
    methods: Mapping[str, MethodResult]
    artefacts: Mapping[str, tuple[SeedArtefacts, ...]]

    @property
    def alpha(self) -> float:
        """The operating α the rows are summarised at (the protocol's)."""
        return self.protocol["alpha"]

    def to_json(self) -> dict:
        return {"protocol": dict(self.protocol), "methods": {n: m.to_json() for n, m in self.methods.items()}}


def run_protocol(
    batch: RolloutBatch | Mapping[str, RolloutBatch], pcfg: ProtocolConfig | None = None, *, progress: bool = True,
    search_dir: Path | None = None, run=None,
) -> ProtocolResult:
    """SAFE-MLP / SAFE-LSTM under the paper's protocol, every seed of ``pcfg.seeds`` (default: the paper's).

    ``batch`` may be several features of one store ({feature name: batch}, same episodes), the
    aggregations a preset searches. With ``search_dir``, each finished (seed, feature, model) unit of
    the search is kept there and a rerun loads it instead of training it
    (:mod:`safe_jax.evaluation.search_units`); the result is the same either way. ``run``: where the units
    train (:mod:`safe_jax.evaluation.search_backend`; default this process), the same result on any."""
    pcfg = ProtocolConfig() if pcfg is None else pcfg
    batches = {str(batch.feature_name): batch} if isinstance(batch, RolloutBatch) else dict(batch)
    units = None if search_dir is None else search_units.SearchUnits(Path(search_dir))
    methods, artefacts = {}, {}
    for kind in pcfg.models:
        row, arts = run_model(batches, kind, pcfg, progress=progress, units=units, run=run)
        methods[row.name] = row
        artefacts[row.name] = arts
    return ProtocolResult(protocol=dataclasses.asdict(pcfg), methods=methods, artefacts=artefacts)
