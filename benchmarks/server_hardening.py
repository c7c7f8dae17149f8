"""What one hostile client costs the monitored server and the other clients: server RSS
before/after a 200 MB frame, and a canary client's call latency while a 200 MB frame arrives or a
model call is held. Serves a tiny π0 on 127.0.0.1 in this process.

    python -m benchmarks.server_hardening --out docs/benchmarks

The canary's calls during the big frame cannot be interleaved with its baseline calls (the frame
is one event), so the two are compared as medians, each with its 95 % bootstrap interval, and
their difference with an interval resampling each side on its own ("within noise" when it holds
0); the load average (1/5/15 min) is written beside them. Writes ``server_hardening.{json,md}``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import resource
import threading
import time

import numpy as np
import tyro

from benchmarks import common


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench")
    frame_mb: float = 200.0
    max_message_mb: float = 16.0
    canary_calls: int = 10


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def main(args: Args) -> dict:
    from openpi_client import msgpack_numpy, websocket_client_policy
    import websockets.exceptions
    import websockets.sync.client

    from openpi_hooks.serving.policy import MonitoredPolicy
    from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread
    from openpi_hooks.small_models import tiny

    policy = MonitoredPolicy(tiny.make_tiny_libero_policy("pi0", seed=0), episode_idle_s=None)
    server = MonitoredPolicyServer(policy, host="127.0.0.1", port=0, max_message_mb=args.max_message_mb)
    serve_in_thread(server)
    canary = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
    obs = tiny.libero_example(0)
    canary.infer(obs)  # compile

    def canary_ms(n):
        out = []
        for _ in range(n):
            t = time.perf_counter()
            canary.infer(obs)
            out.append(1e3 * (time.perf_counter() - t))
        return out

    # the hostile client runs in this process too: its frame is built before the "before" RSS
    frame = msgpack_numpy.Packer().pack({"observation/image": b"\0" * int(args.frame_mb * 2**20)})
    baseline = canary_ms(args.canary_calls)
    rss_before = _rss_mb()
    closed_code = None

    def send_big():
        nonlocal closed_code
        with websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", compression=None,
                                            max_size=None) as ws:
            msgpack_numpy.unpackb(ws.recv())
            try:
                ws.send(frame)
                ws.recv(timeout=60)
            except websockets.exceptions.ConnectionClosed as e:
                closed_code = None if e.rcvd is None else e.rcvd.code

    t = threading.Thread(target=send_big)
    t.start()
    during_big = canary_ms(args.canary_calls)
    t.join(120)
    rss_after = _rss_mb()

    release = threading.Event()
    real = policy.infer
    held = {"n": 0}

    def hold(o, **kw):
        if held["n"] == 0:
            held["n"] += 1
            release.wait(30)
        return real(o, **kw)

    policy.infer = hold
    other = threading.Thread(target=lambda: websocket_client_policy.WebsocketClientPolicy(
        host="127.0.0.1", port=server.port).infer(obs))
    other.start()
    time.sleep(0.5)
    import urllib.request

    t0 = time.perf_counter()
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=30) as r:
        status = r.status
    health_ms = 1e3 * (time.perf_counter() - t0)
    release.set()
    other.join(60)
    policy.infer = real
    server.shutdown()
    slowdown = common.unpaired_difference(during_big, baseline)
    load = common.load_average()
    figs = {
        "frame_mb": args.frame_mb, "max_message_mb": args.max_message_mb,
        "rss_mb_before_big_frame": round(rss_before, 1), "rss_mb_after_big_frame": round(rss_after, 1),
        "peak_rss_mb_process": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "big_frame_close_code": closed_code,
        "canary_ms_baseline": [round(x, 1) for x in baseline],
        "canary_ms_during_big_frame": [round(x, 1) for x in during_big],
        "canary_ms_baseline_ci95": list(common.bootstrap_interval(baseline)),
        "canary_ms_during_big_frame_ci95": list(common.bootstrap_interval(during_big)),
        "canary_slowdown_during_big_frame": slowdown, "load_avg": load,
        "healthz_status_during_held_call": status, "healthz_ms_during_held_call": round(health_ms, 1),
    }
    slowdown_text = common.effect_text(slowdown["median_ms"], slowdown["ci95_ms"], noise=slowdown["within_noise"],
                                       digits=1, unit=" ms")
    md = "\n".join([
        f"- {args.frame_mb:g} MB frame against --max-message-mb {args.max_message_mb:g}: closed with code "
        f"{closed_code}; server RSS {rss_before:.0f} → {rss_after:.0f} MB",
        f"- canary call ms (median [95 % CI], {args.canary_calls} calls each): baseline "
        f"{common.interval_text(np.median(baseline), figs['canary_ms_baseline_ci95'], digits=1)}, while the big "
        f"frame arrives "
        f"{common.interval_text(np.median(during_big), figs['canary_ms_during_big_frame_ci95'], digits=1)} "
        f"(max {max(during_big):.1f}); difference "
        f"{slowdown_text}; "
        f"load (1/5/15 min) {common.load_text(load)}",
        f"- /healthz while a model call is held: HTTP {status} in {health_ms:.1f} ms",
    ])
    common.write(args.out, "server_hardening", figs, md)
    print(md)
    return figs


if __name__ == "__main__":
    main(tyro.cli(Args))
