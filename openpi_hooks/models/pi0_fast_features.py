"""π0-FAST decoding that also returns, per generated token, the hidden states that produced it
and the token's uncertainty.

:func:`sample_actions_with_features` re-implements ``openpi.models.pi0_fast.Pi0FAST.sample_actions``
(prefill a KV cache, then greedy / temperature decoding until every batch element emits EOS or
``max_decoding_steps``) and adds to the ``lax.while_loop`` carry, for token ``i``:

- ``encoded`` / ``pre_logits`` ``[B, n, width]``: the last Gemma layer's output at the position that
  produced token ``i`` before / after ``final_norm`` (row 0 comes from the last prefill position);
- ``logprob`` ``[B, n]``: log p(token_i) under the (temperature-1) softmax over the full vocabulary;
- ``entropy`` ``[B, n]``: the entropy of that distribution, restricted to ``entropy_vocab`` (a
  half-open id range, renormalised) when given, e.g. :func:`~fast_token_stats.fast_action_vocab` for the FAST action
  tokens — text tokens ("Action:", "|") would have no probability under the action-only distribution,
  so the log-prob is always the full-vocabulary one;
- ``mask`` ``[B, n]``: True up to and including the element's first EOS, False after it and for steps
  the loop never ran (those rows stay zero);
- with ``action_vocab`` (the FAST action-token id range, :func:`~fast_token_stats.action_vocab_of`), the statistics the
  SAFE authors' code scores token uncertainty with (``--baselines-as official``), from the softmax
  over those ids alone: ``action_top_logprob`` ``[B, n]``, the log of its largest probability (not
  the sampled token's), and ``action_entropy`` ``[B, n]``, its entropy. They are kept for every
  decoded position, text tokens included, as the authors do; the full logits ``[n, V]`` are not.

The sampled tokens follow the same op sequence as openpi's loop, so they are identical for the same RNG.
Feature axes: ``("token",)`` then width (its sources ``pi0fast/encoded`` and ``pi0fast/pre_logits``:
:mod:`openpi_hooks.models.kinds`).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, Key
from openpi.models import model as _model
from openpi.models import pi0_fast as _pi0_fast

from openpi_hooks.models import guards
from openpi_hooks.models.fast_token_stats import action_stats, token_stats, vocab_size

ACTION_STATS = ("action_top_logprob", "action_entropy")  # raw keys added when an action_vocab is given
# Shapes (jaxtyping; b batch, k samples, n decoding steps, v vocabulary, w width, s KV-cache length). Named
# here rather than inline: ruff reads a string inside an annotation as a forward reference (F722).
Rng = Key[Array, ""]
Rngs = Key[Array, " k"]
Tokens = Float[Array, "b n"]
KTokens = Float[Array, "k b n"]
LastLogit = Float[Array, "b 1 v"]
Hidden = Float[Array, "b w"]
Lengths = Int[Array, " b"]
DecodeMask = Bool[Array, "b 1 s"]


def check_model(model) -> None:
    if not isinstance(model, _pi0_fast.Pi0FAST):
        raise TypeError(f"expected an openpi.models.pi0_fast.Pi0FAST, got {type(model).__name__}")
    guards.require_attrs(
        _pi0_fast, ["make_attn_mask", "left_to_right_align", "put_along_last_axis", "PALIGEMMA_EOS_TOKEN"],
        "openpi.models.pi0_fast",
    )
    guards.require_attrs(model, ["embed_inputs", "PaliGemma"], "Pi0FAST")
    guards.require_params(
        type(model).sample_actions,
        ["rng", "observation", "max_decoding_steps", "temperature"],
        "Pi0FAST.sample_actions",
    )
    guards.require_attrs(model.PaliGemma.llm.module, ["vocab_size", "width"], "Pi0FAST's Gemma module")


def feature_width(model) -> int:
    return int(model.PaliGemma.llm.module.width)


class _Prefill(NamedTuple):
    """The prefix (images + prompt) pass every decode starts from: its KV cache, sized for the decode."""

    last_logit: LastLogit  # logits of the last prefix position: they decode token 0
    kv_cache: Any  # gemma_fast KVCache, stacked over layers: (idx [L, b], k [L, b, T, n, h], v [L, b, T, n, h])
    encoded: Hidden  # last layer at the last prefix position, before final_norm
    pre_logits: Hidden  # ... and after it
    prefill_size: int
    prefill_len: Lengths
    prefix_start: Lengths


def _check_args(model, max_decoding_steps, entropy_vocab=None, action_vocab=None) -> None:
    if not isinstance(max_decoding_steps, int) or max_decoding_steps < 1:
        raise ValueError(f"max_decoding_steps must be a positive Python int (static), got {max_decoding_steps!r}")
    check_model(model)
    for name, vocab in (("entropy_vocab", entropy_vocab), ("action_vocab", action_vocab)):
        if vocab is not None:
            lo, hi = vocab
            if not 0 <= lo < hi <= vocab_size(model):
                raise ValueError(f"{name} {vocab} is not a range inside the vocabulary [0, {vocab_size(model)})")


def _prefill(model: _pi0_fast.Pi0FAST, observation: _model.Observation, max_decoding_steps: int) -> _Prefill:
    """openpi's prefix pass, op for op (left-aligned, KV cache padded for ``max_decoding_steps``)."""
    observation = _model.preprocess_observation(
        None, observation, train=False, image_keys=list(observation.images.keys())
    )
    prefix_token_embeddings, prefix_mask, prefix_ar_mask = model.embed_inputs(observation)
    prefix_attn_mask = _pi0_fast.make_attn_mask(prefix_mask, prefix_ar_mask)
    prefix_token_embeddings, prefix_mask, prefix_attn_mask = _pi0_fast.left_to_right_align(
        prefix_token_embeddings, prefix_mask, prefix_attn_mask
    )
    prefill_size = prefix_token_embeddings.shape[1]
    prefill_len = jnp.sum(prefix_mask, axis=-1)
    prefix_start = prefill_size - prefill_len

    prefix_attn_mask = jnp.pad(prefix_attn_mask, ((0, 0), (0, 0), (0, max_decoding_steps)))
    prefix_positions = jnp.cumsum(prefix_mask, axis=-1) - 1
    prefix_logits, kv_cache, prefix_out = model.PaliGemma.llm(
        embedded_prefix=prefix_token_embeddings, mask=prefix_attn_mask, positions=prefix_positions, decode=True
    )
    return _Prefill(
        last_logit=prefix_logits[:, -1:],
        kv_cache=kv_cache,
        encoded=prefix_out["encoded"][:, -1],
        pre_logits=prefix_out["pre_logits"][:, -1],
        prefill_size=prefill_size,
        prefill_len=prefill_len,
        prefix_start=prefix_start,
    )


