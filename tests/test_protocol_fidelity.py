"""The paper's protocol, exactly (issue 14): its task splits, the strict flag rule and T-det's
normaliser, the authors' "by final end" rule, and the finite-sample CP quantile."""

import jax.numpy as jnp
import numpy as np
import pytest

from safe_jax import conformal, metrics, splits


def test_paper_split_gives_the_authors_unseen_tasks_on_libero_10():
    task_ids = np.repeat(np.arange(10), 50)
    got = [splits.task_split(task_ids, s).unseen_tasks for s in (0, 1, 2)]
    assert got == [(0, 3, 5), (5, 7, 8), (6, 8, 9)]  # the sets the authors' figure script hard-codes


def test_paper_split_uses_floor_and_leaves_numpys_global_rng_alone():
    task_ids = np.repeat(np.arange(10), 11)  # 0.6 * 11 = 6.6: floor 6 train, round would give 7
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    sp = splits.task_split(task_ids, 1)
    assert np.array_equal(np.random.get_state()[1], before)
    assert sp.train.size == 7 * 6 and sp.eval_seen.size == 7 * 5 and sp.rule == "paper"
    all_rows = np.concatenate([sp.train, sp.eval_seen, sp.eval_unseen])
    assert np.unique(all_rows).size == all_rows.size == task_ids.size


def test_the_old_rule_stays_available_under_its_own_name():
    task_ids = np.repeat(np.arange(10), 11)
    old = [splits.task_split(task_ids, s, rule="rng_choice").unseen_tasks for s in (0, 1, 2)]
    assert old == [(5, 6, 9), (3, 4, 7), (1, 2, 6)]  # the pre-#14 default_rng(s).choice sets
    assert splits.task_split(task_ids, 0, rule="rng_choice").train.size == 7 * 7  # round(6.6)
    with pytest.raises(ValueError, match="unknown split rule"):
        splits.task_split(task_ids, 0, rule="torch")


def _one(scores, lengths, labels, band, **kw):
    s = jnp.asarray(scores, jnp.float32)
    mask = jnp.arange(s.shape[1])[None, :] < jnp.asarray(lengths)[:, None]
    out = metrics.cp_metrics(s, mask, jnp.asarray(lengths), jnp.asarray(labels), jnp.asarray(band, jnp.float32)[None],
                             **kw)
    return {k: float(np.asarray(v)[0]) for k, v in out.items()}


def test_flag_is_strict_and_t_det_normalisers_are_the_documented_ones():
    band = [1.0, 1.0, 1.0, 1.0]
    # failure 0 touches the band at step 1 (=, not >) and exceeds it at step 2; failure 1 never does.
    scores = [[0.0, 1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
    lengths, labels = [4, 2], [1, 1]
    paper = _one(scores, lengths, labels, band)
    assert paper["tpr"] == 0.5 and paper["t_det"] == pytest.approx(((2 + 1) / 4 + 1.0) / 2)
    ge = _one(scores, lengths, labels, band, strict=False)
    assert ge["t_det"] == pytest.approx(((1 + 1) / 4 + 1.0) / 2)
    longest = _one([[0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], [2, 4], [1, 1], band, t_det_norm="longest")
    assert longest["t_det"] == pytest.approx(((1 + 1) / 4 + 1.0) / 2)  # own length would give (2/2 + 1) / 2


def test_by_final_end_holds_a_finished_rollouts_last_score():
    band = [5.0, 5.0, 0.5, 0.5]  # the band falls after the success ended at step 2
    scores, lengths, labels = [[0.0, 1.0, 9.0, 9.0], [0.0, 0.0, 0.0, 0.0]], [2, 4], [0, 1]
    assert _one(scores, lengths, labels, band)["fpr"] == 0.0
    assert _one(scores, lengths, labels, band, after_end="hold_last")["fpr"] == 1.0  # 1.0 held > 0.5


def test_conservative_quantile_is_the_finite_sample_order_statistic():
    r = jnp.asarray(np.arange(1.0, 29.0), jnp.float32)  # n2 = 28 ratios 1..28
    assert float(conformal.conservative_quantile(r, jnp.float32(0.15))) == 25.0  # ceil(29 * 0.85) = 25
    assert float(conformal.conservative_quantile(r, jnp.float32(0.01))) == np.inf  # ceil(29 * 0.99) = 29 > 28
    assert float(jnp.quantile(r, 0.85)) < 25.0  # the authors' interpolated quantile sits below it


def test_conservative_band_covers_at_least_one_minus_alpha_on_exchangeable_successes():
    rng = np.random.default_rng(0)
    T, n_cal, n_test, alpha = 12, 40, 400, 0.15
    cover = {"authors": [], "conservative": []}
    for d in range(30):
        y = np.cumsum(rng.random((n_cal + n_test, T)), axis=1).astype(np.float32)
        for rule in cover:
            b = conformal.calibrate(y[:n_cal], np.full(n_cal, T), [alpha], seed=d, quantile=rule).upper[0]
            flag = conformal.first_flag(jnp.asarray(y[n_cal:]), jnp.ones((n_test, T), bool), b, strict=True)
            cover[rule].append(float((np.asarray(flag) < 0).mean()))
    assert np.mean(cover["conservative"]) >= 1 - alpha
    assert np.mean(cover["conservative"]) > np.mean(cover["authors"])
