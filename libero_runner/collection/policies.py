"""The policies the collector can drive: anything with ``infer(obs: dict) -> dict``.

- :class:`WebsocketPolicy`: an openpi policy server (``ws://host:port``), connected with a bounded
  number of retries and a per-call timeout, and reconnected after the server drops a connection
  (openpi's server replies to an exception with its traceback and closes the socket).
- an openpi ``Policy`` loaded in-process from ``--policy.config`` / ``--policy.dir``.
- :class:`RandomPolicy` / ``zero``: cheap stand-ins that emit fake ``safe/feature/...`` keys, so
  the collection loop, the store and the CLI are testable without a model.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
from pathlib import Path
import time
from typing import Annotated, Any, Protocol

import numpy as np
import tyro

from openpi_hooks.models import kinds
from safe_jax.shared import wire
from safe_jax.shared.acting_options import DEFAULT_RULE, OnFlag, ResampleRule
from safe_jax.shared.errors import SafeJaxError


class Policy(Protocol):
    def infer(self, obs: dict) -> dict: ...


class PolicyError(SafeJaxError, RuntimeError):
    """One request failed (the server replied with an error, or dropped the connection)."""


class PolicyUnreachable(SafeJaxError, RuntimeError):
    """The policy server could not be reached within the configured retries."""


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """Which policy to run. ``--policy ws://host:port`` (a server), ``--policy random`` /
    ``--policy zero`` (no model, fake features: for tests), ``--policy tiny:pi0`` (a random-weight
    openpi model, in-process), ``--policy organism:DIR`` (a model organism trained here, e.g.
    ``organism:organisms/pi0``, in-process), or ``--policy.config NAME --policy.dir CHECKPOINT`` (an openpi
    policy loaded in this process)."""

    url: Annotated[str, tyro.conf.arg(aliases=("--policy",))] = "ws://127.0.0.1:8000"
    servers: str | None = None
    """several policy servers, 'host:port,host:port' (replaces the url): worker i talks to server i mod n"""
    api_key: str | None = None
    """the key of a server started with --api-key (default: $SAFE_JAX_API_KEY, the variable serve reads too)"""
    config: str | None = None
    """openpi training config name (e.g. pi0_libero), to load the policy in this process"""
    dir: str | None = None
    """its checkpoint directory"""
    # In-process only (a server has its own): openpi_hooks' feature / detector options, the collector's names for
    # fields of openpi_hooks.serving.factory.PolicyOptions (validated there, once).
    features: tuple[str, ...] | None = None
    """aggregated features to emit (unset: the model's, e.g. pi0/pre_velocity:hori=mean,diff=last)"""
    detector: str | None = None
    """SAFE detector checkpoint to run online (its scores are recorded as monitor/*)"""
    num_samples: int = 0
    """extra action samples per call (recorded as samples/actions)"""
    sample_temperature: float = 1.0
    """π0-FAST decoding temperature of those samples (the SAFE authors sampled at 0.5)"""
    on_flag: OnFlag = "report"
    """what the detector's flag does (needs --policy.detector): as `safe-jax serve --on-flag` (docs/acting.md)"""
    candidates: int = 0
    """K candidate chunks per call of --policy.on-flag resample"""
    resample_rule: ResampleRule = DEFAULT_RULE
    """--policy.on-flag resample's choice, as `safe-jax serve --resample-rule`"""
    # Connecting: attempts x (open timeout + backoff) bounds the wait for an absent server.
    connect_attempts: int = 5
    connect_timeout_s: float = 10.0
    retry_backoff_s: float = 2.0
    # A single inference call that takes longer than this is a failed request.
    infer_timeout_s: float = 300.0

    def server_urls(self) -> list[str]:
        """``--policy.servers`` as websocket urls; one clear error for a malformed entry."""
        urls = []
        for entry in (self.servers or "").split(","):
            entry = entry.strip()
            host, _, port = entry.removeprefix("ws://").rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ValueError(f"--policy.servers entry {entry!r} is not host:port (in {self.servers!r})")
            urls.append(f"ws://{host}:{port}")
        return urls

    def for_worker(self, index: int) -> PolicySpec:
        """The spec worker ``index`` runs: its share of ``--policy.servers`` (round robin), else this one."""
        if not self.servers:
            return self
        urls = self.server_urls()
        return dataclasses.replace(self, url=urls[index % len(urls)], servers=None)

    def describe(self) -> str:
        if self.config or self.dir:
            return f"in-process openpi config={self.config} dir={self.dir}"
        return self.url


def make_policy(spec: PolicySpec) -> Policy:
    spec = spec.for_worker(0)  # a single process talks to the first of --policy.servers
    if spec.config or spec.dir:
        if not (spec.config and spec.dir):
            raise ValueError("an in-process policy needs both --policy.config and --policy.dir")
        return _in_process_policy(spec, checkpoint=(spec.config, spec.dir))
    url = spec.url
    if url.startswith(("ws://", "wss://")):
        return WebsocketPolicy(
            url,
            api_key=spec.api_key if spec.api_key is not None else os.environ.get(wire.API_KEY_ENV) or None,
            attempts=spec.connect_attempts,
            open_timeout_s=spec.connect_timeout_s,
            backoff_s=spec.retry_backoff_s,
            infer_timeout_s=spec.infer_timeout_s,
        )
    if url in ("random", "zero"):
        return RandomPolicy(zero=url == "zero")
    if url.startswith("tiny:"):  # a random-weight openpi model of the real classes, in-process
        return _in_process_policy(spec, tiny=url[len("tiny:"):])
    if url.startswith("organism:"):
        return _in_process_policy(spec, organism=url[len("organism:"):])
    tiny = ", ".join(f"'tiny:{name}'" for name in kinds.STOCK_NAMES)
    raise ValueError(f"unknown policy {url!r}: use ws://host:port, 'random', 'zero', {tiny}, 'organism:DIR', or "
                     "--policy.config/--policy.dir")


def _in_process_policy(spec: PolicySpec, *, checkpoint: tuple[str, str] | None = None, tiny: str | None = None,
                       organism: str | None = None):
    """The same feature-emitting (optionally monitored) policy the server wraps, built in this process by the
    one composition root (:func:`openpi_hooks.serving.factory.build`)."""
    from openpi_hooks.serving import factory

    if tiny is not None:
        if tiny not in kinds.STOCK_NAMES:
            raise ValueError(f"unknown tiny model {tiny!r}; expected " + " or ".join(
                ", ".join(f"tiny:{name}" for name in kinds.STOCK_NAMES).rsplit(", ", 1)))
        which = factory.Tiny(model=tiny)
    elif organism is not None:
        which = factory.Organism(dir=Path(organism))
    else:
        which = factory.Checkpoint(config=checkpoint[0], dir=checkpoint[1])
    return factory.build(factory.PolicyOptions(
        policy=which, features=spec.features, num_samples=spec.num_samples, sample_temperature=spec.sample_temperature,
        detector=None if spec.detector is None else Path(spec.detector),
        on_flag=spec.on_flag, candidates=spec.candidates, resample_rule=spec.resample_rule))


# ----------------------------------------------------------------------------- websocket


class WebsocketPolicy:
    """An openpi websocket policy server, with bounded connection retries and reconnection."""

    def __init__(
        self,
        url: str,
        *,
        api_key: str | None = None,
        attempts: int = 5,
        open_timeout_s: float = 10.0,
        backoff_s: float = 2.0,
        infer_timeout_s: float = 300.0,
    ):
        from openpi_client import msgpack_numpy

        if attempts < 1:
            raise ValueError(f"connect attempts must be >= 1, got {attempts}")
        self.url = url
        self._headers = {wire.AUTH_HEADER: wire.auth_value(api_key)} if api_key else None
        self._attempts = attempts
        self._open_timeout_s = open_timeout_s
        self._backoff_s = backoff_s
        self._infer_timeout_s = infer_timeout_s
        self._msgpack = msgpack_numpy
        self._packer = msgpack_numpy.Packer()
        self._ws = None
        self.metadata: dict = {}
        self._connect()

    def _connect(self) -> None:
        import websockets.sync.client

        last: Exception | None = None
        for attempt in range(self._attempts):
            if attempt:
                time.sleep(self._backoff_s * attempt)
            try:
                # Entered as a context manager (closed in close()): websockets >= 17.1 deprecates
                # holding a bare connect(), whose future default is a reconnecting iterator.
                ws = websockets.sync.client.connect(
                    self.url, compression=None, max_size=None, open_timeout=self._open_timeout_s,
                    additional_headers=self._headers,
                ).__enter__()
                self.metadata = self._msgpack.unpackb(ws.recv(timeout=self._open_timeout_s))
                self._ws = ws
                return
            except (OSError, TimeoutError, EOFError) as e:
                last = e
            except Exception as e:  # websockets' InvalidURI / InvalidHandshake / ConnectionClosed
                last = e
                if type(e).__name__ == "InvalidURI":
                    break
                if getattr(getattr(e, "response", None), "status_code", None) == 401:  # retrying cannot help
                    raise PolicyUnreachable(
                        f"the policy server at {self.url} refused the API key (HTTP 401): pass the server's "
                        f"--api-key as --policy.api-key or ${wire.API_KEY_ENV}"
                    ) from None
        raise PolicyUnreachable(
            f"could not connect to the policy server at {self.url} after {self._attempts} attempt(s) "
            f"({type(last).__name__}: {last}); is it running (e.g. `python -m openpi_hooks.serving.serve ...`)?"
        )

    def infer(self, obs: dict) -> dict:
        if self._ws is None:
            self._connect()
        try:
            self._ws.send(self._packer.pack(obs))
            reply = self._ws.recv(timeout=self._infer_timeout_s)
        except TimeoutError:
            self.close()
            raise PolicyError(f"the server at {self.url} did not answer within {self._infer_timeout_s} s") from None
        except Exception as e:  # ConnectionClosed and friends: reconnect on the next call
            self.close()
            raise PolicyError(f"connection to {self.url} lost ({type(e).__name__}: {e})") from None
        if isinstance(reply, str):
            # openpi's server sends its traceback as text, then closes the connection.
            self.close()
            raise PolicyError(f"the server reported an error:\n{reply.strip()}")
        return self._msgpack.unpackb(reply)

    def close(self) -> None:
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):
                ws.close()


