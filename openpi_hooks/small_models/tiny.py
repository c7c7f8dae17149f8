"""Tiny, random-weight π0 / π0.5 / π0-FAST models of the *real* openpi classes, for tests, benchmarks and
``policy:tiny`` (no checkpoint and no network needed).

Usage::

    from openpi_hooks.small_models import tiny
    model, cfg = tiny.make_tiny_pi0(seed=0)           # openpi.models.pi0.Pi0 (SigLIP mu/32, dummy Gemma)
    model, cfg = tiny.make_tiny_pi05(seed=0)          # the same class with pi05=True (adaRMS expert, no state token)
    model, cfg = tiny.make_tiny_pi0_fast(seed=0)      # openpi.models.pi0_fast.Pi0FAST (w64 d2 Gemma)
    obs = tiny.fake_observation(cfg)                  # a batched openpi Observation for model.sample_actions
    policy = tiny.make_tiny_libero_policy("pi0")      # openpi Policy with LIBERO-style transforms
    example = tiny.libero_example()                   # one LIBERO-style client observation dict

The pieces the model organism shares with these (π0 with a small SigLIP, the local PaliGemma
tokenizer) live in :mod:`openpi_hooks.small_models.siglip_variant` and :mod:`openpi_hooks.small_models.local_tokenizer`.
π0-FAST reads ``gemma_fast.get_config`` at construction, so a tiny config is substituted for that
call; its weights initialise to zeros (greedy decoding then emits token 0 forever), so
:func:`make_tiny_pi0_fast` re-randomises them. The FAST action codec (which downloads its model)
is replaced by :class:`BinActionCodec`, a per-value uniform binning with the same
``__call__`` / ``decode`` interface.
"""

from __future__ import annotations

import dataclasses
import types

import flax.nnx as nnx
import jax
import jax.numpy as jnp
from jaxtyping import Float
import ml_collections
import numpy as np
from openpi import transforms as _transforms
from openpi.models import gemma_fast as _gemma_fast
from openpi.models import model as _model
from openpi.models import pi0 as _pi0
from openpi.models import pi0_config as _pi0_config
from openpi.models import pi0_fast as _pi0_fast
from openpi.models import tokenizer as _tokenizer
from openpi.policies import libero_policy as _libero_policy
from openpi.policies import policy as _policy

from openpi_hooks.models import kinds, openpi_policy
from openpi_hooks.models.jax_cache import persistent_cache_disabled  # noqa: F401  (re-exported for tests/benchmarks)
from openpi_hooks.small_models.local_tokenizer import DEFAULT_VOCAB_SIZE as TINY_VOCAB_SIZE
from openpi_hooks.small_models.local_tokenizer import (
    LocalPaligemmaTokenizer,
    load_sentencepiece,
    sentencepiece_model,
)
from openpi_hooks.small_models.siglip_variant import DEFAULT_VARIANT as TINY_SIGLIP_VARIANT
from openpi_hooks.small_models.siglip_variant import PATCH_LOCK, SiglipVariantPi0, siglip_variant, swap_attr

TINY_DECODING_STEPS = 16


# ----------------------------------------------------------------------------- π0


def tiny_pi0_config(
    *, action_dim: int = 8, action_horizon: int = 10, max_token_len: int = 16, pi05: bool = False,
    discrete_state_input: bool | None = None,
) -> _pi0_config.Pi0Config:
    return _pi0_config.Pi0Config(
        paligemma_variant="dummy",
        action_expert_variant="dummy",
        action_dim=action_dim,
        action_horizon=action_horizon,
        max_token_len=max_token_len,
        pi05=pi05,
        discrete_state_input=discrete_state_input,
    )


def make_tiny_pi0(seed: int = 0, **config_kwargs) -> tuple[_pi0.Pi0, _pi0_config.Pi0Config]:
    """A random-weight π0 (dummy Gemma w64 for both experts, SigLIP mu/32). Returns (model, config)."""
    cfg = tiny_pi0_config(**config_kwargs)
    model = SiglipVariantPi0(cfg, rngs=nnx.Rngs(jax.random.key(seed)), variant=TINY_SIGLIP_VARIANT)
    return model, cfg


def make_tiny_pi05(seed: int = 0, **config_kwargs) -> tuple[_pi0.Pi0, _pi0_config.Pi0Config]:
    """A random-weight π0.5: ``Pi0Config(pi05=True)`` with the dummy Gemmas and SigLIP mu/32, shaped like
    ``pi05_libero`` (action horizon 10, state not in the prompt: ``discrete_state_input=False``)."""
    config_kwargs.setdefault("discrete_state_input", False)
    return make_tiny_pi0(seed, pi05=True, **config_kwargs)


# ----------------------------------------------------------------------------- π0-FAST


