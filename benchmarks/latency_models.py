"""The models ``benchmarks.latency`` times: openpi_hooks' tiny ones, or openpi's default full-size
configs with fan-in-scaled random weights created directly in the wanted dtype from the abstract
model (``nnx.eval_shape``), so a 3.24 B-parameter π0 needs 6.5 GB, not 13 + 6.5."""

from __future__ import annotations

import dataclasses
import functools

import flax.nnx as nnx
import jax
import jax.numpy as jnp
import numpy as np

from openpi_hooks.models import kinds

Kind = kinds.StockName
FLOW = tuple(n for n in kinds.STOCK_NAMES if isinstance(kinds.get(n), kinds.FlowKind))  # π0.5 runs π0's sampler

# elements drawn at once: a 1.2 G-element Gemma MLP weight in one draw needs > 20 GB of f32 temporaries
_RNG_CHUNK = 1 << 24


@functools.partial(jax.jit, static_argnums=(1, 2))
def _normal(key, shape, dtype, std):
    """N(0, std²) in ``dtype``, drawn in f32 a block of leading-axis rows at a time (``lax.map``), so the
    only full-size buffer is the ``dtype`` result."""
    row = int(np.prod(shape[1:])) if len(shape) > 1 else 1
    if len(shape) < 2 or shape[0] * row <= _RNG_CHUNK:
        return (jax.random.normal(key, shape, jnp.float32) * std).astype(dtype)
    n = shape[0]
    block = max(d for d in range(1, min(n, max(1, _RNG_CHUNK // row)) + 1) if n % d == 0)  # rows per draw
    draw = lambda k: (jax.random.normal(k, (block, *shape[1:]), jnp.float32) * std).astype(dtype)
    return jax.lax.map(draw, jax.random.split(key, n // block)).reshape(shape)


def make_model(kind: Kind, size: str, seed: int, param_dtype: str, compute_dtype: str | None = None):
    """(model, config). Full size: openpi's default config (its ``dtype`` set to ``compute_dtype`` when
    given), random weights in ``param_dtype``."""
    from openpi.models import model as _model
    from openpi.models import pi0_config, pi0_fast

    from openpi_hooks.small_models import tiny

    model_type = kinds.get(kind).openpi_model_type()
    if size == "tiny":
        return {_model.ModelType.PI0: tiny.make_tiny_pi0, _model.ModelType.PI05: tiny.make_tiny_pi05,
                _model.ModelType.PI0_FAST: tiny.make_tiny_pi0_fast}[model_type](seed)
    # π0.5 as pi05_libero configures it (action horizon 10, state not in the prompt)
    cfg = {_model.ModelType.PI0: lambda: pi0_config.Pi0Config(),
           _model.ModelType.PI05: lambda: pi0_config.Pi0Config(pi05=True, action_horizon=10,
                                                               discrete_state_input=False),
           _model.ModelType.PI0_FAST: lambda: pi0_fast.Pi0FASTConfig()}[model_type]()
    if compute_dtype is not None:
        cfg = dataclasses.replace(cfg, dtype=compute_dtype)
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
