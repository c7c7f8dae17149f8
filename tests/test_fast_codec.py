"""The locally fitted FAST codec and openpi's FAST tokenizer over it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from openpi_hooks.small_models.fast_codec import CODEC_FILE, FASTCodec, FASTCodecError, dct_coefficients
from openpi_hooks.small_models.local_tokenizer import (
    LocalFASTTokenizer,
    load_sentencepiece,
    sentencepiece_model,
    unused_id_range,
)

H, A, SCALE = 10, 7, 10.0


def smooth_chunks(n: int, seed: int = 0) -> np.ndarray:
    """[n, H, A] slow cosines in [-1, 1], like normalised arm motions."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, H)[None, :, None]
    amp, freq, phase = rng.uniform(-0.8, 0.8, (n, 1, A)), rng.uniform(0, 1.5, (n, 1, A)), rng.uniform(0, 3, (n, 1, A))
    return amp * np.cos(np.pi * freq * t + phase)


@pytest.fixture(scope="module")
def codec() -> FASTCodec:
    return FASTCodec.fit(smooth_chunks(300), vocab_size=256, scale=SCALE)


def _hand_dct(x: np.ndarray) -> np.ndarray:
    """Orthonormal DCT-II along axis 0, written out from its definition."""
    n_len = x.shape[0]
    out = np.zeros_like(x, dtype=np.float64)
    for k in range(n_len):
        s = np.sqrt((1 if k == 0 else 2) / n_len)
        for n in range(n_len):
            out[k] += s * x[n] * np.cos(np.pi * k * (2 * n + 1) / (2 * n_len))
    return out


def test_coefficients_are_the_orthonormal_dct_flattened_frequency_major():
    chunk = np.array([[0.9, -0.3], [0.1, 0.4], [-0.6, 0.8]])  # H=3, a=2
    expected = np.round(SCALE * _hand_dct(chunk)).astype(int)
    np.testing.assert_array_equal(dct_coefficients(chunk[None], SCALE)[0], expected)
    codec = FASTCodec.fit(np.stack([chunk, -chunk, 0.5 * chunk]), vocab_size=64, scale=SCALE)
    # frequency-major: [f0 d0, f0 d1, f1 d0, f1 d1, f2 d0, f2 d1]
    np.testing.assert_array_equal(codec.coefficients(codec(chunk[None])[0]), expected.reshape(-1))


def test_round_trip_error_is_within_the_rounding_bound(codec):
    x = smooth_chunks(50, seed=1)  # not the fitting chunks
    y = codec.decode(codec(x), time_horizon=H, action_dim=A)
    assert y.shape == x.shape and y.dtype == np.float32
    bound = 0.5 * np.sqrt(H) / SCALE  # |coefficient error| <= 0.5/scale, the inverse DCT keeps norms
    per_dim_norm = np.linalg.norm(y - x, axis=1)
    assert per_dim_norm.max() <= bound + 1e-6
    assert np.abs(y - x).max() <= bound
    # the rounding is the only loss: re-encoding the decoded chunk gives the same tokens
    assert codec(y) == codec(x)


def test_out_of_range_coefficients_clip_to_the_fitted_range(codec):
    big = 5 * smooth_chunks(4, seed=2)
    coefs = codec.coefficients(codec(big)[0])
    assert coefs.min() >= codec.min_coef and coefs.max() <= codec.max_coef


def test_bpe_compresses_smooth_chunks(codec):
    tokens = codec(smooth_chunks(100, seed=3))
    assert codec.vocab_size > codec.max_coef - codec.min_coef + 1  # merges were learned
    assert np.mean([len(t) for t in tokens]) < 0.5 * H * A


def test_fit_is_deterministic_and_depends_on_its_inputs(codec):
    again = FASTCodec.fit(smooth_chunks(300), vocab_size=256, scale=SCALE)
    assert again == codec and again.bpe_json == codec.bpe_json
    assert FASTCodec.fit(smooth_chunks(300), vocab_size=128, scale=SCALE) != codec
    assert FASTCodec.fit(smooth_chunks(300, seed=9), vocab_size=256, scale=SCALE).bpe_json != codec.bpe_json


