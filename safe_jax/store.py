"""The rollout store: the on-disk contract between collectors (runner, hooks) and detectors.

Layout of a store directory::

    STORE/
      manifest.jsonl           # one JSON line per finished episode, append-only
      episodes/<key>.npz       # one compressed file per episode, written atomically

An episode file holds per-policy-call arrays (leading axis ``T`` = number of policy calls):

    env_step            [T]        int    env step at which the policy was queried
    actions             [T, H, a]  float  the action chunk returned
    feature/<name>      [T, d]     float  an aggregated last-layer feature (several allowed)
    token/logprob       [T, m]     float  optional: log p of each generated token
    token/entropy       [T, m]     float  optional: entropy of each token's distribution
    token/mask          [T, m]     bool   optional: valid tokens (False after EOS / padding)
    samples/actions     [T, K, H, a]      optional: K sampled action chunks per call
    monitor/<name>      [T]        optional: online monitor outputs (score, threshold, flag)

plus ``__meta__`` (a 0-d unicode array holding the episode's JSON metadata, so a file is
self-describing). Only numpy and json are needed to write a store; see README "Rollout format".
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from safe_jax.errors import SafeJaxError

SCHEMA_VERSION = 1
MANIFEST = "manifest.jsonl"
EPISODE_DIR = "episodes"
FEATURE_PREFIX = "feature/"

REQUIRED_META = ("task_id", "task_name", "instruction", "episode_index", "init_state_index", "success", "seed")
_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


class StoreError(SafeJaxError, ValueError):
    """A rollout store or episode is malformed; the message names the problem."""


def episode_key(task_id: int, episode_index: int) -> str:
    """The canonical key of an episode: one (task, episode) pair is one file."""
    return f"task{int(task_id):03d}_ep{int(episode_index):04d}"


# ----------------------------------------------------------------------------- writing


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


def _atomic_write_bytes(path: Path, write_fn) -> None:
    """Write via a temp file in the same directory, fsync, then rename: a crash leaves either
    the old state or the complete new file, never a partial one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; a store is data other users read
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class RolloutWriter:
    """Appends finished episodes to a store. Safe to resume: ``done_keys()`` lists what is on disk.

    Several writer *processes* must use separate stores (shard, then ``merge_stores``); the
    manifest append is a single ``write`` of one line, so a killed process leaves at worst a
    torn final line, which the reader ignores (the episode file is then re-listed on resume).
    """

    def __init__(self, root: str | os.PathLike, *, create: bool = True):
        self.root = Path(root)
        if create:
            (self.root / EPISODE_DIR).mkdir(parents=True, exist_ok=True)
        elif not (self.root / EPISODE_DIR).is_dir():
            raise StoreError(f"{self.root} is not a rollout store (no '{EPISODE_DIR}/' directory)")

    def done_keys(self) -> set[str]:
        """Keys of episodes whose file is complete on disk (the file is the source of truth)."""
        return {p.stem for p in (self.root / EPISODE_DIR).glob("*.npz")}

    def write_episode(self, meta: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> str:
        """Write one episode atomically, then record it in the manifest. Returns its key."""
        _validate_episode(meta, arrays)
        meta = dict(meta)
        meta["schema_version"] = SCHEMA_VERSION
        meta["success"] = bool(meta["success"])
        meta["num_steps"] = int(np.asarray(arrays["env_step"]).shape[0])
        key = meta.setdefault("key", episode_key(meta["task_id"], meta["episode_index"]))
        if not _KEY_RE.match(key):
            raise StoreError(f"episode key {key!r} may contain only letters, digits, '_', '-', '.'")
        meta["features"] = sorted(k[len(FEATURE_PREFIX):] for k in arrays if k.startswith(FEATURE_PREFIX))
        meta_json = json.dumps(meta, sort_keys=True, default=json_default)
        payload = {k: np.asarray(v) for k, v in arrays.items()}
        payload["__meta__"] = np.array(meta_json)
        path = self.root / EPISODE_DIR / f"{key}.npz"
        try:
            _atomic_write_bytes(path, lambda f: np.savez_compressed(f, **payload))
            with open(self.root / MANIFEST, "a", encoding="utf-8") as f:
                f.write(meta_json + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:  # e.g. ENOSPC: say so plainly; the temp file is already removed
            raise StoreError(f"could not write episode {key} to {self.root}: {e}") from e
        return key


def json_default(o):
    """``json.dumps(default=...)`` for numpy scalars/arrays and dataclasses (shared by the
    store, checkpoints and reports)."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


# ----------------------------------------------------------------------------- reading


def read_manifest(root: str | os.PathLike) -> list[dict]:
    """Metadata of every complete episode, one per key (a later line for a key wins).

    Episodes whose file exists but whose manifest line was lost (a crash between rename and
    append) are recovered from the file's own ``__meta__``."""
    root = Path(root)
    if not (root / EPISODE_DIR).is_dir():
        raise StoreError(f"{root} is not a rollout store (no '{EPISODE_DIR}/' directory)")
    by_key: dict[str, dict] = {}
    manifest = root / MANIFEST
    if manifest.exists():
        for lineno, line in enumerate(manifest.read_text(encoding="utf-8").splitlines(), 1):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line from a killed writer; the file scan below recovers it
            by_key[rec["key"]] = rec
    files = {p.stem: p for p in (root / EPISODE_DIR).glob("*.npz")}
    for key in list(by_key):
        if key not in files:
            del by_key[key]  # listed but file gone: not complete
    for key, path in files.items():
        if key not in by_key:
            by_key[key] = read_episode(path)[0]
    for rec in by_key.values():
        v = rec.get("schema_version")
        if v != SCHEMA_VERSION:
            raise StoreError(f"episode {rec.get('key')} has schema_version {v}; this safe-jax reads {SCHEMA_VERSION}")
    return sorted(by_key.values(), key=lambda r: (r["task_id"], r["episode_index"], r["key"]))


def read_episode(path: str | os.PathLike) -> tuple[dict, dict[str, np.ndarray]]:
    """(metadata, arrays) of one episode file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError ...
        raise StoreError(f"episode file {path} is unreadable ({type(e).__name__}: {e})") from e
    if "__meta__" not in arrays:
        raise StoreError(f"episode file {path} has no '__meta__' record")
    meta = json.loads(str(arrays.pop("__meta__")))
    # Fill what a foreign writer (numpy + json only) may have left out; the arrays are the truth.
    meta.setdefault("key", Path(path).stem)
    meta.setdefault("features", sorted(k[len(FEATURE_PREFIX):] for k in arrays if k.startswith(FEATURE_PREFIX)))
    if "env_step" in arrays:
        meta.setdefault("num_steps", int(arrays["env_step"].shape[0]))
    return meta, arrays


@dataclasses.dataclass(frozen=True)
class RolloutBatch:
    """Variable-length rollouts padded to a common length (static shapes for jit).

    ``labels`` follow the detector convention: 1 = failure, 0 = success."""

    features: np.ndarray  # [N, T_max, D] float32, zero past each length
    mask: np.ndarray  # [N, T_max] bool
    lengths: np.ndarray  # [N] int32
    labels: np.ndarray  # [N] int32
    task_ids: np.ndarray  # [N] int32
    feature_name: str
    keys: tuple[str, ...] = ()
    env_steps: np.ndarray | None = None  # [N, T_max] int32
    meta: tuple[dict, ...] = ()
    extras: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)  # padded [N, T_max, ...]

    @property
    def num(self) -> int:
        return int(self.features.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[-1])

    def subset(self, idx: np.ndarray | Sequence[int]) -> "RolloutBatch":
        """Rows ``idx`` (trailing padding beyond the subset's longest rollout is kept: shapes stay static)."""
        idx = np.asarray(idx, dtype=np.int64)
        return dataclasses.replace(
            self,
            features=self.features[idx],
            mask=self.mask[idx],
            lengths=self.lengths[idx],
            labels=self.labels[idx],
            task_ids=self.task_ids[idx],
            keys=tuple(self.keys[i] for i in idx) if self.keys else (),
            env_steps=None if self.env_steps is None else self.env_steps[idx],
            meta=tuple(self.meta[i] for i in idx) if self.meta else (),
            extras={k: v[idx] for k, v in self.extras.items()},
        )

    def require_both_classes(self, what: str = "this step") -> None:
        n_fail = int(self.labels.sum())
        if n_fail == 0 or n_fail == self.num:
            kind = "no failures" if n_fail == 0 else "no successes"
            raise StoreError(f"{what} needs both successes and failures, but the {self.num} rollouts have {kind}")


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
    if not recs:
        raise StoreError(f"store {root} holds no (error-free) episodes")
    common = set(recs[0].get("features", []))
    for r in recs[1:]:
        common &= set(r.get("features", []))
    return sorted(common)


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
        _, arrays = read_episode(root / EPISODE_DIR / f"{r['key']}.npz")
        x = np.asarray(arrays[FEATURE_PREFIX + feature], dtype=np.float32)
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


def merge_stores(
    sources: Sequence[str | os.PathLike], dest: str | os.PathLike, *, features: Sequence[str] | None = None
) -> int:
    """Copy the episodes of several stores into ``dest``. A key present in two sources (or
    already in ``dest``) is an error: shards must be disjoint. ``features`` keeps only those
    features (every other per-step array is kept), e.g. to ship a small store. Returns the
    episodes copied."""
    keep = None if features is None else {FEATURE_PREFIX + f for f in features}
    dest_w = RolloutWriter(dest)
    seen = {k: Path(dest) for k in dest_w.done_keys()}
    plan = []
    for src in sources:
        for rec in read_manifest(src):
            k = rec["key"]
            if k in seen:
                raise StoreError(f"duplicate episode {k}: in {seen[k]} and {src}")
            seen[k] = Path(src)
            plan.append((Path(src), k))
    for src, k in plan:
        meta, arrays = read_episode(src / EPISODE_DIR / f"{k}.npz")
        if keep is not None:
            if missing := sorted(keep - set(arrays)):
                raise StoreError(f"episode {k} of {src} has no {missing}; it has {sorted(arrays)}")
            arrays = {n: a for n, a in arrays.items() if not n.startswith(FEATURE_PREFIX) or n in keep}
        dest_w.write_episode(meta, arrays)
    return len(plan)
