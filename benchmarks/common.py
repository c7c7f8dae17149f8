"""Shared by the benchmark scripts: the machine description and its load, A/B-interleaved timing,
the noise of a figure (median and 95 % bootstrap interval over repetitions; a difference or ratio
whose interval holds 0 or 1 is "within noise"), and writing a JSON of raw figures plus a markdown
summary."""

from __future__ import annotations

from collections.abc import Callable, Sequence
import json
import os
from pathlib import Path
import statistics
import time

import numpy as np

from safe_jax.reports.evaluation_report import machine


def load_average() -> list[float]:
    """The machine's 1, 5 and 15 minute load averages (``os.getloadavg``), written beside each figure."""
    return [round(x, 2) for x in os.getloadavg()]


def interleaved(fns: dict[str, Callable[[], object]], *, warmup: int = 2, reps: int = 7,
                settle_s: float = 0.0) -> dict[str, dict]:
    """Time each callable ``reps`` times, round-robin (A, B, C, A, B, C, ...) after ``warmup``
    rounds, so drift in machine load hits every variant alike. Each callable must block until
    its result is ready. ``settle_s`` sleeps (untimed) before every timed call: an arm that runs
    right after another framework's (XLA's thread pool, then PyTorch's) is slowed by it for a
    while after it returns (docs/benchmarks/README, "Reading training.md"). Returns per
    variant the median, its 95 % bootstrap interval, the min and all samples in milliseconds, and
    the load average when the timed rounds began and ended."""
    for _ in range(warmup):
        for f in fns.values():
            f()
    load_before = load_average()
    samples = {k: [] for k in fns}
    for _ in range(reps):
        for k, f in fns.items():
            if settle_s:
                time.sleep(settle_s)
            t = time.perf_counter()
            f()
            samples[k].append((time.perf_counter() - t) * 1e3)
    load_after = load_average()
    return {k: {"median_ms": statistics.median(v), "ci95_ms": list(bootstrap_interval(v)), "min_ms": min(v),
                "samples_ms": v, "load_avg_before": load_before, "load_avg_after": load_after}
            for k, v in samples.items()}


def write(out_dir: str | os.PathLike, name: str, figures: dict, markdown: str) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = {"benchmark": name, "machine": machine(), **figures}
    j = out / f"{name}.json"
    j.write_text(json.dumps(figures, indent=1))
    m = out / f"{name}.md"
    mach = figures["machine"]
    m.write_text(f"# {name}\n\nMachine: {mach['cpu_model']}, {mach['cores']} cores, "
                 f"jax devices {mach.get('jax_devices')} (load {mach.get('load_avg_1m')})\n\n{markdown}\n")
    return j, m


def bootstrap_interval(values, *, stat: Callable = statistics.median, reps: int = 2000, level: float = 0.95,
                       seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat`` over ``values`` (resampled with replacement)."""
    values = np.asarray(values, float)
    rng = np.random.default_rng(seed)
    draws = [stat(values[rng.integers(0, len(values), len(values))]) for _ in range(reps)]
    lo, hi = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def wilson_interval(successes: int, n: int, *, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a success rate (95 % for the default z); (0, 1) when n is 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * (p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5
    return max(0.0, centre - half), min(1.0, centre + half)


# Below this many rounds a percentile bootstrap has too few distinct resamples for a 95 % interval
# (2 rounds give 3), so a difference or ratio from fewer is reported within noise whatever its spread.
MIN_ROUNDS = 5


def within_noise(interval: Sequence[float], null: float, *, rounds: int = MIN_ROUNDS) -> bool:
    """Whether a difference's (null 0) or ratio's (null 1) interval holds the null value, or it
    comes from fewer than ``MIN_ROUNDS`` rounds."""
    return rounds < MIN_ROUNDS or interval[0] <= null <= interval[1]


def paired_difference(treatment_ms: Sequence[float], control_ms: Sequence[float]) -> dict:
    """treatment − control per interleaved round (the same round's load hits both), as its median,
    95 % bootstrap interval, both also in % of the control's median, and whether it is within noise."""
    diffs = np.asarray(treatment_ms, float) - np.asarray(control_ms, float)
    control = statistics.median(control_ms)
    lo, hi = bootstrap_interval(diffs)
    median = float(np.median(diffs))
    return {"median_ms": median, "ci95_ms": [lo, hi], "pct": 100 * median / control,
            "ci95_pct": [100 * lo / control, 100 * hi / control],
            "within_noise": within_noise((lo, hi), 0.0, rounds=diffs.size)}


def unpaired_difference(treatment_ms: Sequence[float], control_ms: Sequence[float], *, reps: int = 2000,
                        seed: int = 0) -> dict:
    """median(treatment) − median(control) for two conditions that cannot be interleaved round by
    round (one happens during an event), with a 95 % bootstrap interval resampling each side on its
    own, and whether it is within noise."""
    treatment, control = np.asarray(treatment_ms, float), np.asarray(control_ms, float)
    rng = np.random.default_rng(seed)
    draws = [np.median(rng.choice(treatment, treatment.size)) - np.median(rng.choice(control, control.size))
             for _ in range(reps)]
    lo, hi = (float(v) for v in np.quantile(draws, [0.025, 0.975]))
    return {"median_ms": float(np.median(treatment) - np.median(control)), "ci95_ms": [lo, hi],
            "within_noise": within_noise((lo, hi), 0.0, rounds=min(treatment.size, control.size))}


def paired_ratio(numerator: Sequence[float], denominator: Sequence[float]) -> dict:
    """numerator / denominator per interleaved round, as its median, 95 % bootstrap interval and
    whether it is within noise (the interval holds 1)."""
    ratios = np.asarray(numerator, float) / np.asarray(denominator, float)
    lo, hi = bootstrap_interval(ratios)
    return {"median": float(np.median(ratios)), "ci95": [lo, hi],
            "within_noise": within_noise((lo, hi), 1.0, rounds=ratios.size)}


def interval_text(median: float, interval: Sequence[float], *, digits: int = 2, unit: str = "",
                  signed: bool = False) -> str:
    """``median [lo, hi]unit`` for a table cell."""
    spec = f"{'+' if signed else ''}.{digits}f"
    return f"{median:{spec}} [{interval[0]:{spec}}, {interval[1]:{spec}}]{unit}"


def effect_text(median: float, interval: Sequence[float], *, noise: bool, digits: int = 2, unit: str = "",
                signed: bool = True) -> str:
    """A difference or ratio for a table cell: its median and interval, with "within noise" before
    them when ``noise`` (its ``within_noise`` verdict; then the median is no result)."""
    text = interval_text(median, interval, digits=digits, unit=unit, signed=signed)
    return f"within noise ({text})" if noise else text


def load_text(load: Sequence[float]) -> str:
    """The 1/5/15-minute load average for a table cell."""
    return "/".join(f"{x:.1f}" for x in load)
