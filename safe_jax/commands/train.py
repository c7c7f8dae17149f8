"""``safe-jax train``: one task split -> grid search on eval-seen ROC-AUC -> CP band on the
eval-seen successes -> an orbax detector checkpoint."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from pathlib import Path
import time
from typing import Annotated

import numpy as np
import tyro

from safe_jax.evaluation import evaluate, splits
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid, protocol_alphas
from safe_jax.method import checkpoint, conformal, training
from safe_jax.method.detectors import ModelKind
from safe_jax.rollouts.store import load_rollouts
from safe_jax.shared import checks, output_lock


@dataclasses.dataclass(frozen=True)
class Train:
    """Train a detector on one task split (grid search on eval-seen ROC-AUC), calibrate its CP
    band on eval-seen successes, and save an orbax checkpoint."""

    store: Path
    """rollout store directory"""
    out: Path
    """checkpoint directory to write"""
    feature: str | None = None
    """feature name in the store (default: the store's only feature)"""
    model: ModelKind = "mlp"
    seed: int = 0
    """task-split seed (30% of tasks unseen)"""
    alpha: float = 0.15
    """CP significance level the monitor will use (calibrated with the grid 0.01 ... 0.50)"""
    overwrite: bool = False
    """replace an existing detector at --out (never anything that is not a detector)"""
    grid: Annotated[SafeGrid, tyro.conf.OmitArgPrefixes] = dataclasses.field(default_factory=SafeGrid)
    train: Annotated[training.TrainConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=training.TrainConfig)

    def __post_init__(self):  # grid and train check themselves
        checks.seed(self.seed)
        checks.alpha(self.alpha)

    def protocol(self) -> ProtocolConfig:
        return ProtocolConfig(models=(self.model,), seeds=(self.seed,), grid=self.grid, train=self.train,
                                       alpha=self.alpha)


def run(a: Train) -> Path:
    _check_out(a.out, overwrite=a.overwrite)
    # held for the whole run: a second train on the same --out is refused now, not after it trained
    with output_lock.holding(checkpoint.target_of(a.out)):
        return _train(a)


def _train(a: Train) -> Path:
    batch = load_rollouts(a.store, a.feature)
    pcfg = a.protocol()
    split = splits.task_split(batch.task_ids, a.seed)
    t0 = time.time()
    fit = evaluate.fit_and_select(batch, split, a.model, pcfg)
    s = evaluate.detector_scores(fit.config, fit.params, batch, split.eval_seen)
    # the operating α is calibrated even if it is not on the grid, so the monitor can always use it
    bands = conformal.calibrate_successes(batch, split.eval_seen, s, protocol_alphas(pcfg))
    meta = {"store": str(a.store), "split": split.to_json(), "chosen": fit.chosen,
            "eval_seen_auc": float(np.nanmax(fit.grid_auc_seen)), "train_seconds": time.time() - t0,
            "epochs": a.train.epochs}
    path = checkpoint.save_detector(a.out, fit.config, fit.params, feature_name=batch.feature_name, meta=meta,
                                    alphas=bands.alphas, bands=bands.upper, alpha=a.alpha, overwrite=a.overwrite)
    print(f"saved {a.model} detector to {path} (eval-seen ROC-AUC {meta['eval_seen_auc']:.3f}, chose {fit.chosen})")
    return path


def _check_out(out: Path, *, overwrite: bool) -> None:
    """What ``save_detector`` would refuse after training, refused before it (it still checks, atomically)."""
    if out.exists() or out.is_symlink():
        if not checkpoint.is_detector(out):
            raise checkpoint.CheckpointError(f"--out {out} exists and is not a safe-jax detector; not replacing it")
        if not overwrite:
            raise checkpoint.CheckpointError(f"--out {out} already holds a detector; pass --overwrite to replace it")


def main(argv: Sequence[str]) -> Path:
    return run(tyro.cli(Train, args=list(argv), prog="safe-jax train"))
