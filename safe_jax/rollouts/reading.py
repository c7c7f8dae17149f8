"""Validated reading of a rollout store: one episode file, and the manifest of all of them.

The reader trusts only the file system's own facts: an episode's key is its file's stem, the
file lies in STORE/episodes/, only regular files are opened (:mod:`~safe_jax.rollouts.safe_files`),
and every size is checked against a cap before it is read: the manifest's and each of its lines',
an episode file's, each member's uncompressed size (the zip directory's file_size) and the shape ×
dtype its ``.npy`` header declares, before a byte is inflated. JSON nested deeper than
:data:`MAX_JSON_DEPTH` is refused before it is parsed. Everything the files claim (manifest lines,
``__meta__``, dtypes, ids) is validated and contradictions are errors naming the file (and line).
"""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
import os
from pathlib import Path

import numpy as np

from safe_jax.rollouts.layout import (
    FEATURE_PREFIX,
    MANIFEST,
    SCHEMA_VERSION,
    StoreError,
    check_id,
    check_inside,
    episode_files,
    feature_names,
    valid_key,
)
from safe_jax.rollouts.safe_files import open_regular, read_capped
from safe_jax.shared.json_types import nesting_depth

# Uncompressed bytes one policy call may take, all arrays of an episode together. The largest
# per-call record the format has in practice (K=16 sampled chunks of 50×32 float32) is ~100 KB.
MAX_BYTES_PER_STEP = 1 << 20
EPISODE_SLACK_BYTES = 1 << 20  # headers, metadata, tiny episodes
MAX_EPISODE_BYTES = 512 << 20  # whatever an episode claims about its length
MAX_META_BYTES = 16 << 20
MAX_MANIFEST_BYTES = 256 << 20  # ~250 000 episodes of 1 KB lines
MAX_MANIFEST_LINE_BYTES = 1 << 20
MAX_JSON_DEPTH = 64  # a record nests a few levels; 64 leaves room and stays far from the recursion limit
ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a zip with members, an empty zip
# the fields two manifest lines of one key must agree on (the rest may be superseded by a rewrite)
IDENTITY_FIELDS = ("task_id", "episode_index", "success")
NUMERIC_KINDS = "biuf"  # bool, integers, real floats: no complex, strings, objects or dates in an episode


TORN = object()
"""what :func:`parse_json` returns for text that does not parse (a line torn by a killed writer)"""


def parse_json(text: str, where: str):
    """``text`` as JSON, or :data:`TORN` when it does not parse (a torn line); nesting beyond
    :data:`MAX_JSON_DEPTH` or a number Python refuses (a 5000-digit integer) is a StoreError."""
    if (depth := nesting_depth(text)) > MAX_JSON_DEPTH:
        raise StoreError(f"{where}: JSON nested {depth} levels deep (at most {MAX_JSON_DEPTH}); refusing to parse it")
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return TORN
    except ValueError as e:
        raise StoreError(f"{where}: {e}") from None


def _check_record(rec, where: str) -> dict:
    """A manifest line or a file's ``__meta__``: a JSON object with the fields readers rely on."""
    if not isinstance(rec, dict):
        raise StoreError(f"{where}: episode metadata is a JSON {type(rec).__name__}, not an object")
    for field in ("key", "task_id", "episode_index", "success"):
        if field not in rec:
            raise StoreError(f"{where}: episode metadata has no {field!r}")
    if not valid_key(rec["key"]):
        raise StoreError(f"{where}: episode key {rec['key']!r} is not a valid key (no path separators or '..')")
    for field in ("task_id", "episode_index"):
        check_id(rec[field], field, where)
    if rec["success"] not in (True, False):  # also 0 / 1 from a foreign writer
        raise StoreError(f"{where}: 'success' must be true or false, got {rec['success']!r}")
    if rec.get("schema_version") != SCHEMA_VERSION:
        raise StoreError(
            f"{where}: episode {rec['key']} has schema_version {rec.get('schema_version')}; "
            f"this safe-jax reads {SCHEMA_VERSION}"
        )
    features = rec.get("features", [])
    if not (isinstance(features, list) and all(isinstance(f, str) for f in features)):
        raise StoreError(f"{where}: 'features' must be a list of names, got {features!r}")
    n = rec.get("num_steps")
    if n is not None and (not isinstance(n, int) or isinstance(n, bool) or n < 0):
        raise StoreError(f"{where}: 'num_steps' must be a non-negative integer, got {n!r}")
    return rec


