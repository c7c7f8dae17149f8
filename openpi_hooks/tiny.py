"""Tiny, random-weight π0 / π0-FAST models of the *real* openpi classes, for tests, benchmarks
and the offline demo (no checkpoint and no network needed).

Usage::

    from openpi_hooks import tiny
    model, cfg = tiny.make_tiny_pi0(seed=0)           # openpi.models.pi0.Pi0 (SigLIP mu/32, dummy Gemma)
    model, cfg = tiny.make_tiny_pi0_fast(seed=0)      # openpi.models.pi0_fast.Pi0FAST (w64 d2 Gemma)
    obs = tiny.fake_observation(cfg)                  # a batched openpi Observation for model.sample_actions
    policy = tiny.make_tiny_libero_policy("pi0")      # openpi Policy with LIBERO-style transforms
    example = tiny.libero_example()                   # one LIBERO-style client observation dict

Why these shapes: the SigLIP ``So400m/14`` encoder that ``Pi0`` hard-codes costs seconds per call on a
CPU; ``mu/32`` keeps the real code path at ~30 ms. ``Pi0`` passes ``variant=`` at its call site, so a
``functools.partial`` cannot override it: :class:`TinySiglipPi0` swaps the ``siglip`` module seen by
``pi0.py`` for a shim *only while it constructs itself* (the built linen module keeps the decoded
mu/32 fields). π0-FAST reads ``gemma_fast.get_config`` at construction, so a tiny config is
substituted for that call; its weights initialise to zeros (greedy decoding then emits token 0
forever), so :func:`make_tiny_pi0_fast` re-randomises them.

The PaliGemma / FAST tokenizers download their models at run time; :func:`tiny_tokenizer_model`
trains a real (small) sentencepiece model instead, cached on disk, with PaliGemma's special ids
(pad 0, eos 1, bos 2, unk 3). The FAST action codec is replaced by :class:`BinActionCodec`, a
per-value uniform binning with the same ``__call__`` / ``decode`` interface.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import tempfile
import threading
import types
from pathlib import Path

import flax.nnx as nnx
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import sentencepiece

from openpi import transforms as _transforms
from openpi.models import gemma_fast as _gemma_fast
from openpi.models import model as _model
from openpi.models import pi0 as _pi0
from openpi.models import pi0_config as _pi0_config
from openpi.models import pi0_fast as _pi0_fast
from openpi.models import siglip as _siglip
from openpi.models import tokenizer as _tokenizer
from openpi.policies import libero_policy as _libero_policy
from openpi.policies import policy as _policy
from openpi_hooks.jax_cache import persistent_cache_disabled  # noqa: F401  (re-exported for tests/benchmarks)

TINY_SIGLIP_VARIANT = "mu/32"
TINY_VOCAB_SIZE = 1024
TINY_DECODING_STEPS = 16
_PATCH_LOCK = threading.Lock()  # module-attribute swaps below are process-global


# ----------------------------------------------------------------------------- π0


class TinySiglipPi0(_pi0.Pi0):
    """``openpi.models.pi0.Pi0`` whose SigLIP encoder is ``variant`` instead of the hard-coded So400m/14."""

    def __init__(self, config: _pi0_config.Pi0Config, rngs: nnx.Rngs, variant: str = TINY_SIGLIP_VARIANT):
        def module(*args, **kwargs):
            kwargs["variant"] = variant
            return _siglip.Module(*args, **kwargs)

        shim = types.SimpleNamespace(Module=module)
        with _PATCH_LOCK, _swap_attr(_pi0, "_siglip", shim):
            super().__init__(config, rngs)


def tiny_pi0_config(*, action_dim: int = 8, action_horizon: int = 10, max_token_len: int = 16) -> _pi0_config.Pi0Config:
    return _pi0_config.Pi0Config(
        paligemma_variant="dummy",
        action_expert_variant="dummy",
        action_dim=action_dim,
        action_horizon=action_horizon,
        max_token_len=max_token_len,
    )


def make_tiny_pi0(seed: int = 0, **config_kwargs) -> tuple[_pi0.Pi0, _pi0_config.Pi0Config]:
    """A random-weight π0 (dummy Gemma w64 for both experts, SigLIP mu/32). Returns (model, config)."""
    cfg = tiny_pi0_config(**config_kwargs)
    model = TinySiglipPi0(cfg, rngs=nnx.Rngs(jax.random.key(seed)))
    return model, cfg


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


def tiny_pi0_fast_config(*, action_dim: int = 8, action_horizon: int = 4, max_token_len: int = 48) -> _pi0_fast.Pi0FASTConfig:
    return _pi0_fast.Pi0FASTConfig(action_dim=action_dim, action_horizon=action_horizon, max_token_len=max_token_len)


class TinyPi0FAST(_pi0_fast.Pi0FAST):
    """``openpi.models.pi0_fast.Pi0FAST`` built with a tiny Gemma config and SigLIP ``variant``."""

    def __init__(
        self,
        config: _pi0_fast.Pi0FASTConfig,
        rngs: nnx.Rngs,
        *,
        vocab_size: int = TINY_VOCAB_SIZE,
        variant: str = TINY_SIGLIP_VARIANT,
    ):
        def module(*args, **kwargs):
            kwargs["variant"] = variant
            return _siglip.Module(*args, **kwargs)

        gemma_shim = _shim_module(_gemma_fast, get_config=lambda _variant: tiny_gemma_fast_config(vocab_size))
        siglip_shim = types.SimpleNamespace(Module=module)
        with _PATCH_LOCK, _swap_attr(_pi0_fast, "_gemma", gemma_shim), _swap_attr(_pi0_fast, "_siglip", siglip_shim):
            super().__init__(config, rngs)

    def sample_actions(self, rng, observation, *, max_decoding_steps: int = TINY_DECODING_STEPS, temperature: float = 0.0):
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
        obs = _replace(obs, tokenized_prompt_mask=mask)
        if obs.token_ar_mask is not None:
            obs = _replace(obs, token_ar_mask=jnp.zeros_like(obs.token_ar_mask), token_loss_mask=jnp.zeros_like(mask))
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


# ----------------------------------------------------------------------------- tokenizers

_CORPUS_WORDS = (
    "put both the alphabet soup and tomato sauce in basket cream cheese box butter turn on stove moka pot "
    "black bowl bottom drawer of cabinet close it white mug left plate yellow right pick up book place back "
    "compartment caddy chocolate pudding to microwave open top middle ketchup salad dressing bbq wine bottle "
    "rack on top of ramekin cookie flat stove task state action do something"
).split()


def tiny_tokenizer_model(vocab_size: int = TINY_VOCAB_SIZE, cache_dir: str | os.PathLike | None = None) -> Path:
    """Train (once; cached by vocab size) a real sentencepiece model with PaliGemma's special ids and
    ``vocab_size`` pieces; returns the ``.model`` path. Unused ids are filled with user symbols so the
    model's vocabulary size is exactly ``vocab_size`` (FAST maps action tokens to the top of it)."""
    cache = Path(cache_dir or os.environ.get("SAFE_JAX_TINY_CACHE", Path(tempfile.gettempdir()) / "safe_jax_tiny"))
    cache.mkdir(parents=True, exist_ok=True)
    tag = hashlib.sha1(f"v1-{vocab_size}-{' '.join(_CORPUS_WORDS)}".encode()).hexdigest()[:10]
    path = cache / f"sp_{vocab_size}_{tag}.model"
    if path.exists():
        return path
    rng = np.random.default_rng(0)
    sentences = []
    for _ in range(2000):
        words = rng.choice(_CORPUS_WORDS, size=rng.integers(3, 9))
        nums = " ".join(str(n) for n in rng.integers(0, 256, size=rng.integers(0, 9)))
        sentences.append(f"Task: {' '.join(words)}, State: {nums};\nAction: {nums}|")
    base_pieces = 300
    if vocab_size <= base_pieces + 8:
        raise ValueError(f"vocab_size must exceed {base_pieces + 8}, got {vocab_size}")
    n_filler = vocab_size - base_pieces
    out = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(sentences),
        model_writer=out,
        vocab_size=vocab_size,
        model_type="bpe",
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        user_defined_symbols=[f"<unused{i}>" for i in range(n_filler)],
        hard_vocab_limit=False,
        byte_fallback=False,
        minloglevel=2,
    )
    sp = sentencepiece.SentencePieceProcessor(model_proto=out.getvalue())
    if sp.vocab_size() != vocab_size:
        raise RuntimeError(f"tiny sentencepiece model has {sp.vocab_size()} pieces, wanted {vocab_size}")
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(out.getvalue())
    os.replace(tmp, path)  # atomic: concurrent test workers may race here
    return path


