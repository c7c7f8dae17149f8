"""π0-FAST decoding that also returns, per generated token, the hidden states that produced it
and the token's uncertainty.

:func:`sample_actions_with_features` re-implements ``openpi.models.pi0_fast.Pi0FAST.sample_actions``
(prefill a KV cache, then greedy / temperature decoding until every batch element emits EOS or
``max_decoding_steps``) and adds to the ``lax.while_loop`` carry, for token ``i``:

- ``encoded`` / ``pre_logits`` ``[B, n, width]``: the last Gemma layer's output at the position that
  produced token ``i`` before / after ``final_norm`` (row 0 comes from the last prefill position);
- ``logprob`` ``[B, n]``: log p(token_i) under the (temperature-1) softmax over the full vocabulary;
- ``entropy`` ``[B, n]``: the entropy of that distribution, restricted to ``entropy_vocab`` (a
  half-open id range, renormalised) when given, e.g. :func:`fast_action_vocab` for the FAST action
  tokens — text tokens ("Action:", "|") would have no probability under the action-only distribution,
  so the log-prob is always the full-vocabulary one;
- ``mask`` ``[B, n]``: True up to and including the element's first EOS, False after it and for steps
  the loop never ran (those rows stay zero).

The sampled tokens follow the same op sequence as openpi's loop, so they are identical for the same RNG.
Feature axes: ``("token",)`` then width.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from openpi.models import model as _model
from openpi.models import pi0_fast as _pi0_fast
from openpi_hooks import guards

SOURCES = {"encoded": "pi0fast/encoded", "pre_logits": "pi0fast/pre_logits"}
AXES = ("token",)


def check_model(model) -> None:
    if not isinstance(model, _pi0_fast.Pi0FAST):
        raise TypeError(f"expected an openpi.models.pi0_fast.Pi0FAST, got {type(model).__name__}")
    guards.require_attrs(
        _pi0_fast, ["make_attn_mask", "left_to_right_align", "put_along_last_axis", "PALIGEMMA_EOS_TOKEN"],
        "openpi.models.pi0_fast",
    )
    guards.require_attrs(model, ["embed_inputs", "PaliGemma"], "Pi0FAST")
    guards.require_params(
        type(model).sample_actions, ["rng", "observation", "max_decoding_steps", "temperature"], "Pi0FAST.sample_actions"
    )
    guards.require_attrs(model.PaliGemma.llm.module, ["vocab_size", "width"], "Pi0FAST's Gemma module")


def feature_width(model) -> int:
    return int(model.PaliGemma.llm.module.width)


def vocab_size(model) -> int:
    return int(model.PaliGemma.llm.module.vocab_size)


def fast_action_vocab(paligemma_vocab_size: int, fast_vocab_size: int = 2048, skip_tokens: int = 128) -> tuple[int, int]:
    """The id range openpi's FASTTokenizer maps action tokens to: ``V-1-skip-t`` for t in [0, fast_vocab)."""
    hi = paligemma_vocab_size - skip_tokens  # exclusive: V-1-skip is the largest id
    lo = hi - fast_vocab_size
    if lo < 0:
        raise ValueError(f"a {fast_vocab_size}-token FAST vocabulary does not fit in {paligemma_vocab_size} ids")
    return lo, hi


def _token_stats(logits: jax.Array, token: jax.Array, entropy_vocab: tuple[int, int] | None):
    """logits [B, V] f32, token [B] -> (logprob [B], entropy [B])."""
    logp = jax.nn.log_softmax(logits, axis=-1)
    lp = jnp.take_along_axis(logp, token[:, None].astype(jnp.int32), axis=-1)[:, 0]
    if entropy_vocab is not None:
        lo, hi = entropy_vocab
        sub = jax.nn.log_softmax(logits[:, lo:hi], axis=-1)
    else:
        sub = logp
    ent = -jnp.sum(jnp.exp(sub) * sub, axis=-1)
    return lp, ent


