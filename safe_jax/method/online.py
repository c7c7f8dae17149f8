"""Online conformal calibration: the CP band adapts to the outcomes a deployment reports, so that
the long-run false-alarm rate on *successful* episodes tracks the target α even where the
calibration set was not exchangeable with the deployment (new tasks, drift).

The functional band is ``band(t) = μ(t) + w·h(t)`` (:mod:`safe_jax.method.conformal`); online calibration
moves only the width multiplier ``w``, one scalar per *slot* (the whole deployment, or one per
task). After each finished episode that succeeded, with ``err = 1`` if it was flagged:

* ``rule="aci"`` (adaptive conformal inference, Gibbs & Candès 2021):
  ``α_{k+1} = α_k + γ(α − err)`` and ``w = Q_R(1 − α_k)``, the empirical quantile (linear
  interpolation, as calibration uses) of the calibration ratios ``R_j = max_t (y_j(t) − μ(t))/h(t)``;
  ``α_k ≤ 0`` means ``w = +∞`` (never flag), ``α_k ≥ 1`` means ``w = −∞`` (always flag).
* ``rule="quantile"`` (online quantile tracking, the P part of Angelopoulos et al. 2023's conformal PID):
  ``w_{k+1} = w_k + γ(err − α)``: needs no calibration ratios, so it also runs from a band alone.

Failed episodes carry no miscoverage information (α bounds false alarms on successes) and leave
the state unchanged. With ``per_task`` each task has its own slot, which starts from the calibrated
band and adapts from that task's successes only.

Everything here is a pure function of arrays (jittable, vmappable over α or stream orders); the
state is a small pytree that :func:`save_state` writes atomically and :func:`load_state` reads.
A monitored server needs only :func:`episode_band` (before an episode), :func:`observe` (after
its outcome) and the save/load pair; ``docs/online.md`` spells out the calls.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int
import numpy as np

from safe_jax.method import conformal
from safe_jax.shared import atomic
from safe_jax.shared.array_types import Mask, Orders, PerRollout, Scalar, Scores
from safe_jax.shared.errors import SafeJaxError

Rule = Literal["aci", "quantile"]
STATE_FORMAT = "safe-jax-online/1"

# Shapes of this module only (jaxtyping; n episodes, t steps, k slots, r calibration ratios); the
# shared ones come from safe_jax.shared.array_types.
Curve = Float[Array, " t"]
Ratios = Float[Array, " r"]
Slots = Float[Array, " k"]
Counts = Int[Array, " k"]
Count = Int[Array, ""]
StreamFirst = Int[Array, "*b n"]
StreamW = Float[Array, "*b n"]


class OnlineStateError(SafeJaxError, ValueError):
    """An online-calibration state file that is missing, damaged, or does not fit the band it is used with."""


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """How the band adapts (static: one compiled program per config)."""

    rule: Rule = "quantile"
    gamma: float = 0.5
    """step size: of α_k for ``aci``, of w (in units of h) for ``quantile``. The defaults (quantile
    tracking, γ = 0.5) were chosen on shifted synthetic streams for parts from calibration rollouts;
    from a band alone (h = the band) the same rule chose γ = 0.2: docs/online.md"""
    per_task: bool = False
    """one slot per task (a new task starts from the calibrated band) instead of one for the deployment"""
    slots: int = 1
    """number of slots (≥ the number of task slots used when ``per_task``)"""

    def slot(self, task: ArrayLike) -> Array:
        return jnp.asarray(task, jnp.int32) if self.per_task else jnp.zeros_like(jnp.asarray(task, jnp.int32))


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class BandParts:
    """One α's band as ``μ(t) + w·h(t)``, plus the calibration ratios ACI takes quantiles of."""

    mean: Curve
    width: Curve  # > 0
    ratios: Ratios  # sorted; empty when the parts come from a band alone
    alpha: Scalar  # the target miscoverage


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class OnlineState:
    level: Slots  # per slot: α_k (aci) or w_k (quantile)
    successes: Counts  # successful episodes observed, per slot
    false_alarms: Counts  # ... of which were flagged
    failures: Counts  # failed episodes observed (no update; reported)
    episodes: Count  # outcomes observed in all


