"""What the fused SAFE monitor adds to a policy call (figure 1) and what K action samples cost
(figure 2), for π0 and π0-FAST, measured side by side in one run.

    python -m benchmarks.latency --size tiny --out docs/benchmarks         # openpi_hooks.small_models.tiny models
    python -m benchmarks.latency --size full --reps 3 --out runs/bench     # default Pi0Config / Pi0FASTConfig

Variants, all ``jax.jit``-ed with the model state as an argument (as openpi's ``module_jit`` does):

- ``plain``: openpi's own ``sample_actions`` (π0: 10 flow steps; π0-FAST: greedy, ``--fast-decoding-steps`` cap);
- ``features``: :class:`openpi_hooks.serving.policy.MonitoredPolicy`'s jitted step without a detector —
  sampling that carries the last-layer features + on-device aggregation (+ π0-FAST token stats);
- ``fused_<mlp|lstm>``: the same jitted step with a detector: features + aggregation + the
  detector's streaming step + the CP band compare, one call (what the server runs);
- ``separate_<mlp|lstm>``: ``features``, then the monitor as a second jitted call on its output;
- ``samples_k<K>``: K action samples (``openpi_hooks.models.features.sample_k``, K in ``--num-samples``; π0: the
  sampler vmapped over K keys; π0-FAST: one batched decode over K rows, prefix once);
- ``samples_k<K>_vmap`` (π0-FAST, largest K): the single-call sampler vmapped over the keys, the
  implementation ``sample_k`` replaced — the before of the same run;
- ``prefix``: the prefix pass alone (images + prompt through the VLM): the part K samples share;
- ``fused_<mlp|lstm>_k<K>``: the fused step with ``num_samples=K`` (the server's sample-consistency path).

Prefix once: the compiled programs' SigLIP convolutions (one per image) and the dots over the prefix
tokens are listed per program; a K-sample program that computed its prefix K-wide would show them
with K times the rows. The paper's K = 10 figures (+152 % π0, +221 % π0-FAST: RTX 3090, vmap + jit)
are printed beside ours.

Timings are A/B interleaved (:func:`benchmarks.common.interleaved`), batch 1, medians after the
first (compiling) call and ``--warmup`` rounds, each with a 95 % bootstrap interval over the
repetitions. A variant's overhead is the median over rounds of (variant − plain) within a round,
with its interval; one whose interval holds 0 is reported "within noise". The load average
(1/5/15 min) is written beside each table. The monitor step alone is timed too, with many more
repetitions: at full size on a CPU a policy call's run-to-run spread is far larger than the
monitor, so the difference of two policy calls cannot resolve it, while the step alone can.

Full size: the parameters are created directly in ``--param-dtype`` (bf16 on an accelerator, the dtype
openpi's ``policy_config`` restores checkpoints in for inference; f32 on a CPU) as fan-in-scaled random
normals, from the abstract model (``nnx.eval_shape``), so a 3.24 B-parameter π0 needs 6.5 GB, not 13 + 6.5.
With f32 parameters on a CPU, π0-FAST also computes in f32 (``--compute-dtype``): its layers cast each
weight to the activation dtype at every use, so bf16 activations would re-round all 2.9 B weights at every
decode step.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
from pathlib import Path
import time
from typing import Literal

import flax.nnx as nnx
import jax
import numpy as np
import tyro

from benchmarks import common
from benchmarks.latency_checks import check_outputs, prefix_length, prefix_ops, rss_gib
from benchmarks.latency_models import FLOW, Kind, make_model, param_counts
from benchmarks.latency_report import count_text, markdown

Detector = Literal["mlp", "lstm"]

NUM_FLOW_STEPS = 10  # the paper's π0 setting
FAST_CAP_ACCELERATOR = 256  # the paper's π0-FAST decoding budget
FAST_CAP_CPU_FULL = 8  # full π0-FAST on 2 CPU cores: ~50 s of prefix, then seconds per decode step
PAPER_K10_PCT = {"pi0": 152.0, "pi0_fast": 221.0}  # 10 samples vs 1, the paper's footnote (RTX 3090); no π0.5


@dataclasses.dataclass(frozen=True)
class Args:
    out: Path = Path("runs/bench")
    size: Literal["tiny", "full"] = "tiny"
    """tiny: small_models.tiny models; full: openpi's default Pi0Config() / Pi0FASTConfig(), random weights"""
    models: tuple[Kind, ...] = ("pi0", "pi0_fast")
    detectors: tuple[Detector, ...] = ("mlp", "lstm")
    """detectors timed fused and separate (each adds two compiled programs)"""
    num_steps: int = NUM_FLOW_STEPS
    """π0 flow-matching steps"""
    fast_decoding_steps: int | None = None
    """π0-FAST decoding cap; default 256, or 8 for --size full on a CPU"""
    num_samples: tuple[int, ...] = (2, 5, 10)
    """K values for figure 2 (none skips it)"""
    fused_k: bool = True
    """also time the fused step with num_samples = the largest K (the server's sample-consistency path)"""
    vmap_baseline: bool = True
    """π0-FAST: also time the vmapped single-call sampler at the largest K (the unfused way to draw K samples)"""
    prefix: bool = True
    """also time the prefix pass alone (what the K samples share)"""
    separate: bool = True
    """also time the monitor as a second jitted call after the feature-emitting policy"""
    warmup: int = 1
    """interleaved warm-up rounds after the first (compiling) call of each variant"""
    reps: int = 15
    monitor_reps: int = 200
    """repetitions of the monitor step alone"""
    param_dtype: Literal["auto", "bfloat16", "float32"] = "auto"
    """full size only: dtype of the random parameters; auto = bfloat16 (openpi's inference dtype) on an
    accelerator, float32 on a CPU, where XLA upcasts every bf16 weight to f32 inside the program (full
    π0: 6.0 GiB of bf16 arguments + 10.4 GiB of temporaries, vs 12.1 + 0.7 GiB with f32 parameters)"""
    compute_dtype: Literal["auto", "bfloat16", "float32"] = "auto"
    """full size only: the config's dtype (activations, KV cache); auto = float32 for π0-FAST with float32
    parameters, else the config's default (bfloat16; π0 keeps it, as in its recorded full-size run)"""
    seed: int = 0
    name: str | None = None
    """output file stem; default ``latency`` (tiny) or ``latency_full``"""


