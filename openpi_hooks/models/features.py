"""One entry point over both models: sample actions + raw last-layer features, optional K extra
samples, and on-device aggregation into named features — all traceable inside one ``jax.jit``.

Feature names follow :class:`safe_jax.rollouts.features.FeatureSpec`: ``<source>:<axis>=<op>,...`` with

=====================  =====================  ==============================================
source                 axes                   what
=====================  =====================  ==============================================
``pi0/pre_velocity``   ``diff``, ``hori``     π0 action-expert output, every flow step
``pi05/pre_velocity``  ``diff``, ``hori``     π0.5 action-expert output (adaRMS-conditioned on the flow
                                              time), every flow step
``pi0fast/encoded``    ``token``              π0-FAST last layer before ``final_norm``
``pi0fast/pre_logits`` ``token``              π0-FAST last layer after ``final_norm``
=====================  =====================  ==============================================

π0-FAST token aggregation only uses valid tokens (up to and including EOS).

Each kind's sources, defaults, sampler and masks are its adapter's (:mod:`openpi_hooks.models.kinds`); this
module is the same for every kind. π0.5 (``Pi0`` with ``pi05=True``) runs π0's sampler unchanged; it is
its own kind (source ``pi05/…``) so a π0 detector is refused on a π0.5 policy: same shapes, different network.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from openpi_hooks.models import kinds
from safe_jax.rollouts.features import FeatureSpec

Kind = str | kinds.ModelKind  # a kind's name or its adapter


def model_kind(model) -> str:
    """The name of ``model``'s kind (its adapter: :func:`openpi_hooks.models.kinds.for_model`)."""
    return kinds.for_model(model).name


def feature_width(model) -> int:
    return kinds.for_model(model).feature_width(model)


@dataclasses.dataclass(frozen=True)
class FeatureSet:
    """Validated feature specs for one model kind (``kind``: its name)."""

    kind: str
    specs: tuple[FeatureSpec, ...]
    width: int

    @classmethod
    def create(cls, kind: Kind, names: tuple[str, ...] | None, width: int) -> FeatureSet:
        adapter = kinds.get(kind)
        names = adapter.default_features if names is None else tuple(names)
        specs = []
        for name in names:
            spec = FeatureSpec.parse(name)
            check_spec(adapter, spec)
            specs.append(spec)
        if len({s.name for s in specs}) != len(specs):
            raise ValueError(f"duplicate feature names in {names}")
        return cls(kind=adapter.name, specs=tuple(specs), width=width)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def dims(self) -> dict[str, int]:
        return {s.name: s.dim(self.width) for s in self.specs}

    def with_name(self, name: str) -> FeatureSet:
        spec = FeatureSpec.parse(name)
        if spec.name in self.names:
            return self
        check_spec(self.kind, spec)
        return dataclasses.replace(self, specs=(*self.specs, spec))


def check_spec(kind: Kind, spec: FeatureSpec) -> None:
    """Raise a ValueError naming the problem if ``spec`` cannot be computed from a ``kind`` model."""
    adapter = kinds.get(kind)
    sources = adapter.sources
    if spec.source not in sources:
        raise ValueError(f"feature {spec.name!r}: a {adapter.name} model emits sources {sorted(sources)}, "
                         f"not {spec.source!r}")
    _, axes = sources[spec.source]
    got = [a for a, _ in spec.axes]
    if sorted(got) != sorted(axes):
        raise ValueError(
            f"feature {spec.name!r}: source {spec.source!r} has axes {axes}; name an op for each exactly once"
        )


def sample_with_features(kind: Kind, model, rng, observation, sample_kwargs: dict[str, Any], **options):
    """(model-space actions [B, ...], raw feature dict). Traceable."""
    adapter = kinds.get(kind)
    adapter.check_sample_kwargs(sample_kwargs)
    return adapter.sample(model, rng, observation, sample_kwargs, **options)


def aggregate(fs: FeatureSet, raw: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Aggregate raw features into ``{name: float32 [B, d]}`` (on device, inside the caller's jit)."""
    adapter = kinds.get(fs.kind)
    masks = adapter.masks(raw)
    out = {}
    for spec in fs.specs:
        key, axes = adapter.sources[spec.source]
        out[spec.name] = spec.apply(raw[key].astype(jnp.float32), axes, masks).astype(jnp.float32)
    return out


def sample_k(kind: Kind, model, rng, observation, k: int, sample_kwargs: dict[str, Any], temperature: float):
    """K extra action samples [K, B, ...]; sample ``j`` is the one a single call with ``split(rng, K)[j]``
    would draw (π0: its flow noise; π0-FAST: its token stream at ``temperature``), drawn by the kind's
    :meth:`~openpi_hooks.models.kinds.ModelKind.sample_k`. Traceable."""
    if not isinstance(k, int) or k < 1:
        raise ValueError(f"k must be a positive Python int (static), got {k!r}")
    adapter = kinds.get(kind)
    keys = jax.random.split(rng, k)
    kw = {key: v for key, v in sample_kwargs.items() if key != "noise"}
    adapter.check_sample_kwargs(kw, "sampler")
    return adapter.sample_k(model, keys, observation, kw, temperature)


def sample_k_vmapped(kind: Kind, model, rng, observation, k: int, sample_kwargs: dict[str, Any], temperature: float):
    """The single-call sampler vmapped over ``split(rng, K)``: the reference :func:`sample_k` must
    equal sample for sample, and the baseline the latency benchmark compares it with."""
    adapter = kinds.get(kind)
    keys = jax.random.split(rng, k)
    kw = {key: v for key, v in sample_kwargs.items() if key != "noise"}
    if "temperature" in adapter.sample_kwargs:
        kw["temperature"] = temperature
    return jax.vmap(lambda r: sample_with_features(adapter, model, r, observation, kw)[0])(keys)