def parts_from_calibration(
    scores: Scores, lengths: PerRollout, alpha: float, *, seed: int = 0, length: int | None = None
) -> BandParts:
    """μ, h and the ratios R of :func:`safe_jax.method.conformal.calibrate` for one α, from the same successful
    calibration rollouts and seed: ``μ + quantile(R, 1 − α)·h`` is the band ``calibrate`` returns."""
    scores = np.asarray(scores, np.float32)
    n = scores.shape[0]
    if n < 4:
        raise OnlineStateError(f"online calibration needs at least 4 successful calibration rollouts, got {n}")
    T = int(np.max(lengths)) if length is None else int(length)
    y = conformal.pad_with_last(jnp.asarray(scores), jnp.asarray(lengths), T)
    y = y[jax.random.permutation(jax.random.key(seed), n)]
    n1 = conformal.d1_size(n)
    mean, width, ratios = _parts(y[:n1], y[n1:], jnp.int32(conformal.cp_rank(n1, alpha)))
    return BandParts(mean=mean, width=width, ratios=jnp.sort(ratios), alpha=jnp.float32(alpha))


# the static band's own steps (a test pins μ + w·h to calibrate's band)
_parts = jax.jit(conformal.band_parts)


def parts_from_band(band: ArrayLike, alpha: float) -> BandParts:
    """A calibrated band alone (what a checkpoint holds): ``μ = 0, h = band, w₀ = 1``, so ``w`` scales
    the band. Only ``rule="quantile"`` can run from it (ACI needs the calibration ratios)."""
    band = jnp.asarray(band, jnp.float32)
    if band.ndim != 1 or band.size == 0 or not bool(jnp.all(jnp.isfinite(band))) or not bool(jnp.all(band > 0)):
        raise OnlineStateError("a band-only online calibration needs a finite, positive 1-d band "
                               "(recompute the parts from calibration rollouts instead)")
    return BandParts(mean=jnp.zeros_like(band), width=band, ratios=jnp.zeros((0,), jnp.float32),
                     alpha=jnp.float32(alpha))


def initial_w(parts: BandParts) -> Scalar:
    """The calibrated multiplier: the static band's w."""
    if parts.ratios.shape[-1] == 0:
        return jnp.ones_like(parts.alpha)
    return jnp.quantile(parts.ratios, 1.0 - parts.alpha)


def init_state(cfg: OnlineConfig, parts: BandParts) -> OnlineState:
    """Every slot at the calibrated band."""
    if cfg.rule == "aci" and parts.ratios.shape[-1] == 0:
        raise OnlineStateError("rule 'aci' needs the calibration ratios; parts from a band alone support 'quantile'")
    start = parts.alpha if cfg.rule == "aci" else initial_w(parts)
    zeros = jnp.zeros((cfg.slots,), jnp.int32)
    return OnlineState(level=jnp.full((cfg.slots,), start, jnp.float32), successes=zeros, false_alarms=zeros,
                       failures=zeros, episodes=jnp.zeros((), jnp.int32))


def multiplier(cfg: OnlineConfig, parts: BandParts, state: OnlineState, task: ArrayLike) -> Scalar:
    """The w an episode of ``task`` is monitored with now."""
    level = state.level[cfg.slot(task)]
    if cfg.rule == "quantile":
        return level
    q = 1.0 - level
    inside = jnp.quantile(parts.ratios, jnp.clip(q, 0.0, 1.0))
    return jnp.where(q > 1.0, jnp.inf, jnp.where(q < 0.0, -jnp.inf, inside))


