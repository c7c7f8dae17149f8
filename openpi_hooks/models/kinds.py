"""One adapter per openpi model kind, keyed by openpi's ``ModelType``: everything the hooks do differently
for π0, π0.5 and π0-FAST, in one place.

A kind's adapter (:class:`ModelKind`) holds

- which models it is (:meth:`~ModelKind.matches`; π0.5 is openpi's ``Pi0`` built from ``Pi0Config(pi05=True)``,
  told apart by the model's ``pi05`` attribute) and the openpi class whose ``sample_actions`` its sampler
  re-implements (:meth:`~ModelKind.base_class`, what the sampler check walks up to);
- the sampler: one call with features (:meth:`~ModelKind.sample`), K samples (:meth:`~ModelKind.sample_k`)
  and K candidates each with its features (:meth:`~ModelKind.candidates`, and why it cannot draw K different
  ones: :meth:`~ModelKind.cannot_sample`);
- the ``sample_kwargs`` names its sampler understands, the static size among them (:attr:`~ModelKind.size_kwarg`,
  filled from the model's own default) and its sampler's options (:meth:`~ModelKind.sampler_options`);
- its feature sources (``source -> (raw key, axes)``), default features and per-token outputs;
- its compile quirks (:attr:`~ModelKind.fresh_compile_on_cpu`, see :mod:`openpi_hooks.models.jax_cache`).

The stock kinds' names are openpi's ``ModelType`` values, spelled once (:data:`StockName`). Adding a kind is
one adapter registered here (:func:`register`), a subclass of :class:`FlowKind` or :class:`FastKind` when it
runs one of openpi's loops; :func:`for_model` then finds it for its models (the most recently registered
match wins, so a kind for a subclass of ``Pi0`` goes before π0's), and features, serving, the self-check
and the collector use it unchanged.

This module imports neither openpi nor JAX (the options of ``serve``, ``collect`` and the organism name the kinds
before either loads); the samplers are imported where an adapter first samples.
"""

from __future__ import annotations

from collections.abc import Iterator
import contextlib
import dataclasses
import inspect
from typing import Any, Literal, get_args

from openpi_hooks.models import guards

StockName = Literal["pi0", "pi05", "pi0_fast"]
"""openpi's ``ModelType`` values: the stock kinds (``tests/test_model_kinds.py`` holds them to openpi's enum)"""
STOCK_NAMES: tuple[str, ...] = get_args(StockName)

EntropyVocab = Literal["full", "action"] | tuple[int, int]
TOKEN_STATS = ("logprob", "entropy", "mask")  # π0-FAST's per-token outputs (and its sampler's ACTION_STATS)


