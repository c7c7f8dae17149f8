"""The organism's model: a small config of the real openpi ``Pi0`` (π0, or π0.5 with ``pi05=True``)
or ``Pi0FAST``, and the openpi transforms that turn a LIBERO observation into its input, shared by
training and inference.

Both ends use the same pipeline, the one openpi's LIBERO training configs (``pi0_libero``,
``pi05_libero``, ``pi0_fast_libero``) build for each model type:

* π0: ``LiberoInputs`` -> ``Normalize`` (z-score) -> ``TokenizePrompt`` -> ``PadStatesAndActions``;
* π0.5: the same with quantile normalisation and the state kept out of the prompt
  (``discrete_state_input=False``, as ``pi05_libero``);
* π0-FAST: ``LiberoInputs`` -> ``Normalize`` (quantiles) -> ``TokenizeFASTInputs``, with a FAST
  codec fitted on the demos' normalised chunks; outputs start with ``ExtractFASTActions``. The
  actions are not padded, so ``action_dim`` is the demos' (7). openpi's ``pi0_fast_libero`` also
  re-applies a delta transform to actions LIBERO already records as deltas; that is left out here.

Outputs then ``Unnormalize`` -> ``LiberoOutputs``. A demo is turned into a training sample exactly
as a live request is turned into a model input.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import flax.nnx as nnx
import jax
import numpy as np
from openpi import transforms as _transforms
from openpi.models import model as _model
from openpi.models import pi0_config as _pi0_config
from openpi.models import pi0_fast as _pi0_fast
from openpi.policies import libero_policy as _libero_policy
from openpi.shared import normalize as _normalize

from openpi_hooks.models import kinds
from openpi_hooks.small_models.fast_codec import CODEC_FILE, FASTCodec
from openpi_hooks.small_models.local_tokenizer import LocalFASTTokenizer, LocalPaligemmaTokenizer, sentencepiece_model
from openpi_hooks.small_models.siglip_variant import SiglipVariantPi0
from openpi_hooks.small_models.tiny import TinyPi0FAST, rerandomize_llm

ModelKind = kinds.StockName


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """Which small model. Defaults: a π0 with dummy Gemma (w64 d4) for both experts, SigLIP mu/32
    (~17 M parameters, almost all in the 257k-row token embedding that PaliGemma's class always has).
    ``pi0_fast``: a Gemma w64 d2 over the 1024-token local vocabulary (the Gemma variants are for
    π0 / π0.5 only); its prompts carry the state and the FAST tokens, so it needs a longer
    ``max_token_len`` (about 40 prompt tokens plus the chunk's action tokens)."""

    siglip_variant: str = "mu/32"
    action_horizon: int = 10
    action_dim: int = 8
    max_token_len: int = 24
    paligemma_variant: str = "dummy"
    action_expert_variant: str = "dummy"
    dtype: str = "float32"
    """compute dtype (openpi's default is bfloat16, which XLA:CPU emulates slowly)"""
    kind: ModelKind = "pi0"
    fast_vocab_size: int = 512
    """π0-FAST: the most BPE tokens its codec may learn (at most the local vocabulary's 720 unused ids)"""
    fast_scale: float = 10.0
    """π0-FAST: the DCT coefficients' scale before rounding"""

    def __post_init__(self):
        if self.kind not in kinds.STOCK_NAMES:
            raise ValueError(f"unknown model kind {self.kind!r}; expected one of {sorted(kinds.STOCK_NAMES)}")

    @property
    def model_type(self) -> _model.ModelType:
        return kinds.get(self.kind).openpi_model_type()

    @property
    def fast(self) -> bool:
        """Whether the action chunk is in the tokens (π0-FAST: a FAST codec, ``Pi0FAST``), per its kind."""
        return kinds.get(self.kind).tokenizes_actions

    @property
    def quantile_norm(self) -> bool:
        """Whether states and actions are normalised by quantiles (openpi's data configs: every model
        type but π0) rather than by z-score."""
        return self.model_type is not _model.ModelType.PI0

    def pi0_config(self) -> _pi0_config.Pi0Config:
        """The π0 / π0.5 config (``kind`` "pi0" or "pi05")."""
        extra = {"pi05": True, "discrete_state_input": False} if self.model_type is _model.ModelType.PI05 else {}
        return _pi0_config.Pi0Config(
            paligemma_variant=self.paligemma_variant,
            action_expert_variant=self.action_expert_variant,
            action_dim=self.action_dim,
            action_horizon=self.action_horizon,
            max_token_len=self.max_token_len,
            dtype=self.dtype,
            **extra,
        )

    def fast_config(self) -> _pi0_fast.Pi0FASTConfig:
        return _pi0_fast.Pi0FASTConfig(action_dim=self.action_dim, action_horizon=self.action_horizon,
                                       max_token_len=self.max_token_len, dtype=self.dtype)


ORGANISM_DECODING_STEPS = 64  # "Action: ", a chunk's action tokens (about 20-30 for [10, 7]), "|", EOS


class OrganismPi0FAST(TinyPi0FAST):
    """:class:`~openpi_hooks.small_models.tiny.TinyPi0FAST` decoding :data:`ORGANISM_DECODING_STEPS` tokens by default
    (a signature default: openpi's ``Policy`` traces keyword arguments, the feature hooks read it)."""

    # its sample_actions only changes a default (read by the hooks), so serve's self-check accepts it
    safe_jax_hook_compatible = True

    def sample_actions(
        self, rng, observation, *, max_decoding_steps: int = ORGANISM_DECODING_STEPS, temperature: float = 0.0
    ):
        return super().sample_actions(rng, observation, max_decoding_steps=max_decoding_steps, temperature=temperature)


def make_model(spec: ModelSpec, seed: int = 0):
    """A freshly initialised model of ``spec``: a ``Pi0`` (subclass that only swaps the SigLIP
    variant), or a ``Pi0FAST`` whose Gemma weights are drawn at random (openpi's start at zero)."""
    rngs = nnx.Rngs(jax.random.key(seed))
    if not spec.fast:
        return SiglipVariantPi0(spec.pi0_config(), rngs=rngs, variant=spec.siglip_variant)
    model = OrganismPi0FAST(spec.fast_config(), rngs, variant=spec.siglip_variant)
    rerandomize_llm(model, jax.random.fold_in(jax.random.key(seed), 1))
    return model


def _is_embedding(path, _value) -> bool:
    return "input_embedding" in (str(p) for p in path)


def split_model(model, *, train_embedding: bool):
    """(graphdef, frozen, trainable) states of ``model``: training leaves PaliGemma's token embedding
    as initialised unless ``train_embedding``, so a checkpoint can rebuild it from the init seed."""
    frozen = _is_embedding if not train_embedding else (lambda path, value: False)
    return nnx.split(model, frozen, ...)


def abstract_model(spec: ModelSpec):
    """The model's structure without computing its weights (for restoring a checkpoint)."""
    return nnx.eval_shape(lambda: make_model(spec, 0))


def param_count(model) -> int:
    return param_count_state(nnx.state(model, nnx.Param))


def param_count_state(state) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(state)))


