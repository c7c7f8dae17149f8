"""Served episodes in Rerun: through the websocket server and an unmodified openpi_client, the logger
(a server observer) writes an .rrd whose scores, thresholds, first flag and latency equal the replies."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("rerun")
pytest.importorskip("openpi")


pytest.importorskip("openpi_client")

from openpi_client import websocket_client_policy  # noqa: E402

# the same planted detector as the logger's own tests (a band no score reaches before call FLAG_AT)
from test_rerun_log import FLAG_AT, _planted_monitor  # noqa: E402

from openpi_hooks.serving import rerun_log  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.evaluation.rerun_view import read_columns  # noqa: E402
from safe_jax.shared import wire  # noqa: E402

CALLS = 5


def _scalars(cols, path):
    return np.array([v[0] for v in cols[path]["Scalars:scalars"]])


def test_served_episodes_logged_to_rrd_equal_the_client_replies(tmp_path):
    mon = _planted_monitor()
    policy = MonitoredPolicy(tiny.make_tiny_libero_policy("pi0", seed=0), monitor=mon)
    out = tmp_path / "live.rrd"
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0)
    assert rerun_log.attach(srv) is None  # neither --rerun nor --rerun-save: no logger
    log = rerun_log.attach(srv, save=out)  # what `safe-jax serve --rerun-save` does
    log.jpeg_quality = None  # raw frames, to compare bit for bit
    serve_in_thread(srv)
    replies, sent = [], []
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
        for ep in ("a", "b"):  # explicit boundaries: two monitor episodes on one connection
            for t in range(CALLS):
                obs = {**tiny.libero_example(seed=t, prompt=f"task {ep}"), wire.EPISODE_ID: ep}
                replies.append(client.infer(obs))
                sent.append(obs)
        # observers run after each reply is sent, on their own thread: wait until the last one has queued
        deadline = time.monotonic() + 30
        while log.accepted + log.dropped < len(replies) and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        srv.shutdown()
        log.close()  # drains the queue, flushes the file
    cols = read_columns(out)
    episodes = sorted({int(r[wire.EPISODE]) for r in replies})
    assert len(episodes) == 2 and log.dropped == 0 and log.failed == 0
    logged = 0
    for e in episodes:
        rs = [r for r in replies if int(r[wire.EPISODE]) == e]
        obs = [o for o, r in zip(sent, replies, strict=True) if int(r[wire.EPISODE]) == e]
        base = f"/conn/0/episode/{e}"
        assert cols[f"{base}/safe/score"]["call"] == list(range(len(rs)))
        np.testing.assert_array_equal(np.float32(_scalars(cols, f"{base}/safe/score")),
                                      np.float32([r[wire.SCORE] for r in rs]))
        np.testing.assert_array_equal(np.float32(_scalars(cols, f"{base}/safe/threshold")),
                                      np.float32([r[wire.THRESHOLD] for r in rs]))
        np.testing.assert_allclose(_scalars(cols, f"{base}/latency_ms"),
                                   [r["server_timing"]["infer_ms"] for r in rs], rtol=1e-12)
        flags = [bool(r[wire.FLAG]) for r in rs]
        assert flags == [t >= FLAG_AT for t in range(len(rs))]  # the planted band
        assert cols.get(f"{base}/safe/flag", {}).get("call", []) == ([flags.index(True)] if any(flags) else [])
        bufs = cols[f"{base}/camera/observation/wrist_image"]["Image:buffer"]
        for o, buf in zip(obs, bufs, strict=True):  # the images the policy saw, as the client sent them
            np.testing.assert_array_equal(np.asarray(buf[0], np.uint8).reshape(224, 224, 3),
                                          o["observation/wrist_image"])
        assert [v[0] for v in cols[f"{base}/prompt"]["TextLog:text"]] == [obs[0]["prompt"]]
        logged += len(rs)
    assert logged == len(replies) == log.accepted


def test_serve_flags_parse_and_an_existing_rerun_save_file_is_refused(tmp_path):
    import tyro

    from openpi_hooks.serving import serve as serve_cli
    from safe_jax.shared.errors import ConfigError

    addr = "rerun+http://127.0.0.1:9876/proxy"
    args = tyro.cli(serve_cli.Args, args=["--rerun", addr, "--rerun-save", str(tmp_path / "new.rrd"), "policy:tiny"])
    assert args.rerun == addr and args.rerun_save == tmp_path / "new.rrd"
    (tmp_path / "old.rrd").write_bytes(b"keep")
    with pytest.raises(ConfigError, match="exists"):
        tyro.cli(serve_cli.Args, args=["--rerun-save", str(tmp_path / "old.rrd"), "policy:tiny"])
    assert (tmp_path / "old.rrd").read_bytes() == b"keep"