@dataclasses.dataclass(frozen=True, eq=False)
class ModelKind:
    """A model kind's adapter (see the module doc). Subclasses implement the sampler."""

    name: str
    """the kind's name: ``safe/model`` on the wire, and the kind the feature names are checked against"""
    model_type: str
    """the value of openpi's ``ModelType`` its data transforms use (``LiberoInputs(model_type=...)``)"""
    sample_kwargs: tuple[str, ...]
    """the ``sample_kwargs`` (openpi ``Policy``'s) its sampler understands"""
    size_kwarg: str
    """the static size among them, filled from the model's ``sample_actions`` default when a policy sets none"""
    default_features: tuple[str, ...]
    sources: dict[str, tuple[str, tuple[str, ...]]]
    """feature source -> (raw key of the sampler's features, its axes)"""
    takes_noise: bool = False
    """whether a call may give the starting noise (flow models)"""
    fresh_compile_on_cpu: bool = False
    """whether its programs must bypass JAX's persistent cache on CPU (:mod:`openpi_hooks.models.jax_cache`)"""
    tokenizes_actions: bool = False
    """whether the action chunk is in the model's tokens (π0-FAST: a FAST codec, causal postfix masks)"""

    def openpi_model_type(self):
        """openpi's ``ModelType`` member (imports openpi)."""
        from openpi.models import model as _model

        return _model.ModelType(self.model_type)

    # -- which models
    def matches(self, model) -> bool:
        raise NotImplementedError

    def base_class(self) -> type:
        """The openpi class whose ``sample_actions`` this kind's sampler re-implements."""
        raise NotImplementedError

    def feature_width(self, model) -> int:
        raise NotImplementedError

    # -- sampling (traceable)
    def sample(self, model, rng, observation, sample_kwargs: dict[str, Any], **options):
        """(model-space actions [B, ...], raw feature dict) of one call."""
        raise NotImplementedError

    def sample_k(self, model, keys, observation, sample_kwargs: dict[str, Any], temperature: float):
        """[K, B, ...] actions, sample ``j`` the one a single call with ``keys[j]`` draws (no ``noise``)."""
        raise NotImplementedError

    def candidates(self, model, keys, observation, sample_kwargs: dict[str, Any], *, noise=None, **options):
        """(actions [K, B, ...], raw features {key: [K, B, ...]}) of the K candidates of ``keys``; ``noise``:
        candidate 0's starting noise (flow models only)."""
        raise NotImplementedError

    def cannot_sample(self, model, sample_kwargs: dict[str, Any]) -> str:
        """Why this policy cannot draw K different chunks ('' when it can)."""
        return ""

    def sampler_options(self, model, output_transform, entropy_vocab: EntropyVocab) -> dict:
        """Keyword options of :meth:`sample` / :meth:`candidates` fixed per policy (none by default)."""
        return {}

    # -- the sampler's outputs
    def masks(self, raw: dict) -> dict | None:
        """Masks of the feature axes (:meth:`safe_jax.rollouts.features.FeatureSpec.apply`), or None."""
        return None

    def token_outputs(self, raw: dict, take) -> dict | None:
        """Per-token outputs a reply carries (``take`` picks the call's row of a raw array), or None."""
        return None

    # -- sample_kwargs
    def check_sample_kwargs(self, sample_kwargs: dict[str, Any], what: str = "feature sampler") -> None:
        unknown = set(sample_kwargs) - set(self.sample_kwargs)
        if unknown:
            raise ValueError(f"sample_kwargs {sorted(unknown)} are not understood by the {self.name} {what}")

    def sampling_kwargs(self, model, sample_kwargs: dict) -> dict:
        """``sample_kwargs`` with the static size filled from the model's own ``sample_actions`` default, so the
        feature sampler runs exactly what ``Policy.infer`` would (a subclass may change it)."""
        if self.size_kwarg not in sample_kwargs:
            default = inspect.signature(type(model).sample_actions).parameters[self.size_kwarg].default
            if not isinstance(default, int):
                raise guards.OpenpiVersionError(f"{type(model).__name__}.sample_actions has no int default for "
                                                f"{self.size_kwarg}")
            sample_kwargs[self.size_kwarg] = default
        for k in ("num_steps", "max_decoding_steps"):
            if k in sample_kwargs and not isinstance(sample_kwargs[k], int):
                sample_kwargs[k] = int(sample_kwargs[k])
        return sample_kwargs


def _without_noise(sample_kwargs: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in sample_kwargs.items() if k != "noise"}