def prefill(model: _pi0_fast.Pi0FAST, observation: _model.Observation, max_decoding_steps: int):
    """The prefix pass alone, for timing breakdowns: the KV cache (sized for ``max_decoding_steps``) and
    the logits of the last prefix position."""
    _check_args(model, max_decoding_steps)
    pre = _prefill(model, observation, max_decoding_steps)
    return pre.kv_cache, pre.last_logit


def _decode_mask(pre: _Prefill, step, max_decoding_steps: int) -> DecodeMask:
    """openpi's attention mask of decode step ``step``: the valid prefix and the tokens decoded so far."""
    span = jnp.arange(pre.prefill_size + max_decoding_steps)[None, None, :]
    return jnp.logical_and(
        span >= pre.prefix_start[:, None, None],
        span < (jnp.broadcast_to(pre.prefill_size + step + 1, (pre.prefix_start.shape[0], 1, 1))),
    )


def sample_actions_with_features(
    model: _pi0_fast.Pi0FAST,
    rng: Rng,
    observation: _model.Observation,
    *,
    max_decoding_steps: int = 256,
    temperature: float = 0.0,
    entropy_vocab: tuple[int, int] | None = None,
    action_vocab: tuple[int, int] | None = None,
) -> tuple[Tokens, dict[str, Array]]:
    """Returns ``(tokens [B, max_decoding_steps] float, features)`` with features as in the module doc."""
    _check_args(model, max_decoding_steps, entropy_vocab, action_vocab)
    self = model
    eos = _pi0_fast.PALIGEMMA_EOS_TOKEN
    pre = _prefill(model, observation, max_decoding_steps)
    last_logit = pre.last_logit
    batch = last_logit.shape[0]
    output_tokens = jnp.zeros((batch, max_decoding_steps))
    width = feature_width(self)
    hid_dtype = pre.encoded.dtype
    feats0 = {
        "encoded": jnp.zeros((batch, max_decoding_steps, width), hid_dtype),
        "pre_logits": jnp.zeros((batch, max_decoding_steps, width), hid_dtype),
        "logprob": jnp.zeros((batch, max_decoding_steps), jnp.float32),
        "entropy": jnp.zeros((batch, max_decoding_steps), jnp.float32),
        "mask": jnp.zeros((batch, max_decoding_steps), bool),
    }
    if action_vocab is not None:
        feats0.update({k: jnp.zeros((batch, max_decoding_steps), jnp.float32) for k in ACTION_STATS})
    # hidden states of the position whose logits produce the next token
    last_hidden = (pre.encoded, pre.pre_logits)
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
        logits32 = last_logit[:, 0].astype(jnp.float32)
        lp, ent = token_stats(logits32, token[:, 0], entropy_vocab)
        valid = ~seen_eos
        new = {"encoded": last_enc, "pre_logits": last_pre, "logprob": lp, "entropy": ent, "mask": valid}
        if action_vocab is not None:
            new.update(zip(ACTION_STATS, action_stats(logits32, action_vocab), strict=True))
        feats = {k: feats[k].at[:, step].set(v) for k, v in new.items()}
        seen_eos = seen_eos | has_eos

        token_embedding = self.PaliGemma.llm(token, embed_only=True)
        positions = pre.prefill_len[:, None] + step + 1
        mask = _decode_mask(pre, step, max_decoding_steps)
        last_logit, kv_cache, out = self.PaliGemma.llm(
            embedded_prefix=token_embedding, mask=mask, positions=positions, decode=True, kv_cache=cache
        )
        new_hidden = (out["encoded"][:, -1], out["pre_logits"][:, -1], feats, seen_eos)
        return (rng, last_logit, output_tokens, kv_cache, all_eos, step + 1), new_hidden

    def cond(carry):
        (_, _, _, _, all_eos, step), _ = carry
        return (~all_eos) & (step < max_decoding_steps)

    init = ((rng, last_logit, output_tokens, pre.kv_cache, False, 0), (*last_hidden, feats0, seen_eos0))
    (_, _, output_tokens, _, _, _), (_, _, feats, _) = jax.lax.while_loop(cond, step, init)
    return output_tokens, feats


