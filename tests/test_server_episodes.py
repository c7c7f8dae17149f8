"""Monitor episode boundaries: explicit ids/resets, prompt changes, idle gaps (in process, with a fake
clock), and openpi's LIBERO-example loop shape through the unmodified openpi_client (one client,
many episodes, no episode keys): per-episode safe/step restarts at 0 and flags equal the detector's
run over each episode alone."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

import jax  # noqa: E402
from openpi_client import websocket_client_policy  # noqa: E402

from openpi_hooks.serving.client import MonitoredClientPolicy  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy, ObservationError, Session  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

monitor_lib = pytest.importorskip("safe_jax.method.monitor")

pytestmark = pytest.mark.openpi

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
BAND_LEN = 4
IDLE_S = 1.0  # the served tests' idle rule; their "env reset" sleeps 2.5x that, calls within an episode ~0


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture(scope="module")
def clocked(base_policy, monitor):
    clock = FakeClock()
    return MonitoredPolicy(base_policy, monitor=monitor, episode_idle_s=3.0, clock=clock), clock


@pytest.fixture(scope="module")
def server(base_policy, monitor):
    policy = MonitoredPolicy(base_policy, monitor=monitor, episode_idle_s=IDLE_S)
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0)
    serve_in_thread(srv)
    yield srv
    srv.shutdown()


def _obs(seed=0, prompt="put the black bowl on the plate", **extra):
    return {**tiny.libero_example(seed, prompt=prompt), **extra}


def _ep(reply):
    return int(reply["safe/episode"]), int(reply["safe/step"]), str(reply["safe/episode_start"])


def test_prompt_change_and_idle_gap_start_episodes(clocked):
    policy, clock = clocked
    s = Session()
    got = []
    for t, prompt in [(0.0, "a"), (1.0, "a"), (2.2, "a"), (2.5, "b"), (3.0, "b"), (7.0, "b"), (8.0, "b")]:
        clock.t = t
        got.append(_ep(policy.infer(_obs(prompt=prompt), session=s)))
    assert [g[:2] for g in got] == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (2, 0), (2, 1)]
    assert got[0][2] == "first call" and got[1][2] == "" and got[3][2] == "prompt changed"
    assert got[5][2].startswith("idle 4.0 s > 3 s")


def test_explicit_ids_take_precedence_and_reset_restarts(clocked):
    policy, clock = clocked
    s = Session()
    clock.t = 100.0
    assert _ep(policy.infer(_obs(prompt="a", **{"safe/episode_id": "x"}), session=s))[:2] == (0, 0)
    clock.t = 200.0  # a long gap and a new prompt, but the same id: the client is in charge
    assert _ep(policy.infer(_obs(prompt="b", **{"safe/episode_id": "x"}), session=s)) == (0, 1, "")
    assert _ep(policy.infer(_obs(prompt="b", **{"safe/episode_id": "y"}), session=s)) == (1, 0, "new safe/episode_id")
    assert _ep(policy.infer(_obs(prompt="b", **{"safe/episode_id": "y", "safe/reset": True}), session=s)) == (
        2, 0, "safe/reset")


def test_a_failed_call_changes_no_episode_state(clocked):
    policy, clock = clocked
    s = Session()
    clock.t = 0.0
    policy.infer(_obs(prompt="a"), session=s)
    bad = _obs(prompt="other task")
    del bad["observation/wrist_image"]
    with pytest.raises(ObservationError):
        policy.infer(bad, session=s)
    with pytest.raises(ObservationError, match="scalar bool"):
        policy.infer(_obs(prompt="a", **{"safe/reset": np.array([1, 2])}), session=s)
    assert _ep(policy.infer(_obs(prompt="a"), session=s)) == (0, 1, "")


def _libero_example_loop(client, prompts, calls_per_episode, reset_pause_s):
    """openpi's examples/libero/main.py shape: one client for all episodes, client.reset() a no-op,
    a pause (env reset + wait steps) between episodes, no safe/* episode keys."""
    episodes = []
    for i, prompt in enumerate(prompts):
        if i:
            time.sleep(reset_pause_s)
        client.reset()
        episodes.append([client.infer(_obs(10 * i + t, prompt=prompt, **{"safe/return_features": True}))
                         for t in range(calls_per_episode)])
    return episodes


def test_libero_example_loop_shape_with_the_stock_client(server, monitor):
    client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    # 4 episodes × 6 calls: tasks a, a, b, b (so episodes 2 and 4 split on the idle gap alone)
    episodes = _libero_example_loop(client, ["task a", "task a", "task b", "task b"], 6, 2.5 * IDLE_S)
    flags_by_episode = []
    for i, replies in enumerate(episodes):
        assert [int(r["safe/step"]) for r in replies] == list(range(6))
        assert {int(r["safe/episode"]) for r in replies} == {i}
        start = replies[0]["safe/episode_start"]
        assert start == ("first call" if i == 0 else "prompt changed" if i == 2 else start)
        if i in (1, 3):
            assert start.startswith("idle ")
        assert all(r["safe/episode_start"] == "" for r in replies[1:])
        # flags exactly where the detector, run over this episode alone, puts them
        feats = np.stack([r[f"safe/feature/{FEATURE}"] for r in replies])
        offline = jax.device_get(monitor_lib.run_stream(monitor, feats))
        np.testing.assert_array_equal([bool(r["safe/flag"]) for r in replies], offline["flag"])
        np.testing.assert_allclose([r["safe/score"] for r in replies], offline["score"], rtol=1e-5, atol=1e-6)
        flags_by_episode.append(offline["flag"])
        print(f"episode {i} ({start or 'continues'}): steps {[int(r['safe/step']) for r in replies]}, "
              f"flags {[int(bool(r['safe/flag'])) for r in replies]}")
    # the planted detector flags somewhere and not everywhere (else the comparison shows nothing)
    all_flags = np.concatenate(flags_by_episode)
    assert all_flags.any() and not all_flags.all()
    # one run over all 24 calls (what the server did before) disagrees with the per-episode runs
    feats = np.stack([r[f"safe/feature/{FEATURE}"] for rs in episodes for r in rs])
    joined = jax.device_get(monitor_lib.run_stream(monitor, feats))
    assert not np.allclose(joined["score"], np.concatenate([
        jax.device_get(monitor_lib.run_stream(monitor, feats[6 * i:6 * i + 6]))["score"] for i in range(4)]))


def test_monitored_client_reset_starts_an_episode(server):
    client = MonitoredClientPolicy(host="127.0.0.1", port=server.port)
    first = [_ep(client.infer(_obs(t))) for t in range(3)]
    client.reset()
    second = [_ep(client.infer(_obs(t))) for t in range(2)]
    assert [s for _, s, _ in first] == [0, 1, 2] and [s for _, s, _ in second] == [0, 1]
    assert second[0][0] == first[0][0] + 1 and second[0][2] == "new safe/episode_id"


def test_observers_see_every_answered_call_off_the_inference_path(server):
    seen, done = [], threading.Event()

    def observer(conn_id, episode, obs, reply, latency_s):
        # observers run after the reply is sent, so a call of an earlier test's connection can still
        # arrive here under load: keep only this test's calls (its prompt is used nowhere else)
        if obs.get("prompt") != "observed":
            return
        seen.append((conn_id, episode, int(reply["safe/step"]), obs["prompt"], latency_s > 0))
        if len(seen) == 3:
            done.set()

    server.add_observer(observer)
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        for t in range(3):
            client.infer(_obs(t, prompt="observed"))
        assert done.wait(30)
    finally:
        server._observers.remove(observer)
    assert [s[2] for s in seen] == [0, 1, 2] and len({s[0] for s in seen}) == 1
    assert all(s[4] for s in seen)


def test_the_client_helper_imports_without_openpi_or_jax():
    import subprocess
    import sys

    # openpi_client itself needs numpy (msgpack-numpy); the helper adds nothing heavier than it
    code = ("import sys\n"
            "for m in ('openpi', 'jax', 'flax', 'openpi_hooks.serving.policy'): sys.modules[m] = None\n"
            "from openpi_hooks.serving.client import MonitoredClientPolicy\n"
            "print(MonitoredClientPolicy.__mro__[1].__name__)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "WebsocketClientPolicy"
