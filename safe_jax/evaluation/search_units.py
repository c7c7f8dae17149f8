"""The protocol's search, kept on disk one unit at a time, so a long search survives an interruption.

A unit is one (split seed, feature, model) grid fit: every lr × λ × init config trained on the
split's train rows and scored on its eval-seen rows. Each finished unit is one ``.npz`` file under the
search directory (written atomically: a killed run leaves finished units whole and nothing half),
named by a digest of everything that determines it: the rollouts' arrays, the feature, the split's
rows, the detector and training configs, the grid, and the versions of the numerical libraries. A
rerun loads a unit whose digest matches instead of training it; anything that would change the
unit's numbers gives another digest, so a stale unit is never reused. Seeds are separate units,
so a search can also be split across runs or machines (``--seeds 0`` on one, ``--seeds 1`` on
another) and their unit files copied into one directory.

Successive halving (:mod:`safe_jax.evaluation.halving`) keeps one :class:`RungUnit` per (split seed, feature,
model, rung): the state its configs reached (params, Adam states, shuffling keys), so a rerun resumes at the
last finished rung, training the survivors on from there.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import io
import json
from pathlib import Path
import zipfile

import jax
import numpy as np

from safe_jax.evaluation import splits
from safe_jax.method import detectors as det_lib
from safe_jax.method import training
from safe_jax.rollouts.batch import RolloutBatch
from safe_jax.rollouts.layout import StoreError
from safe_jax.rollouts.safe_files import open_regular
from safe_jax.shared import atomic
from safe_jax.shared.array_types import GridLosses

# Bumped whenever the trainer's numbers or this file layout change, so older units are not reused.
UNIT_FORMAT = 1
LIBRARIES = ("jax", "jaxlib", "flax", "optax", "numpy")
MAX_UNIT_BYTES = 8 << 30  # a 2048-wide LSTM grid of 27 configs is ~0.3 GB; a cap, not a size


@dataclasses.dataclass(frozen=True)
class Unit:
    """One finished grid fit: the trained grid and its eval-seen ROC-AUCs (raw, and -inf where diverged)."""

    trained: training.TrainResult
    auc_seen: np.ndarray
    auc_raw: np.ndarray


def _digest_arrays(batch: RolloutBatch) -> str:
    h = hashlib.sha256()
    for a in (batch.features, batch.mask, batch.lengths, batch.labels, batch.task_ids):
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.data)  # the buffer itself: no copy of a large feature array
    return h.hexdigest()


def _versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in LIBRARIES}


def unit_identity(batch: RolloutBatch, split: splits.Split, config: det_lib.DetectorConfig,
                  train_cfg: training.TrainConfig, grid: training.Grid) -> dict:
    """Everything that determines a unit's numbers, as JSON types."""
    return {
        "format": UNIT_FORMAT, "versions": _versions(), "rollouts": _digest_arrays(batch),
        "feature": str(batch.feature_name), "split": {"seed": split.seed, "rule": split.rule,
                                                      "train": split.train.tolist(),
                                                      "eval_seen": split.eval_seen.tolist()},
        "detector": dataclasses.asdict(config), "train": dataclasses.asdict(train_cfg),
        "grid": {"lr": list(grid.lr), "l2": list(grid.l2), "seed": list(grid.seed)},
    }


def _canonical(identity: dict) -> str:
    return json.dumps(identity, sort_keys=True, separators=(",", ":"))


