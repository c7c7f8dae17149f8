"""``safe-jax serve`` stops gracefully on SIGTERM (what Docker, systemd and Kubernetes send), as on SIGINT: the
call in flight is answered, every client gets close code 1001 (going away), the online state is on disk and the
process exits 0 within ``--shutdown-timeout-s`` + 1.5 s; a second signal exits at once. Servers listen on
127.0.0.1 only; every wait is bounded."""

from __future__ import annotations

import contextlib
import importlib.util
import os
from pathlib import Path
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

from openpi_client import msgpack_numpy  # noqa: E402
import websockets.exceptions  # noqa: E402
import websockets.sync.client  # noqa: E402

from openpi_hooks.serving.episodes import Session  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.serving.shutdown import GracefulShutdown  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.shared import wire  # noqa: E402

pytestmark = pytest.mark.openpi

REPO = Path(__file__).resolve().parents[1]
FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
STARTUP_S = 300  # the tiny π0 server's start on a loaded CPU (model build, self-check compile)
EXIT_ALLOWANCE_S = 5  # on top of the stated bound: this test's polling and a loaded CPU's scheduling
GOING_AWAY = 1001


# ---------------------------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def _connect(port: int):
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None,
                                        open_timeout=60) as ws:
        msgpack_numpy.unpackb(ws.recv(timeout=60))  # metadata
        yield ws


def _close_code(ws, timeout_s: float = 60) -> int | None:
    """The close code the server sent (waits at most ``timeout_s`` for the close)."""
    with pytest.raises(websockets.exceptions.ConnectionClosed) as e:
        ws.recv(timeout=timeout_s)
    return None if e.value.rcvd is None else e.value.rcvd.code


def _start_server(tmp_path: Path, *options: str) -> tuple[subprocess.Popen, int, Path]:
    """``python -m openpi_hooks.serving.serve --port 0 ...`` with its log in a file; returns once it listens."""
    log_path = tmp_path / "server.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "openpi_hooks.serving.serve", "--host", "127.0.0.1",
                                 "--port", "0", *options], cwd=REPO, env=server_env(), stdout=log,
                                stderr=subprocess.STDOUT)
    return proc, _listening_port(proc, log_path), log_path


def server_env() -> dict:
    """A server subprocess's environment: CPU JAX, the suite's persistent compilation cache."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(REPO / ".cache" / "jax"))
    return env


def _listening_port(proc: subprocess.Popen, log_path: Path) -> int:
    """The port a starting server says it serves on, once it does (killed, with its log, if it never does)."""
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        found = re.search(r"serving on 127\.0\.0\.1:(\d+)", log_path.read_text())
        if found:
            return int(found.group(1))
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.kill()
    proc.wait(30)
    raise AssertionError(f"the server did not come up:\n{log_path.read_text()[-3000:]}")


def _wait_for_log(log_path: Path, text: str, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in log_path.read_text():
        assert time.monotonic() < deadline, f"no {text!r} in the server log:\n{log_path.read_text()[-3000:]}"
        time.sleep(0.05)


def _detector(tmp_path: Path) -> Path:
    from safe_jax.evaluation import protocol_config
    from safe_jax.method import checkpoint
    from safe_jax.method import detectors as D

    cfg = D.DetectorConfig(kind="mlp", input_dim=64, hidden=4)
    _, params = D.split_params(cfg, 0)
    alphas = np.asarray(protocol_config.DEFAULT_ALPHAS)
    return checkpoint.save_detector(tmp_path / "pi0_det", cfg, params, feature_name=FEATURE, alphas=alphas,
                                    bands=np.ones((alphas.size, 8), np.float32), alpha=0.15)


# ---------------------------------------------------------------------------------------------- the CLI


def test_sigterm_answers_the_call_in_flight_closes_with_1001_saves_the_state_and_exits_0(tmp_path):
    from safe_jax.method import online

    state, calls = tmp_path / "online.npz", tmp_path / "calls.rrd"
    timeout_s = 10.0
    rerun = ["--rerun-save", str(calls)] if importlib.util.find_spec("rerun") else []  # an optional extra
    proc, port, log = _start_server(tmp_path, "--detector", str(_detector(tmp_path)), "--online-state", str(state),
                                    "--shutdown-timeout-s", str(timeout_s), *rerun,
                                    "policy:tiny", "--policy.model", "pi0")
    try:
        with _connect(port) as caller, _connect(port) as idle:
            _sigterm_during_a_call(proc, caller, idle, timeout_s, log)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    text = log.read_text()
    assert "SIGTERM: shutting down" in text and "Traceback" not in text, text[-3000:]
    _, _, saved, _ = online.load_state(state)
    assert int(saved.episodes) == 1 and int(saved.successes[0]) == 1
    if rerun:  # the Rerun queue was flushed: the call answered during the shutdown is in the file
        from safe_jax.evaluation.rerun_view import read_columns

        assert read_columns(calls)["/conn/0/episode/0/safe/score"]["call"] == [0, 1]


def _sigterm_during_a_call(proc, caller, idle, timeout_s: float, log: Path) -> None:
    """One warm call, then a call reporting the episode's outcome with SIGTERM sent right after it."""
    caller.send(msgpack_numpy.Packer().pack({**tiny.libero_example(0), wire.EPISODE_ID: "e0"}))
    assert msgpack_numpy.unpackb(caller.recv(timeout=300))["actions"].shape == (10, 7)
    # the episode's last call reports its outcome; SIGTERM goes out right after the request
    caller.send(msgpack_numpy.Packer().pack({**tiny.libero_example(1), wire.EPISODE_ID: "e0",
                                             wire.OUTCOME: True}))
    sent = time.monotonic()
    threading.Thread(target=os.kill, args=(proc.pid, signal.SIGTERM)).start()
    reply = msgpack_numpy.unpackb(caller.recv(timeout=60))
    assert reply["actions"].shape == (10, 7) and int(reply[wire.ONLINE_EPISODES]) == 1
    assert _close_code(caller) == GOING_AWAY
    assert _close_code(idle) == GOING_AWAY
    assert proc.wait(timeout_s + 1.5 + EXIT_ALLOWANCE_S) == 0, log.read_text()[-3000:]
    assert time.monotonic() - sent < timeout_s + 1.5 + EXIT_ALLOWANCE_S