# ----------------------------------------------------------------------------- stand-ins


def _stable_seed(text: str) -> int:
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


class RandomPolicy:
    """Random (or all-zero) action chunks plus fake features computed from the request.

    Deterministic per ``safe/episode_id`` prefix (the part before the attempt suffix), so a
    resumed collection reproduces an uninterrupted one exactly. The fake features are real
    functions of the observation (state and image statistics), so they change along an episode.
    """

    FEATURE = "test/obs_stats:raw"

    def __init__(self, *, zero: bool = False, action_horizon: int = 10, action_dim: int = 7, scale: float = 0.5):
        self.zero = zero
        self.action_horizon = action_horizon
        self.action_dim = action_dim
        self.scale = scale
        self._rng = np.random.default_rng(0)
        self._episode = None
        self.calls = 0

    def infer(self, obs: dict) -> dict:
        self.calls += 1
        episode = str(obs.get(wire.EPISODE_ID, "")).split("#")[0]
        if episode != self._episode:
            self._episode = episode
            self._rng = np.random.default_rng(_stable_seed(episode))
        horizon, dim = self.action_horizon, self.action_dim
        if self.zero:
            actions = np.zeros((horizon, dim), np.float32)
            actions[:, -1] = -1.0
        else:
            actions = self._rng.uniform(-self.scale, self.scale, (horizon, dim)).astype(np.float32)
            actions[:, -1] = np.where(self._rng.random(horizon) < 0.5, -1.0, 1.0)
        reply: dict[str, Any] = {"actions": actions}
        if obs.get(wire.RETURN_FEATURES):
            state = np.asarray(obs["observation/state"], np.float32)
            img = np.asarray(obs["observation/image"], np.float32) / 255.0
            wrist = np.asarray(obs["observation/wrist_image"], np.float32) / 255.0
            stats = np.array([img.mean(), img.std(), wrist.mean(), wrist.std()], np.float32)
            reply[wire.feature_key(self.FEATURE)] = np.concatenate([state, stats])
        return reply