def tiny_gemma_fast_config(vocab_size: int = TINY_VOCAB_SIZE) -> ml_collections.ConfigDict:
    return ml_collections.ConfigDict(
        {
            "variant": "tiny",
            "width": 64,
            "depth": 2,
            "mlp_dim": 128,
            "num_heads": 2,
            "num_kv_heads": 1,
            "head_dim": 32,
            "norm_eps": 1e-6,
            "vocab_size": vocab_size,
            "scan": True,
            "remat_policy": "nothing_saveable",
        }
    )


def tiny_pi0_fast_config(
    *, action_dim: int = 8, action_horizon: int = 4, max_token_len: int = 48
) -> _pi0_fast.Pi0FASTConfig:
    return _pi0_fast.Pi0FASTConfig(action_dim=action_dim, action_horizon=action_horizon, max_token_len=max_token_len)


class TinyPi0FAST(_pi0_fast.Pi0FAST):
    """``openpi.models.pi0_fast.Pi0FAST`` built with a tiny Gemma config and SigLIP ``variant``."""

    # its sample_actions only changes a default (read by the hooks), so serve's self-check accepts it
    safe_jax_hook_compatible = True

    def __init__(
        self,
        config: _pi0_fast.Pi0FASTConfig,
        rngs: nnx.Rngs,
        *,
        vocab_size: int = TINY_VOCAB_SIZE,
        variant: str = TINY_SIGLIP_VARIANT,
    ):
        gemma_shim = _shim_module(_gemma_fast, get_config=lambda _variant: tiny_gemma_fast_config(vocab_size))
        with PATCH_LOCK, swap_attr(_pi0_fast, "_gemma", gemma_shim), siglip_variant(_pi0_fast, variant):
            super().__init__(config, rngs)

    def sample_actions(
        self, rng, observation, *, max_decoding_steps: int = TINY_DECODING_STEPS, temperature: float = 0.0
    ):
        # openpi's Policy jits sample_actions without static args, so a decoding budget passed through
        # sample_kwargs would be traced; a tiny default here keeps `Policy.infer` working and fast.
        return super().sample_actions(rng, observation, max_decoding_steps=max_decoding_steps, temperature=temperature)


def make_tiny_pi0_fast(
    seed: int = 0, *, vocab_size: int = TINY_VOCAB_SIZE, init_scale: float = 3.0, **config_kwargs
) -> tuple[_pi0_fast.Pi0FAST, _pi0_fast.Pi0FASTConfig]:
    """A random-weight π0-FAST (Gemma w64 d2, ``vocab_size`` tokens, SigLIP mu/32), Gemma weights
    re-randomised (fan-in scaled normal × ``init_scale``) so greedy decoding emits varied tokens."""
    cfg = tiny_pi0_fast_config(**config_kwargs)
    model = TinyPi0FAST(cfg, rngs=nnx.Rngs(jax.random.key(seed)), vocab_size=vocab_size)
    rerandomize_llm(model, jax.random.key(seed + 1), scale=init_scale)
    return model, cfg


def rerandomize_llm(model: _pi0_fast.Pi0FAST, rng: jax.Array, scale: float = 1.0) -> None:
    """Replace the (zero-initialised) Gemma weights of a π0-FAST in place: each weight gets
    N(0, scale²/fan_in) with fan_in = its second-to-last dim; norm scales stay 0 (i.e. ×1)."""
    state = nnx.state(model.PaliGemma.llm, nnx.Param)
    flat = state.flat_state()
    keys = jax.random.split(rng, len(flat))
    for key, (path, var) in zip(keys, flat.items(), strict=True):
        if "scale" in str(path[-1]):
            continue
        value = var.value
        fan_in = value.shape[-2] if value.ndim >= 2 else value.shape[-1]
        if "input_embedding" in str(path[-1]):
            fan_in = value.shape[-1]  # [vocab, width]: embed and decode both read rows
        var.value = (scale / np.sqrt(fan_in) * jax.random.normal(key, value.shape, jnp.float32)).astype(value.dtype)
    nnx.update(model.PaliGemma.llm, state)


# ----------------------------------------------------------------------------- inputs


def fake_observation(config, *, batch_size: int = 1, seed: int = 0) -> _model.Observation:
    """A random, valid batched Observation for ``config`` (images in [-1, 1], a short prompt)."""
    spec, _ = config.inputs_spec(batch_size=batch_size)
    rng = np.random.default_rng(seed)

    def fill(s: jax.ShapeDtypeStruct):
        if s.dtype == jnp.bool_:
            return jnp.ones(s.shape, bool)
        if jnp.issubdtype(s.dtype, jnp.integer):
            return jnp.asarray(rng.integers(4, 200, s.shape), s.dtype)
        return jnp.asarray(rng.uniform(-1, 1, s.shape), s.dtype)

    obs = jax.tree.map(fill, spec)
    if obs.tokenized_prompt_mask is not None:  # a prompt of 6 tokens, then padding
        L = obs.tokenized_prompt_mask.shape[-1]
        mask = jnp.broadcast_to(jnp.arange(L) < min(6, L), obs.tokenized_prompt_mask.shape)
        obs = dataclasses.replace(obs, tokenized_prompt_mask=mask)
        if obs.token_ar_mask is not None:
            obs = dataclasses.replace(
                obs, token_ar_mask=jnp.zeros_like(obs.token_ar_mask), token_loss_mask=jnp.zeros_like(mask)
            )
    return obs


