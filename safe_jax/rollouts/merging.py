"""Merging rollout stores (e.g. collection shards) into one, resumable and refusing conflicts."""

from __future__ import annotations

from collections.abc import Sequence
import os
from pathlib import Path
import shutil

import numpy as np

from safe_jax.rollouts.layout import FEATURE_PREFIX, StoreError, episode_path
from safe_jax.rollouts.reading import read_episode, read_manifest
from safe_jax.rollouts.writing import RolloutWriter, check_store_target, written_meta
from safe_jax.shared import output_lock


def _same_episode(a: tuple[dict, dict], b: tuple[dict, dict]) -> bool:
    """Same metadata (as the writer records it) and bit-identical arrays."""
    (ma, xa), (mb, xb) = a, b
    return ma == mb and xa.keys() == xb.keys() and all(
        xa[k].dtype == xb[k].dtype and np.array_equal(xa[k], xb[k]) for k in xa
    )


def merge_stores(
    sources: Sequence[str | os.PathLike], dest: str | os.PathLike, *, features: Sequence[str] | None = None
) -> int:
    """Copy the episodes of several stores into ``dest``. A key present in two sources is an error
    (shards must be disjoint), as is a key ``dest`` already holds with *different* content; an
    episode ``dest`` already holds identically is skipped, so a merge that failed part-way (a corrupt
    source file) is resumed by running it again. ``features`` keeps only those features (every other
    per-step array is kept), e.g. to ship a small store. Returns the episodes copied by this call.
    ``dest`` must be a store or not exist yet (:func:`~safe_jax.rollouts.writing.check_store_target`),
    and only one merge writes it at a time (:mod:`safe_jax.shared.output_lock`). When the file system fails
    (a full disk) into a ``dest`` this merge created, that ``dest`` is removed again, so the tree is as before."""
    dest = Path(dest)
    check_store_target(dest)
    with output_lock.holding(dest):
        created = not dest.exists()
        try:
            return _merge(sources, dest, features)
        except (OSError, StoreError) as e:
            file_system = isinstance(e, OSError) or isinstance(e.__cause__, OSError)  # the writer's, wrapped
            if file_system and created and dest.is_dir() and not dest.is_symlink():
                shutil.rmtree(dest, ignore_errors=True)  # all of it written by this call, under its lock
            raise


def _merge(sources: Sequence[str | os.PathLike], dest: Path, features: Sequence[str] | None) -> int:
    keep = None if features is None else {FEATURE_PREFIX + f for f in features}
    seen: dict[str, Path] = {}
    plan = []
    for src in sources:
        for rec in read_manifest(src):
            k = rec["key"]
            if k in seen:
                raise StoreError(f"duplicate episode {k}: in {seen[k]} and {src}")
            if keep is not None and (missing := sorted(keep - {FEATURE_PREFIX + f for f in rec.get("features", [])})):
                raise StoreError(f"episode {k} of {src} has no {missing}; it has features {rec.get('features', [])}")
            seen[k] = Path(src)
            plan.append((Path(src), rec))
    dest_w = RolloutWriter(dest)  # after the sources' manifests passed; sweeps a killed merge's temp files
    in_dest = dest_w.done_keys()

    def copy_of(src: Path, rec: dict) -> tuple[dict, dict]:
        meta, arrays = read_episode(episode_path(src, rec["key"]), num_steps=rec.get("num_steps"))
        if keep is not None:
            if missing := sorted(keep - set(arrays)):
                raise StoreError(f"episode {rec['key']} of {src} has no {missing}; it has {sorted(arrays)}")
            arrays = {n: a for n, a in arrays.items() if not n.startswith(FEATURE_PREFIX) or n in keep}
        return meta, arrays

    # Conflicts with what dest holds are found before anything is copied.
    todo = []
    for src, rec in plan:
        if rec["key"] not in in_dest:
            todo.append((src, rec))
            continue
        meta, arrays = copy_of(src, rec)
        if not _same_episode((written_meta(meta, arrays), arrays), read_episode(episode_path(dest, rec["key"]))):
            raise StoreError(f"duplicate episode {rec['key']}: {dest} already holds a different one than {src}")
    for src, rec in todo:
        dest_w.write_episode(*copy_of(src, rec))
    return len(todo)
