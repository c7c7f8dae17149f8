"""openpi's websocket policy protocol (metadata frame on connect, msgpack-numpy request/reply
frames, ``GET /healthz``), serving a :class:`~openpi_hooks.policy.MonitoredPolicy`.

Differences from ``openpi.serving.websocket_policy_server.WebsocketPolicyServer`` (which this
subclasses, keeping its constructor and ``serve_forever``):

- every connection gets its own monitor :class:`~openpi_hooks.policy.Session`, so concurrent
  clients never share detector state, even if they send the same ``safe/episode_id``;
- a malformed observation gets a text frame ``"malformed observation: ..."`` (the unmodified
  ``openpi_client`` raises it as a RuntimeError) and the connection stays open; any other error
  is answered like openpi does (traceback frame, then close) — only that client is affected;
- ``port=0`` binds a free port, readable as :attr:`port` once :attr:`ready` is set.
"""

from __future__ import annotations

import asyncio
import http
import logging
import threading
import time
import traceback

from openpi.serving import websocket_policy_server as _openpi_server
from openpi_client import msgpack_numpy
import websockets
import websockets.asyncio.server as _server
import websockets.frames

from openpi_hooks.policy import MonitoredPolicy, ObservationError

logger = logging.getLogger(__name__)


class MonitoredPolicyServer(_openpi_server.WebsocketPolicyServer):
    def __init__(
        self, policy: MonitoredPolicy, host: str = "0.0.0.0", port: int | None = None, metadata: dict | None = None
    ):
        super().__init__(policy, host=host, port=port, metadata={**policy.metadata, **(metadata or {})})
        self.ready = threading.Event()
        self.port: int | None = port
        self._server = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def run(self):
        async with _server.serve(
            self._handler, self._host, self._port, compression=None, max_size=None, process_request=_health_check
        ) as server:
            self._server = server
            self._loop = asyncio.get_running_loop()
            self.port = server.sockets[0].getsockname()[1]
            self.ready.set()
            logger.info("serving on %s:%s", self._host, self.port)
            await server.serve_forever()

    def shutdown(self) -> None:
        """Stop serving (thread-safe): closes the listening socket and all connections."""
        if self._server is not None and self._loop is not None:
            self._loop.call_soon_threadsafe(self._server.close)

    async def _handler(self, websocket: _server.ServerConnection):
        logger.info("connection from %s opened", websocket.remote_address)
        packer = msgpack_numpy.Packer()
        session = self._policy.new_session()
        await websocket.send(packer.pack(self._metadata))
        prev_total_time = None
        while True:
            try:
                start = time.monotonic()
                raw = await websocket.recv()
                try:
                    obs = msgpack_numpy.unpackb(raw) if isinstance(raw, bytes) else None
                    if not isinstance(obs, dict):
                        raise ObservationError("malformed observation: expected a msgpack-numpy encoded dict")
                    infer_start = time.monotonic()
                    action = self._policy.infer(obs, session=session)
                except ObservationError as e:
                    logger.warning("client %s: %s", websocket.remote_address, e)
                    await websocket.send(str(e))
                    continue
                action["server_timing"] = {"infer_ms": (time.monotonic() - infer_start) * 1000}
                if prev_total_time is not None:
                    action["server_timing"]["prev_total_ms"] = prev_total_time * 1000
                await websocket.send(packer.pack(action))
                prev_total_time = time.monotonic() - start
            except websockets.ConnectionClosed:
                logger.info("connection from %s closed", websocket.remote_address)
                break
            except Exception:
                logger.exception("client %s: inference failed", websocket.remote_address)
                try:
                    await websocket.send(traceback.format_exc())
                    await websocket.close(
                        code=websockets.frames.CloseCode.INTERNAL_ERROR,
                        reason="Internal server error. Traceback included in previous frame.",
                    )
                except websockets.ConnectionClosed:
                    pass
                break


def _health_check(connection: _server.ServerConnection, request: _server.Request):
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None


def serve_in_thread(server: MonitoredPolicyServer, timeout_s: float = 60.0) -> threading.Thread:
    """Start ``server`` on a daemon thread and wait until it listens (for tests, notebooks, benchmarks)."""
    thread = threading.Thread(target=server.serve_forever, name="safe-jax-server", daemon=True)
    thread.start()
    if not server.ready.wait(timeout_s):
        raise TimeoutError(f"policy server did not start listening within {timeout_s} s")
    return thread
