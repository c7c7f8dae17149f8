"""Where the search's units train: in this process (``local``) or as Ray tasks (``ray``), one task per unit.

    with search_backend.runner("ray", address="auto") as run:
        results = run.map(fn, [(arg, ...), ...], done=save)   # fn(*args) each, wherever it ran; done(i, result)
                                                              # as each finishes; the results in order

A unit is what :mod:`safe_jax.evaluation.search_units` keeps on disk: a (split, feature) grid of the exhaustive
search, or a (split, feature) of one rung of :mod:`safe_jax.evaluation.halving`. The driver loads finished units
and saves new ones, so the search directory stays on its disk and a worker needs no shared file system; a
worker gets the unit's rows and returns its numbers. The same compiled programs run in a worker as here, with
the driver's JAX and XLA settings copied into its runtime env, so a search gives the same result on either
backend. Ray is an optional dependency (``pip install 'safe-jax[ray]'``), imported only for ``ray``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
import logging
import os
from typing import Any, Literal

from tqdm.auto import tqdm

from safe_jax.shared.errors import ConfigError, SafeJaxError

SearchBackend = Literal["local", "ray"]
Done = Callable[[int, Any], None]
"""``done(i, result)``: called as unit ``i`` finishes (the driver saves it), before the next result is awaited"""
SEARCH_BACKENDS: tuple[SearchBackend, ...] = ("local", "ray")
# Copied from the driver into every Ray worker: the worker must compile and run the way the driver does.
JAX_ENV_VARS = (
    "JAX_PLATFORMS",
    "JAX_COMPILATION_CACHE_DIR",
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES",
    "XLA_FLAGS",
    "XLA_PYTHON_CLIENT_PREALLOCATE",
)


class SearchBackendError(SafeJaxError, RuntimeError):
    """The search cannot reach or use its backend (Ray missing, the cluster unreachable, a task lost)."""


class Local:
    """Every unit in this process, in order."""

    name = "local"

    def map(self, fn: Callable, calls: Sequence[tuple], *, done: Done | None = None, desc: str = "") -> list:
        del desc  # each unit shows its own progress bar here
        out = []
        for i, c in enumerate(calls):
            out.append(fn(*c))
            if done is not None:
                done(i, out[-1])
        return out


class RayTasks:
    """Each unit a Ray task of ``cpus`` CPUs; results in the order of ``calls``."""

    name = "ray"

    def __init__(self, ray, cpus: float):
        self._ray = ray
        self._cpus = cpus

    def map(self, fn: Callable, calls: Sequence[tuple], *, done: Done | None = None, desc: str = "") -> list:
        if not calls:
            return []
        ray = self._ray
        remote = ray.remote(fn).options(num_cpus=self._cpus, max_retries=1,
                                        runtime_env={"env_vars": jax_env_vars()})
        refs = [remote.remote(*c) for c in calls]
        index = {r: i for i, r in enumerate(refs)}
        results: dict[int, Any] = {}
        pending = list(refs)
        with tqdm(total=len(refs), desc=desc or "search units on Ray", leave=False) as bar:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                try:
                    result = ray.get(ready[0])
                except ray.exceptions.RayError as e:
                    first = str(e).splitlines()[0] if str(e) else ""
                    raise SearchBackendError(f"a search unit failed on Ray: {type(e).__name__}: {first}") from e
                results[index[ready[0]]] = result
                if done is not None:
                    done(index[ready[0]], result)
                bar.update(1)
        return [results[i] for i in range(len(refs))]


def jax_env_vars(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The driver's JAX / XLA settings, for a worker's runtime env."""
    environ = os.environ if environ is None else environ
    return {k: environ[k] for k in JAX_ENV_VARS if k in environ}


@contextlib.contextmanager
def runner(backend: SearchBackend = "local", *, address: str | None = None, cpus_per_task: float = 1.0
           ) -> Iterator[Local | RayTasks]:
    """The backend's runner; for ``ray``, Ray is started here (``address``: a running cluster, else this
    machine) unless it already runs, and stopped on exit if it was started here."""
    if backend not in SEARCH_BACKENDS:
        raise ConfigError(f"--backend must be one of {', '.join(SEARCH_BACKENDS)}, got {backend!r}")
    if backend == "local":
        yield Local()
        return
    try:
        import ray
    except ImportError:
        raise SearchBackendError("--backend ray needs Ray: pip install 'safe-jax[ray]' (driver and nodes)") from None
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise SearchBackendError(f"cannot reach the Ray cluster at {address}: {e}") from e
    try:
        yield RayTasks(ray, cpus_per_task)
    finally:
        if started_here:
            ray.shutdown()
