"""The paper's protocol for SAFE, end to end, on one rollout store:

for each seed (= one seen/unseen task split):
  train every (lr, λ) config of the grid at once on *train*, pick the config with the best
  eval-seen ROC-AUC (never eval-unseen), calibrate functional CP on eval-seen *successes*,
  then report ROC-AUC on eval-seen and eval-unseen and TPR/TNR/bal-acc/T-det for every α.
Across seeds: mean ± std.

``run_protocol`` returns a :class:`ProtocolResult`: one :class:`safe_jax.results.MethodResult`
per model (the same row type the baselines produce) plus each seed's arrays for the plots.
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Float, Int
import numpy as np

from safe_jax import checks, conformal, metrics, splits, training
from safe_jax import detectors as det_lib
from safe_jax.detectors import ModelKind
from safe_jax.results import CPMetrics, GridPoint, MethodResult, SeedResult
from safe_jax.store import RolloutBatch

# Shapes (jaxtyping; n rollouts, t steps, g grid configs, e epochs). Named rather than inline:
# ruff reads a string inside an annotation as a forward reference (F722).
Scores = Float[np.ndarray, "n t"]
Rows = Int[np.ndarray, " n"]
PerRollout = Int[np.ndarray, " n"]  # labels, horizons
GridAUCs = Float[np.ndarray, " g"]
GridLosses = Float[np.ndarray, "g e"]

DEFAULT_ALPHAS = tuple(float(a) for a in np.round(np.arange(0.01, 0.505, 0.01), 2))  # includes 0.15
MODEL_NAMES: dict[ModelKind, str] = {"mlp": "SAFE-MLP", "lstm": "SAFE-LSTM"}
SAFE_GROUP = "SAFE (Ours)"  # the row group of the paper's Table 1


@dataclasses.dataclass(frozen=True)
class SafeGrid:
    lrs: tuple[float, ...] = (1e-4, 3e-4, 1e-3)
    l2s: tuple[float, ...] = (1e-3, 1e-2, 1e-1)
    init_seeds: tuple[int, ...] = (0,)

    def __post_init__(self):
        checks.safe_grid(self)  # one ConfigError line (empty, non-finite, lr <= 0) before any training

    def grid(self, seed_offset: int = 0) -> training.Grid:
        return training.Grid.product(self.lrs, self.l2s, tuple(s + seed_offset for s in self.init_seeds))


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    models: tuple[ModelKind, ...] = ("mlp", "lstm")
    seeds: tuple[int, ...] = (0, 1, 2)
    grid: SafeGrid = dataclasses.field(default_factory=SafeGrid)
    train: training.TrainConfig = dataclasses.field(default_factory=training.TrainConfig)
    lstm_epochs: int | None = None  # override for SAFE-LSTM (its recurrence is the slow part on CPU)
    hidden: int = 256
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    alpha: float = 0.15  # the operating point reported in tables (paper App. C); calibrated even if not in alphas
    cp_seed: int = 0

    def __post_init__(self):
        checks.protocol(self)  # its own fields; grid and train check themselves


def train_config_for(pcfg: ProtocolConfig, kind: ModelKind) -> training.TrainConfig:
    if kind == "lstm" and pcfg.lstm_epochs is not None:
        return dataclasses.replace(pcfg.train, epochs=pcfg.lstm_epochs)
    return pcfg.train


@dataclasses.dataclass(frozen=True)
class FitResult:
    config: det_lib.DetectorConfig
    params: Any  # the selected config's nnx.State
    chosen: dict  # lr / l2 / seed
    grid_auc_seen: GridAUCs
    losses: GridLosses
    grid: training.Grid


def _horizon(batch: RolloutBatch) -> PerRollout:
    return metrics.task_min_lengths(batch.lengths, batch.task_ids)


@functools.lru_cache(maxsize=32)
def _scorer(config: det_lib.DetectorConfig):
    graphdef = det_lib.abstract_graphdef(config)
    return jax.jit(lambda p, x, m: det_lib.offline_scores(graphdef, p, x, m))


def detector_scores(config: det_lib.DetectorConfig, params: Any, batch: RolloutBatch, rows: Rows) -> Scores:
    """Offline scores of ``batch``'s ``rows`` (padded like the batch)."""
    rows = np.asarray(rows)
    return np.asarray(_scorer(config)(params, jnp.asarray(batch.features[rows]), jnp.asarray(batch.mask[rows])))


def fit_and_select(
    batch: RolloutBatch,
    split: splits.Split,
    kind: ModelKind,
    pcfg: ProtocolConfig,
    *,
    labels_override: PerRollout | None = None,
    progress: bool = True,
) -> FitResult:
    """Train the grid on ``split.train``; select by eval-seen ROC-AUC at the task horizon."""
    tr = batch.subset(split.train)
    labels = tr.labels if labels_override is None else np.asarray(labels_override)
    if labels.min() == labels.max():
        kind_missing = "failures" if labels.max() == 0 else "successes"
        raise ValueError(f"split seed {split.seed}: the train set has no {kind_missing}; SAFE needs both")
    cfg = det_lib.DetectorConfig(kind=kind, input_dim=batch.dim, hidden=pcfg.hidden)
    grid = pcfg.grid.grid(seed_offset=split.seed * 1000)
    res = training.train_grid(cfg, grid, tr.features, tr.mask, labels, train_config_for(pcfg, kind), progress=progress,
                              desc=f"{MODEL_NAMES[kind]} seed {split.seed} ({len(grid)} configs)")
    ev = batch.subset(split.eval_seen)
    horizon = _horizon(batch)[split.eval_seen]
    s = training.scores_for_grid(cfg, res.params, ev.features, ev.mask)
    aucs = np.asarray(
        jax.vmap(metrics.auc_at_task_horizon, in_axes=(0, None, None, None))(
            s, jnp.asarray(ev.mask), jnp.asarray(ev.labels), jnp.asarray(horizon)
        )
    )
    # A diverged config (NaN loss) can never be selected.
    final = res.losses[:, -1]
    aucs_sel = np.where(np.isfinite(final) & np.isfinite(aucs), aucs, -np.inf)
    best = int(np.argmax(aucs_sel))
    return FitResult(cfg, training.index_params(res.params, best), grid.config(best), aucs, res.losses, grid)