@dataclasses.dataclass(frozen=True)
class SearchUnits:
    """The directory of a search's finished units."""

    root: Path

    def path(self, identity: dict) -> Path:
        digest = hashlib.sha256(_canonical(identity).encode()).hexdigest()[:24]
        d = identity["detector"]
        rung = f"-rung{identity['halving']['rung']}" if "halving" in identity else ""
        return self.root / f"{d['kind']}-seed{identity['split']['seed']}{rung}-{digest}.npz"

    def load(self, identity: dict, config: det_lib.DetectorConfig, grid: training.Grid) -> Unit | None:
        """The finished unit of ``identity``, or None when there is none (or it cannot be read: it is then
        trained again and its file replaced)."""
        path = self.path(identity)
        if not path.exists():
            return None
        try:
            return _read(path, identity, config, grid)
        except (StoreError, OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            print(f"search unit {path} is unreadable ({e}); training it again")
            return None

    def save(self, identity: dict, unit: Unit) -> Path:
        leaves = jax.tree_util.tree_leaves(unit.trained.params)
        arrays = {f"param_{i}": np.asarray(a) for i, a in enumerate(leaves)}
        arrays.update(losses=np.asarray(unit.trained.losses), auc_seen=unit.auc_seen, auc_raw=unit.auc_raw,
                      identity=np.frombuffer(_canonical(identity).encode(), np.uint8))
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return atomic.write_bytes(self.path(identity), lambda f: f.write(buf.getbuffer()))


def _read(path: Path, identity: dict, config: det_lib.DetectorConfig, grid: training.Grid) -> Unit:
    with open_regular(path, max_bytes=MAX_UNIT_BYTES, what="search unit") as f, np.load(f, allow_pickle=False) as z:
        if bytes(z["identity"]).decode() != _canonical(identity):
            raise ValueError("it was written for other inputs")
        abstract = jax.eval_shape(lambda: det_lib.init_params(config, jax.random.key(0)))
        shapes, treedef = jax.tree_util.tree_flatten(abstract)
        leaves = [z[f"param_{i}"] for i in range(len(shapes))]
        g = len(grid)
        for leaf, want in zip(leaves, shapes, strict=True):
            if leaf.shape != (g, *want.shape) or leaf.dtype != want.dtype:
                raise ValueError(f"a parameter is {leaf.dtype}{leaf.shape}, expected {want.dtype}{(g, *want.shape)}")
        losses: GridLosses = z["losses"]
        params = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in leaves])
        return Unit(training.TrainResult(params=params, losses=losses, grid=grid, config=config),
                    auc_seen=z["auc_seen"], auc_raw=z["auc_raw"])


@dataclasses.dataclass(frozen=True)
class RungUnit:
    """One finished rung of a halving search for one (split, feature): the state its configs reached, the
    losses of the rung's epochs and their eval-seen ROC-AUCs (raw, and -inf where diverged)."""

    state: training.GridState
    losses: GridLosses
    auc_seen: np.ndarray
    auc_raw: np.ndarray


def _state_leaves(state: training.GridState) -> list:
    return [*jax.tree_util.tree_leaves((state.params, state.opt_state)), jax.random.key_data(state.keys)]


def save_rung(units: SearchUnits, identity: dict, unit: RungUnit) -> Path:
    arrays = {f"leaf_{i}": np.asarray(a) for i, a in enumerate(_state_leaves(unit.state))}
    arrays.update(losses=np.asarray(unit.losses), auc_seen=unit.auc_seen, auc_raw=unit.auc_raw,
                  epochs=np.asarray(unit.state.epochs), identity=np.frombuffer(_canonical(identity).encode(), np.uint8))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return atomic.write_bytes(units.path(identity), lambda f: f.write(buf.getbuffer()))


def load_rung(units: SearchUnits, identity: dict, like: training.GridState) -> RungUnit | None:
    """The finished rung of ``identity`` (its state shaped like ``like``: the same configs at any epoch), or None
    when there is none or it cannot be read (it is then trained again and its file replaced)."""
    path = units.path(identity)
    if not path.exists():
        return None
    try:
        with open_regular(path, max_bytes=MAX_UNIT_BYTES, what="search unit") as f, \
                np.load(f, allow_pickle=False) as z:
            if bytes(z["identity"]).decode() != _canonical(identity):
                raise ValueError("it was written for other inputs")
            want = _state_leaves(like)
            leaves = [z[f"leaf_{i}"] for i in range(len(want))]
            for leaf, w in zip(leaves, want, strict=True):
                if leaf.shape != w.shape or leaf.dtype != w.dtype:
                    raise ValueError(f"a state leaf is {leaf.dtype}{leaf.shape}, expected {w.dtype}{w.shape}")
            treedef = jax.tree_util.tree_structure((like.params, like.opt_state))
            params, opt_state = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(a) for a in leaves[:-1]])
            keys = jax.random.wrap_key_data(jax.numpy.asarray(leaves[-1]), impl=jax.random.key_impl(like.keys))
            state = training.GridState(params, opt_state, keys, int(z["epochs"]))
            return RungUnit(state, z["losses"], z["auc_seen"], z["auc_raw"])
    except (StoreError, OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        print(f"search unit {path} is unreadable ({e}); training it again")
        return None
