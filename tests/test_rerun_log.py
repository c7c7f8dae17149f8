"""The live Rerun logger of the policy server, standalone: a saved .rrd read back with Rerun's reader
holds the replies' scores and thresholds, the flag event at the first flagged call, the images the
policy saw, the prompt and the latency; logging never blocks the caller."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("openpi")

import jax.numpy as jnp  # noqa: E402

from openpi_hooks.serving import rerun_log  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.evaluation.rerun_view import read_columns  # noqa: E402
from safe_jax.method import monitor as monitor_lib  # noqa: E402
from safe_jax.shared import wire  # noqa: E402

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
FLAG_AT = 2


def _planted_monitor():
    """A random detector under a band that no score reaches before call FLAG_AT and every score after."""
    mon = monitor_lib.Monitor.random(FEATURE, 64, kind="mlp", seed=1, band_len=8, hidden=16)
    band = np.where(np.arange(8) < FLAG_AT, 1e30, -1e30).astype(np.float32)
    return dataclasses.replace(mon, params={**mon.params, "band": jnp.asarray(band)})


def _base(conn, episode):
    return f"/conn/{conn}/episode/{episode}"


def _values(cols, path, column="Scalars:scalars"):
    return [v[0] for v in cols[path][column]]


def test_logged_episode_equals_the_monitored_policys_replies(tmp_path):
    """Two episodes of a tiny π0 with a random detector under a planted band (flags from call FLAG_AT)."""
    mon = _planted_monitor()
    policy = MonitoredPolicy(tiny.make_tiny_libero_policy("pi0", seed=0), monitor=mon)
    out = tmp_path / "live.rrd"
    replies, obs_seen = {}, {}
    with rerun_log.RerunLogger(save=out, jpeg_quality=None) as log:
        for ep in ("ep-a", "ep-b"):
            for t in range(6):
                obs = {**tiny.libero_example(seed=10 * t + len(ep), prompt=f"task {ep}"), wire.EPISODE_ID: ep}
                reply = policy.infer(obs)
                assert log.log_call(7, ep, rerun_log.images_of(obs), obs["prompt"], reply, latency_s=0.001 * (t + 1))
                replies.setdefault(ep, []).append(reply)
                obs_seen.setdefault(ep, []).append(obs)
    cols = read_columns(out)
    for ep, rs in replies.items():
        base = _base(7, ep)
        score = np.array([float(r[wire.SCORE]) for r in rs], np.float32)
        thr = np.array([float(r[wire.THRESHOLD]) for r in rs], np.float32)
        assert cols[f"{base}/safe/score"]["call"] == list(range(6))
        np.testing.assert_array_equal(np.float32(_values(cols, f"{base}/safe/score")), score)
        np.testing.assert_array_equal(np.float32(_values(cols, f"{base}/safe/threshold")), thr)
        np.testing.assert_allclose(_values(cols, f"{base}/latency_ms"), np.arange(1, 7), rtol=1e-9)
        flags = [bool(r[wire.FLAG]) for r in rs]
        assert flags == [t >= FLAG_AT for t in range(len(rs))]  # the planted band
        assert cols.get(f"{base}/safe/flag", {}).get("call", []) == ([flags.index(True)] if any(flags) else [])
        assert flags == list(score >= thr)  # the reply's flag is the band compare, so the event is at the first one
        for cam in ("observation/image", "observation/wrist_image"):
            bufs = cols[f"{base}/camera/{cam}"]["Image:buffer"]
            for t, buf in enumerate(bufs):
                np.testing.assert_array_equal(np.asarray(buf[0], np.uint8).reshape(224, 224, 3), obs_seen[ep][t][cam])
        assert _values(cols, f"{base}/prompt", "TextLog:text") == [f"task {ep}"]  # logged once: it never changed


def test_a_stuck_sink_never_blocks_the_caller_and_drops_are_counted(tmp_path, monkeypatch):
    out = tmp_path / "stuck.rrd"
    release = threading.Event()
    log = rerun_log.RerunLogger(save=out, max_queue=4)
    write = log._write
    monkeypatch.setattr(log, "_write", lambda c: (release.wait(30), write(c)))
    reply = {wire.SCORE: np.float32(0.5), wire.THRESHOLD: np.float32(1.0), wire.FLAG: False}
    accepted = [log.log_call("c", 0, {}, "p", {**reply, wire.SCORE: np.float32(i)}, 0.0) for i in range(20)]
    assert not all(accepted) and log.dropped == accepted.count(False)  # returned at once, though nothing was written
    release.set()
    log.close()
    assert not log.log_call("c", 0, {}, "p", reply, 0.0)  # closed: refused, not queued
    kept = [i for i, ok in enumerate(accepted) if ok]
    assert _values(read_columns(out), "/conn/c/episode/0/safe/score") == [float(i) for i in kept]


def test_refuses_to_overwrite_a_save_file_and_needs_a_sink(tmp_path):
    out = tmp_path / "x.rrd"
    out.write_bytes(b"keep me")
    with pytest.raises(rerun_log.RerunLogError, match="exists"):
        rerun_log.RerunLogger(save=out)
    assert out.read_bytes() == b"keep me"
    with pytest.raises(rerun_log.RerunLogError, match="--rerun"):
        rerun_log.RerunLogger()


def test_images_of_finds_the_cameras_of_an_observation():
    obs = tiny.libero_example(0)
    obs["nested"] = {"cam": np.zeros((3, 8, 8), np.uint8), "depth": np.zeros((8, 8), np.float32)}
    assert sorted(rerun_log.images_of(obs)) == ["nested/cam", "observation/image", "observation/wrist_image"]
