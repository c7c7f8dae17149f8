"""The rollout store's layout: the on-disk contract between collectors (runner, hooks) and detectors.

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
    token/action_top_logprob [T, m] float optional: log of the top probability of the softmax over the
                                          FAST action-token ids only (the SAFE authors' token statistic)
    token/action_entropy     [T, m] float optional: entropy of that action-id softmax
    samples/actions     [T, K, H, a]      optional: K sampled action chunks per call
    observation/state   [T, s]     float  optional: the robot state the policy was sent (LIBERO: end-effector
                                          position, axis-angle, gripper joints; s = 8), what a LeRobot
                                          export needs for ``observation.state``
    monitor/<name>      [T]        optional: online monitor outputs (score, threshold, flag)

plus ``__meta__`` (a 0-d unicode array holding the episode's JSON metadata, so a file is
self-describing). Only numpy and json are needed to write a store; see README "Rollout format".

A float array may be stored at half precision (float16: a writer's ``half_precision``, for the
features, the action chunks and the K samples, which are most of an episode's bytes); readers
return it as float32, so nothing downstream sees the difference in type.

This module holds the names and rules both sides share: the schema version, the file names, what
a key may be, and where an episode's file lies (never outside the store).
"""

from __future__ import annotations

from collections.abc import Iterable
import os
from pathlib import Path
import re
import stat

from safe_jax.shared.errors import SafeJaxError

SCHEMA_VERSION = 1
MANIFEST = "manifest.jsonl"
EPISODE_DIR = "episodes"
FEATURE_PREFIX = "feature/"
STATE_KEY = "observation/state"
ACTIONS_KEY, SAMPLES_KEY = "actions", "samples/actions"
# What a half-precision writer stores as float16: the large per-call arrays; states, privileged
# simulator state and monitor outputs stay as given.
HALF_PRECISION_ARRAYS = (FEATURE_PREFIX, SAMPLES_KEY, ACTIONS_KEY)


def half_precision_array(name: str) -> bool:
    """Whether a half-precision writer stores array ``name`` as float16 (when it is a float array)."""
    return name.startswith(HALF_PRECISION_ARRAYS)

# The ranges the readers store ids in: task ids as int32 (RolloutBatch.task_ids), episode indices as int64.
ID_RANGES = {"task_id": (-(2**31), 2**31 - 1), "episode_index": (-(2**63), 2**63 - 1)}

REQUIRED_META = ("task_id", "task_name", "instruction", "episode_index", "init_state_index", "success", "seed")
_KEY_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


class StoreError(SafeJaxError, ValueError):
    """A rollout store or episode is malformed; the message names the problem."""


def episode_key(task_id: int, episode_index: int) -> str:
    """The canonical key of an episode: one (task, episode) pair is one file."""
    return f"task{int(task_id):03d}_ep{int(episode_index):04d}"


def valid_key(key) -> bool:
    """Whether ``key`` can name an episode file: letters, digits, '_', '-', '.', no leading '.', no '..'."""
    return isinstance(key, str) and bool(_KEY_RE.match(key)) and not key.startswith(".") and ".." not in key


def check_id(value, field: str, where: str) -> int:
    """``value`` as the integer id ``field`` (see :data:`ID_RANGES`); a StoreError naming ``where`` for a
    float, a bool or an integer that the arrays it is stored in cannot hold."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise StoreError(f"{where}: {field!r} must be an integer, got {value!r}")
    low, high = ID_RANGES[field]
    if not low <= value <= high:
        raise StoreError(f"{where}: {field!r} {value} is out of range ({low} .. {high})")
    return value


def feature_names(array_names: Iterable[str]) -> list[str]:
    """The feature names among an episode's array names (``feature/<name>``), sorted."""
    return sorted(k[len(FEATURE_PREFIX):] for k in array_names if k.startswith(FEATURE_PREFIX))


def episodes_dir(root: Path) -> Path:
    """``root``'s episode directory; a StoreError when ``root`` is not a store."""
    d = root / EPISODE_DIR
    if not d.is_dir():
        raise StoreError(f"{root} is not a rollout store (no '{EPISODE_DIR}/' directory)")
    return d


def check_inside(root: str | os.PathLike, path: Path, what: str) -> None:
    """Refuse ``path`` in store ``root`` when it resolves outside the store (a symlinked ``episodes/`` or
    manifest): a reader opens nothing outside the store, whatever its links say."""
    store = Path(root).resolve()
    if not path.resolve().is_relative_to(store):
        raise StoreError(f"{what} {path} resolves to {path.resolve()}, outside the store {store}; refusing to read "
                         "it (put the files themselves in the store instead of a link)")


def episode_files(root: Path) -> dict[str, Path]:
    """key -> file of every episode on disk. A name that cannot be a key, a file (e.g. a symlink)
    that resolves outside the store, or one that is not a regular file (a FIFO, a directory, a device
    named ``*.npz``) is an error: nothing outside the store is ever opened, and nothing that could block."""
    d = episodes_dir(root)
    if d.exists() or d.is_symlink():
        check_inside(root, d, "the episodes directory")
    inside = d.resolve()
    files = {}
    for p in d.glob("*.npz"):
        if not valid_key(p.stem):
            raise StoreError(f"episode file {p}: its name is not a valid key (letters, digits, '_', '-', '.')")
        if not p.resolve().is_relative_to(inside):
            raise StoreError(f"episode file {p} resolves to {p.resolve()}, outside the store; refusing to read it")
        try:
            mode = p.stat().st_mode
        except OSError as e:  # a dangling link
            raise StoreError(f"episode file {p} cannot be read ({e.strerror})") from e
        if not stat.S_ISREG(mode):
            what = "a directory" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else "not a regular file"
            raise StoreError(f"episode file {p} is {what}; refusing to read it")
        files[p.stem] = p
    return files


def episode_path(root: str | os.PathLike, key: str) -> Path:
    """The file of episode ``key`` in store ``root``, checked to lie inside the store."""
    root = Path(root)
    if not valid_key(key):
        raise StoreError(f"store {root}: episode key {key!r} is not a valid key (no path separators or '..')")
    d = episodes_dir(root)
    p = d / f"{key}.npz"
    if not p.resolve().is_relative_to(d.resolve()):
        raise StoreError(f"episode file {p} resolves to {p.resolve()}, outside the store; refusing to read it")
    return p
