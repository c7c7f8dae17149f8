"""The conformal rank k = ⌈(n + 1)(1 − α)⌉ is computed exactly, and the authors' metric variants
(flag at ≥, T-det over the longest rollout without +1, flags before T_task only) do what they say."""

from fractions import Fraction
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safe_jax.evaluation import metrics
from safe_jax.method import conformal, online

GRID = [i / 100 for i in range(1, 100)]


def _float32_rank(n, alpha):
    a = jnp.float32(alpha)
    return int(jnp.ceil((n + 1) * (1.0 - a)).astype(jnp.int32))


def test_rank_is_the_rational_one_where_float32_and_float64_miss_it():
    pairs = [(n, a) for n in range(1, 201) for a in GRID]
    exact = {p: math.ceil((p[0] + 1) * (1 - Fraction(round(p[1] * 100), 100))) for p in pairs}
    assert all(conformal.cp_rank(n, a) == exact[(n, a)] for n, a in pairs)
    # the same α read back from a float32 grid gives the same rank
    assert all(conformal.cp_rank(n, float(np.float32(a))) == exact[(n, a)] for n, a in pairs)
    f32 = [p for p in pairs if _float32_rank(*p) != exact[p]]
    f64 = [p for p in pairs if math.ceil((p[0] + 1) * (1 - p[1])) != exact[p]]
    assert (24, 0.4) in f32 and len(f32) > 50  # the pairs this test guards
    assert (9, 0.7) in f64 and len(f64) > 50


def _walks(n, t, seed):
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.normal(size=(n, t)), axis=1).astype(np.float32)


def _band_with_rank(y, perm, alpha, k):
    y = y[perm]
    n1 = conformal.d1_size(len(y))
    mu, h, r = (np.asarray(x) for x in conformal.band_parts(jnp.asarray(y[:n1]), jnp.asarray(y[n1:]), jnp.int32(k)))
    return mu + np.quantile(r, 1 - alpha) * h


def test_calibrated_band_uses_the_exact_rank_not_float32s():
    n, alpha = 80, 0.40  # n1 = 24: exact k = 15, float32 gives 16
    assert conformal.d1_size(n) == 24 and conformal.cp_rank(24, alpha) == 15 and _float32_rank(24, alpha) == 16
    y = _walks(n, 12, 0)
    lengths = np.full(n, 12)
    perm = np.asarray(jax.random.permutation(jax.random.key(0), n))
    right, wrong = _band_with_rank(y, perm, alpha, 15), _band_with_rank(y, perm, alpha, 16)
    assert np.abs(right - wrong).max() > 1e-3  # the data tell the two ranks apart
    band = conformal.calibrate(y, lengths, [alpha], seed=0).upper[0]
    np.testing.assert_allclose(band, right, rtol=1e-5, atol=1e-5)
    parts = online.parts_from_calibration(y, lengths, alpha, seed=0)
    np.testing.assert_allclose(np.asarray(parts.mean + online.initial_w(parts) * parts.width), right,
                               rtol=1e-5, atol=1e-5)


def test_conservative_quantile_uses_the_exact_rank():
    r = jnp.arange(1.0, 25.0, dtype=jnp.float32)  # n2 = 24 ratios 1..24
    assert float(conformal.conservative_quantile(r, 0.40)) == 15.0  # float32's 16 would give 16.0


def _one(scores, lengths, labels, band, **kw):
    s = jnp.asarray(scores, jnp.float32)
    mask = jnp.arange(s.shape[1])[None] < jnp.asarray(lengths)[:, None]
    out = metrics.cp_metrics(s, mask, jnp.asarray(lengths), jnp.asarray(labels), jnp.asarray(band, jnp.float32)[None],
                             **kw)
    return {k: float(np.asarray(v)[0]) for k, v in out.items()}


