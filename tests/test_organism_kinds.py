"""The organism's three model kinds (π0, π0.5, π0-FAST) on a tiny synthetic demo store: each
builds openpi's transform list for its model type, trains two steps with openpi's own loss, and
loads back as an openpi policy that answers a LIBERO request with an action chunk."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("openpi")
pytestmark = pytest.mark.openpi

from openpi import transforms as _transforms  # noqa: E402
from openpi.models import pi0_fast as _pi0_fast  # noqa: E402

from libero_runner.organism import dataset as D  # noqa: E402
from libero_runner.organism import train as T  # noqa: E402
from openpi_hooks.small_models import organism_model as M  # noqa: E402
from safe_jax.rollouts.store import RolloutWriter  # noqa: E402
from tests.test_organism_train import (  # noqa: E402
    INSTRUCTIONS,
    _write_demo,
    assert_compact_answers_as_full,
    served_as_policy_organism,
)

SPECS = {
    "pi0": M.ModelSpec(action_horizon=4),
    "pi05": M.ModelSpec(kind="pi05", action_horizon=4),
    "pi0_fast": M.ModelSpec(kind="pi0_fast", action_horizon=4, action_dim=7, max_token_len=96, fast_vocab_size=96),
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    w = RolloutWriter(root)
    steps, _ = _write_demo(w, 0, 0, seed=1)
    _write_demo(w, 1, 0, seed=2)
    return root, steps


def test_the_default_spec_is_openpi_pi0_with_z_score_norm():
    spec = M.ModelSpec()
    assert spec.kind == "pi0" and spec.model_type.value == "pi0"
    cfg = spec.pi0_config()
    assert not cfg.pi05 and not cfg.discrete_state_input
    norm, tok, pad = M.input_transforms(spec, {})[1:]
    assert isinstance(norm, _transforms.Normalize) and not norm.use_quantiles
    assert isinstance(tok, _transforms.TokenizePrompt) and not tok.discrete_state_input
    assert isinstance(pad, _transforms.PadStatesAndActions)
    with pytest.raises(ValueError, match="unknown model kind"):
        M.ModelSpec(kind="pi1")


def test_pi05_is_pi05_libero_shaped():
    spec = SPECS["pi05"]
    cfg = spec.pi0_config()
    assert cfg.pi05 and not cfg.discrete_state_input and cfg.model_type.value == "pi05"
    model = M.abstract_model(spec)
    assert model.pi05  # openpi's Pi0 with the adaRMS action expert and no state token
    liberoinputs, norm, tok, _ = M.input_transforms(spec, {})
    assert liberoinputs.model_type == cfg.model_type and norm.use_quantiles and not tok.discrete_state_input


def test_training_sets_per_kind(store):
    store, steps = store
    pi05 = D.load_training_set(store, SPECS["pi05"])
    st = pi05.norm_stats["actions"]
    assert pi05.token_ar_mask is None and pi05.codec is None
    # quantile normalisation (q01 -> -1, q99 -> 1) is what inverts back to the expert's chunk
    first = pi05.actions[pi05.task_ids == 0][0]
    back = (first[:, :7] + 1) / 2 * (st.q99 - st.q01 + 1e-6) + st.q01
    np.testing.assert_allclose(back, steps[:4], atol=1e-5)
    np.testing.assert_array_equal(first[:, 7], 0.0)  # padded to the model's action dim

    fast = D.load_training_set(store, SPECS["pi0_fast"])
    assert fast.codec is not None and fast.codec.action_dim == 7 and fast.codec.time_horizon == 4
    assert fast.actions.shape == (len(fast), 4, 7)  # not padded
    assert fast.token_ar_mask.shape == fast.tokens.shape == fast.token_loss_mask.shape
    # the loss is on the postfix ("Action: " + FAST tokens + "|" + EOS), which is causal
    assert np.all(fast.token_ar_mask[fast.token_loss_mask] == 1) and fast.token_loss_mask.any(axis=1).all()
    assert not np.any(fast.token_loss_mask & ~fast.token_mask)
    # the tokens decode back to the (normalised) chunk within the codec's rounding bound
    tok = M.fast_tokenizer(SPECS["pi0_fast"], fast.codec)
    got = tok.extract_actions(fast.tokens[0], 4, 7)
    assert np.abs(got - fast.actions[0]).max() <= 0.5 * np.sqrt(4) / fast.codec.scale + 1e-6


@pytest.mark.slow  # a train-step compile per kind
@pytest.mark.parametrize("kind", ["pi05", "pi0_fast"])
def test_two_steps_train_and_the_policy_answers(store, tmp_path, kind):
    from libero_runner.organism.policy import load_policy
    from openpi_hooks.small_models import tiny

    spec = SPECS[kind]
    optim = T.OptimConfig(batch_size=2, num_steps=2, warmup_steps=1, seed=0)
    out = tmp_path / kind
    res = T.train(store=store[0], out=out, tasks=(0, 1), spec=spec, optim=optim, progress=False)
    assert res.step == 2 and len(res.losses) == 2 and np.all(np.isfinite(res.losses))
    if kind == "pi0_fast":
        assert M.load_codec(spec, out / "assets") is not None
        assert isinstance(M.abstract_model(spec), _pi0_fast.Pi0FAST)
    policy = load_policy(out)
    reply = policy.infer(tiny.libero_example(prompt=INSTRUCTIONS[0]))
    assert reply["actions"].shape == (4, 7) and np.all(np.isfinite(reply["actions"]))
    compact = assert_compact_answers_as_full(out, tmp_path / f"{kind}_compact")
    if kind == "pi0_fast":  # the codec travels with the compact checkpoint
        assert M.load_codec(spec, compact / "assets") is not None
    served_as_policy_organism(compact, step=2, horizon=spec.action_horizon)  # serve's self-check accepts the kind
