"""The newer detectors (FIPER, TDQC, ACC, LLMD) and their papers' metrics: hand values on tiny inputs where a
plausible misreading gives another number, and a planted signal each scorer must find."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from safe_jax.baselines import action_consistency as ac
from safe_jax.baselines import chunk_consistency as acc
from safe_jax.baselines import fiper, llmd, registry, tdqc
from safe_jax.baselines.baseline_spec import Baseline, BaselineOptions
from safe_jax.baselines.learned_ood import OODConfig
from safe_jax.commands import baselines as cli
from safe_jax.evaluation import calibration_metrics as cm
from safe_jax.evaluation import metrics
from tests.planted import planted_batch

OPTS = BaselineOptions(chunk=256, ood=OODConfig(hidden=64, rnd_out=32, steps=300))
FAST_TDQC = tdqc.TDQCConfig(hidden=32, steps=300, batch_size=16, target_update=20)


# ----------------------------------------------------------------------------- ACC


def test_acc_averages_over_the_overlap_only():
    # H = 3, stride 1: cur[j] is compared with prev[j + 1] for j < 2; the third step has no partner
    prev = np.array([0.0, 1.0, 2.0])
    cur = np.array([1.0, 3.0, 10.0])
    actions = np.stack([prev, cur])[None, :, :, None].astype(np.float32)  # [1, 2, 3, 1]
    env_steps = np.array([[0, 1]])
    mask = np.ones((1, 2), bool)
    got = acc.acc_scores(actions, env_steps, mask)
    # overlap only: (|1 − 1| + |3 − 2|) / 2 = 0.5; over the whole chunk it would be 1/3 (same pairs, / H)
    # or (1 + 2 + 8) / 3 unshifted
    np.testing.assert_allclose(got, [[0.0, 0.5]], rtol=1e-6)
    np.testing.assert_allclose(acc.acc_scores(actions, env_steps, mask, scale=np.array([2.0])), [[0.0, 0.25]])


def test_acc_unstandardised_is_stac_single_and_no_overlap_scores_zero():
    b = planted_batch(n_tasks=3, per_task=4, seed=1)
    a = b.extras["actions"]
    np.testing.assert_allclose(acc.acc_scores(a, b.env_steps, b.mask),
                               ac.stac_single_scores(a, b.env_steps, b.mask), rtol=1e-5, atol=1e-6)
    wide = b.env_steps * 10  # stride 50 > H = 10: nothing overlaps
    assert not acc.acc_scores(a, wide, b.mask).any()


# ----------------------------------------------------------------------------- FIPER


def test_fiper_and_rule_needs_both_indicators():
    rnd = np.array([[0.5, 2.0, 2.0, 0.0]])
    ace = np.array([[2.0, 0.5, 2.0, 0.0]])
    mask = np.array([[True, True, True, False]])
    assert fiper.first_alarm(fiper.alarm(rnd, ace, mask, 1.0, 1.0)).tolist() == [2]
    assert fiper.first_alarm(fiper.alarm(rnd, ace, mask, 1.0, 1.0, rule="or")).tolist() == [0]  # the misreading
    assert fiper.first_alarm(fiper.alarm(rnd, ace, mask, 3.0, 1.0)).tolist() == [-1]


def test_fiper_window_threshold_and_ace_by_hand():
    mask = np.array([[True, True, True, True, False]])
    s = np.array([[1.0, 2.0, 3.0, 4.0, 9.0]])
    np.testing.assert_allclose(fiper.window_mean(s, mask, 2), [[1.0, 1.5, 2.5, 3.5, 0.0]])
    maxima = np.arange(1.0, 10.0)  # n = 9: ⌈10 · 0.9⌉ = 9th smallest, ⌈10 · 0.8⌉ = 8th
    assert fiper.threshold(maxima, 0.1) == 9.0 and fiper.threshold(maxima, 0.2) == 8.0
    assert fiper.threshold(maxima[:3], 0.1) == 3.0  # too few for α: the largest
    # K = 2 one-dimensional samples at 0 and d, one horizon step: Ĥ = −log(½ φ_b(0) (1 + e^{−d²/2b²}))
    d, b = 1.5, 0.5
    samples = np.array([0.0, d], np.float32).reshape(1, 2, 1, 1)
    want = -np.log(0.5 / np.sqrt(2 * np.pi * b * b) * (1 + np.exp(-d * d / (2 * b * b))))
    np.testing.assert_allclose(fiper.ace_scores(samples, np.ones(1), b), [want], rtol=1e-5)
    np.testing.assert_allclose(fiper.ace_scores(samples * 2, np.full(1, 2.0), b), [want], rtol=1e-5)  # scaled


def test_fiper_and_score_is_positive_exactly_when_both_fire():
    b = planted_batch(n_tasks=4, per_task=10, plant=("features", "samples"), signal=2.0, seed=2)
    train, evals = b.subset(np.arange(0, 40, 2)), [b.subset(np.arange(1, 40, 2))]
    (cfg, (and_score,)), *_ = fiper.score_grid_for("and")(train, evals, OPTS)
    assert set(cfg) == {"window", "bandwidth", "alpha"}
    assert np.isfinite(and_score).all() and not and_score[~evals[0].mask].any()


# ----------------------------------------------------------------------------- TDQC


def test_tdqc_lambda_return_by_hand():
    p_bar = np.array([[0.2, 0.4, 0.6], [0.3, 0.9, 0.0]])  # rollout 2 has 2 calls (the third is padding)
    labels, lengths = np.array([1, 0]), np.array([3, 2])
    got = np.asarray(tdqc.td_lambda_targets(p_bar, labels, lengths, 0.5, 10))
    # t=0: ½·0.4 + ¼·0.6 + ¼·1 = 0.6; t=1: ½·0.6 + ½·1 = 0.8; t=2: y. Rollout 2: ½·0.9 + ½·0, then y
    np.testing.assert_allclose(got[0], [0.6, 0.8, 1.0], rtol=1e-6)
    np.testing.assert_allclose(got[1, :2], [0.45, 0.0], rtol=1e-6)
    # the Monte-Carlo target (y everywhere) is only λ = 1; H = 1 is TD(0)
    np.testing.assert_allclose(np.asarray(tdqc.td_lambda_targets(p_bar, labels, lengths, 1.0, 10))[0], [1, 1, 1])
    np.testing.assert_allclose(np.asarray(tdqc.td_lambda_targets(p_bar, labels, lengths, 0.5, 1))[0], [0.4, 0.6, 1])
    # the authors' terminal: the last call's p̄ is never bootstrapped from
    authors = np.asarray(tdqc.td_lambda_targets(p_bar, labels, lengths, 0.5, 10, terminal="authors"))
    np.testing.assert_allclose(authors[0], [0.7, 1.0, 1.0], rtol=1e-6)


# ----------------------------------------------------------------------------- LLMD


def test_llmd_pools_the_within_class_covariance():
    tokens = np.array([[0.0], [2.0], [10.0], [14.0]], np.float32)
    classes = np.array([0, 0, 1, 1])
    got = llmd.llmd_scores(tokens, classes, np.array([[3.0]], np.float32))
    pooled = (1 + 1 + 4 + 4) / (4 - 2)  # Σ_c Σ (x − μ_c)² / (N − C)
    np.testing.assert_allclose(got, [2.0 / np.sqrt(pooled + 1e-4)], rtol=1e-5)
    per_class = 2.0 / np.sqrt(2.0 + 1e-4)  # class 0's own variance: the misreading
    assert abs(got[0] - per_class) > 0.3
    one = llmd.llmd_scores(tokens, np.zeros(4), np.array([[3.0]], np.float32))
    np.testing.assert_allclose(one, [3.5 / np.sqrt(np.var(tokens, ddof=1) + 1e-4)], rtol=1e-5)


def test_llmd_tokens_from_a_concat_spec():
    assert llmd.token_count("pi0/pre_velocity:hori=concat2,diff=last") == 2
    assert llmd.token_count("pi0/pre_velocity:hori=mean,diff=last") == 1
    train = np.array([[0.0, 10.0], [2.0, 12.0]], np.float32)  # two calls, two 1-D tokens each
    got = llmd.llmd_scores(train, np.zeros(2), np.array([[5.0, 5.0]], np.float32), n_tokens=2)
    tok = train.reshape(-1, 1)
    sd = np.sqrt(np.var(tok, ddof=1) + 1e-4)
    np.testing.assert_allclose(got, [(abs(5 - tok.mean()) + abs(5 - tok.mean())) / 2 / sd], rtol=1e-5)
    b = planted_batch(n_tasks=2, per_task=4)
    assert "no per-token features" in llmd.why_no_tokens(b)


# ----------------------------------------------------------------------------- metrics


def test_ece_equal_mass_and_equal_width_bins_differ():
    p, y = np.array([0.1, 0.2, 0.3, 0.9]), np.array([0, 1, 0, 1])
    # equal width (0, .5], (.5, 1]: {.1, .2, .3} gap |.2 − 1/3|, {.9} gap .1 → ¾·(2/15) + ¼·0.1
    assert cm.expected_calibration_error(p, y, n_bins=2, binning="equal_width") == pytest.approx(0.125)
    # equal mass: runs {.1, .2}, {.3, .9}, edge .25 → ½·|.15 − .5| + ½·|.6 − .5|
    assert cm.expected_calibration_error(p, y, n_bins=2, binning="equal_mass") == pytest.approx(0.225)


def test_brier_accuracies_and_time_quantile_by_hand():
    probs = np.array([[0.2, 0.8], [0.5, 0.0]])
    mask = np.array([[True, True], [True, False]])
    assert cm.brier_score(probs, np.array([1, 0]), mask) == pytest.approx((0.64 + 0.04 + 0.25) / 3)
    np.testing.assert_allclose(cm.at_time_quantile(probs, np.array([2, 1]), 0.5), [0.8, 0.5])
    alarm, labels, lengths = np.array([2, -1, 0, -1]), np.array([1, 1, 0, 0]), np.array([4, 4, 4, 4])
    assert cm.balanced_accuracy(alarm, labels) == pytest.approx(0.5)
    assert cm.time_weighted_accuracy(alarm, labels, lengths) == pytest.approx((0.5 + 0 + 0 + 1) / 4)


# ----------------------------------------------------------------------------- planted signals


def _auc(scores, batch) -> float:
    top = np.where(batch.mask, scores, -np.inf).max(1)
    return float(metrics.roc_auc(top, batch.labels))


def _split(batch):
    idx = np.arange(batch.num)
    return batch.subset(idx[idx % 2 == 0]), [batch.subset(idx[idx % 2 == 1])]


def _shuffled(batch, seed=0):
    return dataclasses.replace(batch, labels=np.random.default_rng(seed).permutation(batch.labels))


SCORERS = {
    "acc": (("chunks",), acc.score_grid),
    "fiper_rnd": (("features",), fiper.score_grid_for("rnd")),
    "fiper_ace": (("samples",), fiper.score_grid_for("ace")),
    "fiper_and": (("features", "samples"), fiper.score_grid_for("and")),
    "tdqc": (("features",), tdqc.score_grid_for("features", FAST_TDQC)),
    "tdqc_tokens": (("tokens",), tdqc.score_grid_for("token_probs", FAST_TDQC)),
    "llmd_call": (("features",), llmd.score_grid_for(per_token=False)),
}


@pytest.mark.parametrize("key", sorted(SCORERS))
def test_planted_signal_is_found_and_random_labels_are_not(key):
    plant, score_grid = SCORERS[key]
    found = planted_batch(n_tasks=6, per_task=12, plant=plant, signal=2.0, seed=3)
    train, evals = _split(found)
    best = max(_auc(s[0], evals[0]) for _, s in score_grid(train, evals, OPTS))
    assert best > 0.9, (key, best)
    noise = _shuffled(planted_batch(n_tasks=10, per_task=16, plant=(), seed=4))  # 80 eval rollouts: AUC sd ≈ 0.07
    train, evals = _split(noise)
    aucs = [_auc(s[0], evals[0]) for _, s in score_grid(train, evals, OPTS)]
    assert abs(np.mean(aucs) - 0.5) < 0.2, (key, aucs)


# ----------------------------------------------------------------------------- the registry's entries

# each newer entry and the tests above that check its scorer by hand (and its planted signal, where given)
REFERENCE_TESTS = {
    "fiper_rnd": ("test_fiper_window_threshold_and_ace_by_hand",),
    "fiper_ace": ("test_fiper_window_threshold_and_ace_by_hand",),
    "fiper": ("test_fiper_and_rule_needs_both_indicators", "test_fiper_and_score_is_positive_exactly_when_both_fire"),
    "tdqc": ("test_tdqc_lambda_return_by_hand",),
    "tdqc_tokens": ("test_tdqc_lambda_return_by_hand",),
    "acc": ("test_acc_averages_over_the_overlap_only",
            "test_acc_unstandardised_is_stac_single_and_no_overlap_scores_zero"),
    "llmd": ("test_llmd_pools_the_within_class_covariance", "test_llmd_tokens_from_a_concat_spec"),
    "llmd_call": ("test_llmd_pools_the_within_class_covariance",),
}


def test_the_newer_entries_follow_table_1_keyword_built_each_with_a_reference_test():
    keys = [b.key for b in registry.NEWER_BASELINES]
    assert keys == list(REFERENCE_TESTS)
    assert registry.BASELINES == registry.TABLE1_BASELINES + registry.NEWER_BASELINES
    assert len(registry.TABLE1_BASELINES) == 17 and {b.group for b in registry.NEWER_BASELINES} == {"Newer"}
    assert all(f.kw_only for f in dataclasses.fields(Baseline))  # an entry cannot be built positionally
    with pytest.raises(TypeError):
        Baseline(*(getattr(registry.NEWER_BASELINES[0], f.name) for f in dataclasses.fields(Baseline)))
    for b in registry.NEWER_BASELINES:
        assert all(callable(globals().get(t)) for t in REFERENCE_TESTS[b.key]), b.key
    # and a planted signal each one must find (llmd's per-token split is checked by hand above)
    assert set(keys) - set(SCORERS) == {"fiper", "llmd"} and "fiper_and" in SCORERS
    # only TDQC's score is a probability, so only its rows get a Brier score and ECE
    assert {b.key for b in registry.BASELINES if b.scores_are_probabilities} == {"tdqc", "tdqc_tokens"}
    assert registry.select(",".join(keys)) == registry.NEWER_BASELINES
    assert registry.select("all")[-len(keys):] == registry.NEWER_BASELINES


def test_methods_option_takes_the_newer_keys(tmp_path, monkeypatch):
    """``safe-jax baselines --methods`` hands its keys to the registry: the newer ones are accepted there; and
    its ``--flag-rule`` reaches the harness's measure options."""
    seen = {}

    def fake_run(batches, *, seeds, methods, alphas, options, measure):
        seen["methods"], seen["rule"] = registry.select(methods), measure.flag_rule
        raise SystemExit(0)

    monkeypatch.setattr(cli, "load_for_baselines", lambda store, features: {})
    monkeypatch.setattr(cli.harness, "run_baselines", fake_run)
    with pytest.raises(SystemExit):
        cli.main(["--store", str(tmp_path), "--methods", "fiper,tdqc,acc,llmd_call", "--flag-rule", "at_or_above"])
    assert [b.key for b in seen["methods"]] == ["fiper", "tdqc", "acc", "llmd_call"]
    assert seen["rule"] == "at_or_above"


