"""What the fused SAFE monitor adds to a policy call (figure 1) and what K action samples cost
(figure 2), for π0 and π0-FAST, measured side by side in one run.

    python -m benchmarks.latency --size tiny --out runs/bench              # openpi_hooks.tiny models
    python -m benchmarks.latency --size full --reps 3 --out runs/bench     # default Pi0Config / Pi0FASTConfig

Variants, all ``jax.jit``-ed with the model state as an argument (as openpi's ``module_jit`` does):

- ``plain``: openpi's own ``sample_actions`` (π0: 10 flow steps; π0-FAST: greedy, ``--fast-decoding-steps`` cap);
- ``features``: :class:`openpi_hooks.policy.MonitoredPolicy`'s jitted step without a detector —
  sampling that carries the last-layer features + on-device aggregation (+ π0-FAST token stats);
- ``fused_<mlp|lstm>``: the same jitted step with a detector: features + aggregation + the
  detector's streaming step + the CP band compare, one call (what the server runs);
- ``separate_<mlp|lstm>``: ``features``, then the monitor as a second jitted call on its output;
- ``samples_k<K>``: K action samples from the vmapped sampler (``openpi_hooks.features.sample_k``);
- ``fused_<mlp|lstm>_k<K>``: the fused step with ``num_samples=K`` (the server's sample-consistency path).

Timings are A/B interleaved (:func:`benchmarks.common.interleaved`), batch 1, medians after the
first (compiling) call and ``--warmup`` rounds. The monitor step alone is timed too, with many
more repetitions: at full size on a CPU a policy call's run-to-run spread is far larger than the
monitor, so the difference of two medians cannot resolve it, while the step alone can.

Full size: the parameters are created directly in ``--param-dtype`` (bf16 by default, the dtype
openpi's ``policy_config`` restores checkpoints in for inference) as fan-in-scaled random normals,
from the abstract model (``nnx.eval_shape``), so a 3.24 B-parameter π0 needs 6.5 GB, not 13 + 6.5.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import gc
import resource
import time
from pathlib import Path
from typing import Literal

import flax.nnx as nnx
import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks import common

Kind = Literal["pi0", "pi0_fast"]
Detector = Literal["mlp", "lstm"]

NUM_FLOW_STEPS = 10  # the paper's π0 setting
FAST_CAP_ACCELERATOR = 256  # the paper's π0-FAST decoding budget
FAST_CAP_CPU_FULL = 32  # a full π0-FAST decode step costs ~0.5 s on 2 CPU cores


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench")
    size: Literal["tiny", "full"] = "tiny"
    """tiny: openpi_hooks.tiny models; full: openpi's default Pi0Config() / Pi0FASTConfig(), random weights"""
    models: tuple[Kind, ...] = ("pi0", "pi0_fast")
    detectors: tuple[Detector, ...] = ("mlp", "lstm")
    """detectors timed fused and separate (each adds two compiled programs)"""
    num_steps: int = NUM_FLOW_STEPS
    """π0 flow-matching steps"""
    fast_decoding_steps: int | None = None
    """π0-FAST decoding cap; default 256, or 32 for --size full on a CPU"""
    num_samples: int = 10
    """K for figure 2 (0 skips it)"""
    fused_k: bool = True
    """also time the fused step with num_samples=K (the server's sample-consistency path)"""
    separate: bool = True
    """also time the monitor as a second jitted call after the feature-emitting policy"""
    warmup: int = 1
    """interleaved warm-up rounds after the first (compiling) call of each variant"""
    reps: int = 7
    monitor_reps: int = 200
    """repetitions of the monitor step alone"""
    param_dtype: Literal["auto", "bfloat16", "float32"] = "auto"
    """full size only: dtype of the random parameters; auto = bfloat16 (openpi's inference dtype) on an
    accelerator, float32 on a CPU, where XLA upcasts every bf16 weight to f32 inside the program (full
    π0: 6.0 GiB of bf16 arguments + 10.4 GiB of temporaries, vs 12.1 + 0.7 GiB with f32 parameters)"""
    seed: int = 0
    name: str | None = None
    """output file stem; default ``latency`` (tiny) or ``latency_full``"""


