"""The rollout store: load a store as a :class:`RolloutBatch`, and the store's public API in one place.

Collectors, detectors, reports and tests import the store's names from here; each lives in the
module of its job: the on-disk layout and key rules (:mod:`~safe_jax.rollouts.layout`), writing
(:mod:`~safe_jax.rollouts.writing`), validated reading (:mod:`~safe_jax.rollouts.reading`), the
padded batch type (:mod:`~safe_jax.rollouts.batch`) and merging (:mod:`~safe_jax.rollouts.merging`).
This module itself turns a store into one padded batch of one feature.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from safe_jax.rollouts.batch import RolloutBatch
from safe_jax.rollouts.features import FeatureSpec
from safe_jax.rollouts.layout import (
    EPISODE_DIR,
    FEATURE_PREFIX,
    MANIFEST,
    STATE_KEY,
    StoreError,
    episode_key,
    episode_path,
)
from safe_jax.rollouts.merging import merge_stores
from safe_jax.rollouts.reading import IDENTITY_FIELDS, read_episode, read_manifest
from safe_jax.rollouts.writing import RolloutWriter

__all__ = [
    "EPISODE_DIR",
    "FEATURE_PREFIX",
    "MANIFEST",
    "STATE_KEY",
    "RolloutBatch",
    "RolloutWriter",
    "StoreError",
    "available_features",
    "episode_key",
    "episode_path",
    "load_rollouts",
    "merge_stores",
    "pad_stack",
    "read_episode",
    "read_manifest",
]


def pad_stack(seqs: Sequence[np.ndarray], length: int | None = None, dtype=None) -> np.ndarray:
    """Stack [T_i, ...] arrays into [N, T_max, ...], zero-padded at the end."""
    if not seqs:
        raise StoreError("nothing to stack: the rollout set is empty")
    T = length or max(s.shape[0] for s in seqs)
    tail = seqs[0].shape[1:]
    for s in seqs:
        if s.shape[1:] != tail:
            raise StoreError(f"inconsistent trailing shapes {s.shape[1:]} vs {tail}")
    out = np.zeros((len(seqs), T, *tail), dtype=dtype or seqs[0].dtype)
    for i, s in enumerate(seqs):
        out[i, : s.shape[0]] = s
    return out


def available_features(root: str | os.PathLike, *, include_errors: bool = False) -> list[str]:
    """Feature names present in *every* episode of the store (by default every episode that did
    not end in an environment error: those may have no policy steps at all)."""
    return _common_features([r for r in read_manifest(root) if include_errors or not r.get("error")], root)


def _common_features(recs: Sequence[dict], root) -> list[str]:
    """The features every record has, and the ``first_last`` aggregations their halves make
    (``derived_features``): a store need not hold a concatenation it holds both parts of."""
    if not recs:
        raise StoreError(f"store {root} holds no (error-free) episodes")
    common = set(recs[0].get("features", []))
    for r in recs[1:]:
        common &= set(r.get("features", []))
    return sorted(common | derived_features(common))


def _halves(name: str) -> tuple[str, str] | None:
    try:
        parts = FeatureSpec.parse(name).halves()
    except ValueError:  # a foreign writer's name that is no aggregation spec: stored, never derived
        return None
    return None if parts is None else (parts[0].name, parts[1].name)


def _pairs_with(name: str) -> set[str]:
    """The ``first_last`` features ``name`` may be a half of: one of its first/last axes made first_last."""
    try:
        spec = FeatureSpec.parse(name)
    except ValueError:
        return set()
    return {dataclasses.replace(spec, axes=(*spec.axes[:i], (axis, "first_last"), *spec.axes[i + 1:])).name
            for i, (axis, op) in enumerate(spec.axes) if op in ("first", "last")}


def derived_features(stored: Iterable[str]) -> set[str]:
    """The ``first_last`` features not in ``stored`` whose two halves are, stored or derived in turn
    (``hori=first_last,diff=first_last`` from the two ``hori=first_last`` ones): ``source:hori=first_last,
    diff=last`` is ``source:hori=first,diff=last`` then ``source:hori=last,diff=last``, column for column,
    as the hook's aggregation concatenates them."""
    have, derived, frontier = set(stored), set(), set(stored)
    while frontier:
        new = set()
        for cand in set().union(*map(_pairs_with, frontier)) - have - derived:
            halves = _halves(cand)
            if halves and all(h in have or h in derived or h in new for h in halves):
                new.add(cand)
        derived |= new
        frontier = new
    return derived


