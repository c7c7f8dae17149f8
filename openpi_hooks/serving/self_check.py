"""The start-up self-check of ``safe-jax serve``: refuse to serve a monitored policy that would not
answer what openpi's own ``Policy.infer`` answers, or whose detector cannot run on it.

1. the sampler: a model class overriding ``sample_actions`` would be bypassed by the hooks (they
   re-implement openpi's loop), unless the class declares its override hook-compatible
   (:data:`~openpi_hooks.serving.sampler_check.HOOK_COMPATIBLE`, e.g. one that only changes a default);
   the monitored policy itself refuses such a model when it is built;
2. the detector: its feature name, model kind and dimension must fit the policy;
3. the actions: one example observation through openpi's ``Policy.infer`` and through the hooked
   path with the same RNG key must give identical actions (catches a changed ``sample_actions``
   whose signature did not change). Both RNGs are restored afterwards, so serving starts where
   openpi's own server would. A ``--on-flag resample`` policy sends the chosen one of K candidates,
   so its plain sampler (the one the candidates are drawn with) is compared, in a features-only twin.
"""

from __future__ import annotations

import logging

import jax
import numpy as np

from openpi_hooks.models import jax_cache, openpi_policy
from openpi_hooks.serving.episodes import Session
from openpi_hooks.serving.policy import MonitoredPolicy
from openpi_hooks.serving.sampler_check import HOOK_COMPATIBLE, SelfCheckError, check_sampler

__all__ = ["HOOK_COMPATIBLE", "SelfCheckError", "check_actions", "check_detector", "check_sampler", "run"]

logger = logging.getLogger(__name__)


def check_detector(policy: MonitoredPolicy) -> None:
    if policy.monitor is not None and policy.monitor_error:
        raise SelfCheckError(f"detector does not fit this policy: {policy.monitor_error}")


def check_actions(policy: MonitoredPolicy, example: dict) -> float:
    """Run ``example`` through both paths with the same key; raise unless the actions are identical.
    Returns the max |Δ| (0.0)."""
    if policy.on_flag.mode == "resample":
        policy = MonitoredPolicy(policy.base_policy, features=policy.feature_set.names)
    base = policy.base_policy
    base_rng, hooked_rng = openpi_policy.rng(base), policy.rng
    try:
        # openpi's path compiled with the persistent cache off: JAX 0.5.3's cache can hand openpi's own
        # Policy.infer a loaded executable that returns other actions while the hooked path is
        # unaffected, which would fail this check spuriously
        with jax_cache.persistent_cache_disabled():
            want = np.asarray(base.infer(dict(example))["actions"])
        policy.rng = base_rng
        got = np.asarray(policy.infer(dict(example), session=Session(name="self-check"))["actions"])
    finally:
        openpi_policy.set_rng(base, base_rng)
        policy.rng = hooked_rng
    if want.shape != got.shape:
        raise SelfCheckError(f"self-check: hooked actions have shape {got.shape}, openpi's Policy.infer {want.shape}")
    delta = float(np.max(np.abs(want.astype(np.float64) - got.astype(np.float64)))) if want.size else 0.0
    if not np.array_equal(want, got):
        raise SelfCheckError(
            f"self-check: the monitored sampler's actions differ from openpi's Policy.infer by up to {delta:.3g} for "
            "the same RNG key: the installed openpi's sampler changed in behaviour; update openpi_hooks"
        )
    return delta


def run(policy: MonitoredPolicy, example: dict | None) -> None:
    """All checks (``example``: None skips the actions check, with a warning)."""
    check_sampler(policy.model)
    check_detector(policy)
    if example is None:
        logger.warning("self-check: no example observation for this policy's inputs; actions not compared")
        return
    check_actions(policy, example)
    logger.info("self-check passed: actions identical to openpi's Policy.infer (%s)", jax.default_backend())
