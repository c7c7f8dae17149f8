"""Work around a wrong-result bug of JAX's persistent compilation cache on XLA:CPU.

With jax/jaxlib 0.5.3 on CPU, an executable of π0-FAST's decoding loop *loaded from* the
persistent cache (``JAX_COMPILATION_CACHE_DIR``) runs its ``lax.while_loop`` zero times — the
tokens come back all zero — while a fresh compile of the same program is correct. π0's loop is
unaffected. The trigger is a loop condition reading a value computed from the decoded tokens
(openpi's ``all_eos`` early stop); a condition on the step counter alone is unaffected. Programs
that contain that loop are therefore compiled with the cache bypassed on CPU: a kind declares it
(``fresh_compile_on_cpu`` of its adapter, :mod:`openpi_hooks.models.kinds`).
"""

from __future__ import annotations

import contextlib

import jax
from jax._src import compilation_cache as _cc  # reset_cache: no public equivalent

from openpi_hooks.models import kinds


@contextlib.contextmanager
def persistent_cache_disabled():
    """Compile inside this block without the persistent cache (uses jax's private ``reset_cache``)."""
    old = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    _cc.reset_cache()
    try:
        yield
    finally:
        jax.config.update("jax_enable_compilation_cache", old)
        _cc.reset_cache()


def needs_fresh_compile(kind: str | kinds.ModelKind) -> bool:
    """Whether a program of this model kind must bypass the persistent cache on this backend."""
    return kinds.get(kind).fresh_compile_on_cpu and jax.default_backend() == "cpu"
