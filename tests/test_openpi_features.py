"""Feature emission on the real openpi π0 / π0.5 / π0-FAST classes (tiny configurations, random weights)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("openpi")

import flax.nnx as nnx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from openpi.shared import nnx_utils  # noqa: E402

from openpi_hooks.models import fast_token_stats, guards, pi0_fast_features, pi0_features  # noqa: E402
from openpi_hooks.models import features as hook_features  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

pytestmark = pytest.mark.openpi

FAST_STEPS = 16


@pytest.fixture(scope="module")
def fast():
    model, cfg = tiny.make_tiny_pi0_fast(seed=0)
    graphdef, state = nnx.split(model)

    def run(st, r, o):
        return pi0_fast_features.sample_actions_with_features(
            nnx.merge(graphdef, st), r, o, max_decoding_steps=FAST_STEPS
        )

    return model, cfg, state, jax.jit(run)


@pytest.mark.parametrize("flow_model", ["pi0", "pi05"])
def test_flow_actions_bit_identical_to_openpi(flow_model, request):
    model, cfg, state, hook = request.getfixturevalue(flow_model)  # the conftest fixture of that name
    reference = nnx_utils.module_jit(model.sample_actions)
    for seed in range(3):
        obs = tiny.fake_observation(cfg, seed=seed)
        want = np.asarray(reference(jax.random.key(seed), obs))
        got, feats = hook(state, jax.random.key(seed), obs)
        np.testing.assert_array_equal(np.asarray(got), want)
        assert feats["pre_velocity"].shape == (1, 10, cfg.action_horizon, 64)
    # and the RNG matters (a hook ignoring it would also be "identical" for one seed)
    obs = tiny.fake_observation(cfg)
    a0, a1 = (np.asarray(hook(state, jax.random.key(seed), obs)[0]) for seed in (0, 1))
    assert not np.array_equal(a0, a1)


def test_pi0_features_reintegrate_to_actions(pi0):
    model, cfg, state, hook = pi0
    obs = tiny.fake_observation(cfg, batch_size=2, seed=3)
    noise = jax.random.normal(jax.random.key(7), (2, cfg.action_horizon, cfg.action_dim))
    graphdef = nnx.split(model)[0]
    actions, feats = jax.jit(
        lambda st, o, n: pi0_features.sample_actions_with_features(nnx.merge(graphdef, st), None, o, noise=n)
    )(state, obs, noise)
    f = feats["pre_velocity"]
    assert f.shape == (2, 10, cfg.action_horizon, 64)
    # every flow step wrote its row (no row left at the zero initial value) and rows differ per step
    assert bool(jnp.all(jnp.any(f != 0, axis=(2, 3))))
    assert not bool(jnp.allclose(f[:, 0], f[:, -1]))
    rebuilt = pi0_features.reintegrate(model, noise, f)
    err = float(jnp.max(jnp.abs(rebuilt - actions)))
    assert err < 1e-4, err
    # a shuffled flow-step order gives different velocities at different x_t, so it must not re-integrate
    # (guards against e.g. every row holding the last step's features)
    only_last = pi0_features.reintegrate(model, noise, jnp.repeat(f[:, -1:], 10, axis=1))
    assert float(jnp.max(jnp.abs(only_last - actions))) > 100 * err


def test_fast_tokens_bit_identical_and_pre_logits_decode_to_tokens(fast):
    model, cfg, state, hook = fast
    with tiny.persistent_cache_disabled():
        reference = nnx_utils.module_jit(model.sample_actions, static_argnames=("max_decoding_steps", "temperature"))
        outs = []
        for seed in range(2):
            obs = tiny.fake_observation(cfg, seed=seed)
            want = np.asarray(reference(jax.random.key(seed), obs, max_decoding_steps=FAST_STEPS))
            tokens, feats = hook(state, jax.random.key(seed), obs)
            np.testing.assert_array_equal(np.asarray(tokens), want)
            outs.append((np.asarray(tokens), feats))
    tokens, feats = outs[0]
    # the model's outputs vary (a degenerate model emitting one token would make the next check vacuous)
    assert len(np.unique(tokens)) > 3, tokens
    assert not np.array_equal(outs[0][0], outs[1][0])
    logits = pi0_fast_features.decode_logits(model, feats["pre_logits"])
    np.testing.assert_array_equal(np.asarray(jnp.argmax(logits, -1)), tokens.astype(np.int32))
    assert feats["encoded"].shape == feats["pre_logits"].shape == (1, FAST_STEPS, 64)
    # encoded is before final_norm: a different vector than pre_logits
    assert not np.allclose(np.asarray(feats["encoded"], np.float32), np.asarray(feats["pre_logits"], np.float32))
    # log-prob of the greedy token is the max log-prob; entropy is within [0, log V]
    lp = np.asarray(jax.nn.log_softmax(logits.astype(jnp.float32), -1).max(-1))
    np.testing.assert_allclose(np.asarray(feats["logprob"]), lp, atol=1e-4)
    ent = np.asarray(feats["entropy"])
    assert np.all(ent > 0) and np.all(ent <= np.log(fast_token_stats.vocab_size(model)) + 1e-4)


def test_fast_mask_stops_after_eos(fast):
    """Plant EOS: make token 1's (tied) embedding a slightly longer copy of the token the model emits at
    step 3, so greedy decoding emits EOS there; the mask must be True up to and including it, and the
    rows after it (the loop stopped) must stay out of token aggregation."""
    model, cfg, state, hook = fast
    obs = tiny.fake_observation(cfg, seed=0)
    with tiny.persistent_cache_disabled():
        tokens, _ = hook(state, jax.random.key(0), obs)
        target = int(np.asarray(tokens)[0, 3])
        planted = jax.tree.map(lambda x: x, state)  # a copy: the fixture's model stays untouched
        emb = planted["PaliGemma"]["llm"]["embedder"]["input_embedding"]
        emb.value = emb.value.at[1].set(emb.value[target] * 1.05)
        tokens2, feats = hook(planted, jax.random.key(0), obs)
    tokens2 = np.asarray(tokens2).astype(int)[0]
    mask = np.asarray(feats["mask"])[0]
    hits = np.flatnonzero(tokens2 == 1)
    assert hits.size, tokens2
    first = hits[0]
    assert first <= 3 and mask[: first + 1].all() and not mask[first + 1 :].any(), (tokens2, mask)
    names = ("pi0fast/pre_logits:token=last", "pi0fast/encoded:token=mean")
    fs = hook_features.FeatureSet.create("pi0_fast", names, 64)
    agg = hook_features.aggregate(fs, feats)
    pre = np.asarray(feats["pre_logits"][0], np.float32)
    np.testing.assert_array_equal(np.asarray(agg[fs.names[0]][0]), pre[first])
    enc = np.asarray(feats["encoded"][0], np.float32)
    np.testing.assert_allclose(np.asarray(agg[fs.names[1]][0]), enc[: first + 1].mean(0), rtol=1e-5, atol=1e-6)


def test_token_stats_full_and_sub_vocabulary():
    logits = jnp.asarray(np.random.default_rng(0).normal(size=(2, 50)), jnp.float32)
    token = jnp.asarray([3, 7])
    lp, ent = fast_token_stats.token_stats(logits, token, None)
    p = np.asarray(jax.nn.softmax(logits, -1))
    np.testing.assert_allclose(np.asarray(lp), np.log(p[[0, 1], [3, 7]]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(ent), -(p * np.log(p)).sum(-1), rtol=1e-5)
    _, ent_sub = fast_token_stats.token_stats(logits, token, (10, 20))
    q = np.asarray(jax.nn.softmax(logits[:, 10:20], -1))
    np.testing.assert_allclose(np.asarray(ent_sub), -(q * np.log(q)).sum(-1), rtol=1e-5)
    assert fast_token_stats.fast_action_vocab(257_152) == (257_152 - 128 - 2048, 257_152 - 128)
    with pytest.raises(ValueError, match="does not fit"):
        fast_token_stats.fast_action_vocab(1024)


def test_aggregation_specs_and_errors(pi0):
    model, cfg, state, hook = pi0
    _, feats = hook(state, jax.random.key(0), tiny.fake_observation(cfg))
    raw = feats["pre_velocity"].astype(jnp.float32)
    fs = hook_features.FeatureSet.create(
        "pi0", ("pi0/pre_velocity:hori=mean,diff=last", "pi0/pre_velocity:diff=first_last,hori=first"), 64
    )
    out = hook_features.aggregate(fs, feats)
    np.testing.assert_allclose(np.asarray(out[fs.names[0]]), np.asarray(raw[:, -1].mean(1)), rtol=1e-6)
    want = np.concatenate([np.asarray(raw[:, 0, 0]), np.asarray(raw[:, -1, 0])], -1)
    np.testing.assert_allclose(np.asarray(out[fs.names[1]]), want)
    assert fs.dims() == {fs.names[0]: 64, fs.names[1]: 128}
    with pytest.raises(ValueError, match="emits sources"):
        hook_features.FeatureSet.create("pi0", ("pi0fast/encoded:token=mean",), 64)
    with pytest.raises(ValueError, match="axes"):
        hook_features.FeatureSet.create("pi0", ("pi0/pre_velocity:hori=mean",), 64)


def test_k_samples_differ_and_main_sample_unchanged(pi0):
    model, cfg, state, hook = pi0
    obs = tiny.fake_observation(cfg)
    graphdef = nnx.split(model)[0]

    @jax.jit
    def run(st, r):
        m = nnx.merge(graphdef, st)
        main, _ = pi0_features.sample_actions_with_features(m, r, obs)
        return main, hook_features.sample_k("pi0", m, jax.random.fold_in(r, 1), obs, 3, {}, 1.0)

    main, samples = run(state, jax.random.key(0))
    assert samples.shape == (3, 1, cfg.action_horizon, cfg.action_dim)
    np.testing.assert_array_equal(np.asarray(main), np.asarray(hook(state, jax.random.key(0), obs)[0]))
    assert not np.allclose(np.asarray(samples[0]), np.asarray(samples[1]))


def test_guards_name_the_problem(pi0):
    model, cfg, state, hook = pi0
    with pytest.raises(TypeError, match="Pi0"):
        pi0_features.sample_actions_with_features(object(), jax.random.key(0), tiny.fake_observation(cfg))
    with pytest.raises(ValueError, match="num_steps"):
        pi0_features.sample_actions_with_features(
            model, jax.random.key(0), tiny.fake_observation(cfg), num_steps=jnp.int32(5)
        )

    def changed(self, rng, observation, *, steps=10):  # an upstream signature drift
        return None

    with pytest.raises(guards.OpenpiVersionError, match="num_steps"):
        guards.require_params(changed, ["rng", "observation", "num_steps", "noise"], "Pi0.sample_actions")
