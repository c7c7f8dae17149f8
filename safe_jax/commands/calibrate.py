"""``safe-jax calibrate``: recompute a detector's CP bands on successful rollouts (e.g. fresh
deployment data) and write them back into the same checkpoint."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from pathlib import Path

import numpy as np
import tyro

from safe_jax.evaluation import evaluate, splits
from safe_jax.evaluation.protocol_config import DEFAULT_ALPHAS
from safe_jax.method import checkpoint, conformal
from safe_jax.rollouts.store import StoreError
from safe_jax.shared import checks


@dataclasses.dataclass(frozen=True)
class Calibrate:
    """(Re)calibrate a checkpoint's CP bands on successful rollouts."""

    detector: Path
    store: Path
    alpha: float | None = None
    """operating α to store, one of the checkpoint's calibrated grid; unset: keep the checkpoint's"""
    all_successes: bool = False
    """use every successful rollout of the store (e.g. fresh deployment data) instead of the
    checkpoint's eval-seen split"""

    def __post_init__(self):
        if self.alpha is not None:
            checks.alpha(self.alpha)


def run(a: Calibrate) -> Path:
    det, batch = checkpoint.load_with_rollouts(a.detector, a.store)
    alphas = det.alphas if det.alphas is not None else np.asarray(DEFAULT_ALPHAS)
    alpha = a.alpha if a.alpha is not None else det.alpha
    if a.alpha is not None:  # before any scoring: the grid the bands are recomputed on is the checkpoint's
        conformal.calibrated_alpha(alphas, a.alpha)
    if a.all_successes:
        rows = np.flatnonzero(batch.labels == 0)
    else:
        split = splits.recorded_split(batch.task_ids, det.meta.get("split"))
        if split is None:
            raise checkpoint.CheckpointError(f"{a.detector} records no task split; pass --all-successes to "
                                             "calibrate on every successful rollout of --store")
        rows = split.eval_seen[batch.labels[split.eval_seen] == 0]
    if rows.size == 0:
        raise StoreError(f"{a.store} has no successful rollouts to calibrate on"
                         + ("" if a.all_successes else " in the checkpoint's eval-seen split"))
    s = evaluate.detector_scores(det.config, det.params, batch, rows)
    bands = conformal.calibrate_successes(batch, rows, s, alphas)
    meta = dict(det.meta)
    meta["calibration"] = {"store": str(a.store), "n_successes": int(rows.size), "all_successes": a.all_successes}
    for k in ("format", "detector", "feature", "alpha", "alphas"):
        meta.pop(k, None)
    # writing back into the detector it read is what calibrate is for
    checkpoint.save_detector(a.detector, det.config, det.params, feature_name=det.feature_name, meta=meta,
                             alphas=bands.alphas, bands=bands.upper, alpha=alpha, overwrite=True)
    print(f"calibrated {a.detector} on {rows.size} successful rollouts (α={alpha})")
    return a.detector


def main(argv: Sequence[str]) -> Path:
    return run(tyro.cli(Calibrate, args=list(argv), prog="safe-jax calibrate"))
