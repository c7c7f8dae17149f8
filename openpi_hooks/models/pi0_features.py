"""π0 sampling that also returns the action expert's last-layer features at every flow step.

:func:`sample_actions_with_features` is a re-implementation of ``openpi.models.pi0.Pi0.sample_actions``
(flow matching from t=1 to t=0 with a prefix KV cache) whose ``lax.while_loop`` carry also holds a
``[B, num_steps, H, width]`` buffer: row ``i`` is ``suffix_out[:, -H:]`` of flow step ``i`` (after the
expert's final norm, before ``action_out_proj``). Carrying the buffer is free at run time; writing into
an ``nnx.Variable`` inside the loop is not possible (flax 0.10.2 raises ``UnexpectedTracerError``) and a
``jax.debug.callback`` costs a host round trip per call. The arithmetic on ``x_t`` and ``time`` is the
same sequence of ops as openpi's, so the actions are bit-identical for the same RNG / noise.

Feature axes (for :class:`safe_jax.rollouts.features.FeatureSpec`): ``("diff", "hori")`` then width; the sources
that name this tensor (``pi0/pre_velocity``, ``pi05/pre_velocity``) are the kinds' (:mod:`openpi_hooks.models.kinds`).
"""

from __future__ import annotations

import einops
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Key
from openpi.models import model as _model
from openpi.models import pi0 as _pi0

from openpi_hooks.models import guards

# Shapes (jaxtyping; b batch, h action horizon, a action dim, s flow steps, w width). Named here: ruff reads a
# string inside an annotation as a forward reference (F722).
Rng = Key[Array, ""]
Noise = Float[Array, "b h a"]
ActionChunks = Float[Array, "b h a"]
PreVelocity = Float[Array, "b s h w"]


def check_model(model) -> None:
    """Raise a clear error unless ``model`` is an openpi π0 with the layout this sampler reads."""
    if not isinstance(model, _pi0.Pi0):
        raise TypeError(f"expected an openpi.models.pi0.Pi0, got {type(model).__name__}")
    guards.require_attrs(_pi0, ["make_attn_mask"], "openpi.models.pi0")
    guards.require_attrs(
        model, ["embed_prefix", "embed_suffix", "PaliGemma", "action_out_proj", "action_horizon", "action_dim"], "Pi0"
    )
    guards.require_params(
        type(model).sample_actions, ["rng", "observation", "num_steps", "noise"], "Pi0.sample_actions"
    )
    guards.require_params(type(model).embed_suffix, ["obs", "noisy_actions", "timestep"], "Pi0.embed_suffix")


def feature_width(model) -> int:
    return int(model.action_out_proj.in_features)


def _prefix(model: _pi0.Pi0, observation: _model.Observation):
    """openpi's prefix pass (images + prompt through the VLM), op for op: (prefix mask, KV cache, token dtype)."""
    prefix_tokens, prefix_mask, prefix_ar_mask = model.embed_prefix(observation)
    prefix_attn_mask = _pi0.make_attn_mask(prefix_mask, prefix_ar_mask)
    positions = jnp.cumsum(prefix_mask, axis=1) - 1
    _, kv_cache = model.PaliGemma.llm([prefix_tokens, None], mask=prefix_attn_mask, positions=positions)
    return prefix_mask, kv_cache, prefix_tokens.dtype


def prefill(model: _pi0.Pi0, observation: _model.Observation):
    """The prefix pass alone (preprocessing included), for timing breakdowns: the KV cache the flow loop reads."""
    check_model(model)
    return _prefix(model, _model.preprocess_observation(None, observation, train=False))[1]


def sample_actions_with_features(
    model: _pi0.Pi0,
    rng: Rng | None,
    observation: _model.Observation,
    *,
    num_steps: int = 10,
    noise: Noise | None = None,
) -> tuple[ActionChunks, dict[str, PreVelocity]]:
    """Returns ``(actions [B, H, a], {"pre_velocity": [B, num_steps, H, width]})``.

    ``num_steps`` must be a Python int (the feature buffer has a static shape)."""
    if not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive Python int (static), got {num_steps!r}")
    check_model(model)
    self = model
    observation = _model.preprocess_observation(None, observation, train=False)
    dt = -1.0 / num_steps
    batch_size = observation.state.shape[0]
    if noise is None:
        noise = jax.random.normal(rng, (batch_size, self.action_horizon, self.action_dim))

    prefix_mask, kv_cache, feat_dtype = _prefix(self, observation)

    width = feature_width(self)
    feats0 = jnp.zeros((batch_size, num_steps, self.action_horizon, width), dtype=feat_dtype)

    def step(carry):
        x_t, time, i, feats = carry
        suffix_tokens, suffix_mask, suffix_ar_mask, adarms_cond = self.embed_suffix(
            observation, x_t, jnp.broadcast_to(time, batch_size)
        )
        suffix_attn_mask = _pi0.make_attn_mask(suffix_mask, suffix_ar_mask)
        prefix_attn = einops.repeat(prefix_mask, "b p -> b s p", s=suffix_tokens.shape[1])
        full_attn_mask = jnp.concatenate([prefix_attn, suffix_attn_mask], axis=-1)
        positions = jnp.sum(prefix_mask, axis=-1)[:, None] + jnp.cumsum(suffix_mask, axis=-1) - 1
        (_, suffix_out), _ = self.PaliGemma.llm(
            [None, suffix_tokens],
            mask=full_attn_mask,
            positions=positions,
            kv_cache=kv_cache,
            adarms_cond=[None, adarms_cond],
        )
        h = suffix_out[:, -self.action_horizon :]
        v_t = self.action_out_proj(h)
        # clamp: the float `time` condition decides the trip count, the index only where to write
        row = jnp.minimum(i, num_steps - 1)
        feats = jax.lax.dynamic_update_slice_in_dim(feats, h.astype(feats.dtype)[:, None], row, axis=1)
        return x_t + dt * v_t, time + dt, i + 1, feats

    def cond(carry):
        _, time, _, _ = carry
        return time >= -dt / 2  # openpi's condition, robust to floating-point error

    x_0, _, _, feats = jax.lax.while_loop(cond, step, (noise, 1.0, 0, feats0))
    return x_0, {"pre_velocity": feats}


def reintegrate(model: _pi0.Pi0, noise: jax.Array, feats: jax.Array) -> jax.Array:
    """``noise + Σ_i dt · action_out_proj(feats_i)``: the actions the features imply (a consistency check)."""
    num_steps = feats.shape[1]
    dt = -1.0 / num_steps
    v = model.action_out_proj(feats)  # [B, S, H, a]
    return noise + dt * jnp.sum(v.astype(jnp.float32), axis=1)
