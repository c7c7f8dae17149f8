"""Detector checkpoints (orbax): params, the detector config, the feature it expects, CP bands.

A checkpoint directory is self-sufficient for deployment: ``load_detector`` gives everything
the online monitor needs, and refuses (clearly) a feature of another dimension or a damaged
directory.

Writes cannot destroy anything. ``save_detector`` refuses a path that holds anything but a
safe-jax detector, and replaces a detector only with ``overwrite=True``. The new checkpoint
is written and verified beside the target, then swapped in by renames (old → ``.NAME.safe-jax-old``,
new → NAME, then the old one is renamed to a trash name and removed), so a kill at any instant leaves the old or the new
checkpoint loadable; the next load/save recovers a half-done swap. orbax's own ``force=True``
deletes the target *before* writing: it is never used here.

A symlink to a detector is followed: the detector it points to is replaced in place and the link
kept (a dangling link is refused). One save per target at a time (:mod:`safe_jax.shared.output_lock`).

The format (names, metadata rules, content hash) is :mod:`safe_jax.method.checkpoint_format`.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
import shutil
from typing import Any
import uuid

from flax import nnx
import jax
import numpy as np
import orbax.checkpoint as ocp

from safe_jax.method import conformal
from safe_jax.method import detectors as det_lib
from safe_jax.method.checkpoint_format import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    content_hash,
    first_non_finite,
    is_alpha,
    is_detector,
    named_leaves,
    pure_dict,
    validate_meta,
    without_none,
)
from safe_jax.rollouts.store import RolloutBatch, load_rollouts
from safe_jax.shared import atomic, output_lock
from safe_jax.shared.json_types import to_json_types

# Names of the swap's siblings: ".NAME" + suffix, in the target's parent directory.
_NEW_INFIX = ".safe-jax-new-"
_OLD_SUFFIX = ".safe-jax-old"
_TRASH_INFIX = ".safe-jax-trash-"  # a superseded copy being removed: renamed first, so a kill mid-removal
# leaves a name that is unmistakably ours, never a half-deleted ".safe-jax-old" that looks foreign

# Test seam: called with the name of each step of the swap ("written", "aside", "swapped", "trashed", "removed"),
# so a test can SIGKILL the process at exactly that instant.
_swap_hook = None


@dataclasses.dataclass
class LoadedDetector:
    config: det_lib.DetectorConfig
    params: Any  # nnx.State
    feature_name: str
    meta: dict
    alphas: np.ndarray | None = None  # [A]
    bands: np.ndarray | None = None  # [A, T]
    source: str = ""  # the directory it was read from (for messages)

    @property
    def feature_dim(self) -> int:
        return self.config.input_dim

    @property
    def alpha(self) -> float | None:
        return self.meta.get("alpha")

    def band(self, alpha: float | None = None) -> np.ndarray:
        if self.bands is None:
            raise CheckpointError("this checkpoint has no CP band: run `safe-jax calibrate` first")
        alpha = self.alpha if alpha is None else alpha
        if alpha is None:
            raise CheckpointError(f"detector {self.source} names no alpha; pass one")
        try:
            return self.bands[conformal.alpha_index(self.alphas, alpha)]
        except KeyError as e:
            raise CheckpointError(e.args[0]) from None

    @property
    def graphdef(self):
        return det_lib.abstract_graphdef(self.config)

    def fitting(self, batch: RolloutBatch, store: str | os.PathLike) -> RolloutBatch:
        """``batch`` (``store``'s rollouts), or a :class:`CheckpointError` when its feature has another
        dimension than this detector's input."""
        if batch.dim != self.feature_dim:
            raise CheckpointError(f"{store}: store feature dim {batch.dim} != detector {self.source or ''}'s "
                                  f"{self.feature_dim}")
        return batch


def _read_meta(path: Path):
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        return ckptr.restore(path, ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]


# ----------------------------------------------------------------------------- the swap


def _aside(path: Path) -> Path:
    return path.parent / f".{path.name}{_OLD_SUFFIX}"


def _step(name: str) -> None:
    if _swap_hook is not None:
        _swap_hook(name)


def _discard(copy: Path, target: Path) -> None:
    trash = target.parent / f".{target.name}{_TRASH_INFIX}{uuid.uuid4().hex[:12]}"
    os.rename(copy, trash)
    _step("trashed")
    shutil.rmtree(trash)


def recover(path: str | os.PathLike) -> None:
    """Finish what a killed save left: remove its unfinished new copies and half-removed old ones;
    if the target is gone but the old copy was set aside, put it back; if both exist, the swap
    completed: drop the old copy. Only our own, recognisable siblings are touched (a foreign
    '.NAME.safe-jax-old' is an error)."""
    path = Path(path).absolute()
    if not path.parent.is_dir():
        return
    for infix in (_NEW_INFIX, _TRASH_INFIX):
        for p in path.parent.glob(f".{path.name}{infix}*"):
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    aside = _aside(path)
    if not (aside.exists() or aside.is_symlink()):
        return
    if not is_detector(aside):
        raise CheckpointError(f"{aside} is in the way of saving {path} and is not a safe-jax detector; move it away")
    if path.exists() or path.is_symlink():
        _discard(aside, path)
    else:
        os.rename(aside, path)
    atomic.fsync_dir(path.parent)


def _check_save_inputs(pure: dict, alphas, bands, alpha) -> tuple[np.ndarray | None, np.ndarray | None]:
    if alpha is not None and not is_alpha(float(alpha)):
        raise CheckpointError(f"alpha must be a number in (0, 1), got {alpha}")
    if bands is not None:
        if alphas is None:
            raise CheckpointError("bands need the alphas they were calibrated for")
        alphas = np.asarray(alphas, np.float32).reshape(-1)
        bands = np.asarray(bands, np.float32)
        if bands.ndim != 2 or bands.shape[0] != alphas.size:
            raise CheckpointError(f"bands must be [A={alphas.size}, T], got shape {bands.shape}")
        if not all(is_alpha(float(a)) for a in alphas):
            raise CheckpointError(f"alphas must lie in (0, 1), got {alphas.tolist()}")
        if alpha is not None:
            try:
                conformal.alpha_index(alphas, alpha)
            except KeyError as e:
                raise CheckpointError(e.args[0]) from None
    leaves = named_leaves(pure, "params") + ([("bands/upper", bands)] if bands is not None else [])
    if (bad := first_non_finite(leaves)) is not None:
        raise CheckpointError(f"refusing to save a detector with NaN/inf values in {bad}")
    return alphas, bands


def save_detector(
    path: str | os.PathLike,
    config: det_lib.DetectorConfig,
    params,
    *,
    feature_name: str,
    meta: dict | None = None,
    alphas: np.ndarray | None = None,
    bands: np.ndarray | None = None,
    alpha: float | None = None,
    overwrite: bool = False,
) -> Path:
    """Write a detector checkpoint to ``path`` without ever losing what was there.

    ``path`` must not exist, or be a safe-jax detector and ``overwrite=True`` (anything else —
    a rollout store, a directory of notes, a file — is refused, whatever ``overwrite`` says).
    The new checkpoint is complete and verified before the old one is moved aside."""
    path = target_of(path)
    pure = without_none(pure_dict(params))
    alphas, bands = _check_save_inputs(pure, alphas, bands, alpha)
    with output_lock.holding(path):
        return _save(path, config, pure, feature_name=feature_name, meta=meta, alphas=alphas, bands=bands,
                     alpha=alpha, overwrite=overwrite)


def target_of(path: str | os.PathLike) -> Path:
    """The directory a save to ``path`` writes: ``path`` itself, or what it links to (a link is kept,
    its target replaced in place); a dangling link is a CheckpointError."""
    path = Path(path).absolute()
    if path.is_symlink():
        if not path.exists():
            raise CheckpointError(f"{path} is a dangling symlink; not writing a detector through it")
        return path.resolve()
    return path


def _save(path: Path, config: det_lib.DetectorConfig, pure: dict, *, feature_name: str, meta: dict | None,
          alphas: np.ndarray | None, bands: np.ndarray | None, alpha: float | None, overwrite: bool) -> Path:
    recover(path)
    if path.exists() or path.is_symlink():
        if not is_detector(path):
            what = "directory" if path.is_dir() else "file"
            raise CheckpointError(f"{path} exists and is a {what} that is not a safe-jax detector; not replacing it")
        if not overwrite:
            raise CheckpointError(f"{path} already holds a detector; pass overwrite=True (--overwrite) to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)

    m = dict(meta or {})
    m.update(
        format=CHECKPOINT_FORMAT,
        detector=dataclasses.asdict(config),
        feature={"name": feature_name, "dim": config.input_dim},
        alpha=None if alpha is None else float(alpha),
        alphas=None if alphas is None else [float(a) for a in np.asarray(alphas)],
        content_sha256=content_hash(pure, alphas, bands),
    )
    items = {
        "params": ocp.args.StandardSave(pure),
        "meta": ocp.args.JsonSave(to_json_types(m, nan_as_null=False)),
    }
    if bands is not None:
        items["bands"] = ocp.args.StandardSave({"alphas": alphas, "upper": bands})
    new = path.parent / f".{path.name}{_NEW_INFIX}{uuid.uuid4().hex[:12]}"
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            ckptr.save(new, ocp.args.Composite(**items))
        load_detector(new)  # what we swap in must load (hash, metadata, shapes)
    except BaseException as e:
        shutil.rmtree(new, ignore_errors=True)
        if isinstance(e, CheckpointError) or not isinstance(e, Exception):
            raise
        raise CheckpointError(f"could not write detector checkpoint {path} ({type(e).__name__}: {e})") from e
    _step("written")
    aside = _aside(path)
    if path.exists():
        os.rename(path, aside)
        _step("aside")
    os.rename(new, path)
    atomic.fsync_dir(path.parent)
    _step("swapped")
    if aside.exists():
        _discard(aside, path)
        _step("removed")
    return path


# ----------------------------------------------------------------------------- loading


def rollouts_for(det: LoadedDetector, store: str | os.PathLike, **load_kwargs):
    """``store``'s rollouts of the feature ``det`` expects (:func:`~safe_jax.rollouts.store.load_rollouts`), or a
    :class:`CheckpointError` when the store's feature has another dimension than the detector's input."""
    return det.fitting(load_rollouts(store, det.feature_name, **load_kwargs), store)


def load_with_rollouts(detector: str | os.PathLike, store: str | os.PathLike,
                       **load_kwargs) -> tuple[LoadedDetector, RolloutBatch]:
    """The detector at ``detector`` and ``store``'s rollouts of the feature it expects
    (:func:`rollouts_for`: another dimension is a :class:`CheckpointError`)."""
    det = load_detector(detector)
    return det, rollouts_for(det, store, **load_kwargs)


def load_detector(
    path: str | os.PathLike, *, expect_dim: int | None = None, expect_feature: str | None = None
) -> LoadedDetector:
    path = Path(path).absolute()
    if not path.exists() and is_detector(_aside(path)):
        path = _aside(path)  # a save was killed between its two renames: the old checkpoint is here
    if not path.is_dir():
        raise CheckpointError(f"detector checkpoint {path} does not exist (or is not a directory)")
    try:
        meta = _read_meta(path)
    except Exception as e:
        raise CheckpointError(f"{path} is not a readable safe-jax detector checkpoint ({type(e).__name__}: {e})") from e
    validate_meta(meta, f"{path}/meta")
    config = det_lib.DetectorConfig(**meta["detector"])
    feature = meta["feature"]["name"]
    if expect_dim is not None and expect_dim != config.input_dim:
        raise CheckpointError(
            f"detector {path} expects feature {feature!r} of dim {config.input_dim}, "
            f"but the features given have dim {expect_dim}"
        )
    if expect_feature is not None and expect_feature != feature:
        raise CheckpointError(f"detector {path} was trained on feature {feature!r}, not {expect_feature!r}")
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: det_lib.build(config, nnx.Rngs(0))))
    target = without_none(jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), abstract.to_pure_dict()))
    items = {"params": ocp.args.StandardRestore(target)}
    has_bands = (path / "bands").is_dir()
    try:
        if has_bands:  # the band's length is the calibration's: the target is what the checkpoint records
            stored = ocp.StandardCheckpointHandler().metadata(path / "bands").tree
            items["bands"] = ocp.args.StandardRestore(
                jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), stored))
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            restored = ckptr.restore(path, ocp.args.Composite(**items))
    except Exception as e:
        raise CheckpointError(
            f"{path}: detector weights are damaged or do not match its config ({type(e).__name__}: {e})"
        ) from e
    pure = without_none(restored["params"])
    alphas = bands = None
    if has_bands:
        alphas = np.asarray(restored["bands"]["alphas"]).reshape(-1)
        bands = np.asarray(restored["bands"]["upper"])
        n_meta = None if meta.get("alphas") is None else len(meta["alphas"])
        if bands.ndim != 2 or bands.shape[0] != alphas.size or n_meta != alphas.size:
            raise CheckpointError(f"{path}: band shape {bands.shape} does not match its {alphas.size} alphas / meta")
    if meta["format"] == CHECKPOINT_FORMAT and content_hash(pure, alphas, bands) != meta["content_sha256"]:
        raise CheckpointError(f"{path}: content hash mismatch: weights or band modified or damaged since saved")
    leaves = named_leaves(pure, "params") + ([("bands/upper", bands), ("bands/alphas", alphas)] if has_bands else [])
    if (bad := first_non_finite(leaves)) is not None:
        raise CheckpointError(f"{path}: {bad} holds NaN/inf values; this detector cannot monitor anything")
    state = nnx.split(det_lib.build(config, nnx.Rngs(0)))[1]
    state.replace_by_pure_dict(restored["params"])
    return LoadedDetector(config=config, params=state, feature_name=feature, meta=meta, alphas=alphas, bands=bands,
                          source=str(path))