def _load_sp(path: Path) -> sentencepiece.SentencePieceProcessor:
    return sentencepiece.SentencePieceProcessor(model_proto=Path(path).read_bytes())


class TinyPaligemmaTokenizer(_tokenizer.PaligemmaTokenizer):
    """openpi's PaliGemma prompt tokenizer over a local sentencepiece model (no download)."""

    def __init__(self, max_len: int = 48, model_path: str | os.PathLike | None = None):
        self._max_len = max_len
        self._tokenizer = _load_sp(Path(model_path) if model_path else tiny_tokenizer_model())


class BinActionCodec:
    """Stand-in for the FAST action tokenizer (same call/decode interface): each of the H×a action
    values in [-1, 1] becomes one of ``n_bins`` tokens; decode pads/truncates to H×a values."""

    def __init__(self, n_bins: int = 256):
        self.n_bins = n_bins

    def __call__(self, actions: np.ndarray) -> list[list[int]]:
        a = np.clip(np.asarray(actions, np.float64), -1, 1)
        bins = np.round((a + 1) / 2 * (self.n_bins - 1)).astype(int)
        return [b.reshape(-1).tolist() for b in bins]

    def decode(self, tokens: list[list[int]], *, time_horizon: int, action_dim: int) -> np.ndarray:
        out = []
        for seq in tokens:
            vals = np.clip(np.asarray(seq, np.float64), 0, self.n_bins - 1) / (self.n_bins - 1) * 2 - 1
            vals = np.resize(vals, time_horizon * action_dim) if vals.size else np.zeros(time_horizon * action_dim)
            out.append(vals.reshape(time_horizon, action_dim).astype(np.float32))
        return np.stack(out)


