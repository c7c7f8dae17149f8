"""One unit of the protocol's search: a (feature, split) grid trained on the split's train rows as one vmapped
program and scored on its eval-seen rows (ROC-AUC at T_task, the selection statistic), loaded from the search
directory when that unit is finished there (:mod:`safe_jax.evaluation.search_units`)."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Float
import numpy as np

from safe_jax.evaluation import metrics, search_backend, search_units, splits
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid, train_config_for
from safe_jax.method import detectors as det_lib
from safe_jax.method import training
from safe_jax.method.detectors import ModelKind
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.shared.array_types import PerRollout
from safe_jax.shared.errors import SafeJaxError

# Shapes (jaxtyping; g grid configs); the shared ones are safe_jax.shared.array_types'.
GridAUCs = Float[np.ndarray, " g"]

MODEL_NAMES: dict[ModelKind, str] = {"mlp": "SAFE-MLP", "lstm": "SAFE-LSTM"}


class ProtocolError(SafeJaxError, ValueError):
    """The rollouts cannot run the protocol (a split without both outcomes, too few successes to calibrate)."""


@dataclasses.dataclass(frozen=True)
class GridFit:
    """One (feature, split) of the search: every grid config trained, and its eval-seen AUC."""

    feature: str
    config: det_lib.DetectorConfig
    trained: training.TrainResult
    auc_seen: GridAUCs  # -inf where the config diverged (it can never be selected)
    auc_raw: GridAUCs


def task_horizon(batch: RolloutBatch) -> PerRollout:
    return metrics.task_min_lengths(batch.lengths, batch.task_ids)


def unit_setup(batch: RolloutBatch, split: splits.Split, kind: ModelKind, pcfg: ProtocolConfig,
                grid: SafeGrid | None) -> tuple[det_lib.DetectorConfig, training.Grid]:
    """The detector config and the grid (init seeds offset by the split's seed) of one unit of the search."""
    cfg = det_lib.DetectorConfig(kind=kind, input_dim=batch.dim, hidden=pcfg.hidden)
    return cfg, (pcfg.grid if grid is None else grid).grid(seed_offset=split.seed * 1000)


def train_set(batch: RolloutBatch, split: splits.Split, labels_override: PerRollout | None = None
              ) -> tuple[RolloutBatch, PerRollout]:
    """The split's train rows and their labels; a ProtocolError unless both outcomes are among them."""
    tr = batch.subset(split.train)
    labels = tr.labels if labels_override is None else np.asarray(labels_override)
    if labels.min() == labels.max():
        kind_missing = "failures" if labels.max() == 0 else "successes"
        raise ProtocolError(f"split seed {split.seed}: the train set has no {kind_missing}; SAFE needs both")
    return tr, labels


def fit_grid(
    batch: RolloutBatch,
    split: splits.Split,
    kind: ModelKind,
    pcfg: ProtocolConfig,
    grid: SafeGrid | None = None,
    *,
    labels_override: PerRollout | None = None,
    progress: bool = True,
) -> GridFit:
    """Train ``grid`` (default ``pcfg.grid``) on ``split.train`` as one vmapped program; score it on eval-seen."""
    tr, labels = train_set(batch, split, labels_override)
    cfg, g = unit_setup(batch, split, kind, pcfg, grid)
    res = training.train_grid(cfg, g, tr.features, tr.mask, labels, train_config_for(pcfg, kind), progress=progress,
                              desc=f"{MODEL_NAMES[kind]} seed {split.seed} ({len(g)} configs)")
    sel, aucs = eval_seen_aucs(batch, split, cfg, res.params, res.losses[:, -1])
    return GridFit(str(batch.feature_name), cfg, res, sel, aucs)


def eval_seen_aucs(batch: RolloutBatch, split: splits.Split, cfg: det_lib.DetectorConfig, params: Any,
                   final_losses: Float[np.ndarray, " g"]) -> tuple[GridAUCs, GridAUCs]:
    """(selectable, raw) eval-seen ROC-AUCs at T_task of every grid member of ``params``: the selection
    statistic, -inf where the config diverged (a NaN final loss or AUC), so it can never be selected."""
    ev = batch.subset(split.eval_seen)
    horizon = task_horizon(batch)[split.eval_seen]
    s = training.scores_for_grid(cfg, params, ev.features, ev.mask)
    aucs = np.asarray(
        jax.vmap(metrics.auc_at_task_horizon, in_axes=(0, None, None, None))(
            s, jnp.asarray(ev.mask), jnp.asarray(ev.labels), jnp.asarray(horizon)
        )
    )
    return np.where(np.isfinite(final_losses) & np.isfinite(aucs), aucs, -np.inf), aucs


def fit_units(calls: Sequence[tuple[RolloutBatch, splits.Split, ModelKind, ProtocolConfig, SafeGrid]],
              units: search_units.SearchUnits | None, run=None, *, progress: bool = True) -> list[GridFit]:
    """:func:`fit_grid` of each ``(batch, split, kind, pcfg, grid)``, loaded from ``units`` when that unit is
    finished there; the others trained on ``run``'s backend (:mod:`~safe_jax.evaluation.search_backend`;
    default here) and each saved to ``units`` as it finishes."""
    run = search_backend.Local() if run is None else run
    out: list[GridFit | None] = [None] * len(calls)
    identities = [None] * len(calls)
    todo = []
    for i, (batch, split, kind, pcfg, grid) in enumerate(calls):
        if units is not None:
            cfg, g = unit_setup(batch, split, kind, pcfg, grid)
            identities[i] = search_units.unit_identity(batch, split, cfg, train_config_for(pcfg, kind), g)
            unit = units.load(identities[i], cfg, g)
            if unit is not None:
                out[i] = GridFit(str(batch.feature_name), cfg, unit.trained, unit.auc_seen, unit.auc_raw)
                continue
        todo.append(i)

    def finished(j: int, gf: GridFit) -> None:
        i = todo[j]
        out[i] = gf
        if units is not None:
            units.save(identities[i], search_units.Unit(gf.trained, gf.auc_seen, gf.auc_raw))

    local = isinstance(run, search_backend.Local)
    run.map(fit_grid_task, [(*calls[i], "bar" if progress and local else "") for i in todo], done=finished,
            desc=f"{len(todo)} search units")
    return out


def fit_grid_task(batch: RolloutBatch, split: splits.Split, kind: ModelKind, pcfg: ProtocolConfig, grid: SafeGrid,
                  bar: str = "") -> GridFit:
    """:func:`fit_grid` with its arrays on the host: what a search unit returns from wherever it ran (``bar``:
    non-empty to show its progress bar)."""
    gf = fit_grid(batch, split, kind, pcfg, grid, progress=bool(bar))
    return dataclasses.replace(gf, trained=dataclasses.replace(gf.trained, params=training.to_host(gf.trained.params)))