def feature_array(arrays: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    """Feature ``name`` of one episode's arrays [T, d]: as stored, or concatenated from its halves."""
    if FEATURE_PREFIX + name in arrays:
        return arrays[FEATURE_PREFIX + name]
    halves = _halves(name)
    if halves is None:
        raise StoreError(f"the episode has no feature {name!r}")
    return np.concatenate([feature_array(arrays, h) for h in halves], axis=1)


def _read_listed(root: Path, rec: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Arrays of a manifest record's episode, checked against the record: the features it lists, and
    the task, index and outcome the file itself records."""
    path = episode_path(root, rec["key"])
    on_file, arrays = read_episode(path, num_steps=rec.get("num_steps"))
    if diff := {f: (rec[f], on_file[f]) for f in IDENTITY_FIELDS if rec[f] != on_file[f]}:
        raise StoreError(f"episode file {path} contradicts its manifest line (manifest vs file: {diff})")
    for f in rec.get("features", []):
        if FEATURE_PREFIX + f not in arrays:
            raise StoreError(f"episode file {path} has no feature {f!r}, though the manifest lists it")
    return arrays


def load_rollouts(
    root: str | os.PathLike,
    feature: str | None = None,
    *,
    extras: Iterable[str] = (),
    include_errors: bool = False,
) -> RolloutBatch:
    """Load a store into a padded :class:`RolloutBatch` of one named feature.

    ``feature=None`` picks the store's only feature (an error if it has several).
    ``extras`` names further per-step arrays (e.g. ``token/logprob``, ``samples/actions``,
    ``actions``) to pad and attach. Episodes that ended in an environment error
    (``meta['error']``) are not labelled outcomes and are skipped unless ``include_errors``.
    """
    recs = [r for r in read_manifest(root) if include_errors or not r.get("error")]
    names = _common_features(recs, root)  # raises if no episode is left
    if feature is None:
        if len(names) != 1:
            raise StoreError(f"store {root} has features {names}; choose one with feature=")
        feature = names[0]
    elif feature not in names:
        raise StoreError(f"feature {feature!r} is not in every episode of {root}; available: {names}")
    feats, steps, extra_seqs = [], [], {k: [] for k in extras}
    root = Path(root)
    for r in recs:
        arrays = _read_listed(root, r)
        x = np.asarray(feature_array(arrays, feature), dtype=np.float32)
        if not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0]
            raise StoreError(f"episode {r['key']}: feature {feature!r} has NaN/inf (first at step {bad[0]})")
        if feats and x.shape[1] != feats[0].shape[1]:
            raise StoreError(
                f"episode {r['key']}: feature {feature!r} has dim {x.shape[1]}, others have {feats[0].shape[1]}"
            )
        if x.shape[0] == 0:
            raise StoreError(f"episode {r['key']} has no policy steps")
        feats.append(x)
        steps.append(np.asarray(arrays["env_step"], dtype=np.int32))
        for k in extras:
            if k not in arrays:
                raise StoreError(f"episode {r['key']} has no array {k!r}; it has {sorted(arrays)}")
            extra_seqs[k].append(np.asarray(arrays[k]))
    lengths = np.array([f.shape[0] for f in feats], dtype=np.int32)
    T = int(lengths.max())
    mask = np.arange(T)[None, :] < lengths[:, None]
    return RolloutBatch(
        features=pad_stack(feats, T, np.float32),
        mask=mask,
        lengths=lengths,
        labels=np.array([0 if r["success"] else 1 for r in recs], dtype=np.int32),
        task_ids=np.array([r["task_id"] for r in recs], dtype=np.int32),
        feature_name=feature,
        keys=tuple(r["key"] for r in recs),
        env_steps=pad_stack(steps, T, np.int32),
        meta=tuple(recs),
        extras={k: pad_stack(v, T) for k, v in extra_seqs.items()},
    )
