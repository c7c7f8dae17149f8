"""The paper's protocol, exactly: its task splits, the strict flag rule and T-det's
normaliser, the authors' "by final end" rule, and the finite-sample CP quantile."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from safe_jax.evaluation import evaluate, metrics, presets, splits
from safe_jax.evaluation.protocol_config import ProtocolConfig
from safe_jax.method import conformal, training
from safe_jax.reports import evaluation_report
from safe_jax.rollouts import store, synthetic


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
    assert old == [(5, 6, 9), (3, 4, 7), (1, 2, 6)]  # default_rng(s).choice's sets
    assert splits.task_split(task_ids, 0, rule="rng_choice").train.size == 7 * 7  # round(6.6)
    with pytest.raises(ValueError, match="unknown split rule"):
        splits.task_split(task_ids, 0, rule="torch")


def _one(scores, lengths, labels, band, **kw):
    s = jnp.asarray(scores, jnp.float32)
    mask = jnp.arange(s.shape[1])[None, :] < jnp.asarray(lengths)[:, None]
    out = metrics.cp_metrics(s, mask, jnp.asarray(lengths), jnp.asarray(labels), jnp.asarray(band, jnp.float32)[None],
                             **kw)
    return {k: float(np.asarray(v)[0]) for k, v in out.items()}


def test_a_checkpoints_recorded_split_is_rebuilt_by_its_own_rule():
    """calibrate / evaluate --detector / online re-split by what the checkpoint recorded: a record with
    no rule was made by ``rng_choice``, and the default rule would give other unseen tasks."""
    tasks = np.repeat(np.arange(10), 4)
    old = splits.task_split(tasks, 0, rule="rng_choice").to_json()
    del old["rule"]  # a split recorded without its rule
    rebuilt = splits.recorded_split(tasks, old)
    assert rebuilt.rule == "rng_choice" and list(rebuilt.unseen_tasks) == old["unseen_tasks"]
    assert rebuilt.unseen_tasks != splits.task_split(tasks, 0).unseen_tasks  # the trap it avoids
    new = splits.task_split(tasks, 1).to_json()
    assert splits.recorded_split(tasks, new).unseen_tasks == (5, 7, 8)
    assert splits.recorded_split(tasks, None) is None and splits.recorded_split(tasks, {"rule": "paper"}) is None
    with pytest.raises(splits.SplitError, match="not the store the detector was trained on"):
        splits.recorded_split(np.repeat(np.arange(7), 4), new)  # another store: other tasks


def test_flag_is_strict_and_t_det_normalisers_are_the_documented_ones():
    band = [1.0, 1.0, 1.0, 1.0]
    # failure 0 touches the band at step 1 (=, not >) and exceeds it at step 2; failure 1 never does.
    scores = [[0.0, 1.0, 2.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
    lengths, labels = [4, 2], [1, 1]
    paper = _one(scores, lengths, labels, band)
    assert paper["tpr"] == 0.5 and paper["t_det"] == pytest.approx(((2 + 1) / 4 + 1.0) / 2)
    ge = _one(scores, lengths, labels, band, rule="at_or_above")
    assert ge["t_det"] == pytest.approx(((1 + 1) / 4 + 1.0) / 2)
    longest = _one([[0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]], [2, 4], [1, 1], band, t_det_norm="longest")
    # the authors' first / T_max, 0-based with no +1; own length would give (2/2 + 1) / 2
    assert longest["t_det"] == pytest.approx((1 / 4 + 1.0) / 2)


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
            flag = conformal.first_flag(jnp.asarray(y[n_cal:]), jnp.ones((n_test, T), bool), b, rule="above")
            cover[rule].append(float((np.asarray(flag) < 0).mean()))
    assert np.mean(cover["conservative"]) >= 1 - alpha
    assert np.mean(cover["conservative"]) > np.mean(cover["authors"])


def test_selection_averages_over_seeds_unless_asked_per_seed():
    table = np.array([[0.9, 0.8, 0.7], [0.5, 0.95, 0.9], [0.6, 0.8, 0.99]])  # means 0.667 0.85 0.863
    assert list(evaluate._select(table, "mean")) == [2, 2, 2]
    assert list(evaluate._select(table, "per_seed")) == [0, 1, 2]
    table[0, 2] = -np.inf  # diverged on one seed: never chosen by the mean rule
    assert list(evaluate._select(table, "mean")) == [1, 1, 1]


def test_pi0_libero_preset_is_the_papers_table():
    p = presets.get("pi0-libero")
    aggs = {f.split(":", 1)[1] for f in p.mlp.features}
    assert aggs == {f"hori={h},diff={d}" for h in ("first", "last", "first_last")
                    for d in ("first", "last", "first_last")}
    assert p.mlp.lrs == p.lstm.lrs == (1e-5, 3e-5, 1e-4, 3e-4, 1e-3) and p.mlp.l2s == (1e-3, 1e-2, 1e-1)
    assert dict(p.mlp.paper_best)["lr"] == "3e-5" and p.mlp.size == 135
    assert presets.get("pi0fast-libero").lstm.l2s == (1e-3, 1e-2, 1e-1)
    assert presets.get("openvla-libero").mlp.l2s[-1] == 1.0  # λ up to 1 where the paper searched it
    assert set(presets.PRESETS) == {"pi0-libero", "pi0fast-libero", "openvla-libero", "pi0star-simplerenv"}
    with pytest.raises(KeyError, match="known presets"):
        presets.get("pi0-bridge")


def test_a_preset_search_selects_the_informative_feature_and_reports_it(tmp_path):
    """Two aggregations of one store, one carrying the planted signal and one pure noise: the
    seed-averaged search picks the informative one for every split; the report names the chosen
    config, the unsearched preset features, and both quantile rules' coverage."""
    synthetic.write_store(tmp_path / "s", synthetic.SyntheticConfig(episodes_per_task=12, dim=8))
    b = store.load_rollouts(tmp_path / "s")
    good, bad = presets.get("pi0-libero").mlp.features[:2]
    noise = np.random.default_rng(0).normal(size=b.features.shape).astype(np.float32) * b.mask[..., None]
    batches = {good: dataclasses.replace(b, feature_name=good), bad: dataclasses.replace(b, features=noise,
                                                                                        feature_name=bad)}
    pcfg = ProtocolConfig(models=("mlp",), seeds=(0, 1), preset="pi0-libero", hidden=16,
                                   train=training.TrainConfig(epochs=100))
    res = evaluate.run_protocol(batches, pcfg, progress=False)
    row = res.methods["SAFE-MLP"]
    assert {s.config["feature"] for s in row.per_seed} == {good}
    assert len(row.per_seed[0].grid_auc_seen) == 2 * 15 and len(row.search["features_not_in_store"]) == 7
    cov = row.summary.coverage
    assert set(cov) == {"authors", "conservative"} and 0 <= cov["conservative"]["seen"].mean <= 1
    assert cov["conservative"]["seen"].mean >= cov["authors"]["seen"].mean  # a wider band covers at least as much
    evaluation_report.write_report(tmp_path / "out", res, b, store="test")
    table = (tmp_path / "out" / "table.md").read_text()
    assert "CP coverage at α = 0.15" in table and f"feature={good}" in table and "not in this store" in table