# "never flag" / "always flag" as finite thresholds: a monitor reports a non-finite threshold as an
# error (safe_jax.method.monitor), and for any finite score s, s >= +MAX is false and s >= -MAX is true.
NEVER = float(np.finfo(np.float32).max)


def band_for(parts: BandParts, w: Scalar) -> Curve:
    """``μ + w·h``; w = ±∞ (ACI's α_k outside (0, 1)) gives ±:data:`NEVER` everywhere: never / always flag."""
    finite = parts.mean + jnp.where(jnp.isinf(w), 0.0, w) * parts.width
    return jnp.where(jnp.isinf(w), jnp.sign(w) * NEVER, jnp.clip(finite, -NEVER, NEVER))


def episode_band(cfg: OnlineConfig, parts: BandParts, state: OnlineState, task: ArrayLike) -> Curve:
    """The thresholds δ_t to monitor the next episode of ``task`` with (a monitor's ``params['band']``)."""
    return band_for(parts, multiplier(cfg, parts, state, task))


def observe(cfg: OnlineConfig, parts: BandParts, state: OnlineState, task: ArrayLike, success: ArrayLike,
            flagged: ArrayLike) -> OnlineState:
    """The state after one finished episode of ``task``: ``success`` its outcome, ``flagged`` whether the
    monitor flagged it at any step. Pure; a failed episode changes only the counts."""
    slot = cfg.slot(task)
    success = jnp.asarray(success, bool)
    err = (jnp.asarray(flagged, bool) & success).astype(jnp.float32)
    step = cfg.gamma * (parts.alpha - err) if cfg.rule == "aci" else cfg.gamma * (err - parts.alpha)
    return OnlineState(
        level=state.level.at[slot].add(jnp.where(success, step, 0.0)),
        successes=state.successes.at[slot].add(success.astype(jnp.int32)),
        false_alarms=state.false_alarms.at[slot].add(err.astype(jnp.int32)),
        failures=state.failures.at[slot].add((~success).astype(jnp.int32)),
        episodes=state.episodes + 1,
    )


def _replay(cfg: OnlineConfig, parts: BandParts, scores: Array, mask: Array, labels: Array, tasks: Array):
    def episode(state, xs):
        s, m, label, task = xs
        w = multiplier(cfg, parts, state, task)
        first = conformal.first_flag(s[None], m[None], band_for(parts, w), rule=conformal.MONITOR_FLAG_RULE)[0]
        state = observe(cfg, parts, state, task, label == 0, first >= 0)
        return state, {"first": first, "w": w}

    return jax.lax.scan(episode, init_state(cfg, parts), (scores, mask, labels, tasks))


