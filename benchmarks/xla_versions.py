"""One SAFE-LSTM training program in plain JAX, to time XLA:CPU of any jax release on it.

    .venv/bin/python benchmarks/xla_versions.py --out docs/benchmarks
    /path/to/other-venv/bin/python benchmarks/xla_versions.py --out docs/benchmarks

safe-jax's own trainer needs flax 0.10.2, and flax 0.10.2 needs jax 0.5.x (openpi's pin). So
``benchmarks.training`` cannot run on a newer jax. This script can: it imports only jax and numpy
(run it as a file, not through the package). It trains a grid of LSTM configurations, vmapped, at
the embedded store's shape (random rows of the same size): the input projection hoisted out of a
``lax.scan`` over time, PyTorch's gate order, per-step BCE and λ‖W‖², SGD. Each run appends one
line per size to ``xla_versions.jsonl`` under ``--out``; ``xla_versions.md`` is rewritten from
every line there.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import jaxlib

SIZES = {"embedded": (8, 66, 56, 64, 2), "paper": (2, 210, 104, 2048, 1)}  # configs, rows, steps, dim, epochs
HIDDEN = 256


def train_program(configs: int, rows: int, steps: int, dim: int, epochs: int, hidden: int = HIDDEN):
    """(jitted grid trainer, its params, its rows): ``epochs`` epochs of ``configs`` LSTMs at once."""
    key = jax.random.key(0)
    kx, kp = jax.random.split(key)
    x = jax.random.normal(kx, (rows, steps, dim))
    y = (jnp.arange(rows) % 2).astype(jnp.float32)

    def init(k):
        k1, k2, k3 = jax.random.split(k, 3)
        bound = 1.0 / hidden**0.5
        draw = lambda k, shape: jax.random.uniform(k, shape, minval=-bound, maxval=bound)
        return {"wi": draw(k1, (dim, 4 * hidden)), "b": jnp.zeros(4 * hidden), "wh": draw(k2, (hidden, 4 * hidden)),
                "wo": draw(k3, (hidden, 1)), "bo": jnp.zeros(1)}

    def cell(wh, carry, gates_in):
        c, h = carry
        i, f, g, o = jnp.split(gates_in + h @ wh, 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), h

    def loss(p):
        gates_in = jnp.moveaxis(x @ p["wi"] + p["b"], 1, 0)
        zero = jnp.zeros((rows, hidden))
        _, hs = jax.lax.scan(lambda carry, g: cell(p["wh"], carry, g), (zero, zero), gates_in)
        s = jnp.clip(jax.nn.sigmoid((hs @ p["wo"])[..., 0] + p["bo"][0]), 1e-7, 1 - 1e-7)
        return (-(y * jnp.log(s) + (1 - y) * jnp.log1p(-s))).mean() + 1e-2 * (p["wh"] ** 2).sum()

    def run(p):
        def epoch(p, _):
            grads = jax.grad(loss)(p)
            return jax.tree_util.tree_map(lambda w, d: w - 1e-3 * d, p, grads), None

        return jax.lax.scan(epoch, p, None, length=epochs)[0]

    return jax.jit(jax.vmap(run)), jax.vmap(init)(jax.random.split(kp, configs))


def measure(size: str, reps: int, shape: tuple[int, ...] | None = None) -> dict:
    configs, rows, steps, dim, epochs = shape or SIZES[size]
    fn, params = train_program(configs, rows, steps, dim, epochs)
    jax.block_until_ready(fn(params))  # compile
    load_before = [round(v, 2) for v in os.getloadavg()]
    samples = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(params))
        samples.append(time.perf_counter() - t)
    per = statistics.median(samples) / (configs * epochs)
    return {"jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "python": platform.python_version(), "size": size, "shape": [configs, rows, steps, dim, epochs],
            "samples_s": samples, "per_config_epoch_ms": 1e3 * per, "load_avg_before": load_before,
            "load_avg_after": [round(v, 2) for v in os.getloadavg()]}


def write_table(out: Path) -> str:
    rows = [json.loads(line) for line in (out / "xla_versions.jsonl").read_text().splitlines() if line.strip()]
    lines = ["| jax | size [configs, rows, steps, dim, epochs] | ms per config-epoch (median) | calls "
             "| load before / after (1 min) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['jax']} | {r['size']} {r['shape']} | {r['per_config_epoch_ms']:.0f} "
                     f"| {len(r['samples_s'])} | {r['load_avg_before'][0]:.1f} / {r['load_avg_after'][0]:.1f} |")
    text = ("# xla_versions\n\nOne plain-JAX SAFE-LSTM grid trainer (`benchmarks/xla_versions.py`) timed under "
            "each jax release that ran it, one line per run, in the order they ran.\n\n" + "\n".join(lines) + "\n")
    (out / "xla_versions.md").write_text(text)
    return text


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench"))
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "xla_versions.jsonl").open("a") as f:
        for size in args.sizes:
            f.write(json.dumps(measure(size, args.reps)) + "\n")
    text = write_table(args.out)
    print(text)
    return text


if __name__ == "__main__":
    main()