def _stuck_client(port: int) -> socket.socket:
    """A websocket client that completes the handshake and then never reads: it never answers a close frame."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    sock.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
    assert sock.recv(12) == b"HTTP/1.1 101"
    return sock


def test_a_second_signal_while_shutting_down_exits_at_once_with_one_line(tmp_path):
    proc, port, log = _start_server(tmp_path, "--skip-self-check", "--shutdown-timeout-s", "60", "policy:tiny")
    try:
        stuck = _stuck_client(port)  # holds the drain (websockets waits 10 s for its close handshake)
        os.kill(proc.pid, signal.SIGTERM)
        _wait_for_log(log, "SIGTERM: shutting down")
        sent = time.monotonic()
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(30) == 128 + signal.SIGINT
        assert time.monotonic() - sent < 5
        stuck.close()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    lines = [line for line in log.read_text().splitlines() if line.startswith("safe-jax serve:")]
    assert lines == ["safe-jax serve: SIGINT while shutting down: exiting now, without waiting for the calls "
                     "in flight"], log.read_text()[-3000:]


# ---------------------------------------------------------------------------------------------- in-process


class SlowPolicy:
    """What the server needs of a monitored policy, answering each call after ``delay_s``."""

    def __init__(self, delay_s: float):
        self.metadata: dict = {}
        self.delay_s = delay_s
        self.started = threading.Event()

    def new_session(self) -> Session:
        return Session()

    def clock(self) -> float:
        return time.monotonic()

    def infer(self, obs, *, session, arrived):
        self.started.set()
        time.sleep(self.delay_s)
        return {"actions": np.zeros((10, 7), np.float32)}


def _drained(delay_s: float, timeout_s: float):
    """Serve a :class:`SlowPolicy`, start one call and an idle connection, drain once the call runs; returns
    (the server, the caller's reply or None, the two close codes, seconds from drain to serve_forever's return)."""
    policy = SlowPolicy(delay_s)
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0)
    thread = serve_in_thread(srv)
    with _connect(srv.port) as caller, _connect(srv.port) as idle:
        caller.send(msgpack_numpy.Packer().pack({"x": 1}))
        assert policy.started.wait(30)
        start = time.monotonic()
        srv.drain(timeout_s, why="test")
        reply = None
        try:
            reply = msgpack_numpy.unpackb(caller.recv(timeout=30))
        except websockets.exceptions.ConnectionClosed as e:
            codes = [None if e.rcvd is None else e.rcvd.code]
        else:
            codes = [_close_code(caller)]
        codes.append(_close_code(idle))
    thread.join(timeout_s + 10)
    assert not thread.is_alive()
    return srv, reply, codes, time.monotonic() - start


def test_drain_answers_the_call_in_flight_then_closes_every_connection_with_1001():
    srv, reply, codes, took = _drained(delay_s=1.0, timeout_s=10.0)
    assert reply is not None and reply["actions"].shape == (10, 7)
    assert codes == [GOING_AWAY, GOING_AWAY] and srv.drained_calls == 1 and srv.abandoned_calls == 0
    assert took < 10.0


def test_drain_gives_up_on_a_call_past_its_timeout_and_still_sends_1001():
    srv, reply, codes, took = _drained(delay_s=6.0, timeout_s=0.5)
    assert reply is None and codes == [GOING_AWAY, GOING_AWAY] and srv.abandoned_calls == 1
    assert took < 0.5 + 1.5 + 2.0  # the bound, plus scheduling slack on a loaded machine


class FakeServer:
    def __init__(self):
        self.drains: list[tuple[float, str]] = []

    def drain(self, timeout_s: float, *, why: str) -> None:
        self.drains.append((timeout_s, why))


def test_the_handlers_are_installed_only_while_serving_and_restored_after():
    before = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    server = FakeServer()
    stop = GracefulShutdown(server, timeout_s=7.0)
    assert {s: signal.getsignal(s) for s in before} == before  # constructing it installs nothing
    with stop:
        assert signal.getsignal(signal.SIGTERM) != before[signal.SIGTERM]
        assert stop.time_left() is None
        signal.raise_signal(signal.SIGTERM)
        assert server.drains == [(7.0, "SIGTERM")] and stop.signum == signal.SIGTERM
        assert 1.0 <= stop.time_left() <= 7.0
    assert {s: signal.getsignal(s) for s in before} == before
    stop.signum = signal.SIGINT  # (after SIGTERM finish() ends the process: the subprocess tests check that)
    with pytest.raises(KeyboardInterrupt):
        stop.finish()  # SIGINT: the CLI's "interrupted", exit 130
    GracefulShutdown(server, timeout_s=7.0).finish()  # no signal: serving ended otherwise, nothing to do
