"""kill -9 of a monitored server with state on disk, 20 times at random points (mid-call, mid-episode, mid-save):
after each restart the online-calibration and drift states load, at most the outcome in flight is lost, no
acknowledged outcome is, and the band the restarted server monitors with is the one its saved state implies.
Each restart is serve's main() in a process that did its imports while the previous one served."""

from __future__ import annotations

import math
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

from openpi_client import websocket_client_policy  # noqa: E402
from test_server_sigterm import REPO, _detector, _listening_port, server_env  # noqa: E402
import websockets  # noqa: E402

from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.method import drift_files, online  # noqa: E402
from safe_jax.method.monitor import load_monitor  # noqa: E402
from safe_jax.shared import wire  # noqa: E402

pytestmark = [pytest.mark.openpi, pytest.mark.slow]

KILLS = 20
CALLS = 3  # per episode; the outcome goes on its last call


def _reference(path: Path, det: Path) -> Path:
    mon = load_monitor(det)
    values = tuple(float(v) for v in np.linspace(-1.0, 1.0, 20))
    drift_files.save_reference(path, drift_files.DriftReference(
        statistic="max_score", values=values, counts=drift_files.CalibrationCounts(8, 10, 1, 10),
        detector=drift_files.DetectorIdentity.of(mon)))
    return path


# A server process that has imported what a start pays for (the interpreter, JAX, openpi, the hooks) and then
# waits for a line on stdin before it runs serve's main() on its arguments: the `python -m
# openpi_hooks.serving.serve` entry, with only its imports moved before the go.
_WARM = ("import sys\n"
         "from openpi_hooks.serving import factory, policy, self_check, serve, server\n"
         "from openpi_hooks.small_models import tiny\n"
         "from openpi.policies import policy_config\n"
         "from openpi.training import config\n"
         "sys.stdin.readline()\n"
         "sys.exit(serve.main(sys.argv[1:]))\n")


class _WarmServers:
    """Serving processes started one ahead: the next one imports while the current one serves, and reads its
    state files only when :meth:`start` tells it to go, after the previous process was killed."""

    def __init__(self, tmp_path: Path, options: tuple[str, ...]):
        self.tmp_path, self.options, self.count = tmp_path, options, 0
        self.next = self._spawn()

    def _spawn(self) -> tuple[subprocess.Popen, Path]:
        self.count += 1
        log_path = self.tmp_path / f"server_{self.count}.log"
        with open(log_path, "w") as log:
            proc = subprocess.Popen([sys.executable, "-c", _WARM, "--host", "127.0.0.1", "--port", "0",
                                     *self.options], cwd=REPO, env=server_env(), stdin=subprocess.PIPE, stdout=log,
                                    stderr=subprocess.STDOUT)
        return proc, log_path

    def start(self) -> tuple[subprocess.Popen, int, Path]:
        """Tell the warm process to start serving; returns once it listens (and warms the one after it)."""
        proc, log_path = self.next
        proc.stdin.write(b"go\n")
        proc.stdin.close()
        port = _listening_port(proc, log_path)
        self.next = self._spawn()
        return proc, port, log_path

    def close(self) -> None:
        self.next[0].kill()
        self.next[0].wait(30)


def _saved_band(path: Path) -> np.ndarray:
    cfg, parts, state, _ = online.load_state(path)
    return np.asarray(online.episode_band(cfg, parts, state, 0))


def test_twenty_kill9s_lose_at_most_the_outcome_in_flight(tmp_path):
    rng = random.Random(0)
    det = _detector(tmp_path)
    ref = _reference(tmp_path / "reference.json", det)
    state, drift_state = tmp_path / "online.npz", tmp_path / "drift.json"
    options = ("--skip-self-check", "--detector", str(det), "--online-state", str(state),
               "--drift-reference", str(ref), "--drift-state", str(drift_state), "--episode-idle-s", "0",
               "policy:tiny")
    acknowledged = 0  # outcomes whose reply came back: the server saved them before it answered
    sent = 0  # outcomes sent, acknowledged or not
    episode = checked_bands = 0
    servers = _WarmServers(tmp_path, options)
    try:
        for kill in range(KILLS):
            expected_band = _saved_band(state) if state.exists() else None
            proc, port, log = servers.start()
            delay = rng.uniform(0.05, 2.5)
            killer = threading.Timer(delay, os.kill, (proc.pid, signal.SIGKILL))
            try:
                client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
                first = True
                while True:
                    episode += 1
                    for t in range(CALLS):
                        last = t == CALLS - 1
                        obs = {**tiny.libero_example(episode * 10 + t), wire.EPISODE_ID: f"e{episode}",
                               **({wire.OUTCOME: rng.random() < 0.7} if last else {})}
                        sent += last
                        reply = client.infer(obs)
                        if first:  # the band of the restarted server's first episode: the saved state's
                            if expected_band is not None:
                                assert np.float32(reply[wire.THRESHOLD]) == np.float32(expected_band[0]), kill
                                checked_bands += 1
                            first = False
                            killer.start()  # from its first reply on (the first call compiles the step)
                        acknowledged += last
            except (websockets.exceptions.WebSocketException, OSError):  # the kill: the connection drops mid-call
                pass
            finally:
                killer.cancel()
                proc.kill()
                proc.wait(30)
            # both states load, and hold every acknowledged outcome and at most the one in flight beyond them
            _, _, st, _ = online.load_state(state)
            assert acknowledged <= int(st.episodes) <= sent, (kill, acknowledged, int(st.episodes), sent)
            acknowledged = sent = int(st.episodes)  # the next round counts from what the file holds
            d, stream = drift_files.load_state(drift_state)
            assert len(d.episodes) <= episode and int(stream.n) == len(d.episodes)
            assert all(math.isfinite(e.log_martingale) for e in d.episodes)
    finally:
        servers.close()
    assert int(online.load_state(state)[2].episodes) > KILLS  # the kills did not stop the work going on
    assert checked_bands >= KILLS - 1  # every restart after the first was checked against its saved band
