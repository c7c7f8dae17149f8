"""Monitor episodes of one client connection: the :class:`Session` state and the rules that start a new
episode (a fresh detector carry, ``safe/step`` from 0) or decide which episode a reported outcome is for.

A call starts an episode on

- an explicit boundary: a new ``safe/episode_id`` or ``safe/reset`` (a client that sends ids is in
  charge: the automatic rules below are off for its calls);
- a prompt change (openpi's LIBERO example runs task after task on one connection);
- an idle gap: more than ``idle_s`` between the previous reply and this request (the env reset between
  two episodes of the same task; see :data:`DEFAULT_EPISODE_IDLE_S`).

A client reports an episode's outcome with ``safe/outcome`` on its last call, or on the first call of the
next episode (a call that starts an episode reports the previous one). One outcome per episode counts; a
second one, or one before any episode, is logged and ignored.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import logging
import math
from typing import Any, NamedTuple

import numpy as np

from safe_jax.shared import wire

logger = logging.getLogger(__name__)

# Why 5 s: openpi's LIBERO example queries the policy every 5 env steps and renders every step. Within an
# episode a request follows the previous reply after those 5 rendered steps; between two episodes the gap
# adds the env reset that rebuilds the sim and 10 rendered "wait" steps that do not ask the policy. 5 s sits
# at the geometric middle of the two gaps seen in tests/test_pi05_serving.py (real simulator), with a
# margin on either side. The server's own inference time is not counted. A faster simulator narrows the
# gap: such a client should send episode ids (see the README).
DEFAULT_EPISODE_IDLE_S = 5.0


@dataclasses.dataclass
class Session:
    """Monitor state of one client: the current episode (id, prompt, index) and the detector carry."""

    episode_id: str | None = None
    state: Any = None
    name: str = "in-process"
    """who the session serves (the server sets the client's address): for the episode log lines"""
    episode: int = -1
    """index of the current episode on this connection (-1: none yet)"""
    prompt: str | None = None
    last_reply_t: float | None = None
    started_by: str = ""
    """why the current call started an episode ('' when it continues one)"""
    band: Any = None
    """with online calibration: the band the current episode is monitored with"""
    flagged: bool = False
    """any call of the current episode flagged by the detector (not by --on-monitor-error)"""
    reported: bool = False
    """the current episode's outcome has been reported"""
    last_actions: Any = None
    """with --on-flag halt: the previous reply's actions (the hold action keeps its gripper)"""
    scored_calls: int = 0
    """calls of the current episode whose score and threshold were finite"""
    max_score: float = -math.inf
    """the current episode's largest score so far (over its scored calls)"""
    max_margin: float = -math.inf
    """the current episode's largest score − threshold so far"""

    def scored(self, score, threshold) -> None:
        """One more scored call of the current episode (float32 arithmetic, as the offline statistics)."""
        score, threshold = np.float32(score), np.float32(threshold)
        self.scored_calls += 1
        self.max_score = max(self.max_score, float(score))
        self.max_margin = max(self.max_margin, float(score - threshold))


class Outcome(NamedTuple):
    """A reported episode outcome that counts."""

    success: bool
    reports_previous: bool
    """reported on the first call of an episode, so it is the previous episode's"""


def next_episode(session: Session, request: dict, prompt: str | None, arrived: float, *,
                 idle_s: float | None, init_state: Callable[[], Any] | None) -> None:
    """Decide whether this call starts an episode (see the module docstring) and set up its carry
    (``init_state``: the detector's initial carry, None without a detector that runs)."""
    episode_id = request.get(wire.EPISODE_ID)
    episode_id = None if episode_id is None else str(episode_id)
    reset = bool(np.asarray(request.get(wire.RESET, False)))
    why = ""
    if session.episode < 0:
        why = "first call"
    elif reset:
        why = wire.RESET
    elif episode_id is not None:
        if episode_id != session.episode_id:
            why = f"new {wire.EPISODE_ID}"
    elif prompt != session.prompt:
        why = "prompt changed"
    elif idle_s is not None and session.last_reply_t is not None and arrived - session.last_reply_t > idle_s:
        why = f"idle {arrived - session.last_reply_t:.1f} s > {idle_s:g} s"
    session.started_by = why
    if why:
        session.episode += 1
        session.flagged = False
        session.reported = False
        session.scored_calls, session.max_score, session.max_margin = 0, -math.inf, -math.inf
        session.state = init_state() if init_state is not None else None
    session.episode_id = episode_id
    session.prompt = prompt


def reported_outcome(session: Session, trial: Session, request: dict) -> Outcome | None:
    """The ``safe/outcome`` of ``request`` if it counts by the episode rules, else None (logged).
    ``session``: the state before this call; ``trial``: after :func:`next_episode` for it."""
    success = bool(np.asarray(request[wire.OUTCOME]))
    if trial.started_by:  # the first call of an episode reports the one before it
        if session.episode < 0 or session.reported:
            logger.warning("%s: %s on the first call of episode %d ignored: %s", session.name, wire.OUTCOME,
                           trial.episode, "no episode before it" if session.episode < 0 else
                           "the previous episode's outcome was already reported")
            return None
        return Outcome(success=success, reports_previous=True)
    if trial.reported:
        logger.warning("%s: a second %s for episode %d ignored", session.name, wire.OUTCOME, trial.episode)
        return None
    return Outcome(success=success, reports_previous=False)
