"""The online failure monitor: a detector's streaming step plus the CP band, as one pure
function that a policy server fuses into its own jitted inference step.

    m = load_monitor(ckpt)
    state = m.init_state()
    state, out = m.step(m.params, state, feature)   # jittable; out: score, threshold, flag, step, valid

``params`` (detector weights and the band) and ``state`` are ordinary pytrees, meant to be
passed as jit *arguments* so that one compiled program serves every episode and checkpoint of
the same shape.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float
import numpy as np

from safe_jax.method import checkpoint as ckpt_lib
from safe_jax.method import conformal
from safe_jax.method import detectors as det_lib

# Shapes (jaxtyping; t policy calls, d feature dim) of one episode's stream.
Feature = Float[ArrayLike, " d"]
FeatureStream = Float[ArrayLike, "t d"]


@dataclasses.dataclass(frozen=True)
class Monitor:
    config: det_lib.DetectorConfig
    feature_name: str
    alpha: float
    params: Any  # {"detector": nnx.State, "band": f32[T_band]}
    source: str = ""
    content_sha256: str = ""
    """the checkpoint's content hash ('' for a detector that was never saved)"""

    @property
    def feature_dim(self) -> int:
        return self.config.input_dim

    @property
    def graphdef(self):
        return det_lib.abstract_graphdef(self.config)

    def init_state(self):
        carry = det_lib.stream_init(self.graphdef, self.params["detector"])
        return {"carry": carry, "t": jnp.zeros((), jnp.int32)}

    def step(self, params: Any, state: Any, feature: Feature) -> tuple[Any, dict[str, jax.Array]]:
        """One policy call's worth of monitoring. Pure; steps past the band use its last value."""
        feature = jnp.asarray(feature, jnp.float32)
        if feature.shape[-1] != self.feature_dim:
            raise ValueError(
                f"monitor expects feature {self.feature_name!r} of dim {self.feature_dim}, got {feature.shape}")
        carry, score = det_lib.stream_step(self.graphdef, params["detector"], state["carry"], feature)
        band = params["band"]
        t = state["t"]
        threshold = band[jnp.minimum(t, band.shape[0] - 1)]
        # A NaN/inf score or threshold must not pass for "no failure" (NaN >= x is False): ``valid``
        # says so, the caller reports it (the policy's safe/error and --on-monitor-error), and the
        # state does not advance, so one bad call does not poison the carry of the rest of the episode.
        valid = jnp.isfinite(score) & jnp.isfinite(threshold)
        flag = conformal.flags(score, threshold, conformal.MONITOR_FLAG_RULE) & valid
        out = {"score": score, "threshold": threshold, "flag": flag, "step": t, "valid": valid}
        new_state = jax.tree.map(lambda n, o: jnp.where(valid, n, o), {"carry": carry, "t": t + 1}, state)
        return new_state, out

    def metadata(self) -> dict:
        return {
            "kind": self.config.kind,
            "feature": self.feature_name,
            "dim": self.feature_dim,
            "alpha": self.alpha,
            "band_length": int(self.params["band"].shape[0]),
            "checkpoint": self.source,
        }

    @classmethod
    def from_detector(cls, det: ckpt_lib.LoadedDetector, alpha: float | None = None, source: str = "") -> Monitor:
        alpha = det.alpha if alpha is None else alpha
        if alpha is None:
            raise ckpt_lib.CheckpointError("the checkpoint names no alpha; pass one")
        band = jnp.asarray(det.band(alpha), jnp.float32)
        return cls(config=det.config, feature_name=det.feature_name, alpha=float(alpha),
                   params={"detector": det.params, "band": band}, source=source,
                   content_sha256=str(det.meta.get("content_sha256", "")))

    @classmethod
    def random(cls, feature_name: str, feature_dim: int, kind: det_lib.ModelKind = "mlp", *, seed: int = 0,
               band_len: int = 64, alpha: float = 0.15, hidden: int = 256) -> Monitor:
        """Random weights and a plausible band: for tests and latency benchmarks."""
        cfg = det_lib.DetectorConfig(kind=kind, input_dim=feature_dim, hidden=hidden)
        _, params = det_lib.split_params(cfg, seed)
        t = np.arange(1, band_len + 1, dtype=np.float32)
        band = 0.5 * t if kind == "mlp" else np.full(band_len, 0.5, np.float32)
        return cls(config=cfg, feature_name=feature_name, alpha=alpha,
                   params={"detector": params, "band": jnp.asarray(band)}, source="random")


def load_monitor(path, alpha: float | None = None) -> Monitor:
    return Monitor.from_detector(ckpt_lib.load_detector(path), alpha=alpha, source=str(path))


def run_stream(monitor: Monitor, features: FeatureStream) -> dict[str, jax.Array]:
    """Monitor a whole feature sequence with the streaming step (a scan): what the server
    would have reported call by call. Used to check fused == offline."""
    def body(state, x):
        return monitor.step(monitor.params, state, x)

    _, out = jax.lax.scan(body, monitor.init_state(), jnp.asarray(features, jnp.float32))
    return out