@dataclasses.dataclass(frozen=True, eq=False)
class FlowKind(ModelKind):
    """A kind sampled by openpi's π0 flow-matching loop (:mod:`openpi_hooks.models.pi0_features`): π0, and
    π0.5, whose ``embed_suffix`` returns the adaRMS condition the loop already passes to the expert, so its
    actions stay bit-identical to openpi's. ``pi05``: which of the two ``Pi0`` builds it matches."""

    pi05: bool = False
    takes_noise: bool = True

    @staticmethod
    def _sampler():
        from openpi_hooks.models import pi0_features

        return pi0_features

    def base_class(self) -> type:
        from openpi.models import pi0 as _pi0

        return _pi0.Pi0

    def matches(self, model) -> bool:
        return isinstance(model, self.base_class()) and bool(getattr(model, "pi05", False)) == self.pi05

    def feature_width(self, model) -> int:
        return self._sampler().feature_width(model)

    def sample(self, model, rng, observation, sample_kwargs, **options):
        return self._sampler().sample_actions_with_features(model, rng, observation, **sample_kwargs)

    def sample_k(self, model, keys, observation, sample_kwargs, temperature):
        """vmapped over the keys: the prefix does not depend on the key, so vmap leaves it unbatched (computed
        once), and the flow loop's trip count is static, so only the expert runs K-wide."""
        import jax

        sampler = self._sampler()
        return jax.vmap(lambda r: sampler.sample_actions_with_features(model, r, observation, **sample_kwargs)[0])(keys)

    def candidates(self, model, keys, observation, sample_kwargs, *, noise=None, **options):
        import jax
        import jax.numpy as jnp

        sampler = self._sampler()
        batch = observation.state.shape[0]
        shape = (batch, model.action_horizon, model.action_dim)
        # the draw pi0_features makes from a key, made here so candidate 0 can take the caller's noise
        noises = jax.vmap(lambda key: jax.random.normal(key, shape))(keys)
        if noise is not None:
            noises = noises.at[0].set(jnp.asarray(noise, noises.dtype))
        return jax.vmap(
            lambda n: sampler.sample_actions_with_features(model, None, observation, noise=n, **sample_kwargs)
        )(noises)


@dataclasses.dataclass(frozen=True, eq=False)
class FastKind(ModelKind):
    """A kind decoded by openpi's π0-FAST loop (:mod:`openpi_hooks.models.pi0_fast_features`)."""

    fresh_compile_on_cpu: bool = True
    tokenizes_actions: bool = True

    @staticmethod
    def _sampler():
        from openpi_hooks.models import pi0_fast_features

        return pi0_fast_features

    def base_class(self) -> type:
        from openpi.models import pi0_fast as _pi0_fast

        return _pi0_fast.Pi0FAST

    def matches(self, model) -> bool:
        return isinstance(model, self.base_class())

    def feature_width(self, model) -> int:
        return self._sampler().feature_width(model)

    def sample(self, model, rng, observation, sample_kwargs, **options):
        return self._sampler().sample_actions_with_features(model, rng, observation, **sample_kwargs, **options)

    def sample_k(self, model, keys, observation, sample_kwargs, temperature):
        """All K in one batched loop (:func:`~openpi_hooks.models.pi0_fast_features.sample_tokens_k`): vmapping
        the early-stopping loop would select every sample's KV cache at every step."""
        kw = {**sample_kwargs, "temperature": temperature}
        return self._sampler().sample_tokens_k(model, keys, observation, **kw)

    def candidates(self, model, keys, observation, sample_kwargs, *, noise=None, **options):
        import jax

        if noise is not None:
            raise ValueError("noise= is only understood by π0 / π0.5 models")
        sampler = self._sampler()
        return jax.vmap(
            lambda key: sampler.sample_actions_with_features(model, key, observation, **sample_kwargs, **options)
        )(keys)

    @staticmethod
    def temperature(model, sample_kwargs: dict[str, Any]) -> float:
        """The temperature the policy decodes at: its ``sample_kwargs``' or ``sample_actions``' default."""
        if "temperature" in sample_kwargs:
            return float(sample_kwargs["temperature"])
        return float(inspect.signature(type(model).sample_actions).parameters["temperature"].default)

    def cannot_sample(self, model, sample_kwargs):
        if not self.temperature(model, sample_kwargs) > 0:
            return ("this π0-FAST policy decodes greedily (temperature 0): its K candidates would all be the same "
                    "chunk; serve a policy whose sample_kwargs set a temperature > 0")
        return ""

    def sampler_options(self, model, output_transform, entropy_vocab):
        """The token statistics' options: the entropy's vocabulary range and the action-id range of the softmax
        statistics of ``--baselines-as official`` (None: no FAST tokenizer found in the output transforms)."""
        from openpi_hooks.models import fast_token_stats

        vocab_size = fast_token_stats.vocab_size(model)
        if entropy_vocab == "full":
            entropy_range = None
        elif entropy_vocab == "action":
            entropy_range = fast_token_stats.fast_action_vocab(vocab_size)
        else:
            lo, hi = entropy_vocab
            entropy_range = int(lo), int(hi)
        return {"entropy_vocab": entropy_range,
                "action_vocab": fast_token_stats.action_vocab_of(output_transform, vocab_size)}

    def masks(self, raw):
        return {"token": raw["mask"]}  # token aggregations use valid tokens only (up to and including EOS)

    def token_outputs(self, raw, take):
        return {k: take(raw[k]) for k in (*TOKEN_STATS, *self._sampler().ACTION_STATS) if k in raw}


