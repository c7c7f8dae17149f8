"""Writing a rollout store: episodes appended atomically, each then recorded in the manifest.

A writer writes only into a store: a directory that does not exist yet, an empty one (or one holding
only the marker of :mod:`safe_jax.shared.atomic_dir`), or one that already has ``episodes/``. Anything
else (a detector checkpoint, a report, a directory of notes, a file) is refused before a byte is
written. A symlink to a store is followed: episodes land in the store it points to.
"""

from __future__ import annotations

from collections.abc import Mapping
import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from safe_jax.rollouts.layout import (
    EPISODE_DIR,
    FEATURE_PREFIX,
    MANIFEST,
    REQUIRED_META,
    SCHEMA_VERSION,
    StoreError,
    check_id,
    episode_files,
    episode_key,
    feature_names,
    half_precision_array,
    valid_key,
)
from safe_jax.shared import atomic
from safe_jax.shared.atomic_dir import MARKER
from safe_jax.shared.json_types import to_json_types


def _validate_episode(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    missing = [k for k in REQUIRED_META if k not in meta]
    if missing:
        raise StoreError(f"episode metadata is missing {missing}")
    if "env_step" not in arrays or "actions" not in arrays:
        raise StoreError("episode arrays need at least 'env_step' [T] and 'actions' [T, H, a]")
    T = np.asarray(arrays["env_step"]).shape[0]
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        if arr.ndim == 0 or arr.shape[0] != T:
            raise StoreError(f"array '{name}' has shape {arr.shape}; its leading axis must be T={T} policy calls")
        if name.startswith(FEATURE_PREFIX) and arr.ndim != 2:
            raise StoreError(f"feature '{name}' must be [T, d], got shape {arr.shape}")
    if np.asarray(arrays["actions"]).ndim != 3:
        raise StoreError(f"'actions' must be [T, H, a], got {np.asarray(arrays['actions']).shape}")


class RolloutWriter:
    """Appends finished episodes to a store. Safe to resume: ``done_keys()`` lists what is on disk.

    Several writer *processes* must use separate stores (shard, then ``merge_stores``); the
    manifest append is a single ``write`` of one line, so a killed process leaves at worst a
    torn final line, which the reader ignores (the episode file is then re-listed on resume).

    ``half_precision`` stores the features, action chunks and K samples as float16 (see
    :data:`~safe_jax.rollouts.layout.HALF_PRECISION_ARRAYS`): about half an episode's bytes, read
    back as float32 with a relative rounding error of at most 2**-11.
    """

    def __init__(self, root: str | os.PathLike, *, create: bool = True, half_precision: bool = False):
        self.root = Path(root)
        self.half_precision = half_precision
        if create:
            check_store_target(self.root)
            try:
                (self.root / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise StoreError(f"cannot create the rollout store {self.root}: {e.strerror}") from e
        elif not (self.root / EPISODE_DIR).is_dir():
            raise StoreError(f"{self.root} is not a rollout store (no '{EPISODE_DIR}/' directory)")
        self._sweep_temp_files()

    def _sweep_temp_files(self) -> None:
        """Remove what writers killed mid-write left (``.KEY.npz.*.tmp``, see safe_jax.shared.atomic):
        never a complete episode, and one writer per store means none is in flight now."""
        for p in (self.root / EPISODE_DIR).glob(".*.npz.*.tmp"):
            if p.is_file() and not p.is_symlink():
                p.unlink()

    def done_keys(self) -> set[str]:
        """Keys of episodes whose file is complete on disk (the file is the source of truth)."""
        return set(episode_files(self.root))

    def write_episode(self, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> str:
        """Write one episode atomically, then record it in the manifest. Returns its key."""
        _validate_episode(meta, arrays)
        meta = written_meta(meta, arrays)
        for field in ("task_id", "episode_index"):
            check_id(meta[field], field, "episode metadata")
        key = meta.setdefault("key", episode_key(meta["task_id"], meta["episode_index"]))
        if not valid_key(key):
            raise StoreError(f"episode key {key!r} may contain only letters, digits, '_', '-', '.' (no '..')")
        meta_json = json.dumps(meta, sort_keys=True)
        payload = {k: self._stored(k, np.asarray(v)) for k, v in arrays.items()}
        payload["__meta__"] = np.array(meta_json)
        path = self.root / EPISODE_DIR / f"{key}.npz"
        try:
            atomic.write_npz(path, payload, compressed=True)
            with open(self.root / MANIFEST, "a", encoding="utf-8") as f:
                f.write(meta_json + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:  # e.g. ENOSPC: say so plainly; the temp file is already removed
            raise StoreError(f"could not write episode {key} to {self.root}: {e}") from e
        return key


    def _stored(self, name: str, arr: np.ndarray) -> np.ndarray:
        if self.half_precision and arr.dtype.kind == "f" and arr.dtype.itemsize > 2 and half_precision_array(name):
            finite = arr[np.isfinite(arr)]
            if finite.size and np.abs(finite).max() > np.finfo(np.float16).max:
                raise StoreError(f"array {name!r} holds values beyond float16's range (|x| > 65504); "
                                 "store it without half precision")
            return arr.astype(np.float16)
        return arr


def check_store_target(root: Path) -> None:
    """Refuse ``root`` as a store to write into unless it is one, or nothing is there yet (see the module)."""
    if root.is_symlink() and not root.exists():
        raise StoreError(f"{root} is a dangling symlink; not writing a rollout store through it")
    if not root.exists():
        return
    if not root.is_dir():
        raise StoreError(f"{root} exists and is not a directory; not writing a rollout store there")
    if (root / EPISODE_DIR).is_dir():
        return
    others = sorted(p.name for p in root.iterdir() if p.name != MARKER)
    if others:
        shown = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
        raise StoreError(f"{root} is not a rollout store (no '{EPISODE_DIR}/') and is not empty ({shown}); "
                         "not writing episodes into it: choose an empty or new directory")


def written_meta(meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> dict:
    """The metadata :meth:`RolloutWriter.write_episode` records for these arrays (less a default
    ``key``): plain JSON types, with the schema version, the outcome as a bool, the length and
    the feature names the arrays give."""
    m = json.loads(json.dumps(to_json_types(dict(meta), nan_as_null=False)))
    m.update(schema_version=SCHEMA_VERSION, success=bool(m["success"]),
             num_steps=int(np.asarray(arrays["env_step"]).shape[0]), features=feature_names(arrays))
    return m
