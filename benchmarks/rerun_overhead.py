"""What live Rerun logging (``safe-jax serve --rerun-save``) adds to a monitored policy call, A/B in one run.

    python -m benchmarks.rerun_overhead --out docs/benchmarks

Variants, timed interleaved (:func:`benchmarks.common.interleaved`) on the same
:class:`openpi_hooks.serving.policy.MonitoredPolicy` (a tiny LIBERO π0 from
:mod:`openpi_hooks.small_models.tiny`, with the LIBERO transforms, and a random detector fused into its
jitted step), batch 1, two 224×224 camera images:

- ``off``: ``policy.infer(obs)``, what the server runs today;
- ``on``: ``policy.infer(obs)`` then :meth:`openpi_hooks.serving.rerun_log.RerunLogger.log_call` with the
  observation's images and the reply, the logger writing an ``.rrd`` file (JPEG frames) on its thread.

``on`` minus ``off`` (the median over rounds of the within-round difference, with its 95 % bootstrap
interval; "within noise" when the interval holds 0) is what the server's inference path pays: the
enqueue on the calling thread, plus whatever the logger's thread (image encoding, the file sink)
takes from the same cores while the next call runs. The enqueue alone is timed too, with many more
repetitions, since the difference of two medians cannot resolve microseconds. Calls the logger
dropped (queue full) are reported: a dropped call costs the caller nothing, so a run that dropped
many would understate the cost.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import statistics
import tempfile
import time

import tyro

from benchmarks import common


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench")
    reps: int = 30
    warmup: int = 3
    enqueue_reps: int = 300
    """repetitions of log_call alone"""
    jpeg_quality: int = 85
    """0: log the frames uncompressed"""
    detector: str = "mlp"
    seed: int = 0


def main(args: Args) -> dict:
    import jax

    from openpi_hooks.serving import rerun_log
    from openpi_hooks.serving.policy import MonitoredPolicy
    from openpi_hooks.small_models import tiny
    from safe_jax.method.monitor import Monitor
    from safe_jax.shared import wire

    if args.reps < 1 or args.warmup < 0 or args.enqueue_reps < 1:
        raise ValueError("reps and enqueue_reps must be >= 1, warmup >= 0")
    base = tiny.make_tiny_libero_policy("pi0", seed=args.seed)
    probe = MonitoredPolicy(base)
    name = probe.feature_set.names[0]
    monitor = Monitor.random(name, probe.feature_set.dims()[name], args.detector, seed=args.seed, band_len=64)
    policy = MonitoredPolicy(base, monitor=monitor)
    obs = {**tiny.libero_example(args.seed), wire.EPISODE_ID: "bench"}
    images = rerun_log.images_of(obs)

    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "bench.rrd"
        log = rerun_log.RerunLogger(save=rrd, jpeg_quality=args.jpeg_quality or None)
        calls = {"on": 0}

        def off():
            policy.infer(obs)

        def on():
            t = time.perf_counter()
            reply = policy.infer(obs)
            log.log_call("bench", "ep", images, obs["prompt"], reply, time.perf_counter() - t)
            calls["on"] += 1

        policy.infer(obs)  # compile outside the timing
        timings = common.interleaved({"off": off, "on": on}, warmup=args.warmup, reps=args.reps)
        reply = policy.infer(obs)
        enqueue_us = []
        for _ in range(args.enqueue_reps):
            t = time.perf_counter()
            log.log_call("bench", "enqueue", images, obs["prompt"], reply, 0.0)
            enqueue_us.append((time.perf_counter() - t) * 1e6)
            time.sleep(0.002)  # let the thread keep up: time the enqueue, not a full queue's drop
        t = time.perf_counter()
        log.close()
        close_s = time.perf_counter() - t
        rrd_bytes = rrd.stat().st_size

    overhead = common.paired_difference(timings["on"]["samples_ms"], timings["off"]["samples_ms"])
    figs = {
        "backend": jax.default_backend(),
        "setting": dataclasses.asdict(args) | {"out": str(args.out)},
        "images": {k: list(v.shape) for k, v in images.items()},
        "timings": timings,
        "overhead_ms": overhead["median_ms"],
        "overhead_pct": overhead["pct"],
        "overhead": overhead,
        "load_avg": timings["off"]["load_avg_after"],
        "enqueue_us": {"median": statistics.median(enqueue_us), "ci95": list(common.bootstrap_interval(enqueue_us)),
                       "min": min(enqueue_us),
                       "p95": sorted(enqueue_us)[int(0.95 * (len(enqueue_us) - 1))]},
        "logged_calls": calls["on"] + args.enqueue_reps,
        "dropped": log.dropped,
        "failed": log.failed,
        "close_s": close_s,
        "rrd_bytes": rrd_bytes,
    }
    md = _markdown(figs)
    common.write(args.out, "rerun_overhead", figs, md)
    print(md)
    return figs


def _markdown(f: dict) -> str:
    t = f["timings"]
    e = f["enqueue_us"]
    o = f["overhead"]
    load = common.load_text(f["load_avg"])
    return "\n".join([
        f"Monitored tiny π0 (LIBERO transforms, {f['setting']['detector']} detector fused), batch 1, "
        f"images {f['images']}, backend {f['backend']}, JPEG quality {f['setting']['jpeg_quality']}.",
        "",
        "| variant | median ms [95 % CI] | min ms | load (1/5/15 min) |",
        "|---|---|---|---|",
        f"| off (policy.infer) | {common.interval_text(t['off']['median_ms'], t['off']['ci95_ms'])} "
        f"| {t['off']['min_ms']:.2f} | {load} |",
        f"| on (+ RerunLogger.log_call, .rrd sink) | {common.interval_text(t['on']['median_ms'], t['on']['ci95_ms'])} "
        f"| {t['on']['min_ms']:.2f} | {load} |",
        "",
        f"on − off (median over rounds of the within-round difference [95 % CI]): "
        f"{common.effect_text(o['median_ms'], o['ci95_ms'], noise=o['within_noise'], unit=' ms')}, "
        f"{common.effect_text(o['pct'], o['ci95_pct'], noise=o['within_noise'], digits=1, unit=' %')} of off; "
        f"{f['setting']['reps']} interleaved reps, load {load}.",
        f"log_call alone (the enqueue, on the caller's thread): median "
        f"{common.interval_text(e['median'], e['ci95'], digits=1)} µs, p95 {e['p95']:.1f} µs, "
        f"min {e['min']:.1f} µs over {f['setting']['enqueue_reps']} calls.",
        f"Logged {f['logged_calls']} calls, dropped {f['dropped']}, failed {f['failed']}; close (flush) took "
        f"{f['close_s']:.2f} s; .rrd {f['rrd_bytes'] / 1e6:.1f} MB.",
    ])


if __name__ == "__main__":
    main(tyro.cli(Args))
