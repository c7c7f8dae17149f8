"""A monitored openpi policy: one jitted call per inference does sampling with features, on-device
aggregation, the detector's streaming step and the comparison with the CP band.

    policy = MonitoredPolicy(openpi_policy, monitor=load_monitor(DETECTOR))   # or monitor=None: collection
    out = policy.infer(obs)                      # openpi's outputs + safe/* keys (numpy float32 / bool / int32 / str)

Its parts: the jitted step (:mod:`~openpi_hooks.serving.fused_step`), the request checks
(:mod:`~openpi_hooks.serving.request_checks`), the episodes of a client (:mod:`~openpi_hooks.serving.episodes`),
online calibration (:mod:`~openpi_hooks.serving.online_episodes`) and the reply
(:mod:`~openpi_hooks.serving.replies`). Monitor state lives in a :class:`Session`: one per client
connection (the server makes them). Each new episode is logged with its reason; the reply's
``safe/episode`` counts the episodes of the connection (0 for the first) and ``safe/episode_start`` says
why this call started one ('' when it continues one).

Fail-safe: if the detector cannot run (a non-finite feature at this call, or a detector whose feature /
dimension this model cannot produce) the reply still has the actions, ``safe/error`` says why and
``safe/flag`` is ``on_monitor_error == "flag"``.

What it does on a flag (report, resample among K candidates, halt): :mod:`~openpi_hooks.serving.on_flag`.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import logging
import threading
import time
from typing import Any, Literal

import jax
import jax.numpy as jnp
from jaxtyping import Float
import numpy as np
from openpi.models import model as _model
from openpi.policies import policy as _policy

from openpi_hooks.models import features as hook_features
from openpi_hooks.models import kinds, openpi_policy
from openpi_hooks.serving import fused_step
from openpi_hooks.serving.drift_watch import DriftWatch
from openpi_hooks.serving.episodes import DEFAULT_EPISODE_IDLE_S, Session, next_episode
from openpi_hooks.serving.on_flag import Halts, OnFlagConfig, candidate_keys, check_policy, hold_for
from openpi_hooks.serving.online_band import OnlineBand
from openpi_hooks.serving.online_episodes import OnlineEpisodes
from openpi_hooks.serving.replies import Replies, public_detector_metadata
from openpi_hooks.serving.request_checks import (
    InputSignature,
    ObservationError,
    check_keys,
    check_request,
    prompt_of,
    transform_inputs,
)
from openpi_hooks.serving.sampler_check import check_sampler
from safe_jax.shared import wire
from safe_jax.shared.errors import ConfigError

__all__ = ["DEFAULT_EPISODE_IDLE_S", "MonitoredPolicy", "ObservationError", "OnError", "Session"]

logger = logging.getLogger(__name__)

OnError = Literal["flag", "ignore"]


class MonitoredPolicy(_policy.BasePolicy):
    def __init__(
        self,
        policy: _policy.Policy,
        *,
        monitor=None,
        features: tuple[str, ...] | None = None,
        on_monitor_error: OnError = "flag",
        num_samples: int = 0,
        sample_temperature: float = 1.0,
        entropy_vocab: fused_step.EntropyVocab = "full",
        episode_idle_s: float | None = DEFAULT_EPISODE_IDLE_S,
        clock: Callable[[], float] = time.monotonic,
        online: OnlineBand | None = None,
        on_flag: OnFlagConfig | None = None,
        drift: DriftWatch | None = None,
    ):
        """``episode_idle_s``: an idle gap longer than this starts a new episode (None: never);
        ``clock``: the time source of that rule (tests pass a fake one); ``online``: the band state
        that reported outcomes update (needs a monitor); ``on_flag``: what a flag does (default: report);
        ``drift``: the deployment-drift alarm each finished episode updates (needs a monitor)."""
        parts = openpi_policy.parts(policy)  # openpi's private attributes, read in one place
        if on_monitor_error not in ("flag", "ignore"):
            raise ValueError(f"on_monitor_error must be 'flag' or 'ignore', got {on_monitor_error!r}")
        if num_samples < 0:
            raise ValueError(f"num_samples must be >= 0, got {num_samples}")
        if episode_idle_s is not None and not episode_idle_s > 0:
            raise ValueError(f"episode_idle_s must be > 0 (or None: no idle rule), got {episode_idle_s}")
        self.episode_idle_s = episode_idle_s
        self._clock = clock
        # one call at a time: infer advances the policy RNG and the compile bookkeeping (the server
        # runs inference on worker threads)
        self._lock = threading.Lock()
        self.base_policy = policy
        """the wrapped openpi ``Policy`` (its transforms and metadata are used as they are)"""
        self.model = model = parts.model
        """the openpi model it samples"""
        self.model_kind = kinds.for_model(model)
        """the model's kind adapter (:mod:`openpi_hooks.models.kinds`)"""
        self.kind = self.model_kind.name
        check_sampler(model)  # an overridden sample_actions would be silently bypassed
        sample_kwargs = self.model_kind.sampling_kwargs(model, parts.sample_kwargs)
        self.rng = openpi_policy.rng(policy)
        """the sampling key: each call splits it (the self-check sets it to compare with openpi)"""
        self._base_rng = self.rng  # reseed() derives every episode's stream from it
        flag_on_error = on_monitor_error == "flag"
        self.on_monitor_error = on_monitor_error
        self.num_samples = int(num_samples)
        sampler_options = self.model_kind.sampler_options(model, parts.output_transform, entropy_vocab)
        self.feature_set = hook_features.FeatureSet.create(self.model_kind, features,
                                                           self.model_kind.feature_width(model))
        self.monitor = monitor
        self.monitor_error = ""  # a static reason the detector cannot run on this model ("" when it can)
        if monitor is not None:
            self.feature_set, self.monitor_error = fused_step.detector_fit(monitor, self.feature_set)
            if self.monitor_error:
                logger.error("detector disabled: %s (replies carry safe/error)", self.monitor_error)
        running = monitor if monitor is not None and not self.monitor_error else None
        self._running_monitor = running
        if online is not None and monitor is None:
            raise ValueError("online calibration needs a monitor (a detector)")
        self.online = online
        if drift is not None and running is None:
            raise ConfigError("the drift alarm needs a detector that runs on this model"
                              + (f" ({self.monitor_error})" if self.monitor_error else ""))
        if drift is not None and online is not None and drift.reference.statistic == "margin":
            raise ConfigError("a 'margin' drift reference measures scores against the checkpoint's band, which "
                              "online calibration moves: make the reference with --statistic max_score")
        self.drift = drift
        self._online_episodes = OnlineEpisodes(online, running, monitor_error=self.monitor_error)
        self._input_transform = parts.input_transform
        self._replies = Replies(output_transform=parts.output_transform, monitor=monitor,
                                monitor_error=self.monitor_error, flag_on_error=flag_on_error)
        self.input_signature = InputSignature()
        self._default_session = Session()
        self.sample_temperature = float(sample_temperature)
        self.on_flag = OnFlagConfig() if on_flag is None else on_flag
        if self.on_flag.mode != "report" and running is None:
            raise ConfigError(f"--on-flag {self.on_flag.mode} needs a detector that runs on this model"
                              + (f" ({self.monitor_error})" if self.monitor_error else ""))
        check_policy(self.on_flag, kind=self.model_kind, model=model, sample_kwargs=sample_kwargs)
        self._halts = Halts(hold_for(parts.output_transform)) if self.on_flag.mode == "halt" else None
        self._step = fused_step.FusedStep(
            model, kind=self.model_kind, sample_kwargs=sample_kwargs, sampler_options=sampler_options,
            feature_set=self.feature_set, num_samples=self.num_samples, temperature=self.sample_temperature,
            monitor=running, flag_on_error=flag_on_error,
            candidates=self.on_flag.candidates, resample_rule=self.on_flag.rule,
        )

    def reseed(self, episode_seed: int) -> None:
        """Restart the sampling noise from ``fold_in(policy seed, episode_seed)``.

        Without it the noise is one stream per process, so an episode's actions depend on
        which episodes this process ran before it; the in-process collector calls this at
        each episode start, so a resumed or sharded collection reproduces an uninterrupted one."""
        self.rng = jax.random.fold_in(self._base_rng, int(episode_seed))

    @property
    def jitted_step(self):
        """The one compiled call behind :meth:`infer`: ``(model_state, rng, observation,
        monitor_params, monitor_state, noise) -> (outputs, new_monitor_state)`` (sampling,
        features, aggregation and, with a monitor, the detector step and band compare). For
        benchmarks that time the device work without the host-side transforms."""
        return self._step.jitted

    @property
    def model_state(self):
        """The model's nnx state, the first argument of :attr:`jitted_step`."""
        return self._step.model_state

    @property
    def metadata(self) -> dict[str, Any]:
        return {
            **self.base_policy.metadata,
            wire.META_DETECTOR: public_detector_metadata(self.monitor.metadata()) if self.monitor is not None
            else None,
            wire.META_DETECTOR_ERROR: self.monitor_error,
            wire.META_FEATURES: list(self.feature_set.names),
            wire.META_FEATURE_DIMS: self.feature_set.dims(),
            wire.META_ON_MONITOR_ERROR: self.on_monitor_error,
            wire.META_NUM_SAMPLES: self.num_samples,
            wire.META_SAMPLE_TEMPERATURE: self.sample_temperature,
            wire.META_MODEL: self.kind,
            wire.META_ONLINE: self.online.metadata() if self.online is not None else None,
            wire.META_DRIFT: self.drift is not None,
            wire.META_ON_FLAG: {"mode": self.on_flag.mode, "candidates": self.on_flag.candidates,
                                "rule": self.on_flag.rule,
                                "hold": self._halts is not None and self._halts.hold is not None},
        }

    def new_session(self) -> Session:
        return Session()

    def end_session(self, session: Session) -> None:
        """Its client is gone: its current episode has ended (the server calls this when a connection closes)."""
        if self.drift is not None:
            self.drift.finish(session)
            session.scored_calls = 0  # counted once

    def reset(self) -> None:
        self.end_session(self._default_session)
        self._default_session = Session()

    def status(self) -> dict[str, Any]:
        """What the server's ``GET /status`` returns: the drift alarm and the online band state (None when off)."""
        return {"model": self.kind,
                "detector": public_detector_metadata(self.monitor.metadata()) if self.monitor is not None else None,
                "detector_error": self.monitor_error,
                "drift": self.drift.status() if self.drift is not None else None,
                "online": self.online.metadata() if self.online is not None else None}

    def clock(self) -> float:
        """The time source of the idle-gap rule."""
        return self._clock()

    def infer(  # type: ignore[override]
        self, obs: dict, *, session: Session | None = None,
        noise: Float[np.ndarray, "*b h a"] | None = None,
        arrived: float | None = None,
    ) -> dict:
        """openpi's outputs for ``obs`` plus the ``safe/*`` reply keys; ``noise`` (π0 only): the flow's
        starting noise [H, a] (or [1, H, a]) instead of a draw from the policy's RNG; ``arrived``: when
        the request arrived, on :meth:`clock` (default: now), so time spent queued behind another
        client's call does not count as this client's idle gap."""
        session = self._default_session if session is None else session
        arrived = self._clock() if arrived is None else arrived
        with self._lock:
            return self._infer(obs, session, noise, arrived)

    def _infer(self, obs, session: Session, noise, arrived: float) -> dict:
        if not isinstance(obs, dict):
            raise ObservationError(f"observation must be a dict, got {type(obs).__name__}")
        check_keys(obs)
        request = {k: obs[k] for k in wire.REQUEST_KEYS if k in obs}
        check_request(request)
        obs = {k: v for k, v in obs.items() if not wire.is_safe_key(k)}
        prompt = prompt_of(obs)
        inputs = transform_inputs(obs, self._input_transform)
        signature = self.input_signature.check(inputs)
        self.rng, sample_rng = jax.random.split(self.rng)
        if noise is not None:
            if not self.model_kind.takes_noise:
                raise ObservationError("noise= is only understood by π0 / π0.5 models")
            noise = jnp.asarray(noise)
            noise = noise[None] if noise.ndim == 2 else noise
        observation = _model.Observation.from_dict(inputs)

        # decided on a copy: a call that fails below leaves the session as it was
        trial = dataclasses.replace(session)
        running = self._running_monitor
        next_episode(trial, request, prompt, arrived, idle_s=self.episode_idle_s,
                     init_state=running.init_state if running is not None else None)
        outcome = self._online_episodes.outcome(session, trial, request)
        monitor_params = self._online_episodes.monitor_params(session, trial, outcome)
        monitor_state = trial.state if running is not None else None

        start = time.monotonic()
        out, new_state = self._step(sample_rng, observation, monitor_params, monitor_state, noise)
        out = jax.device_get(out)
        model_ms = (time.monotonic() - start) * 1000
        self.input_signature.fix(signature)
        if trial.started_by:
            logger.info("%s: episode %d starts (%s)", session.name, trial.episode, trial.started_by)
        flagged_before = trial.flagged
        if running is not None:
            trial.state = new_state
            metrics = out["monitor"]
            trial.flagged = trial.flagged or bool(metrics["flag"] & metrics["valid"] & metrics["finite"])
            if metrics["valid"] & metrics["finite"]:
                trial.scored(metrics["score"], metrics["threshold"])
        self._online_episodes.record(outcome, session, trial)
        if trial.started_by and self.drift is not None:
            self.drift.finish(session)  # the episode before this call's (a failed save fails the call)
        trial.last_reply_t = self._clock()
        previous_actions = None if trial.started_by else session.last_actions
        for f in dataclasses.fields(Session):
            setattr(session, f.name, getattr(trial, f.name))
        extra = self._online_episodes.reply_keys()
        if "acting" in out:
            extra = {**extra, **candidate_keys(out)}
        reply = self._replies.assemble(out, inputs, request, model_ms=model_ms, session=session, extra=extra)
        if self._halts is not None:
            reply.update(self._halts.reply_keys(session, newly_flagged=session.flagged and not flagged_before,
                                                previous_actions=previous_actions, actions=reply["actions"]))
            session.last_actions = np.asarray(reply["actions"])
        return reply