# ----------------------------------------------------------------------------- one model


def _jitted_core(mp):
    """MonitoredPolicy's jitted step (sample + features + aggregation [+ detector + band])."""
    return mp.jitted_step


def _compile(fn, *args):
    """``fn.lower(*args).compile()`` (Lowered rebuilds the Observation with ArgInfo leaves, which openpi's
    runtime type checks refuse)."""
    from openpi.shared import array_typing as at

    with at.disable_typechecking():
        return fn.lower(*args).compile()


def bench_model(kind: Kind, args: Args, progress=None) -> dict:
    """One model's figures. ``progress(partial)`` is called after each first call with what is known so far."""
    from openpi_hooks.models import features as hook_features
    from openpi_hooks.models import jax_cache, openpi_policy, pi0_fast_features, pi0_features
    from openpi_hooks.serving.policy import MonitoredPolicy
    from openpi_hooks.small_models import tiny
    from safe_jax.method.monitor import Monitor

    t0 = time.perf_counter()
    param_dtype = args.param_dtype
    if param_dtype == "auto":
        param_dtype = "float32" if jax.default_backend() == "cpu" else "bfloat16"
    compute_dtype = None if args.compute_dtype == "auto" else args.compute_dtype
    fast = kind not in FLOW  # a π0-FAST loop: its own sizes, dtype and vmap baseline
    if args.compute_dtype == "auto" and fast and param_dtype == "float32":
        compute_dtype = "float32"
    model, cfg = make_model(kind, args.size, args.seed, param_dtype, compute_dtype if args.size == "full" else None)
    jax.block_until_ready(nnx.state(model))
    create_s = time.perf_counter() - t0
    counts = param_counts(model)
    mem_after_create = rss_gib()
    print(f"[{kind}/{args.size}] {count_text(counts['total'])} params {counts['dtypes']}, compute {cfg.dtype}, "
          f"created in {create_s:.1f} s, {mem_after_create}", flush=True)

    if kind in FLOW:
        sample_kwargs = {"num_steps": args.num_steps}
        cap = 0
    else:
        cap = args.fast_decoding_steps
        if cap is None:
            on_cpu_full = args.size == "full" and jax.default_backend() == "cpu"
            cap = FAST_CAP_CPU_FULL if on_cpu_full else FAST_CAP_ACCELERATOR
        sample_kwargs = {"max_decoding_steps": int(cap), "temperature": 0.0}
    obs = tiny.fake_observation(cfg, batch_size=1, seed=args.seed)
    rng = jax.random.key(args.seed + 1)
    graphdef, state = nnx.split(model)

    def policy_for(monitor=None, num_samples=0):
        base = openpi_policy.make(model, sample_kwargs=dict(sample_kwargs), seed=args.seed)
        return MonitoredPolicy(base, monitor=monitor, num_samples=num_samples)

    feat_policy = policy_for()
    feature_name = feat_policy.feature_set.names[0]
    feature_dim = feat_policy.feature_set.dims()[feature_name]
    monitors = {d: Monitor.random(feature_name, feature_dim, d, seed=args.seed) for d in args.detectors}
    ks = sorted(set(args.num_samples))
    k_max = ks[-1] if ks else 0
    temperature = 1.0  # MonitoredPolicy's default sample temperature (π0-FAST); π0 ignores it
    k_kwargs = {kk: v for kk, v in sample_kwargs.items() if kk != "temperature"}

    def prefill(st, o):
        m = nnx.merge(graphdef, st)
        if kind in FLOW:
            return pi0_features.prefill(m, o)
        return pi0_fast_features.prefill(m, o, int(cap))

    # π0-FAST programs must compile without the CPU persistent cache (see openpi_hooks.models.jax_cache)
    fresh = jax_cache.persistent_cache_disabled() if jax_cache.needs_fresh_compile(kind) else contextlib.nullcontext()
    with fresh:
        programs = {"plain": jax.jit(lambda st, r, o: nnx.merge(graphdef, st).sample_actions(r, o, **sample_kwargs))}
        if args.prefix:
            programs["prefix"] = jax.jit(prefill)
        for k in ks:
            programs[f"samples_k{k}"] = jax.jit(lambda st, r, o, k=k: hook_features.sample_k(
                kind, nnx.merge(graphdef, st), r, o, k, k_kwargs, temperature))
        if k_max and args.vmap_baseline and fast:
            programs[f"samples_k{k_max}_vmap"] = jax.jit(lambda st, r, o: hook_features.sample_k_vmapped(
                kind, nnx.merge(graphdef, st), r, o, k_max, k_kwargs, temperature))
        # compiled once here, timed below; the HLO says what of the prefix each program holds
        t = time.perf_counter()
        exes = {"plain": _compile(programs["plain"], state, rng, obs)}
        compile_plain_s = time.perf_counter() - t
        for name, fn in programs.items():
            if name != "plain":
                exes[name] = _compile(fn, state, obs) if name == "prefix" else _compile(fn, state, rng, obs)
        ma = exes["plain"].memory_analysis()
        plain_memory_gib = None if ma is None else {
            k: round(getattr(ma, f"{k}_size_in_bytes") / 2**30, 3) for k in ("argument", "temp", "output")}

        fns: dict[str, callable] = {"plain": lambda: jax.block_until_ready(exes["plain"](state, rng, obs))}
        if "prefix" in exes:
            fns["prefix"] = lambda: jax.block_until_ready(exes["prefix"](state, obs))
        # compiled before the first calls too, so that every first call is one clean run (at full size on a
        # CPU a call takes minutes, and a run cut short keeps its first calls: see `progress`)
        feat_step = _compile(_jitted_core(feat_policy), state, rng, obs, None, None)
        fns["features"] = lambda: jax.block_until_ready(feat_step(state, rng, obs, None, None))
        mon_steps = {d: jax.jit(m.step) for d, m in monitors.items()}
        for d, m in monitors.items():
            s0 = m.init_state()
            fused = _compile(_jitted_core(policy_for(m)), state, rng, obs, m.params, s0)
            fns[f"fused_{d}"] = (lambda f=fused, m=m, s0=s0: jax.block_until_ready(f(state, rng, obs, m.params, s0)))

            def separate(m=m, s0=s0, ms=mon_steps[d]):
                out, _ = feat_step(state, rng, obs, None, None)
                jax.block_until_ready((out, ms(m.params, s0, out["features"][m.feature_name])))

            if args.separate:
                fns[f"separate_{d}"] = separate
        for name, exe in exes.items():
            if name.startswith("samples_"):
                fns[name] = lambda exe=exe: jax.block_until_ready(exe(state, rng, obs))
        hlo_programs = {n: e for n, e in exes.items() if n == "plain" or n.startswith("samples_")}
        if k_max and args.fused_k and args.detectors:
            d = args.detectors[0]
            mk = monitors[d]
            s0k = mk.init_state()
            fused_k = _compile(_jitted_core(policy_for(mk, num_samples=k_max)), state, rng, obs, mk.params, s0k)
            hlo_programs[f"fused_{d}_k{k_max}"] = fused_k
            fns[f"fused_{d}_k{k_max}"] = lambda: jax.block_until_ready(fused_k(state, rng, obs, mk.params, s0k))
        prefix_len = prefix_length(kind, prefill, state, obs, int(cap))
        prefix_check = {n: prefix_ops(e.as_text(), prefix_len) for n, e in hlo_programs.items()}
        del hlo_programs

        first_call_s = {}
        for name, f in fns.items():
            t = time.perf_counter()
            f()
            first_call_s[name] = time.perf_counter() - t
            print(f"[{kind}/{args.size}] first call {name}: {first_call_s[name]:.2f} s", flush=True)
            if progress is not None:
                progress({"partial": True, "config": type(cfg).__name__, "compute_dtype": str(cfg.dtype),
                          "params": counts, "create_s": create_s, "sample_kwargs": sample_kwargs,
                          "compile_plain_s": compile_plain_s, "first_call_s": dict(first_call_s),
                          "prefix_len": prefix_len, "prefix_check": prefix_check})
        sanity = check_outputs(kind, exes["plain"](state, rng, obs), feat_step(state, rng, obs, None, None)[0])
        if k_max and fast and f"samples_k{k_max}_vmap" in exes:
            new, old = exes[f"samples_k{k_max}"](state, rng, obs), exes[f"samples_k{k_max}_vmap"](state, rng, obs)
            sanity["batched_equals_vmapped_tokens"] = bool(np.array_equal(np.asarray(new), np.asarray(old)))
        timings = common.interleaved(fns, warmup=args.warmup, reps=args.reps)
    mem_after_run = rss_gib()

    feat_vec = feat_step(state, rng, obs, None, None)[0]["features"][feature_name]
    # as in the fused variants, the init state is built outside the timed call
    s0s = {d: monitors[d].init_state() for d in monitors}
    mon_fns = {d: (lambda d=d: jax.block_until_ready(mon_steps[d](monitors[d].params, s0s[d], feat_vec)))
               for d in monitors}
    monitor_alone = common.interleaved(mon_fns, warmup=3, reps=args.monitor_reps) if mon_fns else {}

    base = timings["plain"]["median_ms"]
    spread = timings["plain"]["samples_ms"]
    overhead = {n: common.paired_difference(t["samples_ms"], spread) for n, t in timings.items() if n != "plain"}
    res = {
        "config": type(cfg).__name__ if args.size == "full" else f"tiny {type(cfg).__name__}",
        "compute_dtype": str(cfg.dtype),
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
        "fusion_saves": {d: common.paired_difference(timings[f"separate_{d}"]["samples_ms"],
                                                     timings[f"fused_{d}"]["samples_ms"])
                         for d in monitors if f"separate_{d}" in timings},
        "load_avg": timings["plain"]["load_avg_after"],
        "prefix_len": prefix_len,
        "prefix_check": prefix_check,
        "prefix_once": all(v == prefix_check["plain"] for v in prefix_check.values()),
        "sanity": sanity,
        "memory_after_create": mem_after_create,
        "memory_after_run": mem_after_run,
    }
    if ks:
        res["k_samples"] = _k_summary(kind, ks, timings, overhead)
    return res


