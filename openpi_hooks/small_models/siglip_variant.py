"""openpi's real ``Pi0`` class with a SigLIP encoder of a chosen size (no copy of openpi's model code).

``Pi0`` hard-codes ``variant="So400m/14"`` at its call site (seconds per call on a CPU), so a
``functools.partial`` of ``siglip.Module`` cannot override it. :func:`siglip_variant` swaps the
``siglip`` module that a model file sees for a shim that replaces the keyword, *only while* the
model constructs itself; the built linen module keeps the decoded fields of ``variant``.

Two users, which is why this lives here and not in either of them: :mod:`openpi_hooks.small_models.tiny`
(random-weight models for tests, benchmarks and ``policy:tiny``) and the model organism
(``openpi_hooks.small_models.organism_model``, which trains one).
"""

from __future__ import annotations

import contextlib
import threading
import types

import flax.nnx as nnx
from openpi.models import pi0 as _pi0
from openpi.models import pi0_config as _pi0_config
from openpi.models import siglip as _siglip

DEFAULT_VARIANT = "mu/32"  # a small SigLIP that keeps the real code path, so CPU tests stay fast
PATCH_LOCK = threading.Lock()  # the swaps below change module attributes: process-global


@contextlib.contextmanager
def swap_attr(obj, name: str, value):
    """Set ``obj.name = value`` inside the block, restoring the old value after it."""
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def siglip_variant(model_module: types.ModuleType, variant: str):
    """A context in which ``model_module`` (``openpi.models.pi0`` or ``pi0_fast``) builds SigLIP
    ``variant`` whatever its call site asks for. Hold :data:`PATCH_LOCK` around it."""

    def module(*args, **kwargs):
        kwargs["variant"] = variant
        return _siglip.Module(*args, **kwargs)

    return swap_attr(model_module, "_siglip", types.SimpleNamespace(Module=module))


class SiglipVariantPi0(_pi0.Pi0):
    """``openpi.models.pi0.Pi0`` whose SigLIP encoder is ``variant`` instead of the hard-coded So400m/14."""

    def __init__(self, config: _pi0_config.Pi0Config, rngs: nnx.Rngs, variant: str = DEFAULT_VARIANT):
        with PATCH_LOCK, siglip_variant(_pi0, variant):
            super().__init__(config, rngs)
