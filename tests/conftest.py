"""Fixtures shared by the openpi tests: tiny real openpi models and LIBERO policies (random weights) and
planted detectors on their π0 feature. Each is built once per test module (module scope)."""

from __future__ import annotations

import gc
import os
import sys

from jaxtyping import install_import_hook
import pytest

# Shapes are checked at run time in the test session: every annotated function of the numerical
# core (the method group and the metrics) is wrapped in jaxtyping's jaxtyped + beartype as it is
# imported, so an array whose shape or dtype contradicts its annotation (or whose named dimensions
# disagree across the arguments of one call) fails the test that passed it. Installed before the
# first import of the core; SAFE_JAX_TYPECHECK=0 turns it off (e.g. to time a test).
TYPECHECKED = ("safe_jax.method", "safe_jax.evaluation.metrics", "safe_jax.evaluation.early")
if os.environ.get("SAFE_JAX_TYPECHECK", "1") != "0":
    # PEP 484's numeric tower: an int is a float where a signature says float (beartype is strict otherwise)
    install_import_hook(TYPECHECKED, "beartype.beartype(conf=beartype.BeartypeConf(is_pep484_tower=True))")

from safe_jax.method import monitor as monitor_lib  # noqa: E402  (after the shape-check hook)

PI0_FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
BAND_LEN = 4  # short, so an episode runs past the band's end


def _tiny():
    # openpi is an optional extra: only the openpi tests (which skip without it) ask for these fixtures
    from openpi_hooks.small_models import tiny

    return tiny


def _flow_model(make):
    """A tiny flow model, its config and nnx state, and the jitted hooked sampler ``(state, rng, obs)``."""
    import flax.nnx as nnx
    import jax

    from openpi_hooks.models import pi0_features

    model, cfg = make(seed=0)
    graphdef, state = nnx.split(model)
    hook = jax.jit(lambda st, r, o: pi0_features.sample_actions_with_features(nnx.merge(graphdef, st), r, o))
    return model, cfg, state, hook


@pytest.fixture(scope="module")
def pi0():
    return _flow_model(_tiny().make_tiny_pi0)


@pytest.fixture(scope="module")
def pi05():
    return _flow_model(_tiny().make_tiny_pi05)


@pytest.fixture(scope="module")
def base_policy():
    """A tiny LIBERO π0 policy (openpi's ``Policy`` with LIBERO transforms)."""
    return _tiny().make_tiny_libero_policy("pi0", seed=0)


@pytest.fixture(scope="module")
def pi05_base_policy():
    """A tiny LIBERO π0.5 policy."""
    return _tiny().make_tiny_libero_policy("pi05", seed=0)


@pytest.fixture(scope="module")
def monitor():
    """A random MLP detector on the π0 feature whose threshold band sits at the score's scale on the tiny
    policy: some calls flag and some do not, and its scores sit just under the band for the first 4 calls
    (0.94–0.99 of it), so one clean success reported online makes the next episode flag."""
    return monitor_lib.Monitor.random(PI0_FEATURE, 64, kind="mlp", seed=3, band_len=BAND_LEN, hidden=16)


@pytest.fixture(scope="module")
def lstm_monitor():
    """A random LSTM detector on the π0 feature (a carry across calls)."""
    return monitor_lib.Monitor.random(PI0_FEATURE, 64, kind="lstm", seed=1, band_len=BAND_LEN, hidden=32)


@pytest.fixture(scope="module", autouse=True)
def _release_compiled_programs():
    """After each test module, drop every compiled XLA program the module left behind.

    On CPU each live executable holds about nine memory mappings of JIT code, and the whole suite
    compiles thousands in one process: past Linux's default ``vm.max_map_count`` (65530) the next
    mapping fails inside XLA's compiler and the process dies of a segfault late in the suite. A
    module's programs are not reused by the next module's tests (their fixtures are module-scoped),
    so clearing costs only the recompilation of shared helpers, mostly from the persistent cache."""
    yield
    if "jax" in sys.modules:
        sys.modules["jax"].clear_caches()
        gc.collect()


# ------------------------------------------------------------------------ two workers (pytest-xdist)
# `make test` runs the suite on two worker processes with ``--dist loadgroup``. Each test module is one
# group, so its module-scoped fixtures (tiny policies, trained detectors) are built once, in one worker.
# Modules that each start a local Ray instance share a group, so two Ray instances never run at once.
# The modules that take longest go first, so the two workers finish close together instead of one
# running the longest module alone at the end.
SHARED_GROUPS = {"test_libero_ray": "ray", "test_search_ray": "ray"}
LONGEST_FIRST = ("test_server_kill9", "test_libero_ray", "test_search_ray", "test_libero_e2e", "test_failure_modes",
                 "test_organism_train", "test_organism_kinds", "test_wire_fuzz", "test_libero_collect")


def pytest_collection_modifyitems(config, items):
    def module_of(item) -> str:
        return item.module.__name__.rsplit(".", 1)[-1] if getattr(item, "module", None) else item.nodeid

    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            name = module_of(item)
            item.add_marker(pytest.mark.xdist_group(SHARED_GROUPS.get(name, name)))
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(module_of(item), len(rank)))  # stable: file order otherwise
