"""The deployment-drift alarm: conformal p-values as a loop computes them, a martingale whose false-alarm rate on
exchangeable streams stays at most δ however long they run, an alarm on a planted shift, a change-point
procedure whose mean grows as n, the one-episode-at-a-time form giving the batch path, its files (a reference
of another detector and an edited state refused), and the label-free success rate on hand-computed counts."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import integrate

from safe_jax.method import drift


def _pvalues_loop(ref, z, theta):
    out, seen = [], list(ref)
    for zn, th in zip(z, theta, strict=True):
        above = sum(v > zn for v in seen)
        ties = sum(v == zn for v in seen) + 1
        out.append((above + th * ties) / (len(seen) + 1))
        seen.append(zn)
    return np.array(out)


def test_pvalues_are_the_online_conformal_rank_with_ties_smoothed():
    ref = np.array([0.1, 0.5, 0.5, 0.9], np.float32)
    z = np.array([0.5, 2.0, -1.0, 0.5], np.float32)
    key = jax.random.key(3)
    theta = np.array([float(jax.random.uniform(jax.random.fold_in(key, i))) for i in range(len(z))])
    got = np.asarray(drift.conformal_pvalues(ref, z, key))
    np.testing.assert_allclose(got, _pvalues_loop(ref, z, theta), rtol=1e-6)
    # by hand: 2.0 is above all 5 before it -> only its own tie: θ / 6; -1.0 is below all 6 -> (6 + θ) / 7
    np.testing.assert_allclose(got[1:3], [theta[1] / 6, (6 + theta[2]) / 7], rtol=1e-6)


def test_the_power_mixture_is_the_integral_over_epsilon():
    p = np.array([0.3, 0.02, 0.5, 0.1])
    for n in range(1, len(p) + 1):
        exact, _ = integrate.quad(lambda e, n=n: np.prod(e * p[:n] ** (e - 1)), 0, 1)
        assert float(drift.power_mixture(jnp.asarray(p, jnp.float32))[n - 1]) == pytest.approx(math.log(exact),
                                                                                                abs=2e-3)
    # a calibrator: ∫_x^1 f = 1 − (x − 1) / ln x, which tends to 1 (the rest of the mass sits below x, in log scale)
    x = 1e-8
    mass, _ = integrate.quad(lambda u: math.exp(float(drift.mixture_calibrator_log(math.exp(-u))) - u),
                             0, -math.log(x), limit=200)
    assert mass == pytest.approx(1 - (x - 1) / math.log(x), abs=5e-4)  # float32's log1p near p = 1


def _streams(key, n_streams, n_ref, n_dep, shift=0.0, change_at=None):
    k1, k2 = jax.random.split(key)
    ref = jax.random.normal(k1, (n_streams, n_ref))
    dep = jax.random.normal(k2, (n_streams, n_dep))
    start = 0 if change_at is None else change_at
    return ref, dep.at[:, start:].add(shift)


@pytest.mark.parametrize("delta", [0.01, 0.05])
def test_exchangeable_streams_alarm_at_most_delta_however_long(delta):
    n = 4000
    ref, dep = _streams(jax.random.key(0), n, 30, 300)
    keys = jax.random.split(jax.random.key(1), n)
    p = jax.vmap(drift.conformal_pvalues)(ref, dep, keys)
    assert abs(float(p.mean()) - 0.5) < 0.01  # uniform under exchangeability
    alarmed = np.asarray(drift.first_crossing(drift.power_mixture(p), 1.0 / delta)) >= 0
    k = int(alarmed.sum())
    # the share that ever alarms is at most δ within its binomial 99 % interval (normal approximation)
    assert k / n <= delta + 2.58 * math.sqrt(delta * (1 - delta) / n), (k, n)


def test_a_planted_shift_is_found_early():
    n = 200
    ref, dep = _streams(jax.random.key(5), n, 30, 200, shift=1.5)
    p = jax.vmap(drift.conformal_pvalues)(ref, dep, jax.random.split(jax.random.key(6), n))
    first = np.asarray(drift.first_crossing(drift.power_mixture(p), 100.0))
    assert (first >= 0).mean() > 0.95 and np.median(first[first >= 0]) < 40


def test_shiryaev_roberts_alarms_when_healthy_no_more_often_than_n_over_a():
    # R_n is a non-negative submartingale with E[R_n] = n, so P(max_{k≤n} R_k ≥ A) ≤ n / A (Doob)
    n, length, level = 4000, 50, 500.0
    ref, dep = _streams(jax.random.key(7), n, 30, length)
    p = jax.vmap(drift.conformal_pvalues)(ref, dep, jax.random.split(jax.random.key(8), n))
    share = float((np.asarray(drift.first_crossing(drift.shiryaev_roberts(p), level)) >= 0).mean())
    bound = length / level
    assert share <= bound + 2.58 * math.sqrt(bound * (1 - bound) / n), share


def test_shiryaev_roberts_alarms_soon_after_a_change():
    # a deployment healthy for 150 episodes, then shifted: the alarm comes after the change, within a few dozen
    ref, dep = _streams(jax.random.key(9), 200, 30, 300, shift=2.0, change_at=150)
    p = jax.vmap(drift.conformal_pvalues)(ref, dep, jax.random.split(jax.random.key(10), 200))
    first = np.asarray(drift.first_crossing(drift.shiryaev_roberts(p), 1000.0))
    after = first[first >= 150] - 150
    assert (first >= 150).mean() > 0.8 and np.median(after) < 30


def test_the_success_rate_inverts_the_flag_rate_through_the_calibrated_rates():
    # TPR 0.9, FPR 0.1, half the deployment flagged: (0.9 - 0.5) / (0.9 - 0.1) = 0.5
    sr = drift.success_rate_estimate(500, 1000, 900, 1000, 100, 1000)
    assert sr.undefined is None and sr.estimate == pytest.approx(0.5)
    assert sr.low < 0.5 < sr.high and sr.high - sr.low < 0.2
    small = drift.success_rate_estimate(25, 50, 45, 50, 5, 50)
    assert small.estimate == pytest.approx(0.5)
    assert small.high - small.low > sr.high - sr.low  # fewer calibration rollouts, a wider interval
    # ten of each cannot tell TPR 0.9 from FPR 0.1 with 95 % confidence: no interval, and it says why
    assert "overlap" in drift.success_rate_estimate(5, 10, 9, 10, 1, 10).undefined
    none = drift.success_rate_estimate(5, 10, 6, 10, 5, 10)
    assert none.undefined is not None and "overlap" in none.undefined and math.isnan(none.low)
    assert drift.success_rate_estimate(0, 0, 1, 1, 0, 1).undefined is not None


def test_alarm_rates_over_orderings_hold_delta_on_in_distribution_episodes_and_time_a_shift():
    from safe_jax.evaluation import drift_audit

    rng = np.random.default_rng(0)
    ref, same = rng.normal(size=60), rng.normal(size=150)
    healthy = drift_audit.alarm_rates(ref, same, deltas=(0.01, 0.05), num_orderings=2000, seed=1)
    for delta, share in zip(healthy.deltas, healthy.share, strict=True):
        assert share <= delta + 2.58 * math.sqrt(delta * (1 - delta) / 2000), (delta, share)
    shifted = drift_audit.alarm_rates(ref, rng.normal(size=150) + 1.5, deltas=(0.01,), num_orderings=200, seed=2)
    assert shifted.share[0] > 0.95
    median, q25, q75 = shifted.delay(0)
    assert 1 <= q25 <= median <= q75 < 60


def test_the_naive_windowed_test_alarms_by_hand_and_more_often_the_longer_it_runs():
    from safe_jax.evaluation import drift_audit

    # Binomial(5, 0.1): P(X >= 2) = 0.081 > 0.05 >= P(X >= 3) = 0.0086, so 3 flags in a window of 5 alarm
    flags = np.array([[0, 1, 1, 1, 0, 0], [1, 1, 0, 0, 0, 1], [0, 0, 0, 0, 1, 1]], bool)
    np.testing.assert_array_equal(drift_audit.windowed_binomial_alarms(flags, 0.1, window=5), [4, -1, -1])
    rng = np.random.default_rng(3)
    healthy = rng.random((2000, 800)) < 0.1  # in distribution: every episode flags with the calibrated rate
    share = [float((drift_audit.windowed_binomial_alarms(healthy[:, :n], 0.1, window=20) >= 0).mean())
             for n in (20, 100, 800)]
    assert share[0] <= 0.05 and share[0] < share[1] < share[2] and share[2] > 0.5, share


def test_one_episode_at_a_time_gives_the_batch_path():
    rng = np.random.default_rng(11)
    ref, z = rng.normal(size=25).astype(np.float32), (rng.normal(size=40) + 0.7).astype(np.float32)
    z[7] = z[3]  # a tie within the stream
    z[9] = ref[0]  # and one with the reference
    key = jax.random.key(4)
    p_batch = np.asarray(drift.conformal_pvalues(ref, z, key))
    s, p_one, log_m, log_sr = drift.stream_init(), [], [], []
    assert float(drift.stream_log_martingale(s)) == pytest.approx(0.0, abs=1e-6)  # M_0 = 1
    for n, zn in enumerate(z):
        p = drift.pvalue(np.concatenate([ref, z[:n]]), zn, drift.tie_break(key, n))
        s = drift.stream_update(s, p)
        p_one.append(float(p))
        log_m.append(float(drift.stream_log_martingale(s)))
        log_sr.append(float(s.log_sr))
    np.testing.assert_array_equal(np.asarray(p_one, np.float32), p_batch)  # the same draws, the same counts
    np.testing.assert_allclose(log_m, drift.power_mixture(p_batch), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(log_sr, drift.shiryaev_roberts(p_batch), rtol=1e-5, atol=1e-5)
    assert int(s.n) == len(z)


def _reference(**overrides):
    from safe_jax.method import drift_files as F

    kw = {"statistic": "max_score", "values": (0.1, 0.2, 0.3, 0.4),
          "counts": F.CalibrationCounts(tp=1, failures=2, fp=0, successes=2),
          "detector": F.DetectorIdentity(feature="f", alpha=0.1, band=(0.5, 0.6), content_sha256="ab" * 32)}
    return F.DriftReference(**{**kw, **overrides})


def test_drift_files_round_trip_and_refuse_what_does_not_fit(tmp_path):
    from safe_jax.method import drift_files as F

    ref = _reference()
    F.save_reference(tmp_path / "ref.json", ref)
    assert F.load_reference(tmp_path / "ref.json") == ref
    assert ref.detector.mismatch(ref.detector) is None
    other = dataclasses.replace(ref.detector, band=(0.5, 0.61))
    assert "band" in ref.detector.mismatch(other)
    assert "α" in ref.detector.mismatch(dataclasses.replace(ref.detector, alpha=0.2))
    bad = _reference(counts=F.CalibrationCounts(tp=3, failures=2, fp=0, successes=2))
    F.save_reference(tmp_path / "bad.json", bad)
    with pytest.raises(F.DriftFileError, match="do not fit"):
        F.load_reference(tmp_path / "bad.json")
    (tmp_path / "junk.json").write_text("{")
    with pytest.raises(F.DriftFileError, match="not a readable"):
        F.load_reference(tmp_path / "junk.json")
    # a state replays to its own path; an edited p-value no longer matches the recorded path: refused
    ps = [0.01, 0.2, 0.03]
    _, path = F.replay(ps)
    eps = tuple(F.Episode(statistic=1.0, flagged=False, p=p, log_martingale=m, log_sr=r)
                for p, (m, r) in zip(ps, path, strict=True))
    F.save_state(tmp_path / "state.json", F.DriftState(ref.sha256, 0.01, 0, eps))
    state, stream = F.load_state(tmp_path / "state.json")
    assert state.episodes == eps and int(stream.n) == 3
    edited = json.loads((tmp_path / "state.json").read_text())
    edited["episodes"][1]["p"] = 0.9
    (tmp_path / "state.json").write_text(json.dumps(edited))
    with pytest.raises(F.DriftFileError, match="episode 1"):
        F.load_state(tmp_path / "state.json")
