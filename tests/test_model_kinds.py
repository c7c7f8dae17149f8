"""openpi's model kinds, one adapter each (:mod:`openpi_hooks.models.kinds`): the stock kinds are openpi's
``ModelType``, every kind-specific choice of the hooks goes through an adapter, and a new kind is one adapter
registered there: a fake kind (a subclass of openpi's ``Pi0`` with a feature source of its own) registered
from this file alone is served, self-check included, to openpi's stock client."""

from __future__ import annotations

import ast
import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from openpi_hooks.models import kinds

ROOT = Path(__file__).resolve().parents[1]


def test_the_kinds_module_is_light_and_spells_the_stock_kinds_once():
    import subprocess
    import sys

    code = ("import sys; from openpi_hooks.models import kinds; "
            "print(kinds.STOCK_NAMES, sorted(m for m in ('jax', 'openpi', 'numpy') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "('pi0', 'pi05', 'pi0_fast') []"  # the options of serve and collect need no JAX
    assert kinds.names()[:3] == kinds.STOCK_NAMES
    with pytest.raises(ValueError, match="unknown model kind 'pi1'"):
        kinds.get("pi1")
    with pytest.raises(ValueError, match="registered already"):
        kinds.register(dataclasses.replace(kinds.PI0))
    with pytest.raises(ValueError, match="stock kind"):
        kinds.unregister("pi0")


def _kind_literals(node) -> bool:
    values = node.elts if isinstance(node, ast.Tuple | ast.List | ast.Set) else [node]
    return any(isinstance(v, ast.Constant) and v.value in kinds.STOCK_NAMES for v in values)


def test_no_module_branches_on_a_kind_name():
    """A comparison with a kind's name (``kind == "pi0_fast"``, ``kind in ("pi0", "pi05")``) is a kind-specific
    choice an adapter should hold (the adapters themselves compare none: each is its kind's)."""
    found = []
    files = [*ROOT.glob("openpi_hooks/**/*.py"), *ROOT.glob("libero_runner/**/*.py"), *ROOT.glob("benchmarks/*.py")]
    for path in files:
        rel = str(path.relative_to(ROOT))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Compare) and any(_kind_literals(c) for c in (node.left, *node.comparators)):
                found.append(f"{rel}:{node.lineno}")
    assert found == []


needs_openpi = pytest.mark.skipif(not all(importlib.util.find_spec(m) for m in ("openpi", "openpi_client")),
                                  reason="needs openpi and openpi_client")


@pytest.mark.openpi
@needs_openpi
def test_the_stock_kinds_are_openpis_model_types(pi0, pi05):
    """Checked against rlinf-openpi 0.1.1's ``openpi.models.model.ModelType``."""
    from openpi.models import model as _model

    assert set(kinds.STOCK_NAMES) == {t.value for t in _model.ModelType}
    for t in _model.ModelType:
        assert kinds.get(t).name == t.value and kinds.get(t).openpi_model_type() is t
    # π0.5 is openpi's Pi0 built with Pi0Config(pi05=True), told apart by the model's pi05 attribute
    assert kinds.for_model(pi0[0]) is kinds.PI0 and kinds.for_model(pi05[0]) is kinds.PI05
    with pytest.raises(TypeError, match="supports openpi Pi0 and Pi0FAST"):
        kinds.for_model(object())


# ----------------------------------------------------------------------------- a fake kind, from this file alone

PROBE_SOURCE = "probe/chunk"
PROBE_FEATURE = f"{PROBE_SOURCE}:hori=mean"


def _probe_classes():
    from openpi_hooks.small_models.siglip_variant import SiglipVariantPi0

    class ProbePi0(SiglipVariantPi0):
        """A π0 whose kind emits the action chunk itself as a feature source."""

    @dataclasses.dataclass(frozen=True, eq=False)
    class ProbeKind(kinds.FlowKind):
        def matches(self, model) -> bool:
            return isinstance(model, ProbePi0)

        def feature_width(self, model) -> int:
            return int(model.action_dim)

        def sample(self, model, rng, observation, sample_kwargs, **options):
            actions, raw = super().sample(model, rng, observation, sample_kwargs, **options)
            return actions, {**raw, "chunk": actions}

    kind = ProbeKind(name="pi0_probe", model_type="pi0", sample_kwargs=("num_steps", "noise"),
                     size_kwarg="num_steps", default_features=(PROBE_FEATURE,),
                     sources={PROBE_SOURCE: ("chunk", ("hori",))})
    return ProbePi0, kind


def _probe_policy(ProbePi0):
    import flax.nnx as nnx
    import jax
    from openpi import transforms as _transforms
    from openpi.policies import libero_policy as _libero_policy

    from openpi_hooks.models import openpi_policy
    from openpi_hooks.small_models import tiny
    from openpi_hooks.small_models.local_tokenizer import LocalPaligemmaTokenizer

    cfg = tiny.tiny_pi0_config()
    model = ProbePi0(cfg, rngs=nnx.Rngs(jax.random.key(0)), variant=tiny.TINY_SIGLIP_VARIANT)
    return openpi_policy.make(
        model,
        transforms=[_libero_policy.LiberoInputs(model_type=cfg.model_type), _transforms.ResizeImages(224, 224),
                    _transforms.TokenizePrompt(LocalPaligemmaTokenizer(cfg.max_token_len)),
                    _transforms.PadStatesAndActions(cfg.action_dim)],
        output_transforms=[_libero_policy.LiberoOutputs()],
    )


@pytest.mark.openpi
@needs_openpi
def test_a_kind_registered_through_its_adapter_alone_is_served_to_the_stock_client():
    from openpi_client import websocket_client_policy

    from openpi_hooks.serving import serve as serve_cli
    from openpi_hooks.serving.policy import MonitoredPolicy
    from openpi_hooks.serving.server import serve_in_thread
    from openpi_hooks.small_models import tiny
    from safe_jax.shared import wire

    ProbePi0, probe = _probe_classes()
    with kinds.registered(probe):
        policy = MonitoredPolicy(_probe_policy(ProbePi0))
        assert policy.model_kind is probe and policy.feature_set.names == (PROBE_FEATURE,)
        # the start-up self-check runs: its actions equal openpi's Policy.infer for the same key
        args = serve_cli.Args(host="127.0.0.1", port=0, policy=serve_cli.Tiny())  # Tiny: a LIBERO example
        server = serve_cli.create_server(args, policy=policy)
        serve_in_thread(server)
        try:
            client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
            meta = client.get_server_metadata()
            assert meta[wire.META_MODEL] == "pi0_probe" and meta[wire.META_FEATURE_DIMS] == {PROBE_FEATURE: 8}
            reply = client.infer({**tiny.libero_example(), wire.RETURN_FEATURES: True})
        finally:
            server.shutdown()
    feature = reply[wire.feature_key(PROBE_FEATURE)]
    # LiberoOutputs keeps the first 7 of the model's 8 action dims; the feature is the chunk's mean over time
    np.testing.assert_allclose(feature[:7], reply["actions"].mean(axis=0), rtol=1e-5, atol=1e-6)
    assert "pi0_probe" not in kinds.names()
    assert kinds.for_model(policy.model) is kinds.PI0  # unregistered: a plain π0 again