def test_save_load_identity(codec, tmp_path):
    path = codec.save(tmp_path)
    assert path == tmp_path / CODEC_FILE
    loaded = FASTCodec.load(tmp_path)
    assert loaded == codec
    x = smooth_chunks(5, seed=4)
    assert loaded(x) == codec(x)
    np.testing.assert_array_equal(loaded.decode(codec(x), time_horizon=H, action_dim=A),
                                  codec.decode(codec(x), time_horizon=H, action_dim=A))
    assert sorted(p.name for p in tmp_path.iterdir()) == [CODEC_FILE]  # no temp file left behind


def test_load_refuses_other_files(tmp_path):
    with pytest.raises(FASTCodecError, match="cannot read"):
        FASTCodec.load(tmp_path)
    (tmp_path / CODEC_FILE).write_text(json.dumps({"format": 99}))
    with pytest.raises(FASTCodecError, match="format"):
        FASTCodec.load(tmp_path)


@pytest.mark.parametrize("tokens", [[], [5], list(range(200)), [-3, 7, 10**6, 2], [0] * 3])
def test_malformed_tokens_decode_to_the_chunk_shape(codec, tokens):
    y = codec.decode([tokens], time_horizon=H, action_dim=A)
    assert y.shape == (1, H, A) and np.all(np.isfinite(y))


def test_the_first_coefficients_are_the_dc_terms(codec):
    x = smooth_chunks(1, seed=5)
    coefs = codec.coefficients(codec(x)[0])
    # the first A coefficients are frequency 0 of each dim: they alone set the decoded per-dim means
    y = codec.decode([codec(x)[0]], time_horizon=H, action_dim=A)[0]
    np.testing.assert_allclose(y.mean(axis=0), coefs[:A] / SCALE / np.sqrt(H), atol=1e-5)


def test_fit_refuses_a_vocab_below_the_alphabet():
    with pytest.raises(FASTCodecError, match="vocab_size"):
        FASTCodec.fit(smooth_chunks(50), vocab_size=8, scale=SCALE)
    with pytest.raises(FASTCodecError, match="finite"):
        FASTCodec.fit(np.full((2, H, A), np.nan), vocab_size=64)


def test_openpi_fast_tokenize_and_extract_actions_round_trip(codec):
    tok = LocalFASTTokenizer(160, codec=codec)
    x = smooth_chunks(3, seed=6)
    state = np.linspace(-1, 1, 8)
    for chunk in x:
        tokens, mask, ar, loss = tok.tokenize("pick up the ketchup and place it in the basket", state, chunk)
        assert tokens.shape == mask.shape == ar.shape == loss.shape == (160,)
        assert mask.sum() < 160  # nothing truncated
        action_ids = tokens[loss & mask][:-1]
        lo, hi = unused_id_range(tok._paligemma_tokenizer)
        n_action = len(codec(chunk[None])[0])
        assert np.all((action_ids[-n_action - 1:-1] >= lo) & (action_ids[-n_action - 1:-1] <= hi))
        got = tok.extract_actions(tokens, H, A)
        assert got.shape == (H, A)
        assert np.abs(got - chunk).max() <= 0.5 * np.sqrt(H) / SCALE
    # a prefix-only sequence (no "Action: ") decodes to zeros, as openpi's does
    prefix, *_ = tok.tokenize("pick up the ketchup", state, None)
    np.testing.assert_array_equal(tok.extract_actions(prefix, H, A), np.zeros((H, A)))


def test_codec_larger_than_the_unused_block_is_refused():
    lo, hi = unused_id_range(load_sentencepiece(sentencepiece_model(keep_whitespace=True)))
    too_big = FASTCodec.fit(smooth_chunks(300), vocab_size=hi - lo + 200, scale=30.0)
    assert too_big.vocab_size > hi - lo + 1
    with pytest.raises(FASTCodecError, match="room for"):
        LocalFASTTokenizer(8, codec=too_big)
