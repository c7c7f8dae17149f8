"""Refuse a model class whose ``sample_actions`` the hooks would bypass: the hooked sampler re-implements
openpi's ``Pi0`` / ``Pi0FAST`` loop (the class its kind names: :meth:`~openpi_hooks.models.kinds.ModelKind.base_class`),
so an override in a subclass would silently not run, unless the class declares it hook-compatible
(:data:`HOOK_COMPATIBLE`, e.g. an override that only changes a default)."""

from __future__ import annotations

from openpi_hooks.models import kinds
from safe_jax.shared.errors import SafeJaxError

HOOK_COMPATIBLE = "safe_jax_hook_compatible"
"""Class attribute: True on a Pi0/Pi0FAST subclass whose ``sample_actions`` override only forwards to
openpi's (with other defaults), so the hooked sampler computes the same thing."""


class SelfCheckError(SafeJaxError, RuntimeError):
    """The monitored policy failed the start-up self-check; the message says which part."""


def check_sampler(model) -> None:
    base = kinds.for_model(model).base_class()
    for cls in type(model).__mro__:
        if cls is base:
            return
        if "sample_actions" in vars(cls) and not vars(cls).get(HOOK_COMPATIBLE, False):
            raise SelfCheckError(
                f"{cls.__module__}.{cls.__qualname__} overrides sample_actions; the monitor's sampler re-implements "
                f"openpi's {base.__name__}.sample_actions and would bypass it. Serve the plain openpi model, or set "
                f"{HOOK_COMPATIBLE} = True on the class if the override computes the same actions"
            )
