"""π0-FAST's K samples in one batched decode (``pi0_fast_features.sample_tokens_k``): each sample is,
token for token, what a single openpi call with that sample's key returns — greedy, at temperature,
and when samples stop at different steps."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("openpi")

import flax.nnx as nnx  # noqa: E402
import jax  # noqa: E402
from openpi.shared import nnx_utils  # noqa: E402

from openpi_hooks.models import features as hook_features  # noqa: E402
from openpi_hooks.models import pi0_fast_features  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

pytestmark = pytest.mark.openpi

STEPS = 24
K = 4


@pytest.fixture(scope="module")
def fast():
    model, cfg = tiny.make_tiny_pi0_fast(seed=0)
    graphdef, state = nnx.split(model)
    return model, cfg, graphdef, state


def _batched(graphdef, state, keys, obs, temperature):
    with tiny.persistent_cache_disabled():
        run = jax.jit(lambda st, ks: pi0_fast_features.sample_tokens_k(
            nnx.merge(graphdef, st), ks, obs, max_decoding_steps=STEPS, temperature=temperature))
        return np.asarray(run(state, keys))


def _openpi_calls(model, keys, obs, temperature):
    """openpi's own Pi0FAST.sample_actions, one call per key."""
    with tiny.persistent_cache_disabled():
        ref = nnx_utils.module_jit(model.sample_actions, static_argnames=("max_decoding_steps", "temperature"))
        return np.stack([np.asarray(ref(keys[j], obs, max_decoding_steps=STEPS, temperature=temperature))
                         for j in range(keys.shape[0])])


@pytest.mark.parametrize(("batch", "temperature"), [(2, 0.0), (1, 1.0), (2, 0.7)])
def test_each_batched_sample_is_the_single_call_with_its_key(fast, batch, temperature):
    model, cfg, graphdef, state = fast
    obs = tiny.fake_observation(cfg, batch_size=batch, seed=1)
    keys = jax.random.split(jax.random.key(5), K)
    got = _batched(graphdef, state, keys, obs, temperature)
    want = _openpi_calls(model, keys, obs, temperature)
    assert got.shape == (K, batch, STEPS)
    np.testing.assert_array_equal(got, want)
    assert len(np.unique(want)) > 5, want  # varied tokens: a degenerate model would make this vacuous
    if temperature > 0:  # the per-sample key stream matters: samples differ from each other
        assert len({want[j].tobytes() for j in range(K)}) == K


def test_samples_stop_at_their_own_eos(fast):
    """Plant EOS: token 1's (tied) embedding becomes a longer copy of a token the model often emits,
    so sampled sequences emit EOS at different steps. A single call stops once every row of its batch
    has emitted EOS (a row that finished first keeps decoding) and leaves the rest 0; each batched
    sample must do the same while the others decode on. Two copies of one observation make a batch
    whose rows share the planted token."""
    model, cfg, graphdef, state = fast
    one = tiny.fake_observation(cfg, seed=0)
    obs = jax.tree.map(lambda x: np.concatenate([x, x]), one)
    keys = jax.random.split(jax.random.key(11), 8)
    greedy = _openpi_calls(model, keys[:1], one, 0.0)
    target = int(np.bincount(greedy.astype(int).ravel()).argmax())
    planted = jax.tree.map(lambda x: x, state)
    emb = planted["PaliGemma"]["llm"]["embedder"]["input_embedding"]
    emb.value = emb.value.at[1].set(emb.value[target] * 1.2)
    planted_model = nnx.merge(graphdef, planted)

    got = _batched(graphdef, planted, keys, obs, 0.5)
    want = _openpi_calls(planted_model, keys, obs, 0.5)
    np.testing.assert_array_equal(got, want)
    # how far each single call decoded: the last step with a non-zero token in either row
    decoded = [int(np.flatnonzero(want[j].any(0)).max()) + 1 for j in range(len(keys))]
    assert min(decoded) < STEPS and len(set(decoded)) > 2, decoded  # samples stopped early, at different steps
    first_eos = [[int(np.flatnonzero(want[j, b] == 1)[0]) if (want[j, b] == 1).any() else STEPS for b in range(2)]
                 for j in range(len(keys))]
    for j, n in enumerate(decoded):
        if n < STEPS:  # stopped: both rows have EOS, the later one at the last decoded step
            assert max(first_eos[j]) == n - 1, (first_eos[j], n)
    # and the rule is per sample, not per row: some row went on decoding after its own EOS
    assert any(min(e) < max(e) < STEPS for e in first_eos), first_eos


def test_sample_k_equals_the_vmapped_single_call(fast):
    """features.sample_k (batched decode) and the vmapped single-call sampler it replaced agree."""
    model, cfg, graphdef, state = fast
    obs = tiny.fake_observation(cfg, seed=2)
    kw = {"max_decoding_steps": STEPS}
    with tiny.persistent_cache_disabled():
        new, old = jax.jit(lambda st, r: (
            hook_features.sample_k("pi0_fast", nnx.merge(graphdef, st), r, obs, K, kw, 1.0),
            hook_features.sample_k_vmapped("pi0_fast", nnx.merge(graphdef, st), r, obs, K, kw, 1.0),
        ))(state, jax.random.key(3))
    assert new.shape == (K, 1, STEPS)
    np.testing.assert_array_equal(np.asarray(new), np.asarray(old))


def test_bad_arguments_name_the_problem(fast):
    model, cfg, _, _ = fast
    obs = tiny.fake_observation(cfg)
    with pytest.raises(ValueError, match="K keys"):
        pi0_fast_features.sample_tokens_k(model, jax.random.key(0), obs, max_decoding_steps=4)
    with pytest.raises(ValueError, match="max_decoding_steps"):
        pi0_fast_features.sample_tokens_k(model, jax.random.split(jax.random.key(0), 2), obs, max_decoding_steps=0)
    with pytest.raises(ValueError, match="not understood"):
        hook_features.sample_k("pi0_fast", model, jax.random.key(0), obs, 2, {"num_steps": 4}, 1.0)
    with pytest.raises(ValueError, match="positive"):
        hook_features.sample_k("pi0_fast", model, jax.random.key(0), obs, 0, {}, 1.0)


def test_collect_and_serve_thread_the_sample_temperature():
    """The authors sampled π0-FAST at 0.5: a collection sets it with --policy.sample-temperature (in-process)
    or the server's --sample-temperature; it reaches the sampler, and 1.0 stays the default."""
    from libero_runner.collection.policies import PolicySpec, make_policy
    from openpi_hooks.serving import serve
    from safe_jax.shared.errors import ConfigError

    assert PolicySpec().sample_temperature == serve.Args().sample_temperature == 1.0
    policy = make_policy(PolicySpec(url="tiny:pi0_fast", num_samples=2, sample_temperature=0.5))
    assert policy.sample_temperature == 0.5
    assert policy.metadata["safe/num_samples"] == 2 and policy.metadata["safe/sample_temperature"] == 0.5
    with pytest.raises(ConfigError, match="sample-temperature"):
        make_policy(PolicySpec(url="tiny:pi0_fast", num_samples=2, sample_temperature=-1.0))