def test_the_evaluate_report_ends_with_the_newer_detectors_metrics(tmp_path, monkeypatch):
    """``evaluate --methods all`` (and the demo) print Brier / ECE / TWA in table.md, not only in baselines/."""
    from safe_jax.commands import evaluate as evaluate_cli
    from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid
    from safe_jax.method.training import TrainConfig
    from safe_jax.rollouts import store, synthetic

    real = evaluate_cli.harness.run_baselines

    def two_methods(batch, *, options, **kwargs):
        kwargs["methods"] = "tdqc"
        return real(batch, options=dataclasses.replace(options, tdqc=FAST_TDQC), **kwargs)

    monkeypatch.setattr(evaluate_cli.harness, "run_baselines", two_methods)
    synthetic.write_store(tmp_path / "s", synthetic.SyntheticConfig(episodes_per_task=8, dim=6, min_task_len=10,
                                                                    max_task_len=14))
    batch = store.load_rollouts(tmp_path / "s")
    pcfg = ProtocolConfig(models=("mlp",), seeds=(0, 1), grid=SafeGrid(lrs=(1e-3,), l2s=(1e-2,)),
                          train=TrainConfig(epochs=10), hidden=8)
    evaluate_cli.run_evaluation(batch, tmp_path / "out", pcfg, baselines=True, store_name="s")
    table = (tmp_path / "out" / "table.md").read_text()
    newer = table[table.index("Calibration and alarm metrics"):]
    tdqc_row = next(line for line in newer.splitlines() if line.startswith("| TDQC"))
    assert tdqc_row.split("|")[4].strip() != "–" and " / " in tdqc_row  # a Brier / ECE pair