def _cp_for(scores: Scores, sub: RolloutBatch, bands: conformal.Bands) -> CPMetrics:
    out = metrics.cp_metrics(
        jnp.asarray(scores), jnp.asarray(sub.mask), jnp.asarray(sub.lengths), jnp.asarray(sub.labels),
        jnp.asarray(bands.upper),
    )
    return CPMetrics.from_arrays(bands.alphas, out)


@dataclasses.dataclass(frozen=True)
class SeedArtefacts:
    """What one seed's plots need and JSON cannot hold: the split, the fit, the band, the scores."""

    split: splits.Split
    fit: FitResult
    bands: conformal.Bands
    scores: Mapping[str, Scores]  # "seen" / "unseen": eval rows' scores [n, T]


def run_seed(
    batch: RolloutBatch, seed: int, kind: ModelKind, pcfg: ProtocolConfig, *, progress: bool = True
) -> tuple[SeedResult, SeedArtefacts]:
    split = splits.task_split(batch.task_ids, seed)
    fit = fit_and_select(batch, split, kind, pcfg, progress=progress)
    horizon = _horizon(batch)
    parts = {"seen": split.eval_seen, "unseen": split.eval_unseen}
    scores, auc, auc_full = {}, {}, {}
    for name, rows in parts.items():
        sub = batch.subset(rows)
        s = detector_scores(fit.config, fit.params, batch, rows)
        scores[name] = s
        auc[name] = float(metrics.auc_at_task_horizon(s, sub.mask, sub.labels, horizon[rows]))
        auc_full[name] = float(metrics.roc_auc(metrics.max_score_until(s, sub.mask), sub.labels))
    ev = batch.subset(split.eval_seen)
    succ = ev.labels == 0
    if succ.sum() < 4:
        raise ValueError(f"seed {seed}: only {int(succ.sum())} successful eval-seen rollouts; CP needs >= 4")
    bands = conformal.calibrate(scores["seen"][succ], ev.lengths[succ], protocol_alphas(pcfg), seed=pcfg.cp_seed,
                                length=batch.features.shape[1])
    cp = {name: _cp_for(scores[name], batch.subset(rows), bands) for name, rows in parts.items()}
    grid_aucs = tuple(GridPoint(fit.grid.config(i), float(a)) for i, a in enumerate(fit.grid_auc_seen))
    result = SeedResult(
        seed=seed, config=fit.chosen, auc_seen=auc["seen"], auc_unseen=auc["unseen"], grid_auc_seen=grid_aucs,
        cp_seen=cp["seen"], cp_unseen=cp["unseen"], auc_seen_full=auc_full["seen"],
        auc_unseen_full=auc_full["unseen"], split=split.to_json(),
    )
    return result, SeedArtefacts(split=split, fit=fit, bands=bands, scores=scores)


def protocol_alphas(pcfg: ProtocolConfig) -> tuple[float, ...]:
    """The α grid CP is calibrated on: ``pcfg.alphas`` plus the operating α if it is not among them."""
    return conformal.with_alpha(pcfg.alphas, pcfg.alpha)


@dataclasses.dataclass(frozen=True)
class ProtocolResult:
    """SAFE under the paper's protocol: one :class:`MethodResult` per model (the JSON part) and,
    separately, each seed's :class:`SeedArtefacts` (arrays, params, bands) for plots."""

    protocol: Mapping[str, Any]  # dataclasses.asdict(ProtocolConfig)
    methods: Mapping[str, MethodResult]
    artefacts: Mapping[str, tuple[SeedArtefacts, ...]]

    def to_json(self) -> dict:
        return {"protocol": dict(self.protocol), "methods": {n: m.to_json() for n, m in self.methods.items()}}


def run_protocol(batch: RolloutBatch, pcfg: ProtocolConfig | None = None, *, progress: bool = True) -> ProtocolResult:
    """SAFE-MLP / SAFE-LSTM under the paper's protocol, every seed of ``pcfg.seeds`` (default: the paper's)."""
    pcfg = ProtocolConfig() if pcfg is None else pcfg
    methods, artefacts = {}, {}
    for kind in pcfg.models:
        runs = [run_seed(batch, seed, kind, pcfg, progress=progress) for seed in pcfg.seeds]
        name = MODEL_NAMES[kind]
        methods[name] = MethodResult.of(name, f"safe_{kind}", SAFE_GROUP, [r for r, _ in runs], pcfg.alpha)
        artefacts[name] = tuple(a for _, a in runs)
    return ProtocolResult(protocol=dataclasses.asdict(pcfg), methods=methods, artefacts=artefacts)