def libero_example(seed: int = 0, prompt: str = "put the black bowl on the plate") -> dict:
    """One LIBERO-style client observation (as openpi's ``examples/libero`` client sends it)."""
    rng = np.random.default_rng(seed)
    return {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": rng.uniform(-1, 1, 8).astype(np.float32),
        "prompt": prompt,
    }


# ----------------------------------------------------------------------------- the FAST tokenizer


class BinActionCodec:
    """Stand-in for the FAST action tokenizer (same call/decode interface): each of the H×a action
    values in [-1, 1] becomes one of ``n_bins`` tokens; decode pads/truncates to H×a values."""

    def __init__(self, n_bins: int = 256):
        self.n_bins = n_bins

    def __call__(self, actions: Float[np.ndarray, "b h a"]) -> list[list[int]]:
        a = np.clip(np.asarray(actions, np.float64), -1, 1)
        bins = np.round((a + 1) / 2 * (self.n_bins - 1)).astype(int)
        return [b.reshape(-1).tolist() for b in bins]

    def decode(
        self, tokens: list[list[int]], *, time_horizon: int, action_dim: int
    ) -> Float[np.ndarray, "b h a"]:
        out = []
        for seq in tokens:
            vals = np.clip(np.asarray(seq, np.float64), 0, self.n_bins - 1) / (self.n_bins - 1) * 2 - 1
            vals = np.resize(vals, time_horizon * action_dim) if vals.size else np.zeros(time_horizon * action_dim)
            out.append(vals.reshape(time_horizon, action_dim).astype(np.float32))
        return np.stack(out)


class TinyFASTTokenizer(_tokenizer.FASTTokenizer):
    """openpi's FAST tokenizer over the local sentencepiece model and :class:`BinActionCodec`."""

    def __init__(self, max_len: int = 48, model_path: str | None = None, n_bins: int = 256):
        # openpi's __init__ downloads both models; set the attributes its methods read instead
        self._max_len = max_len
        self._paligemma_tokenizer = load_sentencepiece(model_path if model_path else sentencepiece_model())
        self._fast_tokenizer = BinActionCodec(n_bins)
        self._fast_skip_tokens = 128


# ----------------------------------------------------------------------------- policies


def make_tiny_libero_policy(
    kind: str = "pi0", *, seed: int = 0, default_prompt: str | None = None, sample_kwargs: dict | None = None
) -> _policy.Policy:
    """An openpi ``Policy`` over a tiny model of a stock kind with the LIBERO input/output transforms of
    ``pi0_libero`` / ``pi05_libero`` / ``pi0_fast_libero`` (no normalisation stats: random weights need none)."""
    if kind not in kinds.STOCK_NAMES:
        raise ValueError(f"unknown tiny model kind {kind!r}; expected one of {list(kinds.STOCK_NAMES)}")
    model_type = kinds.get(kind).openpi_model_type()
    if model_type is not _model.ModelType.PI0_FAST:
        model, cfg = make_tiny_pi05(seed) if model_type is _model.ModelType.PI05 else make_tiny_pi0(seed)
        model_inputs = [
            _transforms.InjectDefaultPrompt(default_prompt),
            _transforms.ResizeImages(224, 224),
            # openpi's ModelTransformFactory: π0.5 tokenizes the state into the prompt iff discrete_state_input
            _transforms.TokenizePrompt(LocalPaligemmaTokenizer(cfg.max_token_len),
                                       discrete_state_input=bool(cfg.discrete_state_input)),
            _transforms.PadStatesAndActions(cfg.action_dim),
        ]
        model_outputs = []
    else:
        model, cfg = make_tiny_pi0_fast(seed)
        tok = TinyFASTTokenizer(cfg.max_token_len)
        model_inputs = [
            _transforms.InjectDefaultPrompt(default_prompt),
            _transforms.ResizeImages(224, 224),
            _transforms.TokenizeFASTInputs(tok),
        ]
        model_outputs = [
            _transforms.ExtractFASTActions(tok, action_horizon=cfg.action_horizon, action_dim=cfg.action_dim)
        ]
    return openpi_policy.make(
        model,
        transforms=[_libero_policy.LiberoInputs(model_type=model_type), *model_inputs],
        output_transforms=[*model_outputs, _libero_policy.LiberoOutputs()],
        sample_kwargs=sample_kwargs,
        metadata={"tiny": kind},
        seed=seed,
    )


# ----------------------------------------------------------------------------- helpers


def _shim_module(mod: types.ModuleType, **overrides) -> types.SimpleNamespace:
    """A namespace that forwards every attribute of ``mod`` except ``overrides``."""
    ns = types.SimpleNamespace(**{k: getattr(mod, k) for k in dir(mod) if not k.startswith("__")})
    for k, v in overrides.items():
        setattr(ns, k, v)
    return ns