def sample_actions_with_features(
    model: _pi0_fast.Pi0FAST,
    rng: jax.Array,
    observation: _model.Observation,
    *,
    max_decoding_steps: int = 256,
    temperature: float = 0.0,
    entropy_vocab: tuple[int, int] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Returns ``(tokens [B, max_decoding_steps] float, features)`` with features as in the module doc."""
    if not isinstance(max_decoding_steps, int) or max_decoding_steps < 1:
        raise ValueError(f"max_decoding_steps must be a positive Python int (static), got {max_decoding_steps!r}")
    check_model(model)
    if entropy_vocab is not None:
        lo, hi = entropy_vocab
        if not 0 <= lo < hi <= vocab_size(model):
            raise ValueError(f"entropy_vocab {entropy_vocab} is not a range inside the vocabulary [0, {vocab_size(model)})")
    self = model
    eos = _pi0_fast.PALIGEMMA_EOS_TOKEN
    observation = _model.preprocess_observation(
        None, observation, train=False, image_keys=list(observation.images.keys())
    )
    prefix_token_embeddings, prefix_mask, prefix_ar_mask = self.embed_inputs(observation)
    prefix_attn_mask = _pi0_fast.make_attn_mask(prefix_mask, prefix_ar_mask)
    prefix_token_embeddings, prefix_mask, prefix_attn_mask = _pi0_fast.left_to_right_align(
        prefix_token_embeddings, prefix_mask, prefix_attn_mask
    )
    prefill_size = prefix_token_embeddings.shape[1]
    prefill_len = jnp.sum(prefix_mask, axis=-1)
    prefix_start = prefill_size - prefill_len

    prefix_attn_mask = jnp.pad(prefix_attn_mask, ((0, 0), (0, 0), (0, max_decoding_steps)))
    prefix_positions = jnp.cumsum(prefix_mask, axis=-1) - 1
    prefix_logits, kv_cache, prefix_out = self.PaliGemma.llm(
        embedded_prefix=prefix_token_embeddings, mask=prefix_attn_mask, positions=prefix_positions, decode=True
    )

    last_logit = prefix_logits[:, -1:]
    batch = last_logit.shape[0]
    output_tokens = jnp.zeros((batch, max_decoding_steps))
    width = feature_width(self)
    hid_dtype = prefix_out["encoded"].dtype
    feats0 = {
        "encoded": jnp.zeros((batch, max_decoding_steps, width), hid_dtype),
        "pre_logits": jnp.zeros((batch, max_decoding_steps, width), hid_dtype),
        "logprob": jnp.zeros((batch, max_decoding_steps), jnp.float32),
        "entropy": jnp.zeros((batch, max_decoding_steps), jnp.float32),
        "mask": jnp.zeros((batch, max_decoding_steps), bool),
    }
    # hidden states of the position whose logits produce the next token
    last_hidden = (prefix_out["encoded"][:, -1], prefix_out["pre_logits"][:, -1])
    seen_eos0 = jnp.zeros((batch,), bool)

    def step(carry):
        (rng, last_logit, output_tokens, cache, _, step), (last_enc, last_pre, feats, seen_eos) = carry

        rng, rng_step = jax.random.split(rng)
        token = jax.lax.cond(
            temperature > 0.0,
            lambda _: jax.random.categorical(rng_step, last_logit / temperature, axis=-1),
            lambda _: jnp.argmax(last_logit, axis=-1),
            operand=None,
        )
        output_tokens = _pi0_fast.put_along_last_axis(output_tokens, jnp.broadcast_to(step, (token.shape[0], 1)), token)

        has_eos = jnp.any(token == eos, axis=-1)
        all_eos = jnp.all(has_eos)

        # --- features of token `step` (outside openpi's data flow: the tokens do not depend on them)
        lp, ent = _token_stats(last_logit[:, 0].astype(jnp.float32), token[:, 0], entropy_vocab)
        valid = ~seen_eos
        feats = {
            "encoded": feats["encoded"].at[:, step].set(last_enc),
            "pre_logits": feats["pre_logits"].at[:, step].set(last_pre),
            "logprob": feats["logprob"].at[:, step].set(lp),
            "entropy": feats["entropy"].at[:, step].set(ent),
            "mask": feats["mask"].at[:, step].set(valid),
        }
        seen_eos = seen_eos | has_eos

        token_embedding = self.PaliGemma.llm(token, embed_only=True)
        positions = prefill_len[:, None] + step + 1
        mask = jnp.logical_and(
            jnp.arange(prefill_size + max_decoding_steps)[None, None, :] >= prefix_start[:, None, None],
            jnp.arange(prefill_size + max_decoding_steps)[None, None, :]
            < (jnp.broadcast_to(prefill_size + step + 1, (prefix_start.shape[0], 1, 1))),
        )
        last_logit, kv_cache, out = self.PaliGemma.llm(
            embedded_prefix=token_embedding, mask=mask, positions=positions, decode=True, kv_cache=cache
        )
        new_hidden = (out["encoded"][:, -1], out["pre_logits"][:, -1], feats, seen_eos)
        return (rng, last_logit, output_tokens, kv_cache, all_eos, step + 1), new_hidden

    def cond(carry):
        (_, _, _, _, all_eos, step), _ = carry
        return (~all_eos) & (step < max_decoding_steps)

    init = ((rng, last_logit, output_tokens, kv_cache, False, 0), (*last_hidden, feats0, seen_eos0))
    (_, _, output_tokens, _, _, _), (_, _, feats, _) = jax.lax.while_loop(cond, step, init)
    return output_tokens, feats


def decode_logits(model: _pi0_fast.Pi0FAST, pre_logits: jax.Array) -> jax.Array:
    """Logits from pre-logits with the model's own (tied) embedding: for consistency checks."""
    logits, _ = model.PaliGemma.llm(pre_logits=pre_logits)
    return logits
