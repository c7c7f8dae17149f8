"""Training speed: safe-jax's vmapped grid against the SAFE authors' PyTorch loop.

    python -m benchmarks.training --out docs/benchmarks

``benchmarks.torch_reference`` trains one model per configuration; both arms train the same rows in
the same run, timed interleaved (JAX, torch, JAX, torch, ...), at two sizes:

* ``embedded``: the embedded store's training rows (paper split, seed 0; 64-d, T = 56);
* ``paper``: LIBERO scale, 210 rollouts × 104 steps × 2048-d (random features).

Each arm trains ``--grid`` configurations for ``--epochs`` epochs per repetition; reported are
the median seconds per arm with a 95 % bootstrap interval over repetitions, the ratio torch / JAX
per interleaved round (median and interval; "within noise" when the interval holds 1), the load
average (1/5/15 min) while each pair of arms ran, and the preset search's projected wall time per
split (135 configs × 1000 epochs) from the measured time per config-epoch.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import jax
import numpy as np
import tyro

from benchmarks import common, torch_reference
from safe_jax.method import training
from safe_jax.method.detectors import DetectorConfig

PRESET_CONFIGS, PRESET_EPOCHS = 135, 1000  # the preset search of one split


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench")
    sizes: tuple[str, ...] = ("embedded", "paper")
    models: tuple[str, ...] = ("mlp", "lstm")
    grid: int = 8
    """configurations per arm at the embedded size"""
    paper_grid: int = 2
    """configurations per arm at the paper size (its runs are long on a CPU)"""
    epochs: int = 5
    paper_epochs: int = 1
    reps: int = 5
    torch_threads: int = 2
    settle_s: float = 1.0
    """untimed pause before each timed arm, so neither framework's threads slow the other's run"""
    paper_rollouts: int = 210  # LIBERO: 7 seen tasks × 50 × 60%
    paper_steps: int = 104  # libero_10's 520 env steps / replan 5
    paper_dim: int = 2048


def embedded_rows() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from safe_jax.commands.demo import embedded_default
    from safe_jax.evaluation import splits
    from safe_jax.rollouts.store import load_rollouts

    batch = load_rollouts(embedded_default())
    train = batch.subset(splits.task_split(batch.task_ids, 0, rule="paper").train)
    return train.features, train.mask, train.labels


def paper_rows(args: Args) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(args.paper_rollouts, args.paper_steps, args.paper_dim)).astype(np.float32)
    return x, np.ones(x.shape[:2], bool), rng.integers(0, 2, args.paper_rollouts).astype(np.int32)


def speed_grid(n_configs: int) -> training.Grid:
    """The configurations a speed benchmark trains: lr log-spaced over [1e-4, 3e-3], λ 1e-2, seeds 0..n-1."""
    lrs = tuple(float(v) for v in np.geomspace(1e-4, 3e-3, n_configs))
    return training.Grid(lrs, (1e-2,) * n_configs, tuple(range(n_configs)))


def compare(kind: str, rows, grid: training.Grid, epochs: int, reps: int, settle_s: float) -> dict:
    x, mask, labels = rows
    cfg = DetectorConfig(kind=kind, input_dim=x.shape[-1])
    train_cfg = training.TrainConfig(epochs=epochs)

    def jax_arm():
        jax.block_until_ready(training.train_grid(cfg, grid, x, mask, labels, train_cfg, chunks=1,
                                                  progress=False).params)

    def torch_arm():
        for i in range(len(grid)):
            torch_reference.train(kind, x, mask, labels, epochs=epochs, **grid.config(i))

    timings = common.interleaved({"jax": jax_arm, "torch": torch_arm}, warmup=1, reps=reps, settle_s=settle_s)
    out = {"configs": len(grid), "epochs": epochs, "rows": list(x.shape)}
    for arm, t in timings.items():
        seconds = [v / 1e3 for v in t["samples_ms"]]
        per_config_epoch = float(np.median(seconds)) / (len(grid) * epochs)
        out[arm] = {"median_s": float(np.median(seconds)), "ci95_s": [v / 1e3 for v in t["ci95_ms"]],
                    "samples_s": seconds, "per_config_epoch_s": per_config_epoch,
                    "preset_search_per_split_h": per_config_epoch * PRESET_CONFIGS * PRESET_EPOCHS / 3600}
    ratio = common.paired_ratio(timings["torch"]["samples_ms"], timings["jax"]["samples_ms"])
    out["torch_over_jax"] = ratio["median"]
    out["torch_over_jax_ci95"] = ratio["ci95"]
    out["torch_over_jax_within_noise"] = ratio["within_noise"]
    out["load_avg"] = timings["jax"]["load_avg_after"]
    return out


def main(args: Args) -> dict:
    import torch

    torch.set_num_threads(args.torch_threads)
    load_before = common.load_average()
    figs = {"setting": dataclasses.asdict(args) | {"out": str(args.out)}, "load_avg_before": load_before,
            "results": {}}
    lines = ["| size | model | configs × epochs | JAX median s [95 % CI] | PyTorch median s [95 % CI] "
             "| PyTorch / JAX [95 % CI] | preset search / split, JAX | PyTorch | load (1/5/15 min) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for size in args.sizes:
        rows = embedded_rows() if size == "embedded" else paper_rows(args)
        n_configs, epochs = (args.grid, args.epochs) if size == "embedded" else (args.paper_grid, args.paper_epochs)
        grid = speed_grid(n_configs)
        for kind in args.models:
            r = compare(kind, rows, grid, epochs, args.reps, args.settle_s)
            figs["results"][f"{size}/{kind}"] = r
            j, t = r["jax"], r["torch"]
            ratio = common.effect_text(r["torch_over_jax"], r["torch_over_jax_ci95"],
                                       noise=r["torch_over_jax_within_noise"], unit="×", signed=False)
            lines.append(
                f"| {size} {r['rows']} | {kind} | {n_configs} × {epochs} "
                f"| {common.interval_text(j['median_s'], j['ci95_s'])} "
                f"| {common.interval_text(t['median_s'], t['ci95_s'])} | {ratio} "
                f"| {j['preset_search_per_split_h']:.2f} h | {t['preset_search_per_split_h']:.2f} h "
                f"| {common.load_text(r['load_avg'])} |")
    notes = [f"Load average before the run: {load_before[0]:.2f} (1 min) on {os.cpu_count()} cores"
             + (" — the machine was loaded: ratios are indicative only, re-run on an idle machine."
                if load_before[0] > 0.5 * (os.cpu_count() or 1) else "."),
             f"Arms interleaved (JAX, PyTorch, ...) after one warm-up round, {args.settle_s:g} s untimed pause before "
             "each; the ratio is the median over rounds of "
             "PyTorch / JAX within a round, \"within noise\" when its 95 % bootstrap interval holds 1. The JAX arm "
             "is one vmapped program over the configs, the PyTorch arm one model per config "
             f"(torch threads {args.torch_threads}). Preset search "
             f"projection: {PRESET_CONFIGS} configs × {PRESET_EPOCHS} epochs at the measured time per config-epoch.",
             ""]
    common.write(args.out, "training", figs, "\n".join(notes + lines))
    print("\n".join(notes + lines))
    return figs


if __name__ == "__main__":
    main(tyro.cli(Args))
