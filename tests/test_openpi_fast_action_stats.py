"""π0-FAST's action-id token statistics (``token/action_top_logprob``, ``token/action_entropy``): what
``--baselines-as official`` token uncertainty reads, recorded by the hook next to the paper's ones."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("openpi")

import flax.nnx as nnx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from openpi_hooks.models import fast_token_stats, pi0_fast_features  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

pytestmark = pytest.mark.openpi

STEPS = tiny.TINY_DECODING_STEPS


def _log_softmax(x):
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


def test_action_stats_are_the_softmax_over_the_action_ids_only():
    # row 0: most mass on a text id (2); row 1: on an action id (7). Action ids are [6, 10).
    logits = np.zeros((2, 12), np.float32)
    logits[0, 2], logits[0, 8] = 6.0, 1.0
    logits[1, 7], logits[1, 1] = 3.0, 2.0
    top, ent = fast_token_stats.action_stats(jnp.asarray(logits), (6, 10))
    # hand values: row 0 over ids 6..9 is softmax(0, 0, 1, 0); row 1 is softmax(0, 3, 0, 0)
    e = np.e
    np.testing.assert_allclose(np.asarray(top), [np.log(e / (3 + e)), np.log(e**3 / (3 + e**3))], rtol=1e-6)
    q = np.exp(_log_softmax(logits[:, 6:10].astype(np.float64)))
    np.testing.assert_allclose(np.asarray(ent), -(q * np.log(q)).sum(-1), rtol=1e-6)
    # the full vocabulary's top probability (row 0: the text id) is a different number
    full_top = _log_softmax(logits.astype(np.float64)).max(-1)
    assert abs(full_top[0] - float(top[0])) > 0.5


def test_action_vocab_is_read_off_the_policys_fast_tokenizer():
    base = tiny.make_tiny_libero_policy("pi0_fast", seed=0)
    v = fast_token_stats.vocab_size(base._model)
    # the tiny tokenizer: a 256-bin codec, openpi's skip of 128 ids at the top of a 1024-id vocabulary
    assert fast_token_stats.action_vocab_of(base._output_transform, v) == (v - 128 - 256, v - 128)
    assert fast_token_stats.action_vocab_of(object(), v) is None  # no FAST tokenizer: nothing to record


def test_hook_records_action_stats_without_changing_the_tokens():
    model, cfg = tiny.make_tiny_pi0_fast(seed=0)
    graphdef, state = nnx.split(model)
    vocab = fast_token_stats.fast_action_vocab(fast_token_stats.vocab_size(model), 256)

    def run(st, r, o, action_vocab):
        return pi0_fast_features.sample_actions_with_features(
            nnx.merge(graphdef, st), r, o, max_decoding_steps=STEPS, action_vocab=action_vocab)

    obs = tiny.fake_observation(cfg, seed=0)
    with tiny.persistent_cache_disabled():
        plain_tokens, plain = jax.jit(lambda st, r, o: run(st, r, o, None))(state, jax.random.key(0), obs)
        tokens, feats = jax.jit(lambda st, r, o: run(st, r, o, vocab))(state, jax.random.key(0), obs)
    np.testing.assert_array_equal(np.asarray(tokens), np.asarray(plain_tokens))
    for k in ("logprob", "entropy", "mask"):
        np.testing.assert_array_equal(np.asarray(feats[k]), np.asarray(plain[k]))
    assert not set(pi0_fast_features.ACTION_STATS) & set(plain)
    mask = np.asarray(feats["mask"])[0]
    assert mask.sum() > 3, mask
    logits = np.asarray(pi0_fast_features.decode_logits(model, feats["pre_logits"]), np.float64)[0]
    sub = _log_softmax(logits[:, vocab[0]:vocab[1]])
    top = np.asarray(feats["action_top_logprob"])[0]
    ent = np.asarray(feats["action_entropy"])[0]
    np.testing.assert_allclose(top[mask], sub.max(-1)[mask], atol=2e-4)
    np.testing.assert_allclose(ent[mask], -(np.exp(sub) * sub).sum(-1)[mask], atol=2e-4)


def test_policy_reply_carries_the_action_stats():
    mp = MonitoredPolicy(tiny.make_tiny_libero_policy("pi0_fast", seed=0), monitor=None)
    out = mp.infer({**tiny.libero_example(0), "safe/return_features": True})
    m = out["safe/token/mask"]
    top, ent = out["safe/token/action_top_logprob"], out["safe/token/action_entropy"]
    assert top.shape == ent.shape == m.shape == (STEPS,) and top.dtype == ent.dtype == np.float32
    assert m.any() and np.all(top[m] <= 0) and np.all(top[m] >= -np.log(256) - 1e-4)
    assert np.all(ent[m] >= 0) and np.all(ent[m] <= np.log(256) + 1e-4)
