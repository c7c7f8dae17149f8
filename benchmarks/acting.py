"""What ``--on-flag resample`` adds to a policy call, and whether its candidates' scores differ enough to
choose between, on the tiny π0 LIBERO policy with a random MLP detector.

    python -m benchmarks.acting --out docs/benchmarks            # K = 5, 10 vs report
    python -m benchmarks.acting --candidates 2 --rounds 3 --out /tmp/acting   # a smoke run

Latency: each arm is a :class:`~openpi_hooks.serving.policy.MonitoredPolicy` (report; resample at each K,
rule ``lowest_score``); one round calls every arm once on the same observation, arms interleaved, after a
compiling call and ``--warmup`` rounds. The added latency of resample at K is the median over rounds of
(resample_K − report) within a round, with a 95 % percentile-bootstrap interval over rounds ("within
noise" when it holds 0); the load average before and after is written beside it.

Candidate spread: over ``--spread-calls`` calls of one episode at the largest K, each candidate's score
increment s_t − s_{t−1} (what the MLP detector adds at this call); the within-call spread of the K
increments against the spread of the plain draw's increment across calls (different observations),
and the gain of the lowest candidate over the plain draw, in units of the band's per-call increment.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import statistics

import numpy as np
import tyro

from benchmarks import common
from safe_jax.shared import wire

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
BAND_STEP = 0.5  # Monitor.random's MLP band: 0.5 per call


@dataclasses.dataclass
class Args:
    out: Path = Path("docs/benchmarks")
    candidates: tuple[int, ...] = (5, 10)
    rounds: int = 30
    warmup: int = 2
    spread_calls: int = 20
    seed: int = 0


def _policies(args: Args) -> dict:
    from openpi_hooks.serving.on_flag import OnFlagConfig
    from openpi_hooks.serving.policy import MonitoredPolicy
    from openpi_hooks.small_models import tiny
    from safe_jax.method import monitor as monitor_lib

    base = tiny.make_tiny_libero_policy("pi0", seed=args.seed)
    monitor = monitor_lib.Monitor.random(FEATURE, 64, kind="mlp", seed=3, band_len=64, hidden=16)
    arms = {"report": MonitoredPolicy(base, monitor=monitor)}
    for k in args.candidates:
        arms[f"resample_k{k}"] = MonitoredPolicy(
            base, monitor=monitor, on_flag=OnFlagConfig(mode="resample", candidates=k, rule="lowest_score"))
    return arms


def latency(arms: dict, args: Args) -> dict:
    from openpi_hooks.small_models import tiny

    obs = {**tiny.libero_example(args.seed), wire.EPISODE_ID: "bench"}
    for policy in arms.values():  # compile
        policy.infer(obs)
    timed = common.interleaved({name: (lambda p=p: p.infer(obs)) for name, p in arms.items()},
                               warmup=args.warmup, reps=args.rounds)
    report = timed["report"]["samples_ms"]
    rows = {"report": {"median_ms": timed["report"]["median_ms"], "ci95_ms": timed["report"]["ci95_ms"]}}
    for name in arms:
        if name == "report":
            continue
        added = common.paired_difference(timed[name]["samples_ms"], report)  # paired: the same round
        rows[name] = {"median_ms": timed[name]["median_ms"], "ci95_ms": timed[name]["ci95_ms"],
                      "added_median_ms": added["median_ms"], "added_ci95_ms": added["ci95_ms"],
                      "added_within_noise": added["within_noise"]}
    return {"rows": rows, "samples_ms": {k: v["samples_ms"] for k, v in timed.items()}}


def candidate_spread(policy, args: Args) -> dict:
    from openpi_hooks.small_models import tiny

    previous = 0.0
    within, plain, gain = [], [], []
    for i in range(args.spread_calls):
        reply = policy.infer({**tiny.libero_example(args.seed + 100 + i), wire.EPISODE_ID: "spread"})
        increments = np.asarray(reply[wire.ACTING_SCORES], float) - previous
        within.append(float(np.std(increments)))
        plain.append(float(increments[0]))
        gain.append(float(increments[0] - increments.min()))
        previous = float(reply[wire.SCORE])
    return {"calls": args.spread_calls, "within_call_std": statistics.median(within),
            "plain_across_calls_std": float(np.std(plain)), "gain_median": statistics.median(gain),
            "gain_per_band_step": statistics.median(gain) / BAND_STEP}


def markdown(result: dict) -> str:
    lat = result["latency"]["rows"]
    load = result["load_avg"]
    load_cell = common.load_text(load["after"])
    lines = ["| arm | median ms/call [95 % CI] | added vs report, median [95 % bootstrap interval] "
             "| load after (1/5/15 min) |", "|---|---|---|---|"]
    for name, row in lat.items():
        median = common.interval_text(row["median_ms"], row["ci95_ms"], digits=1)
        added = "" if name == "report" else common.effect_text(row["added_median_ms"], row["added_ci95_ms"],
                                                               noise=row["added_within_noise"], digits=1, unit=" ms")
        lines.append(f"| {name} | {median} | {added} | {load_cell} |")
    s = result["spread"]
    lines += ["", f"Load average (1, 5, 15 min) before {load['before']}, after {load['after']}; "
              f"{result['rounds']} interleaved rounds.", "",
              f"Candidate spread at K = {result['spread_k']} over {s['calls']} calls: within-call std of the K "
              f"score increments {s['within_call_std']:.4f}, the plain draw's increment across calls "
              f"{s['plain_across_calls_std']:.4f}; median gain of the lowest candidate over the plain draw "
              f"{s['gain_median']:.4f} ({s['gain_per_band_step']:.1%} of the band's per-call step)."]
    return "\n".join(lines)


def run(args: Args) -> dict:
    before = common.load_average()
    arms = _policies(args)
    result = {"rounds": args.rounds, "candidates": list(args.candidates), "latency": latency(arms, args)}
    k = max(args.candidates)
    result["spread_k"] = k
    result["spread"] = candidate_spread(arms[f"resample_k{k}"], args)
    result["load_avg"] = {"before": before, "after": common.load_average()}
    common.write(args.out, "acting", result, markdown(result))
    return result


if __name__ == "__main__":
    print(markdown(run(tyro.cli(Args))))
