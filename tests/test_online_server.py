"""Online calibration in the monitored server: ``safe/outcome`` through the stock
openpi_client moves the band exactly as :mod:`safe_jax.method.online` computes offline; the state is shared
by every connection, survives a restart, and a kill -9 during its save loses at most that update."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import threading

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

from openpi_client import websocket_client_policy  # noqa: E402

from openpi_hooks.serving import serve as serve_cli  # noqa: E402
from openpi_hooks.serving.client import MonitoredClientPolicy  # noqa: E402
from openpi_hooks.serving.online_band import OnlineBand  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy, Session  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.method import online  # noqa: E402
from safe_jax.shared import wire  # noqa: E402
from safe_jax.shared.errors import ConfigError  # noqa: E402

monitor_lib = pytest.importorskip("safe_jax.method.monitor")

pytestmark = pytest.mark.openpi

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
CALLS = 4  # per episode
# The planted detector (conftest's `monitor`): on the tiny policy this random MLP's scores sit just under its
# band (0.5·t) for the first 4 calls (0.94–0.99 of it), so w = 1 flags nothing and one clean success (w → 0.97)
# makes the next episode flag: the outcomes visibly change which calls flag.
BAND_LEN = 4


def _policy(base_policy, monitor, path: Path) -> MonitoredPolicy:
    return MonitoredPolicy(base_policy, monitor=monitor, episode_idle_s=None, online=OnlineBand.open(path, monitor))


@contextlib.contextmanager
def _served(policy):
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0)
    serve_in_thread(srv)
    try:
        yield srv
    finally:
        srv.shutdown()


def _client(srv):
    return websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port)


def _obs(seed, episode_id, **extra):
    return {**tiny.libero_example(seed), wire.EPISODE_ID: episode_id, **extra}


class Offline:
    """The calibrator run by hand, as the server should: the reference every served band must equal."""

    def __init__(self, monitor):
        self.cfg = online.OnlineConfig(rule="quantile", gamma=0.2)
        self.parts = online.parts_from_band(monitor.params["band"], monitor.alpha)
        self.state = online.init_state(self.cfg, self.parts)

    def band(self) -> np.ndarray:
        return np.asarray(online.episode_band(self.cfg, self.parts, self.state, 0))

    def observe(self, *, success: bool, flagged: bool) -> None:
        self.state = online.observe(self.cfg, self.parts, self.state, 0, success=success, flagged=flagged)

    def multiplier(self) -> np.float32:
        return np.float32(online.multiplier(self.cfg, self.parts, self.state, 0))


def _run_episodes(client, ref: Offline, plan, tag: str):
    """Episodes of CALLS calls; ``plan``: (success, 'last' | 'next'): the outcome goes on the episode's
    last call or on the next episode's first. Checks each episode's thresholds against ``ref`` and
    feeds ``ref`` the same outcomes. Returns (the outcome still pending, every reply, flags per episode)."""
    pending = None
    replies, flags = [], []
    previous_flagged = False  # (an initial ``pending`` is not supported: nothing is known of its episode)
    for i, (success, where) in enumerate(plan):
        episode = []
        band = None
        for t in range(CALLS):
            extra = {}
            if t == 0 and pending is not None:
                extra[wire.OUTCOME] = pending
            if t == CALLS - 1 and where == "last":
                extra[wire.OUTCOME] = success
            if t == 0:
                if pending is not None:
                    ref.observe(success=pending, flagged=previous_flagged)
                band = ref.band()
            episode.append(client.infer(_obs(100 * i + t, f"{tag}-{i}", **extra)))
        thresholds = np.array([r[wire.THRESHOLD] for r in episode], np.float32)
        steps = [int(r[wire.STEP]) for r in episode]
        assert steps == list(range(CALLS))
        np.testing.assert_array_equal(thresholds, band[np.minimum(steps, BAND_LEN - 1)])  # exact
        previous_flagged = any(bool(r[wire.FLAG]) for r in episode)
        flags.append(previous_flagged)
        if where == "last":
            ref.observe(success=success, flagged=previous_flagged)
            assert episode[-1][wire.ONLINE_MULTIPLIER] == ref.multiplier()
            pending = None
        else:
            pending = success
        replies += episode
    return pending, replies, flags


def test_outcomes_through_the_stock_client_move_the_band_exactly_as_offline(base_policy, monitor, tmp_path):
    path = tmp_path / "online.npz"
    policy = _policy(base_policy, monitor, path)
    ref = Offline(monitor)
    plan = [(True, "next"), (True, "last"), (False, "next"), (True, "next"), (True, "last"), (True, "next"),
            (True, "last"), (False, "last")]
    with _served(policy) as srv:
        client = _client(srv)
        meta = client.get_server_metadata()[wire.META_ONLINE]
        assert (meta["rule"], meta["gamma"], meta["multiplier"], meta["episodes"]) == ("quantile", 0.2, 1.0, 0)
        pending, replies, flags = _run_episodes(client, ref, plan, "a")
        assert pending is None
        meta = _client(srv).get_server_metadata()[wire.META_ONLINE]  # (a client keeps its connect-time copy)
    assert meta["episodes"] == len(plan) == int(replies[-1][wire.ONLINE_EPISODES])
    assert meta["successes"] == 6 and meta["failures"] == 2
    assert np.float32(meta["multiplier"]) == ref.multiplier() == replies[-1][wire.ONLINE_MULTIPLIER]
    # the outcomes mattered: some successes were flagged (w went up), some were not (w went down)
    success_flags = [f for f, (s, _) in zip(flags, plan, strict=True) if s]
    assert any(success_flags) and not all(success_flags)
    assert len({float(r[wire.THRESHOLD]) for r in replies if int(r[wire.STEP]) == 0}) > 2
    # a new band is new params of the same shape: one compiled step for every episode
    assert policy.jitted_step._cache_size() == 1
    # what the server saved is what it reported
    _, _, saved, _ = online.load_state(path)
    np.testing.assert_array_equal(np.asarray(saved.level), np.asarray(ref.state.level))
    assert int(saved.episodes) == len(plan)


def test_the_state_survives_a_restart_and_refuses_another_detector(base_policy, monitor, tmp_path):
    path = tmp_path / "online.npz"
    ref = Offline(monitor)
    with _served(_policy(base_policy, monitor, path)) as srv:
        _run_episodes(_client(srv), ref, [(True, "last"), (True, "last"), (False, "last")], "before")
    before = path.read_bytes()
    with _served(_policy(base_policy, monitor, path)) as srv:  # a fresh process's view: only the file carries over
        client = _client(srv)
        meta = client.get_server_metadata()[wire.META_ONLINE]
        assert np.float32(meta["multiplier"]) == ref.multiplier() and meta["episodes"] == 3
        _, replies, _ = _run_episodes(client, ref, [(True, "last")], "after")  # the band continues from there
    assert int(replies[-1][wire.ONLINE_EPISODES]) == 4
    other = monitor_lib.Monitor.random(FEATURE, 64, kind="mlp", seed=3, band_len=BAND_LEN + 2, hidden=16)
    after = path.read_bytes()
    assert after != before
    with pytest.raises(online.OnlineStateError, match="another detector"):
        OnlineBand.open(path, other)
    with pytest.raises(online.OnlineStateError, match="γ = 0.2, asked for 0.5"):
        OnlineBand.open(path, monitor, gamma=0.5)
    assert path.read_bytes() == after  # refused, not overwritten


def test_two_connections_share_one_state(base_policy, monitor, tmp_path):
    path = tmp_path / "online.npz"
    policy = _policy(base_policy, monitor, path)
    ref = Offline(monitor)
    with _served(policy) as srv:
        a, b = _client(srv), _client(srv)
        # interleaved: each episode's band must include the other connection's outcomes
        for i in range(3):
            _run_episodes(a, ref, [(True, "last")], f"a{i}")
            _run_episodes(b, ref, [(i != 1, "last")], f"b{i}")
        assert _client(srv).get_server_metadata()[wire.META_ONLINE]["episodes"] == 6
        # concurrent: every outcome counts once (one lock around observe + save)
        errors = []

        def worker(tag):
            try:
                c = _client(srv)
                for i in range(2):
                    for t in range(CALLS):
                        c.infer(_obs(t, f"{tag}-{i}", **({wire.OUTCOME: True} if t == CALLS - 1 else {})))
            except Exception as e:  # reported below: an assert in a thread would not fail the test
                errors.append(e)

        threads = [threading.Thread(target=worker, args=(f"w{k}",)) for k in range(3)]
        for th in threads:
            th.start()
        for th in threads:
            th.join(120)
        assert not errors
        meta = _client(srv).get_server_metadata()[wire.META_ONLINE]
    assert meta["episodes"] == 12 and meta["successes"] == 11 and meta["failures"] == 1
    _, _, saved, _ = online.load_state(path)
    assert int(saved.episodes) == 12 and np.float32(saved.level[0]) == np.float32(meta["multiplier"])


def test_the_client_helper_reports_with_the_next_episodes_first_call(base_policy, monitor, tmp_path):
    ref = Offline(monitor)
    with _served(_policy(base_policy, monitor, tmp_path / "online.npz")) as srv:
        client = MonitoredClientPolicy(host="127.0.0.1", port=srv.port)
        for success in (True, False, True):
            episode = [client.infer(tiny.libero_example(t)) for t in range(CALLS)]
            np.testing.assert_array_equal([r[wire.THRESHOLD] for r in episode], ref.band())
            ref.observe(success=success, flagged=any(bool(r[wire.FLAG]) for r in episode))
            client.report_outcome(success=success)
        last = client.infer(tiny.libero_example(0))
    assert str(last[wire.EPISODE_START]) == f"new {wire.EPISODE_ID}" and int(last[wire.ONLINE_EPISODES]) == 3
    assert last[wire.THRESHOLD] == ref.band()[0] and last[wire.ONLINE_MULTIPLIER] == ref.multiplier()


def test_outcomes_that_cannot_count_are_ignored(base_policy, monitor, tmp_path):
    policy = _policy(base_policy, monitor, tmp_path / "online.npz")
    s = Session()
    # the first call of the first episode: there is no episode before it
    r = policy.infer(_obs(0, "x", **{wire.OUTCOME: True}), session=s)
    assert int(r[wire.ONLINE_EPISODES]) == 0
    policy.infer(_obs(1, "x", **{wire.OUTCOME: True}), session=s)  # its last call: counts
    r = policy.infer(_obs(2, "x", **{wire.OUTCOME: False}), session=s)  # a second one for the same episode
    assert int(r[wire.ONLINE_EPISODES]) == 1
    r = policy.infer(_obs(3, "y", **{wire.OUTCOME: False}), session=s)  # the next episode's first: already reported
    assert int(r[wire.ONLINE_EPISODES]) == 1 and policy.online.metadata()["failures"] == 0
    with pytest.raises(Exception, match="safe/outcome must be a scalar bool"):
        policy.infer(_obs(4, "y", **{wire.OUTCOME: "yes"}), session=s)
    # without online calibration the key is accepted and ignored, and the replies carry no online keys
    plain = MonitoredPolicy(base_policy, monitor=monitor, episode_idle_s=None)
    r = plain.infer(_obs(0, "x", **{wire.OUTCOME: True}))
    assert wire.ONLINE_MULTIPLIER not in r and plain.metadata[wire.META_ONLINE] is None


def test_serve_flags_need_a_detector_and_a_state(tmp_path):
    with pytest.raises(ConfigError, match="--online-state needs --detector"):
        serve_cli.Args(online_state=tmp_path / "s.npz")
    with pytest.raises(ConfigError, match="--online-gamma needs --online-state"):
        serve_cli.Args(online_gamma=0.3)
    not_a_state = tmp_path / "notes.npz"
    not_a_state.write_bytes(b"mine")
    with pytest.raises(online.OnlineStateError, match="not a readable online calibration state"):
        OnlineBand.open(not_a_state, monitor_lib.Monitor.random(FEATURE, 8, band_len=4, hidden=8))
    assert not_a_state.read_bytes() == b"mine"


_SAVER = textwrap.dedent("""
    import sys, types
    import numpy as np
    from openpi_hooks.serving.online_band import OnlineBand
    band = np.arange(1, 9, dtype=np.float32)
    mon = types.SimpleNamespace(params={"band": band}, alpha=0.15, source="planted")
    ob = OnlineBand.open(sys.argv[1], mon)
    i = 0
    while True:
        ob.observe(success=True, flagged=i % 7 == 0)
        i += 1
        print(ob.episodes, flush=True)
""")


def test_a_kill_during_the_server_save_loses_at_most_the_last_update(tmp_path):
    path = tmp_path / "online.npz"
    for round_ in range(2):  # the second round resumes from what the first left
        start = online.load_state(path)[2].episodes if path.exists() else 0
        child = subprocess.Popen([sys.executable, "-c", _SAVER, str(path)], stdout=subprocess.PIPE, text=True,
                                 env={**os.environ, "JAX_PLATFORMS": "cpu"})
        seen = []
        try:
            for line in child.stdout:
                seen.append(int(line))
                if len(seen) >= 40 + 13 * round_:
                    break
            os.kill(child.pid, signal.SIGKILL)  # mid-loop: most of a loop iteration is the save
        finally:
            child.kill()
            child.wait(30)
        assert seen[0] == int(start) + 1
        _, _, state, _ = online.load_state(path)  # always loadable
        assert seen[-1] <= int(state.episodes) <= seen[-1] + 1
