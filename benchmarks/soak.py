"""A long run of the monitored server: ``safe-jax serve`` (tiny π0, a detector, online calibration and the drift
alarm) driven by openpi's stock client for tens of thousands of calls, the episodes split by the server's own
prompt-change rule. Every ``--window`` calls it records the server process's RSS, open descriptors and
threads (from /proc) and the client's p50 / p99 round trip over that window.

    python -m benchmarks.soak --calls 20000 --episode-calls 100 --out docs/benchmarks

The verdicts: RSS growth after the warm-up windows (``--warmup``) as a share of the first post-warm-up value
(goal ≤ 5 %), descriptors and threads (goal: no growth), and the p99 of the last windows against the first
post-warm-up ones (median ratio with its bootstrap interval; "within noise" when it holds 1).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
import re
import subprocess
import sys
import tempfile
import time

import numpy as np
import tyro

from benchmarks import common

PROMPTS = ("put the black bowl on the plate", "pick up the alphabet soup and place it in the basket")


@dataclasses.dataclass(frozen=True)
class Args:
    calls: int = 20000
    episode_calls: int = 100
    """calls per episode (the prompt alternates between episodes: the server's prompt-change rule splits them)"""
    window: int = 1000
    warmup: int = 2
    """windows before the reference values (compilation, allocator growth)"""
    out: Path = Path("runs/bench")
    name: str = "soak"


def _proc_figures(pid: int) -> dict:
    status = Path(f"/proc/{pid}/status").read_text()
    rss_kb = int(re.search(r"VmRSS:\s+(\d+) kB", status).group(1))
    threads = int(re.search(r"Threads:\s+(\d+)", status).group(1))
    return {"rss_mb": round(rss_kb / 1024, 1), "fds": len(os.listdir(f"/proc/{pid}/fd")), "threads": threads}


def _detector(tmp: Path) -> tuple[Path, Path]:
    from safe_jax.evaluation import protocol_config
    from safe_jax.method import checkpoint, drift_files
    from safe_jax.method import detectors as D
    from safe_jax.method.monitor import load_monitor

    cfg = D.DetectorConfig(kind="mlp", input_dim=64, hidden=16)
    _, params = D.split_params(cfg, 0)
    alphas = np.asarray(protocol_config.DEFAULT_ALPHAS)
    det = checkpoint.save_detector(tmp / "det", cfg, params, feature_name="pi0/pre_velocity:hori=mean,diff=last",
                                   alphas=alphas, bands=np.ones((alphas.size, 16), np.float32), alpha=0.15)
    ref = drift_files.DriftReference(statistic="max_score", values=tuple(np.linspace(-1, 1, 50).tolist()),
                                     counts=drift_files.CalibrationCounts(20, 25, 2, 25),
                                     detector=drift_files.DetectorIdentity.of(load_monitor(det)))
    return det, drift_files.save_reference(tmp / "reference.json", ref)


def _start(tmp: Path, det: Path, ref: Path) -> tuple[subprocess.Popen, int]:
    log = tmp / "server.log"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "openpi_hooks.serving.serve", "--host", "127.0.0.1", "--port",
                                 "0", "--detector", str(det), "--online-state", str(tmp / "online.npz"),
                                 "--drift-reference", str(ref), "--drift-state", str(tmp / "drift.json"),
                                 "--episode-idle-s", "0", "policy:tiny"], env=env, stdout=f, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline:
        if (m := re.search(r"serving on 127\.0\.0\.1:(\d+)", log.read_text())):
            return proc, int(m.group(1))
        if proc.poll() is not None:
            break
        time.sleep(0.5)
    proc.kill()
    raise RuntimeError(f"the server did not start:\n{log.read_text()[-2000:]}")


def run(a: Args) -> dict:
    from openpi_client import websocket_client_policy

    from openpi_hooks.small_models import tiny

    tmp = Path(tempfile.mkdtemp(prefix="safe-jax-soak-"))
    det, ref = _detector(tmp)
    proc, port = _start(tmp, det, ref)
    windows = []
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
        obs = [tiny.libero_example(i) for i in range(4)]
        lat: list[float] = []
        for i in range(a.calls):
            episode = i // a.episode_calls
            t0 = time.perf_counter()
            client.infer({**obs[i % 4], "prompt": PROMPTS[episode % 2]})
            lat.append((time.perf_counter() - t0) * 1000)
            if (i + 1) % a.window == 0:
                w = np.asarray(lat[-a.window:])
                windows.append({"calls": i + 1, "episodes": episode + 1, **_proc_figures(proc.pid),
                                "p50_ms": round(float(np.percentile(w, 50)), 2),
                                "p99_ms": round(float(np.percentile(w, 99)), 2), "load_1m": common.load_average()[0]})
                print(windows[-1], flush=True)
    finally:
        proc.terminate()
        proc.wait(60)
    ref_w, last = windows[a.warmup], windows[-1]
    tail = windows[-max(1, (len(windows) - a.warmup) // 3):]
    head = windows[a.warmup:a.warmup + len(tail)]
    ratios = [t["p99_ms"] / h["p99_ms"] for t, h in zip(tail, head, strict=True)]
    ratio = [float(np.median(ratios)), *common.bootstrap_interval(ratios)]
    return {"calls": a.calls, "episode_calls": a.episode_calls, "window": a.window, "warmup_windows": a.warmup,
            "windows": windows,
            "rss_growth_pct": round(100 * (max(w["rss_mb"] for w in windows[a.warmup:]) - ref_w["rss_mb"])
                                    / ref_w["rss_mb"], 2),
            "fds": [ref_w["fds"], max(w["fds"] for w in windows[a.warmup:]), last["fds"]],
            "threads": [ref_w["threads"], max(w["threads"] for w in windows[a.warmup:]), last["threads"]],
            "p99_last_over_first": ratio, "p99_within_noise": common.within_noise(ratio[1:], 1.0, rounds=len(tail))}


def markdown(r: dict) -> str:
    lines = [f"{r['calls']} calls, {r['calls'] // r['episode_calls']} episodes of {r['episode_calls']} (split by "
             f"the server's prompt-change rule); tiny π0 + MLP detector + online calibration + drift alarm.", "",
             "| calls | episodes | RSS (MB) | fds | threads | p50 (ms) | p99 (ms) | load (1 min) |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {w['calls']} | {w['episodes']} | {w['rss_mb']} | {w['fds']} | {w['threads']} | {w['p50_ms']} | "
              f"{w['p99_ms']} | {w['load_1m']} |" for w in r["windows"]]
    med, lo, hi = r["p99_last_over_first"]
    lines += ["", f"- RSS growth after {r['warmup_windows']} warm-up windows: {r['rss_growth_pct']} % (goal ≤ 5 %)",
              f"- descriptors (after warm-up, max, last): {r['fds']}; threads: {r['threads']} (goal: no growth)",
              f"- p99 of the last windows over the first post-warm-up ones: {med:.2f} [{lo:.2f}, {hi:.2f}]"
              + (" — within noise" if r["p99_within_noise"] else "")]
    return "\n".join(lines)


def main(a: Args) -> dict:
    r = run(a)
    common.write(a.out, a.name, r, markdown(r))
    return r


if __name__ == "__main__":
    main(tyro.cli(Args))