def _k_summary(kind: Kind, ks: list[int], timings: dict, overhead: dict) -> dict:
    """Figure 2: K samples vs one plain call, the paper's K = 10 figure beside, and where the time goes."""
    base = timings["plain"]["median_ms"]
    out = {"ks": ks, "temperature": 1.0, "samples_vs_plain_pct": {str(k): overhead[f"samples_k{k}"]["pct"] for k in ks},
           "samples_vs_plain_ci95_pct": {str(k): overhead[f"samples_k{k}"]["ci95_pct"] for k in ks},
           "samples_vs_plain_within_noise": {str(k): overhead[f"samples_k{k}"]["within_noise"] for k in ks},
           "paper_k10_pct": PAPER_K10_PCT.get(kind)}
    vmap = [n for n in timings if n.endswith("_vmap")]
    if vmap:
        out["vmap_baseline"] = {"variant": vmap[0], "vs_plain_pct": overhead[vmap[0]]["pct"],
                                "vs_plain_ci95_pct": overhead[vmap[0]]["ci95_pct"],
                                "within_noise": overhead[vmap[0]]["within_noise"]}
    if "prefix" in timings:
        pre = timings["prefix"]["median_ms"]
        # the prefix is paid once per call by every variant; what remains is the per-sample work
        out["breakdown_ms"] = {"prefix": pre, "plain_after_prefix": base - pre,
                               **{f"samples_k{k}_after_prefix": timings[f"samples_k{k}"]["median_ms"] - pre
                                  for k in ks}}
    return out