def test_flag_at_or_above_counts_a_score_equal_to_the_band():
    scores, lengths, labels, band = [[0.0, 1.0, 0.0]], [3], [1], [1.0, 1.0, 1.0]
    assert _one(scores, lengths, labels, band)["tpr"] == 0.0
    assert _one(scores, lengths, labels, band, rule="at_or_above")["tpr"] == 1.0


def test_task_horizon_counts_only_flags_before_t_task():
    # failure 0 flagged at call 1 (< T_task 2), failure 1 at call 3 (after it); one success never flagged
    scores = [[0.0, 9.0, 0.0, 0.0], [0.0, 0.0, 0.0, 9.0], [0.0, 0.0, 0.0, 0.0]]
    lengths, labels, band = [4, 4, 2], [1, 1, 0], [5.0] * 4
    horizon = jnp.asarray([2, 2, 2])
    assert _one(scores, lengths, labels, band)["tpr"] == 1.0
    assert _one(scores, lengths, labels, band, after_end="task_horizon", horizon=horizon)["tpr"] == 0.5
    with pytest.raises(ValueError, match="T_task"):
        _one(scores, lengths, labels, band, after_end="task_horizon")


def test_t_det_by_earliest_stop_is_relative_to_each_rollouts_t_task():
    # failures of lengths 10 and 8, T_task 6 (their task's shortest rollout): the first is flagged at call 2,
    # the second only at call 7, after T_task, so it counts as a miss (1); a success of length 6, never flagged
    scores = np.zeros((3, 10), np.float32)
    scores[0, 2] = scores[1, 7] = 9.0
    lengths, labels, band, horizon = [10, 8, 6], [1, 1, 0], [5.0] * 10, jnp.asarray([6, 6, 6])
    by_stop = functools.partial(_one, scores, lengths, labels, band, after_end="task_horizon", horizon=horizon)
    # the authors' functional_cp_rates, "by earliest stop": first / T_task (0-based), a miss 1
    assert by_stop(t_det_norm="longest")["t_det"] == pytest.approx((2 / 6 + 1) / 2)
    assert by_stop()["t_det"] == pytest.approx((3 / 6 + 1) / 2)  # ours: (first + 1) / T_task
    assert by_stop()["tpr"] == 0.5
    # without the T_task rule both are flagged, relative to the longest rollout (10) or their own length
    assert _one(scores, lengths, labels, band, t_det_norm="longest")["t_det"] == pytest.approx((2 / 10 + 7 / 10) / 2)
    assert _one(scores, lengths, labels, band)["t_det"] == pytest.approx((3 / 10 + 8 / 8) / 2)


def test_the_options_object_carries_the_flag_rule_and_t_task_to_every_cp_rate():
    from safe_jax.evaluation.measure_options import MeasureOptions
    from safe_jax.evaluation.protocol_config import ProtocolConfig
    from safe_jax.shared.errors import ConfigError

    scores = np.asarray([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 9.0], [0.0, 0.0, 0.0, 0.0]], np.float32)
    mask = np.ones(scores.shape, bool)
    lengths, labels, band = np.asarray([4, 4, 4]), np.asarray([1, 1, 0]), np.ones((1, 4), np.float32)
    t_task = np.asarray([2, 2, 2])
    rates = (lambda **kw: float(np.asarray(MeasureOptions(**kw).cp_rates(scores, mask, lengths, labels, band,
                                                                         t_task)["tpr"])[0]))
    assert rates() == 0.5  # only the 9.0 is above the band
    assert rates(flag_rule="at_or_above") == 1.0  # the 1.0 equals it
    assert rates(flag_rule="at_or_above", after_end="task_horizon") == 0.5  # the 9.0 comes after T_task
    opts = ProtocolConfig(flag_rule="at_or_above", after_end="task_horizon").measure_options()
    assert (opts.flag_rule, opts.after_end) == ("at_or_above", "task_horizon")
    with pytest.raises(ConfigError, match="--flag-rule"):
        ProtocolConfig(flag_rule="ge")