def read_manifest(root: str | os.PathLike) -> list[dict]:
    """Metadata of every complete episode, one per key.

    Episodes whose file exists but whose manifest line was lost (a crash between rename and
    append) are recovered from the file's own ``__meta__``; a line that does not parse (torn by a
    killed writer) is skipped for the same reason. A line that parses but is malformed is an error.
    A later line for a key supersedes an earlier one (a re-collected episode); when the two disagree
    on :data:`IDENTITY_FIELDS`, the episode file decides, and a later line it contradicts is an
    error naming both lines."""
    root = Path(root)
    files = episode_files(root)
    manifest = root / MANIFEST
    by_key: dict[str, dict] = {}
    if manifest.exists() or manifest.is_symlink():
        check_inside(root, manifest, "the manifest")
        by_key = _manifest_lines(manifest, files)
    for key in list(by_key):
        if key not in files:
            del by_key[key]  # listed but file gone: not complete
    for key, path in files.items():
        if key not in by_key:
            by_key[key] = read_episode(path)[0]
    return sorted(by_key.values(), key=lambda r: (r["task_id"], r["episode_index"], r["key"]))


def _manifest_lines(manifest: Path, files: Mapping[str, Path]) -> dict[str, dict]:
    """key -> the last valid line of ``manifest`` for it, checked against conflicting earlier lines."""
    data = read_capped(manifest, max_bytes=MAX_MANIFEST_BYTES, what="manifest")
    by_key: dict[str, dict] = {}
    line_of: dict[str, int] = {}
    conflicts: dict[str, tuple[int, int]] = {}
    for lineno, raw in enumerate(data.split(b"\n"), 1):
        if not raw.strip():
            continue
        where = f"{manifest} line {lineno}"
        if len(raw) > MAX_MANIFEST_LINE_BYTES:
            raise StoreError(f"{where} is {len(raw)} bytes long (at most {MAX_MANIFEST_LINE_BYTES}); refusing it")
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise StoreError(f"{where} is not UTF-8 text (byte {e.start}: {e.reason})") from None
        rec = parse_json(line, where)
        if rec is TORN:
            continue  # a torn line from a killed writer; the file scan recovers it
        rec = _check_record(rec, where)
        key = rec["key"]
        if key in by_key and any(by_key[key][f] != rec[f] for f in IDENTITY_FIELDS):
            conflicts[key] = (line_of[key], lineno)
        by_key[key], line_of[key] = rec, lineno
    for key, (first, last) in conflicts.items():
        if key not in files:
            continue
        on_file = read_episode(files[key])[0]
        if any(on_file[f] != by_key[key][f] for f in IDENTITY_FIELDS):
            diff = {f: (on_file[f], by_key[key][f]) for f in IDENTITY_FIELDS if on_file[f] != by_key[key][f]}
            raise StoreError(f"{manifest}: lines {first} and {last} disagree about episode {key}, and line {last} "
                             f"contradicts its file {files[key].name} (file vs line: {diff})")
    return by_key


def _episode_cap(num_steps: int | None) -> int:
    if num_steps is None:
        return MAX_EPISODE_BYTES
    return min(num_steps * MAX_BYTES_PER_STEP + EPISODE_SLACK_BYTES, MAX_EPISODE_BYTES)


def _check_arrays(arrays: Mapping[str, np.ndarray], where: str) -> int:
    """The per-step layout of the format; returns T."""
    if "env_step" not in arrays:
        raise StoreError(f"{where} has no 'env_step' array (one entry per policy call)")
    if arrays["env_step"].ndim != 1:
        raise StoreError(f"{where}: 'env_step' must be [T], got shape {arrays['env_step'].shape}")
    T = arrays["env_step"].shape[0]
    for name, arr in arrays.items():
        if arr.dtype.hasobject:
            raise StoreError(f"{where}: array {name!r} holds Python objects")
        if arr.ndim == 0 or arr.shape[0] != T:
            raise StoreError(f"{where}: array {name!r} has shape {arr.shape}; its leading axis must be T={T}")
        if name.startswith(FEATURE_PREFIX) and arr.ndim != 2:
            raise StoreError(f"{where}: feature {name!r} must be [T, d], got shape {arr.shape}")
    return T


