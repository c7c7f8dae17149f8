"""Detector checkpoints (orbax): params, the detector config, the feature it expects, CP bands.

A checkpoint directory is self-sufficient for deployment: ``load_detector`` gives everything
the online monitor needs, and refuses (clearly) a feature of another dimension or a damaged
directory."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from safe_jax import detectors as det_lib
from safe_jax.errors import SafeJaxError
from safe_jax.store import json_default

CHECKPOINT_FORMAT = "safe-jax-detector/1"


class CheckpointError(SafeJaxError, ValueError):
    pass


@dataclasses.dataclass
class LoadedDetector:
    config: det_lib.DetectorConfig
    params: Any  # nnx.State
    feature_name: str
    meta: dict
    alphas: np.ndarray | None = None  # [A]
    bands: np.ndarray | None = None  # [A, T]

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
        i = int(np.argmin(np.abs(self.alphas - alpha)))
        if abs(float(self.alphas[i]) - float(alpha)) > 1e-6:
            raise CheckpointError(f"alpha {alpha} not calibrated; available {self.alphas.tolist()}")
        return self.bands[i]

    @property
    def graphdef(self):
        return det_lib.abstract_graphdef(self.config)


def _pure(params) -> dict:
    return params.to_pure_dict() if hasattr(params, "to_pure_dict") else params


def _strip_none(d):
    """Nested dict of numpy arrays without the None placeholders of absent biases (orbax
    cannot store them)."""
    if isinstance(d, dict):
        return {k: _strip_none(v) for k, v in d.items() if v is not None}
    return np.asarray(d)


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
    overwrite: bool = True,
) -> Path:
    """Write (atomically, orbax's tmp-dir + rename) a detector checkpoint to ``path``."""
    path = Path(path).absolute()
    m = dict(meta or {})
    m.update(
        format=CHECKPOINT_FORMAT,
        detector=dataclasses.asdict(config),
        feature={"name": feature_name, "dim": config.input_dim},
        alpha=None if alpha is None else float(alpha),
        alphas=None if alphas is None else [float(a) for a in np.asarray(alphas)],
    )
    items = {
        "params": ocp.args.StandardSave(_strip_none(_pure(params))),
        "meta": ocp.args.JsonSave(json.loads(json.dumps(m, default=json_default))),
    }
    if bands is not None:
        items["bands"] = ocp.args.StandardSave({"alphas": np.asarray(alphas, np.float32), "upper": np.asarray(bands, np.float32)})
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
        ckptr.save(path, ocp.args.Composite(**items), force=overwrite)
    return path


def load_detector(path: str | os.PathLike, *, expect_dim: int | None = None, expect_feature: str | None = None) -> LoadedDetector:
    path = Path(path).absolute()
    if not path.is_dir():
        raise CheckpointError(f"detector checkpoint {path} does not exist (or is not a directory)")
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            meta = ckptr.restore(path, ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as e:
        raise CheckpointError(f"{path} is not a readable safe-jax detector checkpoint ({type(e).__name__}: {e})") from e
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: unknown checkpoint format {meta.get('format') if isinstance(meta, dict) else meta!r}")
    config = det_lib.DetectorConfig(**meta["detector"])
    feature = meta["feature"]["name"]
    if expect_dim is not None and expect_dim != config.input_dim:
        raise CheckpointError(
            f"detector {path} expects feature {feature!r} of dim {config.input_dim}, but the features given have dim {expect_dim}"
        )
    if expect_feature is not None and expect_feature != feature:
        raise CheckpointError(f"detector {path} was trained on feature {feature!r}, not {expect_feature!r}")
    graphdef, abstract = nnx.split(nnx.eval_shape(lambda: det_lib.build(config, nnx.Rngs(0))))
    target = _strip_none(jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), abstract.to_pure_dict()))
    items = {"params": ocp.args.StandardRestore(target)}
    has_bands = (path / "bands").is_dir()
    if has_bands:
        items["bands"] = ocp.args.StandardRestore()
    try:
        with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as ckptr:
            restored = ckptr.restore(path, ocp.args.Composite(**items))
    except Exception as e:
        raise CheckpointError(f"{path}: detector weights are damaged or do not match its config ({type(e).__name__}: {e})") from e
    state = nnx.split(det_lib.build(config, nnx.Rngs(0)))[1]
    state.replace_by_pure_dict(restored["params"])
    alphas = bands = None
    if has_bands:
        alphas = np.asarray(restored["bands"]["alphas"])
        bands = np.asarray(restored["bands"]["upper"])
    return LoadedDetector(config=config, params=state, feature_name=feature, meta=meta, alphas=alphas, bands=bands)
