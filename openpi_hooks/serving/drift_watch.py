"""The monitored server's deployment-drift alarm: one state shared by every connection, updated as each episode ends.

    watch = DriftWatch.open(state_path, reference_path, monitor, delta=0.01)
    watch.finish(session)     # an episode ended: its statistic's p-value, the alarm's next step, an atomic save
    watch.status()            # what the server's GET /status returns under "drift"

An episode ends when the next one starts on its connection (any rule of :mod:`openpi_hooks.serving.episodes`)
or when its client closes the connection; one with no scored call (the detector never ran) is not counted.
The p-value is against the reference episodes and every earlier deployment episode, so on a deployment
exchangeable with the reference the power-mixture martingale reaches 1/δ with probability at most δ, however
long the server runs (:mod:`safe_jax.method.drift`); the Shiryaev–Roberts statistic beside it, for a change
after a long healthy stretch, alarms at ``change_arl`` (a healthy deployment: on average no sooner than that
many episodes). An alarm is a report (the log and the status), not a failed process: ``/healthz`` stays OK.
The state file is saved after every episode and loaded at start, so a restart continues the same path.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
import threading

import jax
import numpy as np

from openpi_hooks.serving.episodes import Session
from safe_jax.method import drift
from safe_jax.method.drift_files import (
    DetectorIdentity,
    DriftFileError,
    DriftReference,
    DriftState,
    Episode,
    load_reference,
    load_state,
    save_state,
)
from safe_jax.shared.json_types import to_json_types

logger = logging.getLogger(__name__)

DEFAULT_DELTA = 0.01
DEFAULT_CHANGE_ARL = 1000


class DriftWatch:
    def __init__(self, path: Path, reference: DriftReference, state: DriftState, stream: drift.Stream, *,
                 change_arl: float, reference_name: str = ""):
        self.path = Path(path)
        self.reference = reference
        self.change_arl = float(change_arl)
        self._reference_name = reference_name
        self._values = np.asarray(reference.values, np.float32)
        self._state = state
        self._stream = stream
        self._lock = threading.Lock()

    @classmethod
    def open(cls, path: str | Path, reference_path: str | Path, monitor, *, delta: float = DEFAULT_DELTA,
             change_arl: float = DEFAULT_CHANGE_ARL, seed: int = 0) -> DriftWatch:
        """The state saved at ``path`` (it must be of this reference and δ), or a new one written at once (a bad
        path fails at startup, not after the first episode). The reference must be of ``monitor``'s detector."""
        ref = load_reference(reference_path)
        why = ref.detector.mismatch(DetectorIdentity.of(monitor))
        if why is not None:
            served = monitor.source or "the served one"
            raise DriftFileError(f"{reference_path}: a reference of another detector than {served} ({why}); make it "
                                 "with `safe-jax audit --detector` of this one")
        path = Path(path)
        if path.exists():
            state, stream = load_state(path)
            if state.reference_sha256 != ref.sha256:
                raise DriftFileError(f"{path}: a drift state built on another reference than {reference_path}; "
                                     "start a new state file")
            if not math.isclose(state.delta, delta):
                raise DriftFileError(f"{path}: saved with δ = {state.delta:g}, asked for {delta:g}; drop the flag or "
                                     "start a new state file")
        else:
            state, stream = DriftState(reference_sha256=ref.sha256, delta=float(delta), seed=int(seed)), \
                drift.stream_init()
            save_state(path, state)
        return cls(path, ref, state, stream, change_arl=change_arl, reference_name=Path(reference_path).name)

    def statistic_of(self, session: Session) -> float:
        return session.max_score if self.reference.statistic == "max_score" else session.max_margin

    def finish(self, session: Session) -> Episode | None:
        """Count the session's current episode as finished (None, and nothing counted, if it had no scored call);
        saved before it returns, and if the save fails the state is unchanged."""
        if session.scored_calls == 0:
            return None
        z = np.float32(self.statistic_of(session))
        with self._lock:
            st = self._state
            n = len(st.episodes)
            before = np.concatenate([self._values, np.asarray([e.statistic for e in st.episodes], np.float32)])
            p = drift.pvalue(before, z, drift.tie_break(jax.random.key(st.seed), n))
            stream = drift.stream_update(self._stream, p)
            ep = Episode(statistic=float(z), flagged=bool(session.flagged), p=float(p),
                         log_martingale=float(drift.stream_log_martingale(stream)), log_sr=float(stream.log_sr))
            new = dataclasses.replace(st, episodes=(*st.episodes, ep))
            try:
                save_state(self.path, new)
            except OSError as e:
                raise DriftFileError(f"{self.path}: cannot save the drift state: {e.strerror or e}") from e
            alarmed_before = self._alarm_episode(st.episodes) is not None
            self._state, self._stream = new, stream
        logger.info("%s: drift: deployment episode %d: %s %.4g, p = %.3f, martingale 10^%.2f (alarm at %g)",
                    session.name, n, self.reference.statistic, ep.statistic, ep.p, ep.log_martingale / math.log(10),
                    1 / st.delta)
        if not alarmed_before and ep.log_martingale >= math.log(1 / st.delta):
            logger.warning("drift alarm after %d deployment episodes: the martingale reached 1/δ = %g, so this "
                           "deployment is not exchangeable with the reference %s (a healthy one alarms with "
                           "probability at most δ = %g)", n + 1, 1 / st.delta, self._reference_name, st.delta)
        return ep

    def _alarm_episode(self, episodes, *, change: bool = False) -> int | None:
        level = math.log(self.change_arl if change else 1 / self._state.delta)
        return next((i for i, e in enumerate(episodes) if (e.log_sr if change else e.log_martingale) >= level), None)

    def status(self) -> dict:
        """The alarm, the change-point statistic and the label-free success rate, as JSON types."""
        with self._lock:
            st = self._state
        eps = st.episodes
        n = len(eps)
        flagged = sum(e.flagged for e in eps)
        c = self.reference.counts
        sr = drift.success_rate_estimate(flagged, n, c.tp, c.failures, c.fp, c.successes)
        alarm, change = self._alarm_episode(eps), self._alarm_episode(eps, change=True)
        out = {
            "reference": self._reference_name, "statistic": self.reference.statistic,
            "reference_episodes": len(self.reference.values), "state": self.path.name, "episodes": n,
            "delta": st.delta,
            "martingale": {"log10": eps[-1].log_martingale / math.log(10) if eps else 0.0,
                           "alarm_at": 1 / st.delta, "alarm": alarm is not None, "alarm_episode": alarm},
            "change_point": {"log10": eps[-1].log_sr / math.log(10) if eps else None,
                             "alarm_at": self.change_arl, "alarm": change is not None, "alarm_episode": change},
            "flag_rate": flagged / n if n else None,
            "success_rate": dataclasses.asdict(sr),
            "last_episode": dataclasses.asdict(eps[-1]) if eps else None,
        }
        return to_json_types(out, nan_as_null=True)
