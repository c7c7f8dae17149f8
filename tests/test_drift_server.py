"""The drift alarm in the monitored server, through the stock openpi_client: GET /status reports the alarm after a
scripted shifted stream (and none on a stream the reference dominates), a client that leaves ends its episode,
the state survives a restart, and the path across the restart is the one the offline functions give for the
whole stream; a reference of another detector is refused at startup."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
import time
import urllib.error
import urllib.request

import jax
import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

from openpi_client import websocket_client_policy  # noqa: E402

from openpi_hooks.serving import serve as serve_cli  # noqa: E402
from openpi_hooks.serving.drift_watch import DriftWatch  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.method import drift  # noqa: E402
from safe_jax.method import drift_files as F  # noqa: E402
from safe_jax.shared import wire  # noqa: E402
from safe_jax.shared.errors import ConfigError  # noqa: E402

pytestmark = pytest.mark.openpi

CALLS = 2  # per episode
DELTA = 0.05


def _reference(path, monitor, values):
    """A reference of ``monitor`` whose statistics are ``values``, half of them failures the detector flagged."""
    half = len(values) // 2
    F.save_reference(path, F.DriftReference(
        statistic="max_score", values=tuple(float(v) for v in values),
        counts=F.CalibrationCounts(tp=half - 2, failures=half, fp=2, successes=len(values) - half),
        detector=F.DetectorIdentity.of(monitor)))
    return path


@contextlib.contextmanager
def _served(base_policy, monitor, ref, state):
    policy = MonitoredPolicy(base_policy, monitor=monitor, episode_idle_s=None,
                             drift=DriftWatch.open(state, ref, monitor, delta=DELTA))
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0, api_key="k")
    serve_in_thread(srv)
    try:
        yield srv
    finally:
        srv.shutdown()


def _status(srv, key="k"):
    req = urllib.request.Request(f"http://127.0.0.1:{srv.port}{wire.STATUS_PATH}",
                                 headers={wire.AUTH_HEADER: wire.auth_value(key)})
    with urllib.request.urlopen(req, timeout=30) as r:
        assert r.headers["Content-Type"] == "application/json"
        return json.loads(r.read())


def _episodes(srv, first: int, n: int) -> list[float]:
    """``n`` episodes of CALLS calls on one connection, which then closes; each episode's largest score."""
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port, api_key="k")
    assert client.get_server_metadata()[wire.META_DRIFT] is True
    best = []
    for i in range(first, first + n):
        scores = [client.infer({**tiny.libero_example(10 * i + t), wire.EPISODE_ID: f"e{i}"})[wire.SCORE]
                  for t in range(CALLS)]
        best.append(float(np.max(np.asarray(scores, np.float32))))
    client._ws.close()  # openpi_client has no close(): its socket's
    return best


def _wait_episodes(srv, n):
    deadline = time.monotonic() + 30  # the closed connection's last episode is counted off the event loop
    while (s := _status(srv))["drift"]["episodes"] < n and time.monotonic() < deadline:
        time.sleep(0.05)
    return s