def _repeat_rows(x: Array, k: int, axis: int = 0) -> Array:
    """[..., b, ...] -> [..., k*b, ...] along ``axis``; row ``j*b + i`` is row ``i`` (sample-major)."""
    x = jnp.expand_dims(x, axis)
    shape = list(x.shape)
    shape[axis] = k
    x = jnp.broadcast_to(x, shape)
    return x.reshape(*shape[:axis], k * shape[axis + 1], *shape[axis + 2 :])


def sample_tokens_k(
    model: _pi0_fast.Pi0FAST,
    rngs: Rngs,
    observation: _model.Observation,
    *,
    max_decoding_steps: int = 256,
    temperature: float = 0.0,
) -> KTokens:
    """K token samples in one batched decode: ``out[j]`` is what ``Pi0FAST.sample_actions(rngs[j],
    observation, ...)`` returns, token for token.

    The prefix does not depend on the sample, so it runs once at batch ``b``; its KV cache is then
    repeated to ``k*b`` rows and one ``lax.while_loop`` decodes all of them. Vmapping the
    single-call sampler over the keys instead turns the loop's early-stop test into a per-sample
    predicate, and XLA then selects every sample's whole carry (KV caches included) at every step.

    Matching a single call exactly needs two things kept per sample ``j`` (a group of ``b`` rows):
    its own key stream, split once per step as openpi splits its one key, and its own stop — a
    single call stops when all of its ``b`` rows have emitted EOS, and the tokens it never decodes
    stay 0. A finished group keeps riding the loop (static shapes) but writes nothing; the loop ends
    when every group has stopped or at ``max_decoding_steps``.
    """
    _check_args(model, max_decoding_steps)
    typed = jax.dtypes.issubdtype(rngs.dtype, jax.dtypes.prng_key)
    if rngs.ndim != (1 if typed else 2):
        raise ValueError(f"rngs must be K keys (jax.random.split(rng, K)), got shape {rngs.shape} dtype {rngs.dtype}")
    k = int(rngs.shape[0])
    eos = _pi0_fast.PALIGEMMA_EOS_TOKEN
    pre = _prefill(model, observation, max_decoding_steps)
    batch = pre.last_logit.shape[0]
    rows = k * batch
    # the KV cache is stacked over layers (nn.scan): its batch axis is 1
    kv_cache = jax.tree.map(lambda x: _repeat_rows(x, k, axis=1), pre.kv_cache)
    pre = pre._replace(
        last_logit=_repeat_rows(pre.last_logit, k),
        prefill_len=_repeat_rows(pre.prefill_len, k),
        prefix_start=_repeat_rows(pre.prefix_start, k),
    )
    output_tokens = jnp.zeros((rows, max_decoding_steps))

    def draw(keys, last_logit):
        """One token per row; sample j's b rows are drawn with its key, as one call draws its batch."""
        grouped = last_logit.reshape(k, batch, *last_logit.shape[1:])
        token = jax.lax.cond(
            temperature > 0.0,
            lambda _: jax.vmap(lambda key, lg: jax.random.categorical(key, lg / temperature, axis=-1))(keys, grouped),
            lambda _: jnp.argmax(grouped, axis=-1),
            operand=None,
        )
        return token.reshape(rows, 1)

    def step(carry):
        keys, last_logit, output_tokens, cache, done, step = carry
        split = jax.vmap(jax.random.split)(keys)
        keys, keys_step = split[:, 0], split[:, 1]
        token = draw(keys_step, last_logit)
        live = ~jnp.repeat(done, batch)  # row j*b+i belongs to sample j
        output_tokens = output_tokens.at[:, step].set(jnp.where(live, token[:, 0], 0).astype(output_tokens.dtype))
        has_eos = jnp.any(token == eos, axis=-1).reshape(k, batch)
        done = done | jnp.all(has_eos, axis=-1)

        token_embedding = model.PaliGemma.llm(token, embed_only=True)
        positions = pre.prefill_len[:, None] + step + 1
        mask = _decode_mask(pre, step, max_decoding_steps)
        last_logit, cache, _ = model.PaliGemma.llm(
            embedded_prefix=token_embedding, mask=mask, positions=positions, decode=True, kv_cache=cache
        )
        return keys, last_logit, output_tokens, cache, done, step + 1

    def cond(carry):
        *_, done, step = carry
        return (~jnp.all(done)) & (step < max_decoding_steps)

    init = (rngs, pre.last_logit, output_tokens, kv_cache, jnp.zeros((k,), bool), 0)
    _, _, output_tokens, _, _, _ = jax.lax.while_loop(cond, step, init)
    return output_tokens.reshape(k, batch, max_decoding_steps)


def decode_logits(model: _pi0_fast.Pi0FAST, pre_logits: jax.Array) -> jax.Array:
    """Logits from pre-logits with the model's own (tied) embedding: for consistency checks."""
    logits, _ = model.PaliGemma.llm(pre_logits=pre_logits)
    return logits
