"""What the monitored policy does when the detector flags (``--on-flag``):

- ``report`` (default): nothing but the ``safe/flag`` of the reply;
- ``resample`` (``--candidates K``, ``--resample-rule``): the call draws K candidate chunks in its one
  compiled step, scores each from the current detector state and sends the chosen one
  (:mod:`safe_jax.method.acting`); the reply adds ``safe/acting/chosen`` and ``safe/acting/scores``;
- ``halt``: from the first flag of an episode on, every reply says ``safe/halt`` True and, where the
  environment defines one, carries ``safe/hold_action``; the server goes on serving a client that
  ignores it, and logs the halt once per episode.

The hold action of LIBERO's 7-D actions (6 OSC_POSE deltas + gripper): zero deltas and the gripper
command unchanged from the last executed action. The server does not see which rows of its previous
chunk the client executed; it takes the gripper of that chunk's first row (the one row every client
executes), or −1 (open: LIBERO's settle action) when the episode has had no chunk yet. A client that
knows its last executed action builds the hold with :func:`libero_hold` itself. A halt follows the
detector's own flags (``Session.flagged``), not a ``--on-monitor-error`` flag.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import logging
from typing import Any

import numpy as np

from safe_jax.shared import wire
from safe_jax.shared.acting_options import DEFAULT_RULE, ON_FLAG_CHOICES, RESAMPLE_RULES, OnFlag, ResampleRule
from safe_jax.shared.errors import ConfigError

logger = logging.getLogger(__name__)

LIBERO_ACTION_DIM = 7
LIBERO_OPEN_GRIPPER = -1.0  # the gripper command of LIBERO's settle (dummy) action

Hold = Callable[[np.ndarray | None, int], np.ndarray]


@dataclasses.dataclass(frozen=True)
class OnFlagConfig:
    mode: OnFlag = "report"
    candidates: int = 0
    """K of ``resample`` (>= 2); 0 otherwise"""
    rule: ResampleRule = DEFAULT_RULE

    def __post_init__(self):
        check_options(self.mode, self.candidates, self.rule, has_detector=True)


def check_options(mode: str, candidates: int, rule: str, *, has_detector: bool) -> None:
    """The checks that need no model: one-line :class:`ConfigError` s."""
    if mode not in ON_FLAG_CHOICES:
        raise ConfigError(f"--on-flag must be one of {ON_FLAG_CHOICES}, got {mode!r}")
    if rule not in RESAMPLE_RULES:
        raise ConfigError(f"--resample-rule must be one of {RESAMPLE_RULES}, got {rule!r}")
    if mode == "resample" and candidates < 2:
        raise ConfigError(f"--on-flag resample needs --candidates K >= 2 (K=0 or 1 leaves nothing to choose), "
                          f"got {candidates}")
    if mode != "resample" and candidates:
        raise ConfigError(f"--candidates {candidates} is only for --on-flag resample (got --on-flag {mode})")
    if mode != "report" and not has_detector:
        raise ConfigError(f"--on-flag {mode} needs --detector (it acts on the detector's flag)")


def check_policy(config: OnFlagConfig, *, kind, model, sample_kwargs: dict[str, Any]) -> None:
    """The check that needs the model: resample refuses a policy that cannot draw K different chunks (``kind``:
    the model's :class:`~openpi_hooks.models.kinds.ModelKind`, which knows why it cannot)."""
    if config.mode == "resample":
        why = kind.cannot_sample(model, sample_kwargs)
        if why:
            raise ConfigError(f"--on-flag resample: {why}")


def libero_hold(last_action: np.ndarray | None, horizon: int) -> np.ndarray:
    """[horizon, 7]: zero OSC_POSE deltas, the gripper of ``last_action`` (open when None)."""
    hold = np.zeros((horizon, LIBERO_ACTION_DIM), np.float32)
    hold[:, -1] = LIBERO_OPEN_GRIPPER if last_action is None else float(np.asarray(last_action)[-1])
    return hold


def hold_for(output_transform) -> Hold | None:
    """The hold action of the policy's environment, or None where none is defined (LIBERO: its outputs)."""
    from openpi.policies import libero_policy

    transforms = getattr(output_transform, "transforms", (output_transform,))
    if any(isinstance(t, libero_policy.LiberoOutputs) for t in transforms):
        return libero_hold
    return None


class Halts:
    """The ``halt`` mode's reply keys and its once-per-episode log line."""

    def __init__(self, hold: Hold | None):
        self.hold = hold

    def reply_keys(self, session, *, newly_flagged: bool, previous_actions: np.ndarray | None,
                   actions: np.ndarray) -> dict[str, Any]:
        """``session``: after this call; ``newly_flagged``: its first flag of the episode is this call's;
        ``previous_actions``: the episode's previous chunk (None at its first call)."""
        keys: dict[str, Any] = {wire.HALT: np.bool_(session.flagged)}
        if not session.flagged:
            return keys
        if newly_flagged:
            logger.warning("%s: episode %d halted: the detector flagged (--on-flag halt); replies carry %s",
                           session.name, session.episode, wire.HALT)
        if self.hold is not None:
            last = None if previous_actions is None else previous_actions[0]
            keys[wire.HOLD_ACTION] = self.hold(last, int(np.asarray(actions).shape[0]))
        return keys


def candidate_keys(out: dict) -> dict[str, Any]:
    """The ``resample`` mode's reply keys from the step's (host) outputs."""
    return {wire.ACTING_CHOSEN: np.int32(out["acting"]["chosen"]),
            wire.ACTING_SCORES: np.asarray(out["acting"]["scores"], np.float32)}
