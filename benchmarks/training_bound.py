"""What bounds SAFE-LSTM's training speed on a CPU: the matmul throughput of XLA's CPU backend
against PyTorch's at the LSTM's own shapes, and the cost of one configuration-epoch as the grid grows.

    python -m benchmarks.training_bound --out docs/benchmarks

Part 1 times matmuls, JAX (``jax.jit``, XLA:CPU's Eigen kernels) against PyTorch
(``torch.matmul``, ``--torch-threads``), interleaved, at each shape SAFE-LSTM's training runs: the
recurrent step H→4H of one and of 8 vmapped configurations, the backward's weight-gradient product
over one step's rows, and the hoisted input projection, at the embedded and the paper's size.
Part 2 times ``training.train_grid`` on the embedded store's training rows for growing grids
beside one PyTorch configuration (``benchmarks.torch_reference``): if XLA's cost per
configuration-epoch fell with the grid, per-call overhead would be what bounds it; if it stays
flat, throughput does. Both write median seconds with a 95 % bootstrap interval, GFLOP/s at the
median, and the load average.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks import common, torch_reference
from benchmarks.training import embedded_rows, speed_grid
from safe_jax.method import training
from safe_jax.method.detectors import DetectorConfig

H = 256  # the paper's LSTM width


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench")
    reps: int = 7
    sample_gflop: float = 10.0
    """matmul work per timed sample in part 1: as many calls of a shape as make this much (at least one)"""
    grids: tuple[int, ...] = (2, 8, 32)
    epochs: int = 2
    grid_reps: int = 5
    torch_threads: int = 2
    settle_s: float = 1.0
    """untimed pause before each timed arm, so neither framework's threads slow the other's run"""


# (name, batch, m, k, n): batch > 0 is a batched matmul over that many configurations.
SHAPES = (
    ("recurrent step, 1 config (embedded: 66 rows)", 0, 66, H, 4 * H),
    ("recurrent step, 8 configs vmapped (embedded)", 8, 66, H, 4 * H),
    ("weight gradient of one step (embedded)", 0, H, 66, 4 * H),
    ("input projection, 8 configs (embedded: 66×56 rows, D = 64)", 0, 66 * 56, 64, 8 * 4 * H),
    ("recurrent step, 1 config (paper: 210 rows)", 0, 210, H, 4 * H),
    ("input projection, 2 configs (paper: 210×104 rows, D = 2048)", 0, 210 * 104, 2048, 2 * 4 * H),
)


def matmul_arms(batch: int, m: int, k: int, n: int, calls: int):
    import torch

    lead = (batch,) if batch else ()
    rng = np.random.default_rng(0)
    a = rng.normal(size=(*lead, m, k)).astype(np.float32)
    b = rng.normal(size=(*lead, k, n)).astype(np.float32)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    ta, tb = torch.from_numpy(a), torch.from_numpy(b)
    mm = jax.jit(jnp.matmul)

    def jax_arm():
        for _ in range(calls):
            out = mm(ja, jb)
        out.block_until_ready()

    def torch_arm():
        for _ in range(calls):
            torch.matmul(ta, tb)

    return {"jax": jax_arm, "torch": torch_arm}


def lstm_flops_per_config_epoch(n: int, t: int, d: int) -> float:
    """Matmul FLOPs of one SAFE-LSTM configuration-epoch: the recurrent product forward, its input
    gradient and its weight gradient (3 × 2·n·t·H·4H), and the input projection forward and its
    weight gradient (2 × 2·n·t·d·4H)."""
    return 3 * 2 * n * t * H * 4 * H + 2 * 2 * n * t * d * 4 * H


def part_matmuls(args: Args) -> tuple[dict, list[str]]:
    figs = {}
    lines = ["| shape | JAX GFLOP/s | PyTorch GFLOP/s | PyTorch / JAX per round | load |", "|---|---|---|---|---|"]
    for name, batch, m, k, n in SHAPES:
        per_call = 2.0 * max(batch, 1) * m * k * n
        calls = max(1, round(args.sample_gflop * 1e9 / per_call))
        timings = common.interleaved(matmul_arms(batch, m, k, n, calls), warmup=2, reps=args.reps,
                                     settle_s=args.settle_s)
        flops = per_call * calls
        rate = {arm: flops / (t["median_ms"] / 1e3) / 1e9 for arm, t in timings.items()}
        ratio = common.paired_ratio(timings["jax"]["samples_ms"], timings["torch"]["samples_ms"])
        figs[name] = {"shape": [batch, m, k, n], "calls": calls, "gflops": rate, "timings": timings,
                      "torch_over_jax": ratio}
        ratio_text = common.effect_text(ratio["median"], ratio["ci95"], noise=ratio["within_noise"], unit="×",
                                        signed=False)
        lines.append(f"| {name}: {f'{batch} × ' if batch else ''}[{m}×{k}]·[{k}×{n}] | {rate['jax']:.0f} "
                     f"| {rate['torch']:.0f} | {ratio_text} | {common.load_text(timings['jax']['load_avg_after'])} |")
    return figs, lines


def part_grid(args: Args) -> tuple[dict, list[str]]:
    x, mask, labels = embedded_rows()
    cfg = DetectorConfig(kind="lstm", input_dim=x.shape[-1])
    train_cfg = training.TrainConfig(epochs=args.epochs)
    arms = {}
    for g in args.grids:
        grid = speed_grid(g)

        def jax_arm(grid=grid):
            jax.block_until_ready(training.train_grid(cfg, grid, x, mask, labels, train_cfg, chunks=1,
                                                      progress=False).params)

        arms[f"jax × {g}"] = (jax_arm, g)
    arms["PyTorch × 1"] = (lambda: torch_reference.train("lstm", x, mask, labels, lr=1e-3, l2=1e-2, seed=0,
                                                         epochs=args.epochs), 1)
    timings = common.interleaved({k: f for k, (f, _) in arms.items()}, warmup=1, reps=args.grid_reps,
                                 settle_s=args.settle_s)
    flops = lstm_flops_per_config_epoch(*x.shape)
    figs, lines = {"rows": list(x.shape), "flops_per_config_epoch": flops}, [
        "| arm | configs | median s per call [95 % CI] | ms per config-epoch | GFLOP/s | load |",
        "|---|---|---|---|---|---|"]
    for name, (_, g) in arms.items():
        t = timings[name]
        per = t["median_ms"] / (g * args.epochs)
        figs[name] = {"configs": g, "per_config_epoch_ms": per, "gflops": flops / (per / 1e3) / 1e9, "timings": t}
        lines.append(f"| {name} | {g} | {common.interval_text(t['median_ms'] / 1e3, [v / 1e3 for v in t['ci95_ms']])} "
                     f"| {per:.0f} | {figs[name]['gflops']:.0f} | {common.load_text(t['load_avg_after'])} |")
    return figs, lines


def main(args: Args) -> dict:
    import torch

    torch.set_num_threads(args.torch_threads)
    load_before = common.load_average()
    mm_figs, mm_lines = part_matmuls(args)
    grid_figs, grid_lines = part_grid(args)
    figs = {"setting": dataclasses.asdict(args) | {"out": str(args.out)}, "load_avg_before": load_before,
            "matmuls": mm_figs, "grid": grid_figs}
    text = "\n".join([
        f"Load average before the run: {common.load_text(load_before)} on the 2 cores.",
        "",
        f"Matmul throughput per shape (about {args.sample_gflop:g} GFLOP per sample, {args.reps} interleaved "
        f"rounds, {args.settle_s:g} s untimed pause before each arm; PyTorch threads {args.torch_threads}):",
        "",
        *mm_lines,
        "",
        f"SAFE-LSTM training, embedded rows {grid_figs['rows']}, {args.epochs} epochs per call, "
        f"{args.grid_reps} interleaved rounds, {args.settle_s:g} s untimed pause before each arm; GFLOP/s counts "
        f"{grid_figs['flops_per_config_epoch'] / 1e9:.2f} GFLOP of matmuls per configuration-epoch:",
        "",
        *grid_lines,
    ])
    common.write(args.out, "training_bound", figs, text)
    print(text)
    return figs


if __name__ == "__main__":
    main(tyro.cli(Args))