def test_official_baseline_variants_are_the_authors_formulas():
    from safe_jax.baselines import action_consistency as ac
    from safe_jax.baselines.common import cumsum_scores

    s = np.array([[1.0, 3.0, 2.0, 9.0]], np.float32)
    m = np.array([[True, True, True, False]])
    assert cumsum_scores(s, m).tolist() == [[1.0, 4.0, 6.0, 0.0]]  # the paper's cumsum
    assert cumsum_scores(s, m, running_mean=True).tolist() == [[1.0, 2.0, 2.0, 0.0]]  # the authors' running mean
    x, y = jnp.zeros((1, 2)), jnp.ones((1, 2))  # one sample each, ‖x − y‖² = 2
    # biased MMD² of single points = 2 − 2k(x, y): k = exp(−d²/2) (paper) vs exp(−d²) (authors)
    assert float(ac._mmd2_rbf(x, y, ac.RBF_BANDWIDTH)) == pytest.approx(2 - 2 * np.exp(-1.0))
    assert float(ac._mmd2_rbf(x, y, ac.OFFICIAL_RBF_BANDWIDTH)) == pytest.approx(2 - 2 * np.exp(-2.0), rel=1e-6)


def test_show_preset_prints_the_space_and_marks_what_the_store_has(tmp_path, capsys):
    from safe_jax.commands import main as cli

    synthetic.write_store(tmp_path / "s", synthetic.SyntheticConfig(episodes_per_task=4, dim=4))
    text = cli.main(["evaluate", "--preset", "pi0-libero", "--show-preset", "--store", str(tmp_path / "s")])
    assert "lr [1e-05, 3e-05, 0.0001, 0.0003, 0.001] x λ [0.001, 0.01, 0.1] = 135 configs" in text
    assert text.count("[not in store]") == 18 and "[in store]" not in text  # the synthetic feature is none of them
    assert text in capsys.readouterr().out
