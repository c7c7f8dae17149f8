"""Successive halving over the protocol's search: every configuration starts on a small epoch budget, each rung
keeps the best 1/η, and the survivors train on from their own params and Adam states up to the full epochs.

A *configuration* is one (feature, lr, λ) of the search space, with all its init seeds. At each rung every
surviving configuration is trained, on every split, up to the rung's epochs; its rank statistic is its eval-seen
ROC-AUC at T_task (the protocol's selection statistic) averaged over the splits and its init seeds, -inf if any
of them diverged. The best ``keep`` of the next rung go on; ties go to the earlier configuration. The last
rung trains its survivors to the full ``epochs`` and the protocol's own rule selects among them, exactly as
among an exhaustive grid (:func:`safe_jax.evaluation.evaluate.run_model`).

With η = 3 and n configurations, the rungs are ``K + 1 = ⌊log_η n⌋ + 1`` budgets ``E·η^(k−K)`` (at least one
epoch), keeping ``⌈n / η^k⌉``: for the π0-LIBERO preset's 135 configurations and E = 1000, 12 / 37 / 111 / 333
/ 1000 epochs for 135 / 45 / 15 / 5 / 2 configurations, about 5 % of the exhaustive configuration-epochs.

Each (split, feature, rung) is a unit: trained where ``run`` says (:mod:`~safe_jax.evaluation.search_backend`),
kept as a :class:`~safe_jax.evaluation.search_units.RungUnit` in the search directory,
named by everything that determines it (the unit's inputs, the schedule, and which rows trained at each rung so
far), so an interrupted search resumes at its last finished rung and gives the same result.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
import math

import numpy as np

from safe_jax.evaluation import search_backend, search_units, splits
from safe_jax.evaluation.grid_fit import MODEL_NAMES, GridFit, eval_seen_aucs, train_set, unit_setup
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid, train_config_for
from safe_jax.method import training
from safe_jax.method.detectors import ModelKind
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.shared import checks


@dataclasses.dataclass(frozen=True)
class Rung:
    epochs: int
    """epochs every configuration of this rung has trained at its end (cumulative)"""
    configs: int
    """how many configurations train in this rung"""


def schedule(n_configs: int, epochs: int, eta: int) -> tuple[Rung, ...]:
    """The rungs of successive halving of ``n_configs`` configurations up to ``epochs`` (module docstring); rungs
    whose rounded budget does not grow are merged into the next."""
    checks.at_least(n_configs, 1, name="configurations")
    checks.at_least(epochs, 1, name="epochs")
    checks.at_least(eta, 2, name="--halving-eta")
    top = int(math.floor(math.log(n_configs) / math.log(eta) + 1e-9))
    rungs: list[Rung] = []
    for k in range(top + 1):
        budget = epochs if k == top else max(1, round(epochs * eta ** (k - top)))
        keep = max(1, math.ceil(n_configs / eta ** k))
        if rungs and budget <= rungs[-1].epochs:
            rungs[-1] = Rung(rungs[-1].epochs, keep)  # no epochs to add: the cut happens, the budget stays
        else:
            rungs.append(Rung(budget, keep))
    return tuple(rungs)


@dataclasses.dataclass
class _Track:
    """One (split, feature) of the search: its grid, the state of the rows still training, their record."""

    grid: training.Grid
    fit_inputs: tuple
    state: training.GridState | None
    rows: list[int]
    losses: np.ndarray  # [g, E], NaN where a row did not train
    auc: np.ndarray  # [g] at the last rung each row reached
    history: list[list[int]]


def _rank(tracks: Mapping[tuple[int, int], _Track], alive: Sequence[tuple[int, int]], n_seeds: int,
          n_splits: int) -> np.ndarray:
    """Per alive configuration (feature, config), its mean selectable AUC over splits and init seeds."""
    out = np.empty(len(alive))
    for i, (f, c) in enumerate(alive):
        vals = np.concatenate([tracks[(si, f)].auc[c * n_seeds:(c + 1) * n_seeds] for si in range(n_splits)])
        out[i] = vals.mean() if np.isfinite(vals).all() else -np.inf
    return out


def search(batches: Mapping[str, RolloutBatch], features: Sequence[str], split_list: Sequence[splits.Split],
           kind: ModelKind, pcfg: ProtocolConfig, grid: SafeGrid, units: search_units.SearchUnits | None,
           run=None, *, progress: bool = True) -> tuple[list[list[GridFit]], dict]:
    """The halving search of one model: per split and feature a :class:`GridFit` over the whole grid in which only
    the last rung's rows are selectable (the others' AUC is -inf and their losses NaN past the epochs they
    trained), and a record of the rungs for the report."""
    run = search_backend.Local() if run is None else run
    local = isinstance(run, search_backend.Local)
    train_cfg = train_config_for(pcfg, kind)
    n_seeds = len(grid.init_seeds)
    per_feature = len(grid.lrs) * len(grid.l2s)
    alive = [(f, c) for f in range(len(features)) for c in range(per_feature)]
    rungs = schedule(len(alive), train_cfg.epochs, pcfg.halving_eta)
    tracks: dict[tuple[int, int], _Track] = {}
    for si, sp in enumerate(split_list):
        for f, name in enumerate(features):
            batch = batches[name]
            tr, labels = train_set(batch, sp)
            cfg, g = unit_setup(batch, sp, kind, pcfg, grid)
            identity = (search_units.unit_identity(batch, sp, cfg, train_cfg, g) if units is not None else None)
            tracks[(si, f)] = _Track(g, (batch, sp, cfg, tr, labels, identity), None, [],
                                     np.full((len(g), train_cfg.epochs), np.nan, np.float32),
                                     np.full(len(g), -np.inf), [])
    record = []
    for k, rung in enumerate(rungs):
        if k > 0:
            order = np.argsort(-_rank(tracks, alive, n_seeds, len(split_list)), kind="stable")
            alive = sorted(alive[i] for i in order[:rung.configs])
        todo = []  # (track, call, unit identity, rows) of this rung's units not finished yet
        for (si, f), t in tracks.items():
            rows = [c * n_seeds + s for ff, c in alive if ff == f for s in range(n_seeds)]
            if rows and (prepared := _prepare_rung(t, rows, k, rung, rungs, train_cfg, units)) is not None:
                call, key, rows = prepared
                desc = f"{MODEL_NAMES[kind]} seed {split_list[si].seed} rung {k} ({len(rows)} configs)"
                todo.append((t, (*call, desc if progress and local else ""), key, rows))

        def finished(j: int, result, todo=todo) -> None:
            t, call, key, rows = todo[j]
            state, losses, sel, raw = result
            if units is not None:
                search_units.save_rung(units, key, search_units.RungUnit(state, losses, sel, raw))
            _keep(t, rows, call[4].epochs, state, losses, sel)

        run.map(advance_task, [c for _, c, _, _ in todo], done=finished, desc=f"{MODEL_NAMES[kind]} rung {k}")
        ranked = _rank(tracks, alive, n_seeds, len(split_list))
        record.append({"epochs": rung.epochs, "configs": len(alive),
                       "kept": [{"feature": features[f], **tracks[(0, f)].grid.config(c * n_seeds),
                                 "mean_auc_seen": float(a)} for (f, c), a in zip(alive, ranked, strict=True)]})
    last = set(alive)
    fits = []
    for si in range(len(split_list)):
        row = []
        for f, name in enumerate(features):
            t = tracks[(si, f)]
            batch, _, cfg, *_ = t.fit_inputs
            final = np.array([(f, r // n_seeds) in last for r in range(len(t.grid))])
            sel = np.where(final, t.auc, -np.inf)
            raw = np.where(final, t.auc, np.nan)
            params = _full_params(t)
            row.append(GridFit(name, cfg, training.TrainResult(params, t.losses, t.grid, cfg), sel, raw))
        fits.append(row)
    info = {"eta": pcfg.halving_eta, "rungs": record,
            "config_epochs": sum(r["configs"] * (r["epochs"] - (record[i - 1]["epochs"] if i else 0))
                                 for i, r in enumerate(record)),
            "exhaustive_config_epochs": len(features) * per_feature * train_cfg.epochs}
    return fits, info


def _prepare_rung(t: _Track, rows: list[int], k: int, rung: Rung, rungs: Sequence[Rung], train_cfg, units
                  ) -> tuple | None:
    """Set up one (split, feature) of rung ``k``: loaded from ``units`` if finished there (then None), else the
    call of :func:`advance_task` that trains it and the unit identity to save it under."""
    batch, sp, cfg, tr, labels, identity = t.fit_inputs
    sub = training.Grid(*(tuple(getattr(t.grid, a)[r] for r in rows) for a in ("lr", "l2", "seed")))
    if t.state is None:
        start = training.init_grid_state(cfg, sub, tr.num, train_cfg)
    else:
        start = t.state.take([t.rows.index(r) for r in rows])
    t.history.append(rows)
    key = None
    if units is not None:
        key = {**identity, "halving": {"rung": k, "schedule": [dataclasses.asdict(r) for r in rungs],
                                       "rows": t.history}}
        done = search_units.load_rung(units, key, dataclasses.replace(start, epochs=rung.epochs))
        if done is not None:
            _keep(t, rows, start.epochs, done.state, done.losses, done.auc_seen)
            return None
    return (batch, sp, cfg, sub, start.to_host(), tr, labels, rung.epochs - start.epochs, train_cfg), key, rows


def advance_task(batch: RolloutBatch, split: splits.Split, cfg, grid: training.Grid, start: training.GridState,
                 tr: RolloutBatch, labels, epochs: int, train_cfg: training.TrainConfig, bar: str = ""):
    """One (split, feature) of a rung, wherever it runs: ``epochs`` more epochs from ``start`` and the eval-seen
    AUCs; (state, losses, selectable AUCs, raw AUCs), the state on the host. ``bar``: the progress bar's
    title ('' for none)."""
    state, losses = training.advance_grid(cfg, grid, start.to_device(), tr.features, tr.mask, labels, epochs,
                                          train_cfg, progress=bool(bar), desc=bar or None)
    sel, raw = eval_seen_aucs(batch, split, cfg, state.params, losses[:, -1])
    return state.to_host(), losses, sel, raw


def _keep(t: _Track, rows: list[int], from_epoch: int, state, losses, auc) -> None:
    t.state, t.rows = state, rows
    t.losses[rows, from_epoch:state.epochs] = losses
    t.auc[rows] = auc


def _full_params(t: _Track):
    """The grid's params with every row that reached the last rung in its place (the others: never selected)."""
    import jax

    idx = np.asarray(t.rows, np.int32)
    g = len(t.grid)

    def place(a):
        full = np.zeros((g, *a.shape[1:]), a.dtype)
        full[idx] = np.asarray(a)
        return jax.numpy.asarray(full)

    return jax.tree_util.tree_map(place, t.state.params)
