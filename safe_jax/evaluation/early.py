"""Early-detection metrics: how soon, and for which kinds of failure, a detector raises its alarm.

The headline ROC-AUC (:func:`safe_jax.evaluation.metrics.auc_at_task_horizon`) reads the max score at
T_task, the task's shortest rollout. A monitor is worth most when it alarms *early*, so:

* ROC-AUC at fixed fractions of the task horizon: the max of s_t over the first
  ``ceil(f · T_task)`` calls (at least one), for every f at once (vmapped). f = 1 is the headline.
* ROC-AUC at fixed policy calls c: the max over the first c calls, over the rollouts still
  running at call c (length ≥ c). A rollout that already ended is left out: LIBERO ends a rollout
  at success, so keeping the short ones would let "still running" alone separate the classes.
* Under a CP band (per α, vmapped over bands): the lead time of each failure with an event step
  (``event call − first flag call``; > 0 = the alarm came before the failure was certain), in
  policy calls and in seconds, and the TPR per failure mode (for the ``success`` mode, the FPR).

Pure jnp, static shapes (pad + mask): rollouts are rows of ``scores [n, t]`` with ``mask``; failure
modes are integer ids ``[n]`` (``-1`` = no mode, e.g. unlabelled), ``num_modes`` static.

How they join the evaluation: :func:`measure` is the one place a detector's scores on
one split part become an :class:`safe_jax.evaluation.seed_results.EarlyMetrics`, called by SAFE's
``evaluate._finish_seed`` and the baselines' ``selection.evaluate_selected`` alike. It reads each
rollout's ``failure_mode`` / ``failure_event_call`` from ``batch.meta`` (the rollout store is the
contract; the core names no simulator), with the mode list :func:`mode_names` derives from the
whole store, so every seed of a method lists the same modes; it measures the AUCs at
:data:`FRACTIONS` of the headline's T_task and at :data:`CALLS`, and, under the operating α's band
with the CP columns' strict rule, the per-mode flag rate and lead time. A store whose rollouts
carry no failure modes gets the AUCs and no per-mode block.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import dataclasses
import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int
import numpy as np

from safe_jax.evaluation import metrics
from safe_jax.evaluation.seed_results import EarlyMetrics
from safe_jax.method import conformal
from safe_jax.rollouts.store import RolloutBatch, StoreError
from safe_jax.shared.array_types import Band, Bands, Mask, PerRollout, RolloutMask, Scalar, Scores

FRACTIONS = (0.25, 0.5, 0.75, 1.0)
"""fractions of T_task the tables report"""
CALLS = (1, 3, 5, 10)
"""fixed policy calls the tables report (docs/organism.md's v1 figures are at these)"""
MODE_ORDER = ("success", "drop", "wrong_object", "knocked_over", "no_grasp", "timeout")
"""the order tables list failure modes in: success first, then the LIBERO labeller's modes in its
precedence order (the collector's label list, repeated here because the core must not import the
simulator side); any other name a store holds follows, sorted"""
NO_MODE = ("unlabelled",)
"""names that mean "no failure mode" (like a missing or null ``failure_mode``): id -1, in no mode's rate"""
SECONDS_PER_CALL = 0.25
"""LIBERO: one policy call per 5 replanned env steps at its 20 Hz control rate"""

Fractions = Float[ArrayLike, " f"]
Calls = Int[ArrayLike, " c"]
PerFraction = Float[Array, " f"]
PerCall = Float[Array, " c"]
Horizons = Int[Array, "f n"]
Lead = Float[Array, " n"]
PerMode = Float[Array, " m"]


def fraction_horizons(task_horizon: PerRollout, fractions: Fractions) -> Horizons:
    """[f, n]: the number of calls ``ceil(f · T_task)`` (at least 1) each rollout is read up to."""
    h = jnp.ceil(jnp.asarray(fractions, jnp.float32)[:, None] * jnp.asarray(task_horizon, jnp.float32)[None, :])
    return jnp.maximum(h, 1).astype(jnp.int32)


@jax.jit
def auc_at_fractions(scores: Scores, mask: Mask, labels: PerRollout, task_horizon: PerRollout,
                     fractions: Fractions, valid: RolloutMask | None = None) -> PerFraction:
    """ROC-AUC of max_{t < ceil(f·T_task)} s_t, one per fraction ``f`` (failure = positive)."""
    scores, mask = jnp.asarray(scores, jnp.float32), jnp.asarray(mask, bool)
    valid = jnp.ones(jnp.shape(labels), bool) if valid is None else jnp.asarray(valid, bool)
    horizons = fraction_horizons(task_horizon, fractions)
    return jax.vmap(lambda h: metrics.auc_at_task_horizon(scores, mask, labels, h, valid))(horizons)


@jax.jit
def auc_at_calls(scores: Scores, mask: Mask, labels: PerRollout, calls: Calls,
                 valid: RolloutMask | None = None) -> PerCall:
    """ROC-AUC of max_{t < c} s_t over the rollouts still running at call ``c`` (length ≥ c), per ``c``."""
    scores, mask = jnp.asarray(scores, jnp.float32), jnp.asarray(mask, bool)
    valid = jnp.ones(jnp.shape(labels), bool) if valid is None else jnp.asarray(valid, bool)
    lengths = mask.sum(-1)

    def one(c):
        horizon = jnp.full(lengths.shape, c, jnp.int32)
        return metrics.auc_at_task_horizon(scores, mask, labels, horizon, valid & (lengths >= c))

    return jax.vmap(one)(jnp.asarray(calls, jnp.int32))


def lead_calls(scores: Scores, mask: Mask, band: Band, event_call: PerRollout, *,
               rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE) -> Lead:
    """Per rollout, ``event_call − first flag`` in policy calls; NaN where there is no event
    (``event_call < 0``) or no flag. Positive: the alarm came that many calls before the event.
    ``rule``: :func:`safe_jax.method.conformal.flags`' (default the paper's s_t > δ_t, as the CP columns')."""
    first = conformal.first_flag(jnp.asarray(scores, jnp.float32), jnp.asarray(mask, bool), jnp.asarray(band),
                                 rule=rule)
    event = jnp.asarray(event_call, jnp.int32)
    return jnp.where((first >= 0) & (event >= 0), (event - first).astype(jnp.float32), jnp.nan)


def rate_by_mode(flagged: RolloutMask, mode: PerRollout, num_modes: int, valid: RolloutMask | None = None) -> PerMode:
    """[m]: fraction of the rollouts of each mode that were flagged (NaN for a mode with none).
    For failure modes this is the TPR per mode; for the success mode, the FPR."""
    mode = jnp.asarray(mode, jnp.int32)
    ok = (mode >= 0) if valid is None else (mode >= 0) & jnp.asarray(valid, bool)
    ids = jnp.where(ok, mode, num_modes)  # an extra bucket for rollouts without a mode, dropped below
    n = jax.ops.segment_sum(ok.astype(jnp.float32), ids, num_segments=num_modes + 1)[:num_modes]
    hit = jax.ops.segment_sum((ok & jnp.asarray(flagged, bool)).astype(jnp.float32), ids,
                              num_segments=num_modes + 1)[:num_modes]
    return jnp.where(n > 0, hit / jnp.maximum(n, 1.0), jnp.nan)


def mean_by_mode(values: Lead, mode: PerRollout, num_modes: int) -> PerMode:
    """[m]: mean of the finite ``values`` of each mode's rollouts (NaN where a mode has none)."""
    mode = jnp.asarray(mode, jnp.int32)
    ok = (mode >= 0) & jnp.isfinite(values)
    ids = jnp.where(ok, mode, num_modes)
    n = jax.ops.segment_sum(ok.astype(jnp.float32), ids, num_segments=num_modes + 1)[:num_modes]
    s = jax.ops.segment_sum(jnp.where(ok, values, 0.0), ids, num_segments=num_modes + 1)[:num_modes]
    return jnp.where(n > 0, s / jnp.maximum(n, 1.0), jnp.nan)


@functools.partial(jax.jit, static_argnames=("num_modes", "rule"))
def early_cp_metrics(scores: Scores, mask: Mask, bands: Bands, event_call: PerRollout, mode: PerRollout, *,
                     num_modes: int, seconds_per_call: float | Scalar,
                     rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE) -> dict[str, Array]:
    """Under each row of ``bands`` (one per α): per rollout ``lead_calls`` / ``lead_s`` [a, n], and per
    mode ``flag_rate`` (TPR per failure mode; FPR for success) [a, m], ``lead_calls_mean`` and
    ``lead_s_mean`` [a, m] (over the flagged rollouts with an event), ``flagged_before_event`` [a, m]
    (fraction of a mode's rollouts with an event whose first flag came at or before it). ``rule``
    as in :func:`safe_jax.evaluation.metrics.cp_metrics`, so these join its TPR/TNR columns under the same rule."""
    scores, mask = jnp.asarray(scores, jnp.float32), jnp.asarray(mask, bool)

    def one(band):
        lead = lead_calls(scores, mask, band, event_call, rule=rule)
        flagged = conformal.first_flag(scores, mask, band, rule=rule) >= 0
        has_event = jnp.asarray(event_call) >= 0
        return {
            "lead_calls": lead,
            "lead_s": lead * seconds_per_call,
            "flag_rate": rate_by_mode(flagged, mode, num_modes),
            "lead_calls_mean": mean_by_mode(lead, mode, num_modes),
            "lead_s_mean": mean_by_mode(lead * seconds_per_call, mode, num_modes),
            "flagged_before_event": rate_by_mode(lead >= 0, mode, num_modes, valid=has_event),
        }

    return jax.vmap(one)(jnp.asarray(bands, jnp.float32))


def _where(r: Mapping) -> str:
    return f"episode {r.get('key', '?')}"


def mode_names(records: Iterable[Mapping]) -> tuple[str, ...]:
    """The failure modes present in episode metadata, in :data:`MODE_ORDER` (others appended, sorted);
    () when no episode has one (a store from before failure modes were labelled)."""
    present = set()
    for r in records:
        mode = r.get("failure_mode")
        if mode is not None and not isinstance(mode, str):
            raise StoreError(f"{_where(r)}: failure_mode must be a string or null, got {mode!r}")
        if mode and mode not in NO_MODE:
            present.add(mode)
    return (*(m for m in MODE_ORDER if m in present), *sorted(present - set(MODE_ORDER)))


def encode_modes(records: Iterable[Mapping], names: Sequence[str]) -> tuple[PerRollout, PerRollout]:
    """(mode id [n], event call [n]) from episode metadata (``failure_mode``, ``failure_event_call``):
    the id is the mode's index in ``names``, -1 for a mode not in it or none; the event is -1 where absent."""
    ids, events = [], []
    for r in records:
        mode, event = r.get("failure_mode"), r.get("failure_event_call")
        if event is not None and (isinstance(event, bool) or not isinstance(event, int | np.integer) or event < 0):
            raise StoreError(f"{_where(r)}: failure_event_call must be a policy-call index >= 0 or null, "
                             f"got {event!r}")
        ids.append(names.index(mode) if mode in names else -1)
        events.append(-1 if event is None else int(event))
    return np.asarray(ids, np.int32), np.asarray(events, np.int32)


def measure(scores: Scores, part: RolloutBatch, task_horizon: PerRollout, band: Band | None, *,
            alpha: float | None,
            modes: Sequence[str], seconds_per_call: float = SECONDS_PER_CALL,
            fractions: Sequence[float] = FRACTIONS, calls: Sequence[int] = CALLS,
            rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE) -> EarlyMetrics:
    """One detector's early-detection metrics on one split part (``part``'s rows of ``scores``).

    ``task_horizon``: T_task of ``part``'s rollouts, the headline's (fraction 1 reproduces its AUC
    exactly). ``band``: the CP band of ``alpha`` (the operating point), flagged with the CP columns'
    ``rule`` (:func:`safe_jax.method.conformal.flags`); no band (too few successes to calibrate), no ``modes``
    or no metadata: the AUCs only."""
    s, mask, labels = jnp.asarray(scores, jnp.float32), jnp.asarray(part.mask), jnp.asarray(part.labels)
    as_floats = (lambda x: tuple(float(v) for v in np.asarray(x, np.float64).reshape(-1)))
    aucs = EarlyMetrics(
        fractions=tuple(float(f) for f in fractions), calls=tuple(int(c) for c in calls),
        auc_fraction=as_floats(auc_at_fractions(s, mask, labels, jnp.asarray(task_horizon),
                                                jnp.asarray(fractions, jnp.float32))),
        auc_call=as_floats(auc_at_calls(s, mask, labels, jnp.asarray(calls, jnp.int32))),
    )
    if band is None or alpha is None or not modes or len(part.meta) != part.num:
        return aucs
    ids, events = encode_modes(part.meta, modes)
    out = early_cp_metrics(s, mask, jnp.asarray(band, jnp.float32)[None], events, ids, num_modes=len(modes),
                           seconds_per_call=float(seconds_per_call), rule=rule)
    known = ids >= 0
    count = (lambda keep: tuple(int(c) for c in np.bincount(ids[keep], minlength=len(modes))))
    return dataclasses.replace(
        aucs, alpha=float(alpha), seconds_per_call=float(seconds_per_call), modes=tuple(modes),
        n_mode=count(known), n_event=count(known & (events >= 0)),
        flag_rate=as_floats(out["flag_rate"][0]), lead_calls=as_floats(out["lead_calls_mean"][0]),
        lead_s=as_floats(out["lead_s_mean"][0]), flagged_before_event=as_floats(out["flagged_before_event"][0]),
    )
