"""The guard of openpi's private ``Policy`` attributes: the hooks read the model, the transforms, the
``sample_kwargs`` and the sampling key that openpi's ``Policy`` keeps private, and seed new policies through that
key, all in :mod:`openpi_hooks.models.openpi_policy`. Checked against rlinf-openpi 0.1.1: another release fails
the first test, so the attributes are looked at again before the version is moved on."""

from __future__ import annotations

import ast
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("openpi")
pytestmark = pytest.mark.openpi

import jax  # noqa: E402

from openpi_hooks.models import openpi_policy  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def test_the_installed_openpi_is_the_one_the_private_attributes_were_checked_against():
    assert openpi_policy.CHECKED_AGAINST == "rlinf-openpi 0.1.1"
    name, version = openpi_policy.CHECKED_AGAINST.split()
    assert metadata.version(name) == version, (
        f"openpi is {metadata.version(name)}: check openpi.policies.policy.Policy still keeps "
        f"{openpi_policy.PRIVATE_ATTRS} as openpi_hooks.models.openpi_policy reads them, then update CHECKED_AGAINST")
    import inspect

    from openpi.policies import policy as _policy

    source = inspect.getsource(_policy.Policy)
    for attr in openpi_policy.PRIVATE_ATTRS:
        assert f"self.{attr} = " in source, attr  # set by openpi's constructor
    assert "rng or jax.random.key(0)" in source  # why a typed key is set afterwards (openpi_policy.make)


def test_parts_and_the_key_reach_what_infer_uses(base_policy):
    from openpi_hooks.small_models import tiny

    parts = openpi_policy.parts(base_policy)
    assert parts.model is base_policy._model and parts.sample_kwargs == {}
    example = tiny.libero_example()
    saved = openpi_policy.rng(base_policy)
    try:
        openpi_policy.set_rng(base_policy, jax.random.key(5))
        a = base_policy.infer(dict(example))["actions"]
        openpi_policy.set_rng(base_policy, jax.random.key(5))
        b = base_policy.infer(dict(example))["actions"]
        openpi_policy.set_rng(base_policy, jax.random.key(6))
        c = base_policy.infer(dict(example))["actions"]
    finally:
        openpi_policy.set_rng(base_policy, saved)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    seeded = openpi_policy.make(parts.model, seed=3)
    assert jax.random.key_data(openpi_policy.rng(seeded)).tolist() == jax.random.key_data(jax.random.key(3)).tolist()


def test_no_other_module_touches_openpis_private_policy_attributes():
    """``x._rng`` / ``x._model`` / ... on anything but ``self`` (the collector's stand-ins keep their own ``_rng``)."""
    found = []
    files = [*ROOT.glob("openpi_hooks/**/*.py"), *ROOT.glob("libero_runner/**/*.py"), *ROOT.glob("benchmarks/*.py")]
    for path in files:
        if path == ROOT / "openpi_hooks/models/openpi_policy.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Attribute) and node.attr in openpi_policy.PRIVATE_ATTRS
                    and not (isinstance(node.value, ast.Name) and node.value.id == "self")):
                found.append(f"{path.relative_to(ROOT)}:{node.lineno} .{node.attr}")
    assert found == []
