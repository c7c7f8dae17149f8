"""The paper's protocol for SAFE, end to end, on one rollout store:

for each seed (= one seen/unseen task split):
  train every (lr, λ) config of the grid at once on *train*, pick the config with the best
  eval-seen ROC-AUC (never eval-unseen), calibrate functional CP on eval-seen *successes*,
  then report ROC-AUC on eval-seen and eval-unseen and TPR/TNR/bal-acc/T-det for every α.
Across seeds: mean ± std.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from safe_jax import conformal, metrics, splits, training
from safe_jax import detectors as det_lib
from safe_jax.store import RolloutBatch

DEFAULT_ALPHAS = tuple(float(a) for a in np.round(np.arange(0.01, 0.505, 0.01), 2))  # includes 0.15
MODEL_NAMES = {"mlp": "SAFE-MLP", "lstm": "SAFE-LSTM"}


@dataclasses.dataclass(frozen=True)
class SafeGrid:
    lrs: tuple[float, ...] = (1e-4, 3e-4, 1e-3)
    l2s: tuple[float, ...] = (1e-3, 1e-2, 1e-1)
    init_seeds: tuple[int, ...] = (0,)

    def grid(self, seed_offset: int = 0) -> training.Grid:
        return training.Grid.product(self.lrs, self.l2s, tuple(s + seed_offset for s in self.init_seeds))


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    models: tuple[str, ...] = ("mlp", "lstm")
    seeds: tuple[int, ...] = (0, 1, 2)
    grid: SafeGrid = SafeGrid()
    train: training.TrainConfig = training.TrainConfig()
    lstm_epochs: int | None = None  # override for SAFE-LSTM (its recurrence is the slow part on CPU)
    hidden: int = 256
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    alpha: float = 0.15  # the operating point reported in tables (paper App. C)
    cp_seed: int = 0


def train_config_for(pcfg: ProtocolConfig, kind: str) -> training.TrainConfig:
    if kind == "lstm" and pcfg.lstm_epochs is not None:
        return dataclasses.replace(pcfg.train, epochs=pcfg.lstm_epochs)
    return pcfg.train


@dataclasses.dataclass
class FitResult:
    config: det_lib.DetectorConfig
    params: object  # best config's params
    chosen: dict  # lr / l2 / seed
    grid_auc_seen: np.ndarray  # [G]
    losses: np.ndarray  # [G, epochs]
    grid: training.Grid


def _horizon(batch: RolloutBatch) -> np.ndarray:
    return metrics.task_min_lengths(batch.lengths, batch.task_ids)


@functools.lru_cache(maxsize=32)
def _scorer(config: det_lib.DetectorConfig):
    graphdef = det_lib.abstract_graphdef(config)
    return jax.jit(lambda p, x, m: det_lib.offline_scores(graphdef, p, x, m))


def detector_scores(config: det_lib.DetectorConfig, params, batch: RolloutBatch, rows) -> np.ndarray:
    rows = np.asarray(rows)
    return np.asarray(_scorer(config)(params, jnp.asarray(batch.features[rows]), jnp.asarray(batch.mask[rows])))


def fit_and_select(
    batch: RolloutBatch,
    split: splits.Split,
    kind: str,
    pcfg: ProtocolConfig,
    *,
    labels_override: np.ndarray | None = None,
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


def _cp_for(scores, sub: RolloutBatch, bands: conformal.Bands) -> dict:
    out = metrics.cp_metrics(
        jnp.asarray(scores), jnp.asarray(sub.mask), jnp.asarray(sub.lengths), jnp.asarray(sub.labels),
        jnp.asarray(bands.upper),
    )
    return {k: np.asarray(v) for k, v in out.items()}


def run_seed(batch: RolloutBatch, seed: int, kind: str, pcfg: ProtocolConfig, *, progress: bool = True) -> dict:
    split = splits.task_split(batch.task_ids, seed)
    fit = fit_and_select(batch, split, kind, pcfg, progress=progress)
    horizon = _horizon(batch)
    out = {"split": split.to_json(), "chosen": fit.chosen, "grid_auc_seen": fit.grid_auc_seen.tolist()}
    scores = {}
    for name, rows in (("seen", split.eval_seen), ("unseen", split.eval_unseen)):
        sub = batch.subset(rows)
        s = detector_scores(fit.config, fit.params, batch, rows)
        scores[name] = s
        out[f"auc_{name}"] = float(metrics.auc_at_task_horizon(s, sub.mask, sub.labels, horizon[rows]))
        out[f"auc_{name}_full"] = float(metrics.roc_auc(metrics.max_score_until(s, sub.mask), sub.labels))
    ev = batch.subset(split.eval_seen)
    succ = ev.labels == 0
    if succ.sum() < 4:
        raise ValueError(f"seed {seed}: only {int(succ.sum())} successful eval-seen rollouts; CP needs >= 4")
    bands = conformal.calibrate(scores["seen"][succ], ev.lengths[succ], pcfg.alphas, seed=pcfg.cp_seed,
                                length=batch.features.shape[1])
    for name, rows in (("seen", split.eval_seen), ("unseen", split.eval_unseen)):
        out[f"cp_{name}"] = {k: v.tolist() for k, v in _cp_for(scores[name], batch.subset(rows), bands).items()}
    out["alphas"] = list(pcfg.alphas)
    return {"summary": out, "fit": fit, "bands": bands, "scores": scores, "split": split}


def summarize(per_seed: Sequence[dict], alphas: Sequence[float], alpha: float) -> dict:
    """mean ± std over seeds of the headline numbers, and the CP numbers at ``alpha``."""
    ai = int(np.argmin(np.abs(np.asarray(alphas) - alpha)))
    res = {}
    for key in ("auc_seen", "auc_unseen", "auc_seen_full", "auc_unseen_full"):
        res[key] = metrics.mean_std([s[key] for s in per_seed])
    for split_name in ("seen", "unseen"):
        for m in ("tpr", "tnr", "bal_acc", "t_det"):
            res[f"cp_{split_name}_{m}@{alphas[ai]:g}"] = metrics.mean_std([s[f"cp_{split_name}"][m][ai] for s in per_seed])
    return res


def run_protocol(batch: RolloutBatch, pcfg: ProtocolConfig = ProtocolConfig(), *, progress: bool = True) -> dict:
    """SAFE-MLP / SAFE-LSTM under the paper's protocol; returns JSON-able results plus the raw
    per-seed objects (under ``"_raw"``) for plotting."""
    results = {"models": {}, "_raw": {}, "protocol": dataclasses.asdict(pcfg)}
    for kind in pcfg.models:
        raws = [run_seed(batch, seed, kind, pcfg, progress=progress) for seed in pcfg.seeds]
        per_seed = [r["summary"] for r in raws]
        results["models"][MODEL_NAMES[kind]] = {"per_seed": per_seed, "summary": summarize(per_seed, pcfg.alphas, pcfg.alpha)}
        results["_raw"][MODEL_NAMES[kind]] = raws
    return results