def test_status_reports_the_alarm_after_a_shifted_stream_and_the_state_survives_a_restart(
        base_policy, monitor, tmp_path):
    ref = _reference(tmp_path / "ref.json", monitor, np.linspace(-200.0, -100.0, 100))  # every score is stranger
    state = tmp_path / "drift.json"
    with _served(base_policy, monitor, ref, state) as srv:
        assert _status(srv)["drift"]["episodes"] == 0
        with pytest.raises(urllib.error.HTTPError, match="401"):
            _status(srv, key="wrong")
        z = _episodes(srv, 0, 4)
        s = _wait_episodes(srv, 4)["drift"]
        with urllib.request.urlopen(f"http://127.0.0.1:{srv.port}{wire.HEALTH_PATH}", timeout=30) as r:
            assert r.status == 200  # an alarm is a report, not a failed process
    assert s["episodes"] == 4 and s["martingale"]["alarm"] and s["martingale"]["alarm_episode"] <= 3
    assert s["martingale"]["log10"] >= math.log10(1 / DELTA)
    assert [e["statistic"] for e in json.loads(state.read_text())["episodes"]] == pytest.approx(z, rel=1e-6)

    with _served(base_policy, monitor, ref, state) as srv:  # a restart: the same path, continued
        again = _status(srv)["drift"]
        assert again["episodes"] == 4 and again["martingale"] == s["martingale"]
        z += _episodes(srv, 4, 2)
        s = _wait_episodes(srv, 6)["drift"]
    assert s["episodes"] == 6
    key = jax.random.key(0)
    p = drift.conformal_pvalues(np.asarray(F.load_reference(ref).values, np.float32), np.asarray(z, np.float32), key)
    offline = np.asarray(drift.power_mixture(p)) / math.log(10)
    assert s["martingale"]["log10"] == pytest.approx(float(offline[-1]), rel=1e-5, abs=1e-5)
    flagged = [e["flagged"] for e in json.loads(state.read_text())["episodes"]]
    assert s["flag_rate"] == pytest.approx(sum(flagged) / 6)


def test_a_stream_the_reference_dominates_raises_no_alarm(base_policy, monitor, tmp_path):
    ref = _reference(tmp_path / "ref.json", monitor, np.linspace(100.0, 200.0, 100))  # every score is ordinary
    with _served(base_policy, monitor, ref, tmp_path / "drift.json") as srv:
        _episodes(srv, 0, 4)
        s = _wait_episodes(srv, 4)["drift"]
    assert s["episodes"] == 4 and not s["martingale"]["alarm"] and s["martingale"]["log10"] < 0


def test_a_reference_of_another_detector_or_a_state_of_another_reference_is_refused(monitor, lstm_monitor, tmp_path):
    ref = _reference(tmp_path / "ref.json", lstm_monitor, np.arange(10.0))
    with pytest.raises(F.DriftFileError, match="another detector"):
        DriftWatch.open(tmp_path / "drift.json", ref, monitor)
    assert not (tmp_path / "drift.json").exists()
    mine = _reference(tmp_path / "mine.json", monitor, np.arange(10.0))
    DriftWatch.open(tmp_path / "drift.json", mine, monitor)
    other = _reference(tmp_path / "other.json", monitor, np.arange(12.0))
    with pytest.raises(F.DriftFileError, match="another reference"):
        DriftWatch.open(tmp_path / "drift.json", other, monitor)
    with pytest.raises(F.DriftFileError, match="δ"):
        DriftWatch.open(tmp_path / "drift.json", mine, monitor, delta=0.05)


@pytest.mark.parametrize("options, message", [
    ({"drift_reference": Path("r.json"), "drift_state": Path("s.json")}, "needs --detector"),
    ({"detector": Path("d"), "drift_reference": Path("r.json")}, "together"),
    ({"detector": Path("d"), "drift_reference": Path("r.json"), "drift_state": Path("s.json"), "drift_delta": 1.5},
     "--drift-delta"),
])
def test_serve_drift_options_are_one_line_errors(options, message):
    with pytest.raises(ConfigError, match=message):
        serve_cli.Args(**options)


def test_an_episode_end_compiles_nothing_once_warm(monitor, tmp_path, caplog):
    # the p-value's comparison set grows by one each episode: an eager jnp op there would compile (and keep) a
    # program per length, a leak of megabytes an episode in a long-running server
    from openpi_hooks.serving.episodes import Session

    ref = _reference(tmp_path / "ref.json", monitor, np.linspace(-1.0, 1.0, 30))
    watch = DriftWatch.open(tmp_path / "drift.json", ref, monitor)

    def episode(i):
        s = Session()
        s.scored(0.1 * i, 0.5)
        s.scored(0.05 * i, 0.5)
        watch.finish(s)

    for i in range(3):
        episode(i)
    caplog.set_level("WARNING")
    with jax.log_compiles():
        for i in range(3, 10):
            episode(i)
    assert not [r for r in caplog.records if "ompil" in r.getMessage()], [r.getMessage() for r in caplog.records]
    assert watch.status()["episodes"] == 10