def _check_header(z: np.lib.npyio.NpzFile, name: str, inflated: int, where: str) -> None:
    """The shape × dtype member ``name``'s ``.npy`` header declares, checked before its data is read:
    no more bytes than the zip says it inflates to, and a numeric dtype (a string for ``__meta__``)."""
    with z.zip.open(f"{name}.npy") as member:
        try:
            version = np.lib.format.read_magic(member)
            read_header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
            if version not in read_header:
                raise ValueError(f"unsupported .npy version {version}")
            shape, _, dtype = read_header[version](member)
        except ValueError as e:
            raise StoreError(f"{where}: array {name!r} has no valid .npy header ({e})") from None
    declared = math.prod(shape) * dtype.itemsize
    if declared > inflated:
        raise StoreError(f"{where}: array {name!r} declares shape {shape} of {dtype} ({declared} bytes), more than "
                         f"its {inflated}-byte record; refusing to read it")
    if name == "__meta__":
        if dtype.kind != "U" or shape != ():
            raise StoreError(f"{where}: '__meta__' must hold a JSON object (a 0-d unicode string), got {dtype} "
                             f"of shape {shape}")
    elif dtype.kind not in NUMERIC_KINDS:
        raise StoreError(f"{where}: array {name!r} has dtype {dtype}; an episode holds only booleans, integers "
                         "and real floats")
    elif name.startswith(FEATURE_PREFIX) and dtype.kind != "f":
        raise StoreError(f"{where}: feature {name!r} has dtype {dtype}; features must be real floats")


def _widened(arr: np.ndarray) -> np.ndarray:
    """A half-precision array (a writer's ``half_precision``) as float32, every other array as stored."""
    return arr.astype(np.float32) if arr.dtype == np.float16 else arr


def read_episode(path: str | os.PathLike, *, num_steps: int | None = None) -> tuple[dict, dict[str, np.ndarray]]:
    """(metadata, arrays) of one episode file, validated. The key is the file's stem.

    ``num_steps`` (the manifest's, when known) bounds the uncompressed size; otherwise the file's
    own metadata does, and in any case :data:`MAX_EPISODE_BYTES`. Sizes come from the zip
    directory and the ``.npy`` headers, before anything is decompressed."""
    path = Path(path)
    with open_regular(path, max_bytes=MAX_EPISODE_BYTES, what="episode file") as f:
        return _read_open_episode(f, path, num_steps)


def _read_open_episode(f, path: Path, num_steps: int | None) -> tuple[dict, dict[str, np.ndarray]]:
    key = path.stem
    where = f"episode file {path}"
    if f.read(4) not in ZIP_MAGIC:  # np.load would read a plain .npy whole, whatever its size
        raise StoreError(f"{where} is unreadable (not an .npz archive: no zip signature)")
    try:  # by name: the checks above were on the file it names an instant ago
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # zipfile.BadZipFile, EOFError, ValueError ...
        raise StoreError(f"{where} is unreadable ({type(e).__name__}: {e})") from e
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise StoreError(f"{where} is not an .npz archive")
    try:
        with z:
            sizes = {i.filename.removesuffix(".npy"): i.file_size for i in z.zip.infolist()}
            if "__meta__" not in sizes:
                raise StoreError(f"{where} has no '__meta__' record")
            if sizes["__meta__"] > MAX_META_BYTES:
                raise StoreError(f"{where}: '__meta__' inflates to {sizes['__meta__']} bytes (cap {MAX_META_BYTES})")
            _check_header(z, "__meta__", sizes["__meta__"], where)
            raw = z["__meta__"]
            meta = raw
            if raw.dtype.kind == "U" and raw.ndim == 0:
                meta = parse_json(str(raw), f"{where}: '__meta__'")
                if meta is TORN:
                    raise StoreError(f"{where}: '__meta__' is not valid JSON")
            if not isinstance(meta, dict):
                raise StoreError(f"{where}: '__meta__' must hold a JSON object, got {type(meta).__name__}")
            claimed = meta.get("num_steps") if num_steps is None else num_steps
            if not isinstance(claimed, int) or isinstance(claimed, bool) or claimed < 0:
                claimed = None
            cap = _episode_cap(claimed)
            total = sum(sizes.values())
            if total > cap:
                big = max(sizes, key=sizes.get)
                raise StoreError(
                    f"{where} inflates to {total} bytes ({big!r}: {sizes[big]}), over the {cap}-byte cap for an "
                    f"episode of {claimed if claimed is not None else 'unknown'} steps; refusing to decompress it"
                )
            for name in z.files:
                if name != "__meta__":
                    _check_header(z, name, sizes[name], where)
            arrays = {k: _widened(z[k]) for k in z.files if k != "__meta__"}
    except StoreError:
        raise
    except Exception as e:
        raise StoreError(f"{where} is unreadable ({type(e).__name__}: {e})") from e
    steps = _check_arrays(arrays, where)
    if claimed is not None and steps != claimed:
        raise StoreError(f"{where}: its metadata says {claimed} steps, but 'env_step' has {steps}")
    if meta.setdefault("key", key) != key:
        raise StoreError(f"{where}: its '__meta__' names key {meta['key']!r}, but the file's name says {key!r}")
    # Fill what a foreign writer (numpy + json only) may have left out; the arrays are the truth.
    meta.setdefault("features", feature_names(arrays))
    meta.setdefault("num_steps", steps)
    return _check_record(meta, where), arrays
