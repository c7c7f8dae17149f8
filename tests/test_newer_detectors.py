"""The newer detectors (FIPER, TDQC, ACC, LLMD, ActProbe) and their papers' metrics: hand values on tiny inputs where a
plausible misreading gives another number, and a planted signal each scorer must find."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safe_jax.baselines import action_consistency as ac
from safe_jax.baselines import actprobe, fiper, llmd, registry, tdqc
from safe_jax.baselines import chunk_consistency as acc
from safe_jax.baselines.baseline_spec import Baseline, BaselineOptions
from safe_jax.baselines.learned_ood import OODConfig
from safe_jax.commands import baselines as cli
from safe_jax.evaluation import calibration_metrics as cm
from safe_jax.evaluation import metrics
from tests.planted import planted_batch

OPTS = BaselineOptions(chunk=256, ood=OODConfig(hidden=64, rnd_out=32, steps=300))
FAST_TDQC = tdqc.TDQCConfig(hidden=32, steps=300, batch_size=16, target_update=20)
FAST_ACTPROBE = actprobe.ActProbeConfig(epochs=150, cosine_epochs=150, patience=30)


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


def test_fiper_kde_reading_window_threshold_and_ace_by_hand():
    """The earlier reading (``fiper_ace_kde``): window mean, conservative threshold, KDE entropy."""
    mask = np.array([[True, True, True, True, False]])
    s = np.array([[1.0, 2.0, 3.0, 4.0, 9.0]])
    np.testing.assert_allclose(fiper.window_mean(s, mask, 2), [[1.0, 1.5, 2.5, 3.5, 0.0]])
    maxima = np.arange(1.0, 10.0)  # n = 9: ⌈10 · 0.9⌉ = 9th smallest, ⌈10 · 0.8⌉ = 8th
    assert fiper.threshold(maxima, 0.1, rule="conformal") == 9.0
    assert fiper.threshold(maxima, 0.2, rule="conformal") == 8.0
    assert fiper.threshold(maxima[:3], 0.1, rule="conformal") == 3.0  # too few for α: the largest
    # K = 2 one-dimensional samples at 0 and d, one horizon step: Ĥ = −log(½ φ_b(0) (1 + e^{−d²/2b²}))
    d, b = 1.5, 0.5
    samples = np.array([0.0, d], np.float32).reshape(1, 2, 1, 1)
    want = -np.log(0.5 / np.sqrt(2 * np.pi * b * b) * (1 + np.exp(-d * d / (2 * b * b))))
    np.testing.assert_allclose(fiper.ace_scores(samples, np.ones(1), b), [want], rtol=1e-5)
    np.testing.assert_allclose(fiper.ace_scores(samples * 2, np.full(1, 2.0), b), [want], rtol=1e-5)  # scaled


def test_fiper_rolling_sums_and_quantile_threshold_by_hand():
    """The authors' windows: weighted sums (not means), the newest call weighted most, fewer terms at the
    start; their threshold is the interpolated (1 − α)-quantile of the calibration maxima."""
    mask = np.array([[True, True, True, True, False]])
    s = np.array([[1.0, 2.0, 3.0, 4.0, 9.0]])
    np.testing.assert_allclose(fiper.rolling_sum(s, mask, 2, "uniform"), [[1, 3, 5, 7, 0]])
    # linear, w = 3: β = 1, 1.1, 1.2 → 1.2·1; 1.1·1 + 1.2·2; 1·1 + 1.1·2 + 1.2·3; 1·2 + 1.1·3 + 1.2·4
    np.testing.assert_allclose(fiper.rolling_sum(s, mask, 3, "linear"), [[1.2, 3.5, 6.8, 10.1, 0]], rtol=1e-6)
    e = 2.0**1.1  # exponential, w = 2: β = 1, 2^1.1
    np.testing.assert_allclose(fiper.rolling_sum(s, mask, 2, "exponential"), [[e, 1 + 2 * e, 2 + 3 * e, 3 + 4 * e, 0]],
                               rtol=1e-6)
    for g in fiper.WEIGHTINGS:  # w = 1 is the raw score under every weighting
        np.testing.assert_allclose(fiper.rolling_sum(s, mask, 1, g), s * mask)
    maxima = np.arange(1.0, 10.0)  # np.quantile, linear: position 0.9 · 8 = 7.2 → 8 + 0.2
    assert fiper.threshold(maxima, 0.1) == pytest.approx(8.2) and fiper.threshold(maxima, 0.05) == pytest.approx(8.6)


def test_fiper_histogram_ace_on_integrated_positions_by_hand():
    """ACE in bits over a 3-D histogram of end-effector positions, per chunk index, averaged over the chunk."""
    # deltas → positions: 0.05 × the running sum of the clipped commands, from the call's start
    a = np.zeros((1, 1, 3, 7), np.float32)
    a[0, 0, :, 0] = [1.0, 0.5, 2.0]  # the 2.0 is clipped to 1
    got = fiper.ee_positions(a, np.array([[0.1, 0.2, 0.3]]))
    np.testing.assert_allclose(got[0, 0, :, 0], 0.1 + 0.05 * np.array([1.0, 1.5, 2.5]), rtol=1e-6)
    np.testing.assert_allclose(got[0, 0, :, 1:], [[0.2, 0.3]] * 3, rtol=1e-6)
    np.testing.assert_allclose(fiper.ee_positions(a, positions="raw")[0, 0], a[0, 0, :, :3])  # the authors' input
    # cells: 0.03 × the calibration range per dimension, a dimension that never moves takes the largest range
    cal = np.array([[0.0, 0.0, 0.5], [2.0, 1.0, 0.5]])
    np.testing.assert_allclose(fiper.cell_size(cal), [0.06, 0.03, 0.06], rtol=1e-6)
    # K = 4 samples, H = 2, cell 0.05 (x only moves): index 0 at x = 0, .01, .1, .11 → lo = −0.0011, cells
    # 0, 0, 2, 2 → 1 bit; index 1 all in one cell → 0 bits; ACE = 0.5 (nats would give 0.347)
    pos = np.zeros((1, 4, 2, 3), np.float32)
    pos[0, :, 0, 0] = [0.0, 0.01, 0.10, 0.11]
    pos[0, :, 1, 0] = [0.0, 0.01, 0.02, 0.03]
    cell = np.full(3, 0.05, np.float32)
    np.testing.assert_allclose(fiper.histogram_entropy(pos, cell), [0.5], rtol=1e-6)
    # three cells of sizes 2, 1, 1: −(½ log₂ ½ + 2 · ¼ log₂ ¼) = 1.5 bits at index 0
    pos[0, :, 0, 0] = [0.0, 0.01, 0.10, 0.20]
    np.testing.assert_allclose(fiper.histogram_entropy(pos, cell), [0.75], rtol=1e-6)
    # a common shift of the K positions (the start position) leaves the entropy unchanged
    np.testing.assert_allclose(fiper.histogram_entropy(pos + np.float32(0.37), cell), [0.75], rtol=1e-6)
    # against a direct count with the authors' grid (np.arange edges, np.digitize) on random samples
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(3, 16, 5, 3)).astype(np.float32)
    cell = np.array([0.4, 0.7, 1.1], np.float32)
    want = []
    for m in range(3):
        per_h = []
        for h in range(5):
            p = pts[m, :, h]
            lo, hi = p.min(0) - 0.01 * np.ptp(p, 0), p.max(0) + 0.01 * np.ptp(p, 0)
            idx = np.stack([np.digitize(p[:, d], np.arange(lo[d], hi[d] + cell[d], cell[d])) - 1 for d in range(3)], 1)
            _, counts = np.unique(idx, axis=0, return_counts=True)
            q = counts / counts.sum()
            per_h.append(-(q * np.log2(q)).sum())
        want.append(np.mean(per_h))
    np.testing.assert_allclose(fiper.histogram_entropy(pts, cell), want, rtol=1e-5)


def test_fiper_rnd_score_is_the_l2_distance_and_stops_early():
    from flax import nnx

    from safe_jax.baselines.learned_ood import MLP

    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 5)).astype(np.float32)
    cfg = OODConfig(hidden=8, rnd_out=4, seed=3)
    untrained = dataclasses.replace(fiper.RND_RECIPE, epochs=0)  # no epoch: f is its initialisation
    got = fiper.rnd_scores(x, x[:3], cfg, chunk=8, recipe=untrained)
    k_f, k_g, _ = jax.random.split(jax.random.PRNGKey(3), 3)
    z = (x[:3] - x.mean(0)) / (x.std(0) + 1e-6)
    diff = MLP(5, 8, 4, rngs=nnx.Rngs(k_f))(z) - MLP(5, 8, 4, rngs=nnx.Rngs(k_g))(z)
    np.testing.assert_allclose(got, np.sqrt((np.asarray(diff) ** 2).sum(-1)), rtol=1e-5)  # ‖f − g‖₂, not the mean
    # the epochs stop once the validation loss has not improved for `patience` epochs
    _, k_f2 = jax.random.split(jax.random.PRNGKey(0))
    graph, params = nnx.split(MLP(5, 8, 4, rngs=nnx.Rngs(0)))
    tparams = nnx.split(MLP(5, 8, 4, rngs=nnx.Rngs(1)))[1]
    order = jnp.arange(40, dtype=jnp.int32)
    frozen = dataclasses.replace(fiper.RND_RECIPE, lr=0.0, lr_min=0.0, weight_decay=0.0, patience=3)
    _, epochs = fiper._fit_rnd(graph, params, tparams, jnp.asarray(x), order, k_f2, n_train=36, recipe=frozen)
    assert int(epochs) == 4  # epoch 1 sets the best, epochs 2-4 do not improve on it (lr 0)


def test_fiper_and_score_is_positive_exactly_when_both_fire():
    b = planted_batch(n_tasks=4, per_task=10, plant=("features", "samples"), signal=2.0, seed=2)
    train, evals = b.subset(np.arange(0, 40, 2)), [b.subset(np.arange(1, 40, 2))]
    (cfg, (and_score,)), *_ = fiper.score_grid_for("and")(train, evals, OPTS)
    assert set(cfg) == {"window", "weighting", "alpha"}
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


# ----------------------------------------------------------------------------- ActProbe


def test_actprobe_features_by_hand():
    # H = 3, two action dims, stride 1: cur[j] against prev[j + 1] for j < 2, mean over steps *and* dims
    prev = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    cur = np.array([[1.0, 0.0], [3.0, 2.0], [10.0, 0.0]])
    actions = np.stack([prev, cur])[None].astype(np.float32)  # [1, 2, 3, 2]
    got = actprobe.chunk_features(actions, np.array([[0, 1]]), np.ones((1, 2), bool), replan=2)
    # TCE_1 = (0² + 0² + 1² + 2²) / 4 = 1.25 (the ACC-style mean of norms would be √5 / 2, the sum over dims 2.5);
    # ACM over the executed 2 steps: √(1/4) at call 0, √((1 + 9 + 4) / 4) at call 1; TCE_0 = 0
    np.testing.assert_allclose(got[0], [[0.5, 0.0], [np.sqrt(3.5), 1.25]], rtol=1e-6)
    assert not actprobe.chunk_features(actions, np.array([[0, 5]]), np.ones((1, 2), bool), 2)[0, 1, 1]  # no overlap
    x = actprobe.inputs(got, np.ones((1, 2), bool), np.zeros(2), np.ones(2))
    np.testing.assert_allclose(x[0, :, 2], [0.0, 0.01])  # the call index / 100


def test_actprobe_lstm_conditioning_and_validation_by_hand():
    # one LSTM step with zero weights: the biases alone set the gates (PyTorch's order i, f, g, o)
    h = actprobe.HIDDEN
    pre = {"i": 0.0, "f": -30.0, "g": np.arctanh(0.6), "o": 0.0}
    p = {"w_ih": jnp.zeros((3, 4 * h)), "w_hh": jnp.zeros((h, 4 * h)), "b_hh": jnp.zeros(4 * h),
         "b_ih": jnp.concatenate([jnp.full(h, pre[k]) for k in "ifgo"])}
    h1, c1 = actprobe.lstm_step(p, (jnp.ones((1, h)), jnp.ones((1, h))), jnp.ones((1, 3)))
    np.testing.assert_allclose(c1, 0.5 * 0.6, rtol=1e-5)  # σ(f)·c ≈ 0 + σ(i)·tanh(g)
    np.testing.assert_allclose(h1, 0.5 * np.tanh(0.3), rtol=1e-5)  # σ(o)·tanh(c')
    # task vectors: one-hot over the fit tasks, an unseen task the uniform mixture, "none" zeros
    vec = actprobe.task_vectors([3, 1, 3], np.array([1, 3, 7]), "task")
    np.testing.assert_allclose(vec, [[1, 0], [0, 1], [0.5, 0.5]])
    assert not actprobe.task_vectors([3, 1], np.array([1, 7]), "none").any()
    # the validation AUC reads max_{t < c} p_t, c = min(⌈¼ T_max(task)⌉, T_i)
    np.testing.assert_array_equal(actprobe.taskmax_cutoffs(np.array([8, 10, 3, 2]), np.array([0, 0, 1, 0]), 0.25),
                                  [3, 3, 1, 2])
    auc = actprobe._roc_auc(jnp.array([0.1, 0.4, 0.4, 0.8]), jnp.array([0, 0, 1, 1]))
    assert float(auc) == pytest.approx(3.5 / 4)  # a tie counts ½
    assert float(actprobe._roc_auc(jnp.array([0.1, 0.4]), jnp.array([0, 0]))) == 0.5
    # the fit / validation split: per task and label, int(0.7 n) fit
    tasks, labels = np.array([0] * 5 + [1] * 3), np.array([0, 0, 0, 1, 1, 0, 0, 1])
    fit, val = actprobe.fit_val_split(tasks, labels, 0.7, seed=0)
    assert len(fit) == 2 + 1 + 1 + 0 and sorted(fit.tolist() + val.tolist()) == list(range(8))
    # the probability is causal: a later call's input does not change an earlier call's score
    params = actprobe.init_params(jax.random.PRNGKey(0), 2)
    x = jax.random.normal(jax.random.PRNGKey(1), (1, 4, 3))
    lang = jnp.array([[1.0, 0.0]])
    a, b = actprobe.forward(params, x, lang), actprobe.forward(params, x.at[0, 3].set(9.0), lang)
    np.testing.assert_allclose(a[0, :3], b[0, :3], rtol=1e-6)
    assert ((a > 0) & (a < 1)).all()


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
    "actprobe": (("chunks",), actprobe.score_grid_for(FAST_ACTPROBE)),
    "fiper_rnd": (("features",), fiper.score_grid_for("rnd")),
    "fiper_ace": (("samples",), fiper.score_grid_for("ace")),
    "fiper_ace_kde": (("samples",), fiper.score_grid_for("ace", "kde")),
    "fiper_and": (("features", "samples"), fiper.score_grid_for("and")),
    "tdqc": (("features",), tdqc.score_grid_for("features", FAST_TDQC)),
    "tdqc_tokens": (("tokens",), tdqc.score_grid_for("token_probs", FAST_TDQC)),
    "llmd_call": (("features",), llmd.score_grid_for(per_token=False)),
}


# FIPER's RND recipe counts epochs (250 at lr ≤ 1e-4, minibatches of 256 calls): 12 rollouts per task give one
# minibatch per epoch, too few steps to fit f, so the RND rows get more rollouts
PER_TASK = {"fiper_rnd": 40, "fiper_and": 40}


@pytest.mark.parametrize("key", sorted(SCORERS))
def test_planted_signal_is_found_and_random_labels_are_not(key):
    plant, score_grid = SCORERS[key]
    found = planted_batch(n_tasks=6, per_task=PER_TASK.get(key, 12), plant=plant, signal=2.0, seed=3)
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
    "fiper_rnd": ("test_fiper_rnd_score_is_the_l2_distance_and_stops_early",
                  "test_fiper_rolling_sums_and_quantile_threshold_by_hand"),
    "fiper_ace": ("test_fiper_histogram_ace_on_integrated_positions_by_hand",
                  "test_fiper_rolling_sums_and_quantile_threshold_by_hand"),
    "fiper": ("test_fiper_and_rule_needs_both_indicators", "test_fiper_and_score_is_positive_exactly_when_both_fire"),
    "fiper_ace_kde": ("test_fiper_kde_reading_window_threshold_and_ace_by_hand",),
    "tdqc": ("test_tdqc_lambda_return_by_hand",),
    "tdqc_tokens": ("test_tdqc_lambda_return_by_hand",),
    "acc": ("test_acc_averages_over_the_overlap_only",
            "test_acc_unstandardised_is_stac_single_and_no_overlap_scores_zero"),
    "llmd": ("test_llmd_pools_the_within_class_covariance", "test_llmd_tokens_from_a_concat_spec"),
    "llmd_call": ("test_llmd_pools_the_within_class_covariance",),
    "actprobe": ("test_actprobe_features_by_hand", "test_actprobe_lstm_conditioning_and_validation_by_hand"),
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
    # only TDQC's and ActProbe's scores are probabilities, so only their rows get a Brier score and ECE
    assert {b.key for b in registry.BASELINES if b.scores_are_probabilities} == {"tdqc", "tdqc_tokens", "actprobe"}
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
