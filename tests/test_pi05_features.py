"""π0.5 (openpi ``Pi0`` with ``pi05=True``) through the hooks: actions bit-identical to openpi's own
``Policy.infer`` (to its ``sample_actions``: the flow models' test in test_openpi_features.py), and the
``pi05/pre_velocity`` features bit-identical to what openpi's loop feeds ``action_out_proj`` (the
adaRMS-conditioned expert output)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("openpi")

import flax.nnx as nnx  # noqa: E402
import jax  # noqa: E402
from openpi.shared import nnx_utils  # noqa: E402

from openpi_hooks.models import features as hook_features  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

monitor_lib = pytest.importorskip("safe_jax.method.monitor")

pytestmark = pytest.mark.openpi

FEATURE = "pi05/pre_velocity:hori=mean,diff=last"


_RECORDED: list[np.ndarray] = []  # module level: nnx copies a module's attributes when module_jit splits it


class _RecordingProj(nnx.Module):
    """``action_out_proj`` that hands every input it sees to the host (in call order): what openpi's own
    loop feeds the projection, the reference for the features."""

    def __init__(self, proj):
        self.proj = proj

    def __call__(self, h):
        jax.debug.callback(lambda x: _RECORDED.append(np.asarray(x)), h, ordered=True)
        return self.proj(h)


def test_pi05_is_its_own_kind_with_the_expert_width(pi05):
    model, cfg, _, _ = pi05
    assert cfg.pi05 and hook_features.model_kind(model) == "pi05"
    assert hook_features.feature_width(model) == 64
    fs = hook_features.FeatureSet.create("pi05", None, 64)
    assert fs.names == (FEATURE,)
    # a π0 feature name on a π0.5 model is refused (same shapes, a different network)
    with pytest.raises(ValueError, match="pi05/pre_velocity"):
        hook_features.FeatureSet.create("pi05", ("pi0/pre_velocity:hori=mean,diff=last",), 64)


def test_pi05_features_bit_identical_to_action_out_proj_input(pi05):
    """openpi's own loop, with ``action_out_proj`` recording its inputs: row i of our buffer is exactly
    the tensor flow step i projected (so also the adaRMS time conditioning is the one openpi applied)."""
    model, cfg, state, hook = pi05
    obs = tiny.fake_observation(cfg, seed=4)
    rng = jax.random.key(11)
    _, feats = hook(state, rng, obs)
    feats = np.asarray(feats["pre_velocity"])

    _RECORDED.clear()
    recorded = _RECORDED
    graphdef, st = nnx.split(model)
    spy = nnx.merge(graphdef, st)  # a copy: the fixture's model stays untouched
    spy.action_out_proj = _RecordingProj(spy.action_out_proj)
    actions = nnx_utils.module_jit(spy.sample_actions)(rng, obs)
    jax.effects_barrier()
    assert len(recorded) == feats.shape[1] == 10
    for i, h in enumerate(recorded):
        np.testing.assert_array_equal(feats[:, i], h, err_msg=f"flow step {i}")
    np.testing.assert_array_equal(np.asarray(actions), np.asarray(hook(state, rng, obs)[0]))
    # the time conditioning is in the features: every flow step's row differs from the next
    assert all(not np.array_equal(recorded[i], recorded[i + 1]) for i in range(9))


def test_pi05_policy_actions_identical_through_transforms_with_monitor_and_samples(pi05_base_policy):
    mon = monitor_lib.Monitor.random(FEATURE, 64, kind="mlp", seed=1, band_len=4, hidden=8)
    mp = MonitoredPolicy(pi05_base_policy, monitor=mon, num_samples=2)
    assert mp.kind == "pi05" and mp.metadata["safe/model"] == "pi05" and mp.monitor_error == ""
    obs = {**tiny.libero_example(5), "safe/return_features": True, "safe/episode_id": "a"}
    want = pi05_base_policy.infer(tiny.libero_example(5))["actions"]
    out = mp.infer(obs)
    np.testing.assert_array_equal(out["actions"], want)
    assert out["actions"].shape == (10, 7)
    assert out[f"safe/feature/{FEATURE}"].shape == (64,) and np.isfinite(out["safe/score"])
    assert out["safe/error"] == "" and int(out["safe/step"]) == 0
    assert out["safe/samples/actions"].shape == (2, 10, 7)
    assert not np.allclose(out["safe/samples/actions"][0], out["safe/samples/actions"][1])
    assert int(mp.infer(obs)["safe/step"]) == 1
    # the fused score equals the offline detector on the returned feature
    offline = jax.device_get(monitor_lib.run_stream(mon, out[f"safe/feature/{FEATURE}"][None]))
    np.testing.assert_allclose(out["safe/score"], offline["score"][0], rtol=1e-5, atol=1e-6)


def test_pi0_detector_on_a_pi05_policy_is_named(pi05_base_policy):
    wrong = monitor_lib.Monitor.random("pi0/pre_velocity:hori=mean,diff=last", 64, kind="mlp", band_len=4, hidden=8)
    mp = MonitoredPolicy(pi05_base_policy, monitor=wrong)
    assert "pi05" in mp.monitor_error and "pi0/pre_velocity" in mp.monitor_error