def main(args: Args) -> dict:
    if args.reps < 1 or args.warmup < 0 or args.monitor_reps < 1 or any(k < 1 for k in args.num_samples):
        raise ValueError("reps and monitor_reps must be >= 1, warmup >= 0, and every num_samples K >= 1")
    if not args.models:
        raise ValueError("--models names no model")
    figs = {"size": args.size, "backend": jax.default_backend(), "warmup": args.warmup, "reps": args.reps,
            "setting": dataclasses.asdict(args) | {"out": str(args.out)}, "models": {}}
    name = args.name or ("latency" if args.size == "tiny" else f"latency_{args.size}")
    for kind in args.models:
        def progress(partial, kind=kind):  # a run cut short (timeout) still leaves its first calls on disk
            common.write(args.out, f"{name}_partial", {**figs, "models": {**figs["models"], kind: partial}},
                         "Partial: first calls only (each one clean run of a compiled program), in s:\n\n"
                         + json.dumps(partial["first_call_s"], indent=1))

        figs["models"][kind] = bench_model(kind, args, progress)
        gc.collect()  # one model at a time: the full-size ones are 6 GB each
        md = markdown(figs)
        common.write(args.out, name, figs, md)  # after each model, so a later timeout keeps what was measured
    print(md)
    return figs


if __name__ == "__main__":
    main(tyro.cli(Args))