# ----------------------------------------------------------------------------- models


_RNG_CHUNK = 1 << 24  # elements drawn at once: a 1.2 G-element Gemma MLP weight in one draw needs > 20 GB of f32 temporaries


@functools.partial(jax.jit, static_argnums=(1, 2))
def _normal(key, shape, dtype, std):
    """N(0, std²) in ``dtype``, drawn in f32 a block of leading-axis rows at a time (``lax.map``), so the
    only full-size buffer is the ``dtype`` result."""
    row = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    if len(shape) < 2 or shape[0] * row <= _RNG_CHUNK:
        return (jax.random.normal(key, shape, jnp.float32) * std).astype(dtype)
    n = shape[0]
    block = max(d for d in range(1, min(n, max(1, _RNG_CHUNK // row)) + 1) if n % d == 0)  # rows per draw
    draw = lambda k: (jax.random.normal(k, (block, *shape[1:]), jnp.float32) * std).astype(dtype)  # noqa: E731
    return jax.lax.map(draw, jax.random.split(key, n // block)).reshape(shape)


def make_model(kind: Kind, size: str, seed: int, param_dtype: str):
    """(model, config). Full size: openpi's default config, random weights in ``param_dtype``."""
    from openpi_hooks import tiny

    if size == "tiny":
        return tiny.make_tiny_pi0(seed) if kind == "pi0" else tiny.make_tiny_pi0_fast(seed)
    from openpi.models import pi0_config, pi0_fast

    cfg = pi0_config.Pi0Config() if kind == "pi0" else pi0_fast.Pi0FASTConfig()
    abstract = nnx.eval_shape(lambda: cfg.create(jax.random.key(0)))
    graphdef, state = nnx.split(abstract)
    flat = state.flat_state()
    # XLA's RngBitGenerator ("rbg") draws ~5× faster than threefry on a CPU (full π0 created in ~2 min, not ~4)
    keys = jax.random.split(jax.random.key(seed, impl="rbg"), len(flat))
    for key, (path, var) in zip(keys, flat.items(), strict=True):
        shape, name = var.value.shape, str(path[-1])
        dtype = jnp.dtype(param_dtype)
        if name == "bias":
            var.value = jnp.zeros(shape, dtype)
        elif name == "scale":  # SigLIP LayerNorm multiplies by scale; Gemma's RMSNorm by (1 + scale)
            var.value = (jnp.ones if "img" in path else jnp.zeros)(shape, dtype)
        else:
            fan_in = shape[-1] if name in ("input_embedding", "pos_embedding") or len(shape) < 2 else shape[-2]
            var.value = _normal(key, shape, dtype, 1.0 / float(np.sqrt(fan_in)))
    state = nnx.State.from_flat_path(flat)
    return nnx.merge(graphdef, state), cfg


def param_counts(model) -> dict:
    """Parameter counts read off the model's own state: total, SigLIP (``img``), and the rest."""
    flat = nnx.state(model, nnx.Param).flat_state()
    total = sum(int(v.value.size) for v in flat.values())
    img = sum(int(v.value.size) for p, v in flat.items() if "img" in p)
    dtypes = sorted({str(v.value.dtype) for v in flat.values()})
    return {"total": total, "siglip": img, "rest": total - img, "dtypes": dtypes}


# ----------------------------------------------------------------------------- one model


def _rss_gib() -> dict:
    cur = 0.0
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                cur = int(line.split()[1]) / 2**20
    except OSError:
        pass
    return {"rss_gib": round(cur, 2), "peak_rss_gib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)}


def _jitted_core(mp):
    """MonitoredPolicy's jitted step (sample + features + aggregation [+ detector + band])."""
    return mp.jitted_step


def bench_model(kind: Kind, args: Args) -> dict:
    from openpi.policies import policy as _policy
    from openpi.shared import array_typing as at
    from openpi_hooks import features as hook_features
    from openpi_hooks import jax_cache, tiny
    from openpi_hooks.policy import MonitoredPolicy
    from safe_jax.monitor import Monitor

    t0 = time.perf_counter()
    param_dtype = args.param_dtype
    if param_dtype == "auto":
        param_dtype = "float32" if jax.default_backend() == "cpu" else "bfloat16"
    model, cfg = make_model(kind, args.size, args.seed, param_dtype)
    jax.block_until_ready(nnx.state(model))
    create_s = time.perf_counter() - t0
    counts = param_counts(model)
    mem_after_create = _rss_gib()
    print(f"[{kind}/{args.size}] {_count(counts['total'])} params {counts['dtypes']}, created in {create_s:.1f} s, "
          f"{mem_after_create}", flush=True)

    if kind == "pi0":
        sample_kwargs = {"num_steps": args.num_steps}
    else:
        cap = args.fast_decoding_steps
        if cap is None:
            cap = FAST_CAP_CPU_FULL if (args.size == "full" and jax.default_backend() == "cpu") else FAST_CAP_ACCELERATOR
        sample_kwargs = {"max_decoding_steps": int(cap), "temperature": 0.0}
    obs = tiny.fake_observation(cfg, batch_size=1, seed=args.seed)
    rng = jax.random.key(args.seed + 1)
    graphdef, state = nnx.split(model)

    def policy_for(monitor=None, num_samples=0):
        base = _policy.Policy(model, sample_kwargs=dict(sample_kwargs))
        base._rng = jax.random.key(args.seed)  # openpi evaluates `rng or key(0)`, which a key array cannot answer
        return MonitoredPolicy(base, monitor=monitor, num_samples=num_samples)

    feat_policy = policy_for()
    feature_name = feat_policy.feature_set.names[0]
    feature_dim = feat_policy.feature_set.dims()[feature_name]
    monitors = {d: Monitor.random(feature_name, feature_dim, d, seed=args.seed) for d in args.detectors}

    plain = jax.jit(lambda st, r, o: nnx.merge(graphdef, st).sample_actions(r, o, **sample_kwargs))
    fns: dict[str, callable] = {"plain": lambda: jax.block_until_ready(plain(state, rng, obs))}
    feat_step = _jitted_core(feat_policy)
    fns["features"] = lambda: jax.block_until_ready(feat_step(state, rng, obs, None, None))
    mon_steps = {d: jax.jit(m.step) for d, m in monitors.items()}
    for d, m in monitors.items():
        fused = _jitted_core(policy_for(m))
        s0 = m.init_state()
        fns[f"fused_{d}"] = (lambda f=fused, m=m, s0=s0: jax.block_until_ready(f(state, rng, obs, m.params, s0)))

        def separate(m=m, s0=s0, ms=mon_steps[d]):
            out, _ = feat_step(state, rng, obs, None, None)
            jax.block_until_ready((out, ms(m.params, s0, out["features"][m.feature_name])))

        if args.separate:
            fns[f"separate_{d}"] = separate
    k = args.num_samples
    if k:
        temperature = 1.0  # MonitoredPolicy's default sample temperature (π0-FAST); π0 ignores it
        samp = jax.jit(lambda st, r, o: hook_features.sample_k(
            kind, nnx.merge(graphdef, st), r, o, k, {kk: v for kk, v in sample_kwargs.items() if kk != "temperature"},
            temperature))
        fns[f"samples_k{k}"] = lambda: jax.block_until_ready(samp(state, rng, obs))
        if args.fused_k and args.detectors:
            d = args.detectors[0]
            fused_k = _jitted_core(policy_for(monitors[d], num_samples=k))
            s0k = monitors[d].init_state()
            fns[f"fused_{d}_k{k}"] = lambda: jax.block_until_ready(fused_k(state, rng, obs, monitors[d].params, s0k))

    # π0-FAST programs must compile without the CPU persistent cache (see openpi_hooks.jax_cache)
    fresh = jax_cache.persistent_cache_disabled() if jax_cache.needs_fresh_compile(kind) else contextlib.nullcontext()
    with fresh:
        # XLA's own memory accounting of the plain program: what bounds the model size on this machine
        t = time.perf_counter()
        with at.disable_typechecking():  # Lowered rebuilds the Observation with ArgInfo leaves
            plain_exe = plain.lower(state, rng, obs).compile()
        compile_plain_s = time.perf_counter() - t
        ma = plain_exe.memory_analysis()
        plain_memory_gib = {k: round(getattr(ma, f"{k}_size_in_bytes") / 2**30, 3) for k in ("argument", "temp", "output")} \
            if ma is not None else None
        fns["plain"] = lambda: jax.block_until_ready(plain_exe(state, rng, obs))
        first_call_s = {}
        for name, f in fns.items():
            t = time.perf_counter()
            f()
            first_call_s[name] = time.perf_counter() - t
            print(f"[{kind}/{args.size}] first call {name}: {first_call_s[name]:.2f} s", flush=True)
        sanity = _sanity(kind, plain_exe(state, rng, obs), feat_step(state, rng, obs, None, None)[0])
        timings = common.interleaved(fns, warmup=args.warmup, reps=args.reps)
    mem_after_run = _rss_gib()

    feat_vec = feat_step(state, rng, obs, None, None)[0]["features"][feature_name]
    # as in the fused variants, the init state is built outside the timed call
    s0s = {d: monitors[d].init_state() for d in monitors}
    mon_fns = {d: (lambda d=d: jax.block_until_ready(mon_steps[d](monitors[d].params, s0s[d], feat_vec))) for d in monitors}
    monitor_alone = common.interleaved(mon_fns, warmup=3, reps=args.monitor_reps) if mon_fns else {}

    base = timings["plain"]["median_ms"]
    spread = timings["plain"]["samples_ms"]
    overhead = {n: {"ms": t["median_ms"] - base, "pct": 100 * (t["median_ms"] - base) / base}
                for n, t in timings.items() if n != "plain"}
    res = {
        "config": type(cfg).__name__ if args.size == "full" else f"tiny {type(cfg).__name__}",
        "params": counts,
        "create_s": create_s,
        "sample_kwargs": sample_kwargs,
        "feature": feature_name,
        "feature_dim": feature_dim,
        "first_call_s": first_call_s,
        "compile_plain_s": compile_plain_s,
        "plain_program_memory_gib": plain_memory_gib,
        "timings": timings,
        "overhead_vs_plain": overhead,
        "plain_spread_pct": 100 * (max(spread) - min(spread)) / base,
        "monitor_step_alone": monitor_alone,
        "monitor_step_alone_pct_of_plain": {d: 100 * v["median_ms"] / base for d, v in monitor_alone.items()},
        "fusion_saves_ms": {d: timings[f"separate_{d}"]["median_ms"] - timings[f"fused_{d}"]["median_ms"]
                            for d in monitors if f"separate_{d}" in timings},
        "sanity": sanity,
        "memory_after_create": mem_after_create,
        "memory_after_run": mem_after_run,
    }
    if k:
        res["k_samples"] = {"k": k, "samples_vs_plain_pct": overhead[f"samples_k{k}"]["pct"]}
    return res


def _sanity(kind: str, plain_out, feat_out) -> dict:
    """Checks that the timed programs did the work: π0 actions finite; π0-FAST tokens not all zero
    (a decode loop loaded from the CPU persistent cache runs zero iterations) and how many ran."""
    if kind == "pi0":
        a = np.asarray(plain_out, np.float32)
        if not np.all(np.isfinite(a)):
            raise RuntimeError("π0 returned non-finite actions")
        return {"actions_shape": list(a.shape)}
    tokens = np.asarray(plain_out)
    if not np.any(tokens != 0):
        raise RuntimeError("π0-FAST decoded all-zero tokens: the decode loop ran zero iterations "
                           "(persistent-cache bug, see openpi_hooks.jax_cache) — timings would be meaningless")
    decoded = int(np.asarray(feat_out["token"]["mask"]).sum())
    return {"nonzero_tokens": int((tokens != 0).sum()), "decoded_tokens": decoded, "tokens_shape": list(tokens.shape)}


# ----------------------------------------------------------------------------- report


def _markdown(figs: dict) -> str:
    lines = [f"Size **{figs['size']}**, batch 1, A/B interleaved; medians of {figs['reps']} reps after the compiling call "
             f"and {figs['warmup']} warm-up round(s).", ""]
    for kind, r in figs["models"].items():
        p = r["params"]
        sk = r["sample_kwargs"]
        setting = (f"{sk['num_steps']} flow steps" if kind == "pi0" else
                   f"greedy, decoding cap {sk['max_decoding_steps']} ({r['sanity']['decoded_tokens']} tokens decoded)")
        lines += [f"## {kind} — {r['config']}, {_count(p['total'])} params ({_count(p['siglip'])} SigLIP), "
                  f"{'/'.join(p['dtypes'])}; {setting}", "",
                  f"Feature `{r['feature']}` ({r['feature_dim']}-d). Plain run-to-run spread {r['plain_spread_pct']:.1f}%.", "",
                  "| variant | median ms | min ms | overhead ms | overhead % |", "|---|---|---|---|---|"]
        for name, t in r["timings"].items():
            o = r["overhead_vs_plain"].get(name)
            oh = "— | —" if o is None else f"{o['ms']:+.2f} | {o['pct']:+.2f}%"
            lines.append(f"| {name} | {t['median_ms']:.2f} | {t['min_ms']:.2f} | {oh} |")
        lines.append("")
        for d, v in r["monitor_step_alone"].items():
            saves = r["fusion_saves_ms"].get(d)
            lines.append(f"- monitor step alone ({d}, own jit, {len(v['samples_ms'])} reps): {v['median_ms']:.3f} ms "
                         f"= {r['monitor_step_alone_pct_of_plain'][d]:.3f}% of plain"
                         + ("" if saves is None else f"; fusion saves {saves:+.2f} ms (separate − fused medians)"))
        if "k_samples" in r:
            ks = r["k_samples"]
            lines.append(f"- figure 2: K={ks['k']} vmapped samples vs 1: {ks['samples_vs_plain_pct']:+.0f}% "
                         f"(paper: +152% π0, +221% π0-FAST)")
        lines.append(f"- plain program (XLA memory analysis, GiB): {r['plain_program_memory_gib']}; "
                     f"memory after run: {r['memory_after_run']}; compile plain {r['compile_plain_s']:.1f} s; first calls s: "
                     + ", ".join(f"{n} {s:.1f}" for n, s in r["first_call_s"].items()))
        lines.append("")
    return "\n".join(lines)


def _count(n: int) -> str:
    return f"{n / 1e9:.3f} B" if n >= 1e9 else f"{n / 1e6:.2f} M"


def main(args: Args) -> dict:
    if args.reps < 1 or args.warmup < 0 or args.num_samples < 0 or args.monitor_reps < 1:
        raise ValueError("reps and monitor_reps must be >= 1; warmup and num_samples >= 0")
    if not args.models:
        raise ValueError("--models names no model")
    figs = {"size": args.size, "backend": jax.default_backend(), "warmup": args.warmup, "reps": args.reps,
            "setting": dataclasses.asdict(args) | {"out": str(args.out)}, "models": {}}
    name = args.name or ("latency" if args.size == "tiny" else f"latency_{args.size}")
    for kind in args.models:
        figs["models"][kind] = bench_model(kind, args)
        gc.collect()  # one model at a time: the full-size ones are 6 GB each
        md = _markdown(figs)
        common.write(args.out, name, figs, md)  # after each model, so a later timeout keeps what was measured
    print(md)
    return figs


if __name__ == "__main__":
    main(tyro.cli(Args))