_replay_jit = jax.jit(_replay, static_argnums=0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Replay:
    """One stream replayed: per episode, in stream order, the first flagged step (-1: none) and the w used."""

    first: StreamFirst
    w: StreamW
    final: OnlineState


def replay(cfg: OnlineConfig, parts: BandParts, scores: Scores, mask: Mask, labels: PerRollout,
           tasks: PerRollout) -> Replay:
    """Monitor the episodes in the given order as a deployment would: each with the band of the
    current state, then the state updated from its outcome (``labels``: 1 = failure). A scan."""
    final, out = _replay_jit(cfg, parts, jnp.asarray(scores, jnp.float32), jnp.asarray(mask, bool),
                             jnp.asarray(labels, jnp.int32), jnp.asarray(tasks, jnp.int32))
    return Replay(first=out["first"], w=out["w"], final=final)


def replay_orders(cfg: OnlineConfig, parts: BandParts, scores: Scores, mask: Mask, labels: PerRollout,
                  tasks: PerRollout, orders: Orders) -> Replay:
    """:func:`replay` of every stream order (rows of ``orders``: episode indices) and, when ``parts`` is
    stacked over α (leading axis), every α: one vmapped program; results are [(α,) o, n]."""
    scores, mask = jnp.asarray(scores, jnp.float32), jnp.asarray(mask, bool)
    labels, tasks, orders = jnp.asarray(labels, jnp.int32), jnp.asarray(tasks, jnp.int32), jnp.asarray(orders)

    def one_order(p, order):
        final, out = _replay(cfg, p, scores[order], mask[order], labels[order], tasks[order])
        return Replay(first=out["first"], w=out["w"], final=final)

    fn = jax.vmap(one_order, in_axes=(None, 0))
    if parts.alpha.ndim == 1:
        fn = jax.vmap(fn, in_axes=(0, None))
    return jax.jit(fn)(parts, orders)


def stack_parts(parts: list[BandParts]) -> BandParts:
    """One BandParts with a leading α axis (for :func:`replay_orders`)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *parts)


# --- persistence -------------------------------------------------------------------------------

_ARRAYS = ("mean", "width", "ratios", "alpha", "level", "successes", "false_alarms", "failures", "episodes")


def save_state(path: str | os.PathLike, cfg: OnlineConfig, parts: BandParts, state: OnlineState,
               meta: dict | None = None) -> Path:
    """Write the config, the band parts and the state to one ``.npz`` atomically: a temp file in the
    same directory, fsync, ``os.replace``, fsync of the directory. A crash (kill -9) at any point
    leaves the previous complete file or the new one, never a partial one."""
    path = Path(path)
    header = {"format": STATE_FORMAT, "config": dataclasses.asdict(cfg), "meta": meta or {}}
    arrays = {k: np.asarray(v) for k, v in {**_fields(parts), **_fields(state)}.items()}
    return atomic.write_npz(path, {"header": np.asarray(json.dumps(header)), **arrays}, sync_dir=True)


def _fields(x) -> dict:
    return {f.name: getattr(x, f.name) for f in dataclasses.fields(x)}


def load_state(path: str | os.PathLike) -> tuple[OnlineConfig, BandParts, OnlineState, dict]:
    """What :func:`save_state` wrote: (config, parts, state, meta). One-line OnlineStateError if the
    file is missing, not an online state, or inconsistent."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            arrays = {k: np.asarray(z[k]) for k in _ARRAYS}
    except FileNotFoundError:
        raise OnlineStateError(f"{path}: no online calibration state there") from None
    except (OSError, ValueError, KeyError) as e:
        raise OnlineStateError(f"{path}: not a readable online calibration state ({type(e).__name__}: {e})") from None
    if not isinstance(header, dict) or header.get("format") != STATE_FORMAT:
        raise OnlineStateError(f"{path}: format {header.get('format') if isinstance(header, dict) else None!r}, "
                               f"expected {STATE_FORMAT!r}")
    try:
        cfg = OnlineConfig(**header["config"])
    except (TypeError, KeyError) as e:
        raise OnlineStateError(f"{path}: bad online config ({e})") from None
    slots = arrays["level"].shape
    if arrays["mean"].shape != arrays["width"].shape or arrays["mean"].ndim != 1 or slots != (cfg.slots,) or any(
            arrays[k].shape != slots for k in ("successes", "false_alarms", "failures")):
        raise OnlineStateError(f"{path}: array shapes do not fit together (band {arrays['mean'].shape}, "
                               f"width {arrays['width'].shape}, {cfg.slots} slots, level {slots})")
    parts = BandParts(mean=jnp.asarray(arrays["mean"]), width=jnp.asarray(arrays["width"]),
                      ratios=jnp.asarray(arrays["ratios"]), alpha=jnp.asarray(arrays["alpha"]))
    state = OnlineState(level=jnp.asarray(arrays["level"]), successes=jnp.asarray(arrays["successes"]),
                        false_alarms=jnp.asarray(arrays["false_alarms"]), failures=jnp.asarray(arrays["failures"]),
                        episodes=jnp.asarray(arrays["episodes"]))
    return cfg, parts, state, header.get("meta", {})
