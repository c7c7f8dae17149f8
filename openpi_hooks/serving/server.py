"""openpi's websocket policy protocol (metadata frame on connect, msgpack-numpy request/reply
frames, ``GET /healthz``), serving a :class:`~openpi_hooks.serving.policy.MonitoredPolicy`.

Differences from ``openpi.serving.websocket_policy_server.WebsocketPolicyServer`` (which this
subclasses, keeping its constructor and ``serve_forever``):

- every connection gets its own monitor :class:`~openpi_hooks.serving.episodes.Session` (episode rules in
  :mod:`openpi_hooks.serving.episodes`), so concurrent clients never share detector state;
- decoding, inference and encoding run on a worker thread, not on the event loop: a health check,
  a handshake or another client's frame is answered while a model call runs;
- ``api_key``: every request but ``/healthz`` must carry ``Authorization: Api-Key <key>`` (what
  ``openpi_client``'s ``api_key=`` sends), else HTTP 401 before the websocket handshake;
- ``max_message_mb`` caps a frame (the websocket library refuses a larger one with close code 1009
  before buffering it); browser pages (requests with an ``Origin`` header) are refused unless listed
  in ``allowed_origins``;
- a malformed frame or observation gets one text line (``"malformed observation: ..."``; the
  unmodified ``openpi_client`` raises it as a RuntimeError) and the connection stays open; an
  unexpected failure gets one line naming the exception type — never a traceback or a server path
  (the traceback goes to the server's log);
- :meth:`add_observer`: callables run after each reply, on their own thread (off the inference path);
- ``GET /status`` (API key as above): the policy's :meth:`~openpi_hooks.serving.policy.MonitoredPolicy.status`
  as JSON (the drift alarm, the online band state); a client's closed connection ends its last episode;
- ``port=0`` binds a free port, readable as :attr:`port` once :attr:`ready` is set;
- :meth:`drain`: a graceful stop (what ``safe-jax serve`` does on SIGTERM and SIGINT): calls in flight get
  their reply, then every connection is closed with 1001 (going away).
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
import concurrent.futures
import contextlib
import hmac
import http
import ipaddress
import itertools
import json
import logging
import threading
import time
from typing import Any

from openpi.serving import websocket_policy_server as _openpi_server
from openpi_client import msgpack_numpy
import websockets
import websockets.asyncio.server as _server
from websockets.frames import CloseCode

from openpi_hooks.serving.episodes import Session
from openpi_hooks.serving.policy import MonitoredPolicy
from openpi_hooks.serving.request_checks import ObservationError
from safe_jax.shared import wire

logger = logging.getLogger(__name__)

# The largest openpi observation: DROID/ALOHA send up to 4 uint8 camera images; 4 × 480×640×3 is 3.7 MB
# before msgpack; 16 MB leaves 4x margin (a raw float32 copy of the same images still fits).
DEFAULT_MAX_MESSAGE_MB = 16.0
# A request already on the socket when a drain starts counts as in flight: this pause lets the event loop hand
# it to its connection's handler before the idle connections are closed (loopback delivers in microseconds).
ARRIVAL_GRACE_S = 0.1
# After the drain's timeout: how long the 1001 close frames of the connections still busy get before they are cut.
CLOSE_FRAME_S = 0.5

Observer = Callable[[int, int, dict, dict, float], Any]
"""``observer(connection_id, episode_index, obs, reply, latency_s)``, called after each answered call on
the observer thread, in call order; ``obs`` is the decoded observation (safe/* keys included), ``reply``
what was sent, ``latency_s`` the server-side time of the call. Exceptions are logged, never raised."""


class MonitoredPolicyServer(_openpi_server.WebsocketPolicyServer):
    def __init__(
        self,
        policy: MonitoredPolicy,
        host: str = "0.0.0.0",
        port: int | None = None,
        metadata: dict | None = None,
        *,
        api_key: str | None = None,
        max_message_mb: float = DEFAULT_MAX_MESSAGE_MB,
        allowed_origins: Sequence[str] = (),
        observers: Sequence[Observer] = (),
    ):
        super().__init__(policy, host=host, port=port, metadata={**policy.metadata, **(metadata or {})})
        if not max_message_mb > 0:
            raise ValueError(f"max_message_mb must be > 0, got {max_message_mb}")
        self._policy_keys = set(policy.metadata) - set(metadata or {})
        self.ready = threading.Event()
        self.port: int | None = port
        self._api_key = api_key or None
        self._max_size = int(max_message_mb * 2**20)
        self._origins = [None, *allowed_origins]  # None: a request without Origin (every non-browser client)
        self._observers: list[Observer] = list(observers)
        self._server = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ids = itertools.count()
        # one inference worker: the policy serialises calls anyway; the event loop stays free
        self._infer_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="safe-jax-infer")
        self._observer_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="safe-jax-observe")
        self._observer_failed = 0
        self._draining = False
        self._drain_request: tuple[float, str] | None = None  # (timeout_s, why), set by drain()
        self._drain_task: asyncio.Task | None = None
        self._busy: set[_server.ServerConnection] = set()  # connections whose call is being answered
        self._closing: list[asyncio.Task] = []  # close handshakes the drain started (kept referenced)
        self.drained_calls = 0
        """calls answered after a drain began (then their connection closed)"""
        self.abandoned_calls = 0
        """calls the last drain gave up on (still running at its timeout): their clients got no reply"""
        if self._api_key is None and not is_loopback(host):
            logger.warning("serving on %s without an API key: anyone who can reach this address can query the "
                           "policy (pass --api-key or SAFE_JAX_API_KEY)", host)

    def add_observer(self, observer: Observer) -> None:
        """Register ``observer`` (see :data:`Observer`) for every later call."""
        self._observers.append(observer)

    async def run(self):
        async with _server.serve(
            self._handler, self._host, self._port, compression=None, max_size=self._max_size,
            origins=self._origins, process_request=self._process_request,
        ) as server:
            self._server = server
            self._loop = asyncio.get_running_loop()
            self.port = server.sockets[0].getsockname()[1]
            self.ready.set()
            logger.info("serving on %s:%s", self._host, self.port)
            if self._drain_request is not None:  # asked to stop before the event loop ran
                self._start_drain()
            await server.serve_forever()
            if self._drain_task is not None:
                await self._drain_task  # its last step (the log line) after the handlers it waited for

    def shutdown(self) -> None:
        """Stop serving (thread-safe): closes the listening socket and all connections."""
        if self._server is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._server.close)
        self._observer_pool.shutdown(wait=False)

    def drain(self, timeout_s: float, *, why: str = "shutdown") -> None:
        """Stop serving gracefully; thread-safe, and safe to call from a signal handler (it only schedules).

        New connections are refused; each call in flight is answered, then its connection is closed with
        1001 (going away), as is every idle connection at once; :meth:`serve_forever` returns when all
        connections are closed. A call still running after ``timeout_s`` is abandoned (counted in
        :attr:`abandoned_calls`): its connection gets the 1001 frame all the same and is cut. ``why``
        names the cause in the log (e.g. ``SIGTERM``)."""
        self._drain_request = (timeout_s, why)
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop has stopped: nothing is left to drain
                loop.call_soon_threadsafe(self._start_drain)

    def wait_observers(self, timeout_s: float) -> bool:
        """Wait (at most ``timeout_s``) until the observers have seen every answered call; False on timeout."""
        try:  # the observers run in call order on one thread: a no-op queued now runs after all of them
            self._observer_pool.submit(lambda: None).result(timeout_s)
        except (concurrent.futures.TimeoutError, RuntimeError):  # RuntimeError: the pool was shut down
            return False
        return True

    def _start_drain(self) -> None:
        if self._drain_task is None and self._server is not None and self._drain_request is not None:
            self._drain_task = asyncio.ensure_future(self._drain(*self._drain_request))

    async def _drain(self, timeout_s: float, why: str) -> None:
        server = self._server
        self._draining = True
        server.close(close_connections=False)  # stop accepting; serve_forever returns once every handler has
        logger.info("%s: shutting down within %g s: the calls in flight get their reply, then every connection "
                    "closes with 1001 (going away)", why, timeout_s)
        await asyncio.sleep(ARRIVAL_GRACE_S)
        idle = [ws for ws in server.connections if ws not in self._busy]
        self._closing += [asyncio.ensure_future(ws.close(CloseCode.GOING_AWAY)) for ws in idle]
        # busy connections: their handler closes them after the reply (see _handler)
        handlers = set(server.handler_tasks)
        if handlers:
            _, handlers = await asyncio.wait(handlers, timeout=max(timeout_s - ARRIVAL_GRACE_S, 0.0))
        if not handlers:
            logger.info("%s: drained: %d call(s) answered while shutting down", why, self.drained_calls)
            return
        self.abandoned_calls = len(self._busy)
        if self.abandoned_calls:
            logger.warning("%s: %d call(s) still running after %g s: their connections close without a reply",
                           why, self.abandoned_calls, timeout_s)
        closing = [asyncio.ensure_future(ws.close(CloseCode.GOING_AWAY)) for ws in server.connections]
        self._closing += closing
        if closing:
            await asyncio.wait(closing, timeout=CLOSE_FRAME_S)
        for ws in list(server.all_connections):
            ws.transport.abort()  # a client that does not answer its close frame must not hold the shutdown
        for task in handlers:
            task.cancel()

    # ------------------------------------------------------------------ HTTP, before the handshake

    def _process_request(self, connection: _server.ServerConnection, request: _server.Request):
        if request.path == wire.HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            got = request.headers.get(wire.AUTH_HEADER, "")
            if not hmac.compare_digest(got.encode(), wire.auth_value(self._api_key).encode()):
                logger.warning("refused %s: missing or wrong API key", connection.remote_address)
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        if request.path == wire.STATUS_PATH:
            response = connection.respond(http.HTTPStatus.OK, json.dumps(self._policy.status(), indent=1) + "\n")
            del response.headers["Content-Type"]  # (websockets' Headers adds a value on assignment)
            response.headers["Content-Type"] = "application/json"
            return response
        return None

    # ------------------------------------------------------------------ one connection

    async def _handler(self, websocket: _server.ServerConnection):
        conn_id = next(self._ids)
        logger.info("connection %d from %s opened", conn_id, websocket.remote_address)
        session = self._policy.new_session()
        session.name = f"connection {conn_id} ({_address(websocket)})"
        loop = asyncio.get_running_loop()
        # the policy's metadata as of now (online calibration state changes), then the server's own entries
        meta = {**self._policy.metadata, **{k: v for k, v in self._metadata.items() if k not in self._policy_keys}}
        await websocket.send(msgpack_numpy.Packer().pack(meta))
        prev_total_time = None
        while True:
            try:
                raw = await websocket.recv()
                self._busy.add(websocket)
                try:
                    start = time.monotonic()
                    arrived = self._policy.clock()  # queueing behind another client is not this client's idle time
                    frame, call, latency = await loop.run_in_executor(
                        self._infer_pool, self._answer, raw, session, prev_total_time, arrived
                    )
                    await websocket.send(frame)
                finally:
                    self._busy.discard(websocket)
                if call is not None:
                    prev_total_time = time.monotonic() - start
                    self._observe(conn_id, session.episode, *call, latency)
                if self._draining:  # the reply was the last thing this connection gets
                    self.drained_calls += 1
                    await websocket.close(CloseCode.GOING_AWAY)
                    logger.info("connection %d closed (shutting down)", conn_id)
                    break
            except websockets.ConnectionClosed:
                logger.info("connection %d closed", conn_id)
                with contextlib.suppress(RuntimeError):  # the pool is shut down: the server is stopping
                    await loop.run_in_executor(self._infer_pool, self._end_session, session)
                break

    def _answer(self, raw, session: Session, prev_total_time: float | None, arrived: float):
        """On the inference thread: (frame to send, (observation, reply) or None on error, latency_s)."""
        start = time.monotonic()
        try:
            obs = msgpack_numpy.unpackb(raw) if isinstance(raw, bytes) else None
        except Exception as e:  # msgpack raises several unrelated types for garbage
            return f"malformed observation: not a msgpack-numpy frame ({type(e).__name__})", None, 0.0
        if not isinstance(obs, dict):
            return "malformed observation: expected a msgpack-numpy encoded dict", None, 0.0
        try:
            action = self._policy.infer(obs, session=session, arrived=arrived)
        except ObservationError as e:
            logger.warning("%s: %s", session.name, e)
            return str(e).splitlines()[0], None, 0.0
        except Exception as e:
            logger.exception("%s: inference failed", session.name)
            return f"server error: inference failed ({type(e).__name__}); the server log has the details", None, 0.0
        latency = time.monotonic() - start
        action["server_timing"] = {"infer_ms": latency * 1000}
        if prev_total_time is not None:
            action["server_timing"]["prev_total_ms"] = prev_total_time * 1000
        return msgpack_numpy.Packer().pack(action), (obs, action), latency

    def _end_session(self, session: Session) -> None:
        """Its client left: the episode it was in has ended (a server that drains cuts episodes, not this)."""
        try:
            self._policy.end_session(session)
        except Exception:  # the connection is gone either way; the log says why its episode was not counted
            logger.exception("%s: ending its last episode failed", session.name)

    def _observe(self, conn_id: int, episode: int, obs: dict, reply: dict, latency: float) -> None:
        if not self._observers:
            return
        self._observer_pool.submit(self._run_observers, conn_id, episode, obs, reply, latency)

    def _run_observers(self, conn_id, episode, obs, reply, latency) -> None:
        for observer in list(self._observers):
            try:
                observer(conn_id, episode, obs, reply, latency)
            except Exception:  # an observer must never take serving down; say it once, count the rest
                if not self._observer_failed:
                    logger.exception("observer %r failed", observer)
                self._observer_failed += 1


def is_loopback(host: str) -> bool:
    """Whether ``host`` binds only this machine (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _address(websocket) -> str:
    addr = websocket.remote_address
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) and len(addr) >= 2 else str(addr)


def serve_in_thread(server: MonitoredPolicyServer, timeout_s: float = 60.0) -> threading.Thread:
    """Start ``server`` on a daemon thread and wait until it listens (for tests, notebooks, benchmarks)."""
    thread = threading.Thread(target=server.serve_forever, name="safe-jax-server", daemon=True)
    thread.start()
    if not server.ready.wait(timeout_s):
        raise TimeoutError(f"policy server did not start listening within {timeout_s} s")
    return thread
