"""openpi's ``Policy`` through one door: the parts the hooks read and the sampling key they seed, which openpi
keeps in private attributes with no public accessor.

openpi's public surface is the constructor and ``infer`` / ``metadata``. The monitored policy also needs the
model, the composed input and output transforms and the ``sample_kwargs`` it was built with (:func:`parts`),
and the sampling key (:func:`rng`, :func:`set_rng`: the self-check compares both paths from one key; a new
policy is seeded with :func:`make`, since openpi's constructor evaluates ``rng or key(0)``, which a typed key
cannot answer). Every read or write of those private attributes in the three packages is in this module;
``tests/test_openpi_policy.py`` checks them against the openpi release named in :data:`CHECKED_AGAINST`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
from openpi.policies import policy as _policy

from openpi_hooks.models import guards

CHECKED_AGAINST = "rlinf-openpi 0.1.1"
"""the openpi release whose ``Policy`` the private attributes below were read from"""
PRIVATE_ATTRS = ("_model", "_input_transform", "_output_transform", "_sample_kwargs", "_rng")


@dataclasses.dataclass(frozen=True)
class Parts:
    """What a JAX openpi ``Policy`` was built from (its transforms composed)."""

    model: Any
    input_transform: Any
    output_transform: Any
    sample_kwargs: dict[str, Any]
    """a copy: changing it changes nothing in the policy"""


def parts(policy: _policy.Policy) -> Parts:
    """The parts of ``policy``; an error naming what is missing when openpi's layout changed, a TypeError for a
    PyTorch policy (the hooks sample openpi's JAX models)."""
    if getattr(policy, "_is_pytorch_model", False):
        raise TypeError("MonitoredPolicy needs an openpi JAX model; this Policy wraps a PyTorch model")
    guards.require_attrs(policy, [*PRIVATE_ATTRS, "metadata"], "openpi Policy")
    return Parts(model=policy._model, input_transform=policy._input_transform,
                 output_transform=policy._output_transform, sample_kwargs=dict(policy._sample_kwargs))


def rng(policy: _policy.Policy) -> jax.Array:
    """The key ``policy.infer`` splits its next sampling key from."""
    return policy._rng


def set_rng(policy: _policy.Policy, key: jax.Array) -> None:
    """Make ``policy.infer`` continue from ``key``."""
    policy._rng = key


def make(model, *, transforms=(), output_transforms=(), sample_kwargs: dict | None = None,
         metadata: dict | None = None, seed: int = 0) -> _policy.Policy:
    """openpi's ``Policy`` over ``model``, its sampling key ``key(seed)``."""
    policy = _policy.Policy(model, transforms=transforms, output_transforms=output_transforms,
                            sample_kwargs=sample_kwargs, metadata=metadata)
    set_rng(policy, jax.random.key(seed))
    return policy