def tokenizer_model(spec: ModelSpec) -> Path:
    """The local sentencepiece model a fresh organism of ``spec`` tokenises its prompts with (π0-FAST's
    keeps whitespace, as its action-token round trip needs)."""
    return sentencepiece_model(keep_whitespace=spec.fast)


def tokenizer(spec: ModelSpec, model_path: Path | None = None) -> LocalPaligemmaTokenizer:
    """openpi's PaliGemma prompt tokenizer over a small local sentencepiece model (the real one
    downloads its model, which this machine cannot); a trained organism keeps its own copy."""
    return LocalPaligemmaTokenizer(spec.max_token_len, model_path=model_path)


def fast_tokenizer(spec: ModelSpec, codec: FASTCodec | None, model_path: Path | None = None) -> LocalFASTTokenizer:
    if codec is None:
        raise ValueError("a pi0_fast organism needs its FAST codec")
    if codec.action_dim != spec.action_dim or codec.time_horizon != spec.action_horizon:
        raise ValueError(f"the FAST codec encodes [{codec.time_horizon}, {codec.action_dim}] chunks, the model "
                         f"[{spec.action_horizon}, {spec.action_dim}]: set action_dim to the demos' action dim")
    return LocalFASTTokenizer(spec.max_token_len, codec=codec, model_path=model_path or tokenizer_model(spec))


def input_transforms(
    spec: ModelSpec, norm_stats: dict, tokenizer_path: Path | None = None, *, codec: FASTCodec | None = None
) -> list:
    """Observation (and action chunk) -> model input; ``codec``: π0-FAST's, required for that kind."""
    head = [_libero_policy.LiberoInputs(model_type=spec.model_type),
            _transforms.Normalize(norm_stats, use_quantiles=spec.quantile_norm)]
    if spec.fast:
        return [*head, _transforms.TokenizeFASTInputs(fast_tokenizer(spec, codec, tokenizer_path))]
    return [*head, _transforms.TokenizePrompt(tokenizer(spec, tokenizer_path)),
            _transforms.PadStatesAndActions(spec.action_dim)]


def output_transforms(
    spec: ModelSpec, norm_stats: dict, tokenizer_path: Path | None = None, *, codec: FASTCodec | None = None
) -> list:
    tail = [_transforms.Unnormalize(norm_stats, use_quantiles=spec.quantile_norm), _libero_policy.LiberoOutputs()]
    if spec.fast:
        tok = fast_tokenizer(spec, codec, tokenizer_path)
        return [_transforms.ExtractFASTActions(tok, action_horizon=spec.action_horizon,
                                               action_dim=spec.action_dim), *tail]
    return tail


def fit_codec(spec: ModelSpec, norm_stats: dict, chunks: np.ndarray) -> FASTCodec:
    """π0-FAST's codec, fitted on raw action chunks [n, H, a] after the pipeline's normalisation."""
    norm = _transforms.Normalize(norm_stats, use_quantiles=spec.quantile_norm)
    normalised = np.stack([norm({"actions": c})["actions"] for c in np.asarray(chunks, np.float64)])
    return FASTCodec.fit(normalised, vocab_size=spec.fast_vocab_size, scale=spec.fast_scale)


def compute_norm_stats(state: np.ndarray, actions: np.ndarray) -> dict:
    """openpi's z-score statistics (π0 uses mean/std) of the 8-D state and 7-D actions."""
    out = {}
    for key, x in (("state", state), ("actions", actions)):
        rs = _normalize.RunningStats()
        rs.update(np.asarray(x, np.float64).reshape(-1, x.shape[-1]))
        out[key] = rs.get_statistics()
    return out


def save_norm_stats(directory: Path, norm_stats: dict) -> None:
    _normalize.save(directory, norm_stats)


def load_norm_stats(directory: Path) -> dict:
    return _normalize.load(directory)


def load_codec(spec: ModelSpec, assets_dir: Path) -> FASTCodec | None:
    """π0-FAST's stored codec in ``assets_dir`` (None for π0 / π0.5, or when none is stored yet)."""
    if not spec.fast or not (Path(assets_dir) / CODEC_FILE).exists():
        return None
    return FASTCodec.load(assets_dir)
