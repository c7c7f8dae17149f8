"""The one jitted call behind each monitored inference: sampling with features, on-device aggregation
and, with a detector, its streaming step and the comparison with the CP band.

Fail-safe: a non-finite feature at a call does not advance the detector's carry; its score is NaN and
its flag is the ``--on-monitor-error`` choice.

With ``candidates`` K (``--on-flag resample``) the same call draws K candidate chunks with their features
(:mod:`openpi_hooks.models.candidates`), scores each from the current detector state
(:mod:`safe_jax.method.acting`), and returns the chosen one's actions, features and detector step, and
the new state from the chosen candidate only; ``out["acting"]`` holds the chosen index and every
candidate's score. Without candidates the step is the plain one, op for op.
"""

from __future__ import annotations

from typing import Any

import flax.nnx as nnx
import jax
import jax.numpy as jnp

from openpi_hooks.models import candidates as candidate_lib
from openpi_hooks.models import features as hook_features
from openpi_hooks.models import jax_cache, kinds
from safe_jax.method import acting
from safe_jax.shared.acting_options import DEFAULT_RULE, ResampleRule

EntropyVocab = kinds.EntropyVocab


def detector_fit(monitor, feature_set: hook_features.FeatureSet) -> tuple[hook_features.FeatureSet, str]:
    """The feature set extended by the detector's feature, and a static reason the detector cannot run
    on this model ('' when it can)."""
    try:
        feature_set = feature_set.with_name(monitor.feature_name)
    except ValueError as e:
        return feature_set, (f"detector reads {monitor.feature_name!r}, which this {feature_set.kind} model cannot "
                             f"produce: {e}")
    dim = feature_set.dims()[hook_features.FeatureSpec.parse(monitor.feature_name).name]
    if dim != monitor.feature_dim:
        return feature_set, (f"detector expects {monitor.feature_name!r} of dim {monitor.feature_dim}, "
                             f"this model's is {dim}")
    try:
        feature = jax.ShapeDtypeStruct((dim,), jnp.float32)
        jax.eval_shape(monitor.step, monitor.params, monitor.init_state(), feature)
    except Exception as e:
        return feature_set, f"detector step fails on a [{dim}] feature: {type(e).__name__}: {e}"
    return feature_set, ""


class FusedStep:
    """``kind``: the model's kind (its name or adapter, :mod:`openpi_hooks.models.kinds`); ``sample_kwargs`` and
    ``sampler_options``: its sampler's (the adapter's ``sampling_kwargs`` and ``sampler_options``); ``monitor``:
    the detector to run in the step (None: features only); ``flag_on_error``: the flag of
    a call whose feature is not finite or whose score is invalid; ``candidates``: K chunks to choose from
    by ``resample_rule`` (0: the plain step; K >= 2 needs a monitor)."""

    def __init__(self, model, *, kind: str | kinds.ModelKind, sample_kwargs: dict, sampler_options: dict,
                 feature_set: hook_features.FeatureSet, num_samples: int, temperature: float, monitor,
                 flag_on_error: bool, candidates: int = 0,
                 resample_rule: ResampleRule = DEFAULT_RULE):
        if candidates and (monitor is None or candidates < 2):
            raise ValueError(f"candidates needs a monitor and K >= 2, got K={candidates}, monitor={monitor}")
        self.candidates = candidates
        self.resample_rule = resample_rule
        self.kind = kinds.get(kind)
        self.sample_kwargs = sample_kwargs
        self.sampler_options = sampler_options
        self.feature_set = feature_set
        self.num_samples = num_samples
        self.temperature = temperature
        self.monitor = monitor
        self.flag_on_error = flag_on_error
        self.graphdef, self.model_state = nnx.split(model)
        self.jitted = jax.jit(self._traced)
        self._compiled: set[bool] = set()

    def __call__(self, rng, observation, monitor_params, monitor_state, noise=None) -> tuple[dict, Any]:
        """The jitted step on the model's state; the first compile of a kind that declares the quirk (π0-FAST)
        bypasses the persistent cache on CPU (see :mod:`openpi_hooks.models.jax_cache`)."""
        compile_key = noise is None
        if compile_key not in self._compiled and jax_cache.needs_fresh_compile(self.kind):
            with jax_cache.persistent_cache_disabled():
                result = self.jitted(self.model_state, rng, observation, monitor_params, monitor_state, noise)
        else:
            result = self.jitted(self.model_state, rng, observation, monitor_params, monitor_state, noise)
        self._compiled.add(compile_key)
        return result

    def _traced(self, model_state, rng, observation, monitor_params, monitor_state, noise=None):
        model = nnx.merge(self.graphdef, model_state)
        if self.candidates:
            return self._traced_resample(model, rng, observation, monitor_params, monitor_state, noise)
        sample_kwargs = self.sample_kwargs if noise is None else {**self.sample_kwargs, "noise": noise}
        actions, raw = hook_features.sample_with_features(
            self.kind, model, rng, observation, sample_kwargs, **self.sampler_options
        )
        aggregated = hook_features.aggregate(self.feature_set, raw)
        out = {"actions": actions, "features": {k: v[0] for k, v in aggregated.items()}}
        token = self.kind.token_outputs(raw, lambda x: x[0])
        if token is not None:
            out["token"] = token
        if self.num_samples:
            sample_rng = jax.random.fold_in(rng, 1)
            out["samples"] = hook_features.sample_k(
                self.kind, model, sample_rng, observation, self.num_samples, self.sample_kwargs, self.temperature
            )[:, 0]
        if self.monitor is None:
            return out, monitor_state
        x = out["features"][self.monitor.feature_name]
        finite = jnp.all(jnp.isfinite(x))
        new_state, metrics = self.monitor.step(monitor_params, monitor_state, jnp.where(finite, x, 0.0))
        new_state = jax.tree.map(lambda n, o: jnp.where(finite, n, o), new_state, monitor_state)
        metrics = dict(metrics)
        metrics["score"] = jnp.where(finite, metrics["score"], jnp.nan)
        metrics["flag"] = jnp.where(finite & metrics["valid"], metrics["flag"], self.flag_on_error)
        metrics["finite"] = finite
        out["monitor"] = metrics
        return out, new_state

    def _traced_resample(self, model, rng, observation, monitor_params, monitor_state, noise):
        """The resample step: K candidates scored from ``monitor_state``, the chosen one's outputs."""
        actions_k, raw_k = candidate_lib.sample_candidates(
            self.kind, model, rng, observation, self.candidates, self.sample_kwargs, noise=noise, **self.sampler_options
        )
        aggregated_k = jax.vmap(lambda raw: hook_features.aggregate(self.feature_set, raw))(raw_k)
        features_k = aggregated_k[self.monitor.feature_name][:, 0]
        scored = acting.score_candidates(self.monitor, monitor_params, monitor_state, features_k,
                                         flag_on_error=self.flag_on_error)
        chosen = acting.select_candidate(self.resample_rule, scored)
        out = {"actions": actions_k[chosen], "features": {k: v[chosen, 0] for k, v in aggregated_k.items()}}
        token = self.kind.token_outputs(raw_k, lambda x: x[chosen, 0])
        if token is not None:
            out["token"] = token
        if self.num_samples:
            sample_rng = jax.random.fold_in(rng, 1)
            out["samples"] = hook_features.sample_k(
                self.kind, model, sample_rng, observation, self.num_samples, self.sample_kwargs, self.temperature
            )[:, 0]
        out["monitor"] = acting.take(scored.metrics, chosen)
        out["acting"] = {"chosen": chosen, "scores": scored.metrics["score"]}
        return out, acting.take(scored.states, chosen)