_FLOW_KWARGS = ("num_steps", "noise")
_FLOW_AXES = ("diff", "hori")  # pi0_features' pre_velocity [B, steps, H, width]
_FAST_AXES = ("token",)  # pi0_fast_features' per-token hidden states [B, n, width]

PI0 = FlowKind(name="pi0", model_type="pi0", sample_kwargs=_FLOW_KWARGS, size_kwarg="num_steps",
               default_features=("pi0/pre_velocity:hori=mean,diff=last",),
               sources={"pi0/pre_velocity": ("pre_velocity", _FLOW_AXES)})
# the same tensor of a π0.5 (the expert output after its adaRMS final norm), its own source so a π0 detector
# is refused on a π0.5 policy: same shapes, different network
PI05 = FlowKind(name="pi05", model_type="pi05", sample_kwargs=_FLOW_KWARGS, size_kwarg="num_steps",
                default_features=("pi05/pre_velocity:hori=mean,diff=last",),
                sources={"pi05/pre_velocity": ("pre_velocity", _FLOW_AXES)}, pi05=True)
PI0_FAST = FastKind(name="pi0_fast", model_type="pi0_fast", sample_kwargs=("max_decoding_steps", "temperature"),
                    size_kwarg="max_decoding_steps",
                    default_features=("pi0fast/pre_logits:token=mean", "pi0fast/encoded:token=last"),
                    sources={"pi0fast/encoded": ("encoded", _FAST_AXES),  # last layer before final_norm
                             "pi0fast/pre_logits": ("pre_logits", _FAST_AXES)})  # ... and after it

_REGISTRY: dict[str, ModelKind] = {k.name: k for k in (PI0, PI05, PI0_FAST)}
assert tuple(_REGISTRY) == STOCK_NAMES


def register(kind: ModelKind) -> ModelKind:
    """Add a kind (a new name); models it :meth:`~ModelKind.matches` are then its, before the kinds before it."""
    if kind.name in _REGISTRY:
        raise ValueError(f"a model kind {kind.name!r} is registered already")
    _REGISTRY[kind.name] = kind
    return kind


def unregister(name: str) -> None:
    if name in STOCK_NAMES:
        raise ValueError(f"{name!r} is a stock kind")
    _REGISTRY.pop(name, None)


@contextlib.contextmanager
def registered(kind: ModelKind) -> Iterator[ModelKind]:
    """``kind`` registered for the block (tests)."""
    register(kind)
    try:
        yield kind
    finally:
        unregister(kind.name)


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def get(kind: str | ModelKind) -> ModelKind:
    """The adapter of a kind name (or of openpi's ``ModelType``: its value), or ``kind`` itself."""
    if isinstance(kind, ModelKind):
        return kind
    name = getattr(kind, "value", kind)
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model kind {name!r}; expected one of {sorted(_REGISTRY)}") from None


def for_model(model) -> ModelKind:
    """The adapter of ``model``'s kind: the most recently registered kind that matches it."""
    for kind in reversed(_REGISTRY.values()):
        if kind.matches(model):
            return kind
    raise TypeError(f"openpi_hooks supports openpi Pi0 and Pi0FAST models, got {type(model).__name__}")