class TinyFASTTokenizer(_tokenizer.FASTTokenizer):
    """openpi's FAST tokenizer over a local sentencepiece model and :class:`BinActionCodec`."""

    def __init__(self, max_len: int = 48, model_path: str | os.PathLike | None = None, n_bins: int = 256):
        self._max_len = max_len
        self._paligemma_tokenizer = _load_sp(Path(model_path) if model_path else tiny_tokenizer_model())
        self._fast_tokenizer = BinActionCodec(n_bins)
        self._fast_skip_tokens = 128


# ----------------------------------------------------------------------------- policies


def make_tiny_libero_policy(
    kind: str = "pi0", *, seed: int = 0, default_prompt: str | None = None, sample_kwargs: dict | None = None
) -> _policy.Policy:
    """An openpi ``Policy`` over a tiny model with the LIBERO input/output transforms of
    ``pi0_libero`` / ``pi0_fast_libero`` (no normalisation stats: random weights need none)."""
    if kind == "pi0":
        model, cfg = make_tiny_pi0(seed)
        model_inputs = [
            _transforms.InjectDefaultPrompt(default_prompt),
            _transforms.ResizeImages(224, 224),
            _transforms.TokenizePrompt(TinyPaligemmaTokenizer(cfg.max_token_len)),
            _transforms.PadStatesAndActions(cfg.action_dim),
        ]
        model_outputs = []
        model_type = _model.ModelType.PI0
    elif kind == "pi0_fast":
        model, cfg = make_tiny_pi0_fast(seed)
        tok = TinyFASTTokenizer(cfg.max_token_len)
        model_inputs = [
            _transforms.InjectDefaultPrompt(default_prompt),
            _transforms.ResizeImages(224, 224),
            _transforms.TokenizeFASTInputs(tok),
        ]
        model_outputs = [_transforms.ExtractFASTActions(tok, action_horizon=cfg.action_horizon, action_dim=cfg.action_dim)]
        model_type = _model.ModelType.PI0_FAST
    else:
        raise ValueError(f"unknown tiny model kind {kind!r}; expected 'pi0' or 'pi0_fast'")
    policy = _policy.Policy(
        model,
        transforms=[_libero_policy.LiberoInputs(model_type=model_type), *model_inputs],
        output_transforms=[*model_outputs, _libero_policy.LiberoOutputs()],
        sample_kwargs=sample_kwargs,
        metadata={"tiny": kind},
    )
    # openpi's Policy evaluates `rng or key(0)`, which a key array cannot answer: set it afterwards
    policy._rng = jax.random.key(seed)
    return policy


# ----------------------------------------------------------------------------- helpers


@contextlib.contextmanager
def _swap_attr(obj, name: str, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def _shim_module(mod: types.ModuleType, **overrides) -> types.SimpleNamespace:
    """A namespace that forwards every attribute of ``mod`` except ``overrides``."""
    ns = types.SimpleNamespace(**{k: getattr(mod, k) for k in dir(mod) if not k.startswith("__")})
    for k, v in overrides.items():
        setattr(ns, k, v)
    return ns


def _replace(obs: _model.Observation, **kw) -> _model.Observation:
    import dataclasses

    return dataclasses.replace(obs, **kw)


