"""A served π0.5 (tiny, random weights, the real openpi classes) in the real LIBERO simulator through
the unmodified ``openpi_client``, in openpi's LIBERO-example loop shape: one client for both episodes,
``reset()`` a no-op, every step rendered, 10 wait steps after each env reset, replanning every 5
steps, no safe/* episode keys. The server (self-checked at start) must split the episodes on the idle
gap of the env reset with its default ``--episode-idle-s``."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")
pytest.importorskip("libero")

import jax  # noqa: E402
from openpi_client import websocket_client_policy  # noqa: E402

from openpi_hooks.serving import serve as serve_cli  # noqa: E402
from openpi_hooks.serving.policy import DEFAULT_EPISODE_IDLE_S, MonitoredPolicy  # noqa: E402
from openpi_hooks.serving.server import serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

monitor_lib = pytest.importorskip("safe_jax.method.monitor")

pytestmark = [pytest.mark.openpi, pytest.mark.libero]

FEATURE = "pi05/pre_velocity:hori=mean,diff=last"
REPLAN_STEPS = 5  # openpi's examples/libero/main.py, for π0.5 as for π0 (pi05_libero: action horizon 10)
NUM_STEPS_WAIT = 10
POLICY_STEPS = 10  # two policy calls per episode


@pytest.mark.slow
def test_served_pi05_libero_episodes_through_the_stock_client():
    from libero_runner.sim.env import DUMMY_ACTION, LiberoEnv
    from libero_runner.sim.observation import policy_request
    from libero_runner.sim.suites import suite_tasks

    mon = monitor_lib.Monitor.random(FEATURE, 64, kind="lstm", seed=2, band_len=4, hidden=16)
    policy = MonitoredPolicy(tiny.make_tiny_libero_policy("pi05", seed=0), monitor=mon)
    args = serve_cli.Args(host="127.0.0.1", port=0, policy=serve_cli.Tiny(model="pi05"))
    assert args.episode_idle_s == DEFAULT_EPISODE_IDLE_S
    server = serve_cli.create_server(args, policy=policy)  # runs the start-up self-check (actions vs openpi)
    serve_in_thread(server)
    task = suite_tasks("libero_10")[0]
    gaps_within, gaps_between, episodes = [], [], []
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        assert client.get_server_metadata()["safe/model"] == "pi05"
        with LiberoEnv(task, render_every_step=True) as env:
            last_reply = None
            for init_state in (0, 1):
                client.reset()  # openpi_client: a no-op
                obs = env.reset(init_state)
                replies, plan = [], []
                for t in range(NUM_STEPS_WAIT + POLICY_STEPS):
                    if t < NUM_STEPS_WAIT:
                        obs, _, _, _ = env.step(DUMMY_ACTION)
                        continue
                    if not plan:
                        request = {**policy_request(obs, task.instruction), "safe/return_features": True}
                        if last_reply is not None:
                            (gaps_between if not replies else gaps_within).append(time.monotonic() - last_reply)
                        replies.append(client.infer(request))
                        last_reply = time.monotonic()
                        plan = list(replies[-1]["actions"][:REPLAN_STEPS])
                    obs, _, _, _ = env.step(plan.pop(0))
                episodes.append(replies)
    finally:
        server.shutdown()
    print(f"gaps reply->request: within episodes {np.round(gaps_within, 2)} s, between {np.round(gaps_between, 2)} s")
    for i, replies in enumerate(episodes):
        assert [int(r["safe/step"]) for r in replies] == [0, 1]
        assert [int(r["safe/episode"]) for r in replies] == [i, i]
        assert replies[0]["actions"].shape == (10, 7) and np.isfinite(replies[0]["actions"]).all()
        assert all(r["safe/error"] == "" for r in replies)
        feats = np.stack([r[f"safe/feature/{FEATURE}"] for r in replies])
        offline = jax.device_get(monitor_lib.run_stream(mon, feats))
        np.testing.assert_array_equal([bool(r["safe/flag"]) for r in replies], offline["flag"])
    assert episodes[0][0]["safe/episode_start"] == "first call"
    assert episodes[1][0]["safe/episode_start"].startswith("idle ")  # same task: the env reset's gap alone


@pytest.mark.slow
def test_collect_with_an_in_process_tiny_pi05_uses_its_protocol(tmp_path):
    """safe-jax collect's in-process tiny:pi05 on libero_10: π0.5's LIBERO protocol is pi05_libero's
    action horizon (10) executed 5 steps per call (openpi's example, as for π0), features pi05/..."""
    from libero_runner.collection.collect import CollectArgs, collect
    from libero_runner.collection.policies import PolicySpec
    from safe_jax.rollouts import store

    args = CollectArgs(out=tmp_path, suite="libero_10", policy=PolicySpec(url="tiny:pi05"), tasks="0",
                       episodes="0", quiet=True, max_steps=10)
    s = collect(args)
    assert (s.written, s.errors) == (1, 0)
    (rec,) = store.read_manifest(tmp_path)
    assert rec["error"] is None and FEATURE in rec["features"]
    batch = store.load_rollouts(tmp_path, FEATURE, extras=["actions"])
    assert batch.env_steps[0].tolist() == [10, 15]  # after the 10 wait steps, then every 5
    assert batch.extras["actions"].shape[-2:] == (10, 7)
    assert np.isfinite(batch.features).all() and batch.features.std() > 0
