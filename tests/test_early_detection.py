"""Early-detection metrics against hand-computed values on a four-rollout case.

Rollouts (one task, T_task = 2, the shortest), scores per policy call (· = padding):

    r0 failure (drop)          0.1 0.9 0.9 0.9    event at call 3
    r1 failure (wrong_object)  0.2 0.6 0.2 0.8    event at call 0
    r2 success                 0.3 0.3 0.3  ·
    r3 success                 0.0 0.5  ·   ·
"""

from __future__ import annotations

import numpy as np
import pytest

from safe_jax.evaluation import early, metrics

NAN = float("nan")
SCORES = np.array([[0.1, 0.9, 0.9, 0.9], [0.2, 0.6, 0.2, 0.8], [0.3, 0.3, 0.3, 0.0], [0.0, 0.5, 0.0, 0.0]], np.float32)
LENGTHS = np.array([4, 4, 3, 2])
MASK = np.arange(4)[None] < LENGTHS[:, None]
LABELS = np.array([1, 1, 0, 0])
T_TASK = np.full(4, 2)
EVENT = np.array([3, 0, -1, -1])
MODE = np.array([1, 2, 0, 0])  # 0 success, 1 drop, 2 wrong_object


def test_auc_at_fractions_of_the_task_horizon():
    # f=0.25, 0.5 -> ceil(f*2) = 1 call: (0.1, 0.2) vs (0.3, 0.0): each failure beats one success -> 2/4
    # f=1 -> 2 calls: (0.9, 0.6) vs (0.3, 0.5): all four pairs -> 1
    got = early.auc_at_fractions(SCORES, MASK, LABELS, T_TASK, np.array([0.25, 0.5, 1.0]))
    np.testing.assert_allclose(np.asarray(got), [0.5, 0.5, 1.0])
    np.testing.assert_array_equal(np.asarray(early.fraction_horizons(T_TASK, np.array([0.01, 0.5, 0.75, 1.0])))[:, 0],
                                  [1, 1, 2, 2])


def test_fraction_one_is_the_headline_auc_and_the_vmap_matches_a_loop():
    rng = np.random.default_rng(0)
    n, t = 40, 30
    lengths = rng.integers(5, t + 1, n)
    mask = np.arange(t)[None] < lengths[:, None]
    scores = rng.normal(size=(n, t)).astype(np.float32)
    labels = rng.integers(0, 2, n)
    tasks = rng.integers(0, 4, n)
    horizon = metrics.task_min_lengths(lengths, tasks)
    fractions = np.array([0.25, 0.5, 0.75, 1.0])
    got = np.asarray(early.auc_at_fractions(scores, mask, labels, horizon, fractions))
    assert got[-1] == pytest.approx(float(metrics.auc_at_task_horizon(scores, mask, labels, horizon)))
    for f, g in zip(fractions, got, strict=True):
        h = np.maximum(np.ceil(f * horizon), 1).astype(int)
        assert g == pytest.approx(float(metrics.auc_at_task_horizon(scores, mask, labels, h)))


def test_auc_at_fixed_calls_leaves_out_rollouts_that_already_ended():
    # c=1: all four, as f=0.5 above -> 0.5. c=3: r3 (length 2) is out; (0.9, 0.6) vs 0.3 -> 1.
    # c=4: only the two failures are still running -> no negatives -> NaN (not a number made up)
    got = np.asarray(early.auc_at_calls(SCORES, MASK, LABELS, np.array([1, 3, 4])))
    np.testing.assert_allclose(got[:2], [0.5, 1.0])
    assert np.isnan(got[2])


def _early(bands, **kw):
    out = early.early_cp_metrics(SCORES, MASK, bands, EVENT, MODE, num_modes=3, seconds_per_call=0.25, **kw)
    return {k: np.asarray(v) for k, v in out.items()}


def test_lead_time_and_rates_per_mode_under_two_bands():
    bands = np.array([[0.5, 0.5, 0.5, 0.5], [0.95, 0.95, 0.95, 0.95]], np.float32)
    out = _early(bands, rule="at_or_above")
    # band 0.5, s_t >= δ_t: first flags r0 1, r1 1, r2 never, r3 1 (a tie flags)
    np.testing.assert_array_equal(out["lead_calls"][0], [2.0, -1.0, NAN, NAN])
    np.testing.assert_array_equal(out["lead_s"][0], [0.5, -0.25, NAN, NAN])
    np.testing.assert_array_equal(out["flag_rate"][0], [0.5, 1.0, 1.0])  # success mode: the FPR
    np.testing.assert_array_equal(out["lead_calls_mean"][0], [NAN, 2.0, -1.0])
    np.testing.assert_array_equal(out["flagged_before_event"][0], [NAN, 1.0, 0.0])
    # band 0.95: nothing flags
    np.testing.assert_array_equal(out["flag_rate"][1], [0.0, 0.0, 0.0])
    assert np.isnan(out["lead_calls"][1]).all() and np.isnan(out["lead_calls_mean"][1]).all()
    np.testing.assert_array_equal(out["flagged_before_event"][1], [NAN, 0.0, 0.0])


def test_the_default_flag_rule_is_cp_metrics_strict_one():
    from safe_jax.evaluation import metrics

    band = np.full((1, 4), 0.5, np.float32)
    out = _early(band)  # s_t > δ_t: r3's 0.5 ties the band and does not flag, so the success mode's FPR is 0
    np.testing.assert_array_equal(out["flag_rate"][0], [0.0, 1.0, 1.0])
    cp = metrics.cp_metrics(SCORES, MASK, LENGTHS, LABELS, band)
    assert float(cp["fpr"][0]) == 0.0 and float(cp["tpr"][0]) == 1.0  # the same rule as the CP columns


def test_rate_by_mode_ignores_rollouts_without_a_mode_and_reports_empty_modes_as_nan():
    flagged = np.array([True, False, True, True])
    mode = np.array([0, 0, -1, 2])  # the unlabelled rollout (-1) is flagged but must not count anywhere
    np.testing.assert_array_equal(np.asarray(early.rate_by_mode(flagged, mode, 3)), [0.5, NAN, 1.0])


def test_encode_modes_from_episode_metadata():
    names = ("success", "drop", "wrong_object")
    recs = [{"failure_mode": "drop", "failure_event_call": 7}, {"failure_mode": "success", "failure_event_call": None},
            {"failure_mode": "unlabelled"}, {}]
    ids, events = early.encode_modes(recs, names)
    np.testing.assert_array_equal(ids, [1, 0, -1, -1])
    np.testing.assert_array_equal(events, [7, -1, -1, -1])
