"""--on-flag: report is today's reply bit for bit; resample scores K candidates from one detector state and
sends the chosen one; halt says so and holds; the refusals are one line."""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("openpi")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from openpi_hooks.models import candidates as candidate_lib  # noqa: E402
from openpi_hooks.models import features as hook_features  # noqa: E402
from openpi_hooks.serving import serve as serve_cli  # noqa: E402
from openpi_hooks.serving.on_flag import OnFlagConfig, libero_hold  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.method import acting  # noqa: E402
from safe_jax.method import monitor as monitor_lib  # noqa: E402
from safe_jax.shared import wire  # noqa: E402
from safe_jax.shared.errors import ConfigError  # noqa: E402

pytestmark = pytest.mark.openpi

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
CALLS = 6  # past the shared detectors' 4-call band: the MLP detector flags there


def _episode(policy, episode_id="ep", calls=CALLS, seed0=0):
    return [policy.infer({**tiny.libero_example(seed0 + i), wire.EPISODE_ID: episode_id,
                          wire.RETURN_FEATURES: True}) for i in range(calls)]


# ----------------------------------------------------------------------------- report


def test_report_replies_are_bit_identical_to_the_policy_without_on_flag(base_policy, monitor):
    today = _episode(MonitoredPolicy(base_policy, monitor=monitor))
    report = _episode(MonitoredPolicy(base_policy, monitor=monitor, on_flag=OnFlagConfig(mode="report")))
    assert any(bool(r[wire.FLAG]) for r in today) and not all(bool(r[wire.FLAG]) for r in today)
    for want, got in zip(today, report, strict=True):
        assert sorted(got) == sorted(want)
        assert not {wire.ACTING_CHOSEN, wire.ACTING_SCORES, wire.HALT, wire.HOLD_ACTION} & set(got)
        for key in want:
            if key == "policy_timing":  # a wall-clock time
                continue
            assert type(got[key]) is type(want[key]), key
            np.testing.assert_array_equal(np.asarray(got[key]), np.asarray(want[key]), err_msg=key)
            assert np.asarray(got[key]).dtype == np.asarray(want[key]).dtype, key


# ----------------------------------------------------------------------------- resample


@pytest.fixture(scope="module")
def lowest(base_policy, lstm_monitor):
    return MonitoredPolicy(base_policy, monitor=lstm_monitor,
                           on_flag=OnFlagConfig(mode="resample", candidates=4, rule="lowest_score"))


def test_chosen_score_is_the_offline_score_of_the_chosen_feature(lowest, lstm_monitor):
    replies = _episode(lowest, "offline")
    chosen_features = np.stack([r[wire.feature_key(FEATURE)] for r in replies])
    offline = monitor_lib.run_stream(lstm_monitor, chosen_features)
    got = np.array([r[wire.SCORE] for r in replies])
    np.testing.assert_allclose(got, np.asarray(offline["score"]), rtol=1e-5, atol=1e-6)
    for r in replies:
        scores = r[wire.ACTING_SCORES]
        assert scores.shape == (4,) and scores.dtype == np.float32 and r[wire.ACTING_CHOSEN].dtype == np.int32
        assert int(r[wire.ACTING_CHOSEN]) == int(np.argmin(scores))
        assert scores[int(r[wire.ACTING_CHOSEN])] == r[wire.SCORE]
    assert [int(r[wire.STEP]) for r in replies] == list(range(CALLS))
    assert len({int(r[wire.ACTING_CHOSEN]) for r in replies}) > 1  # the choice does depend on the call


def test_candidates_do_not_advance_each_others_state(lowest, lstm_monitor):
    """After two calls the session's state is the detector stepped on the two chosen features only."""
    session = lowest.new_session()
    features = []
    for i in range(2):
        reply = lowest.infer({**tiny.libero_example(10 + i), wire.RETURN_FEATURES: True}, session=session)
        features.append(reply[wire.feature_key(FEATURE)])
    state = lstm_monitor.init_state()
    for x in features:
        state, _ = lstm_monitor.step(lstm_monitor.params, state, x)
    for want, got in zip(jax.tree.leaves(state), jax.tree.leaves(session.state), strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    assert int(session.state["t"]) == 2  # one step per call, not one per candidate


def test_a_resampling_server_passes_the_start_up_self_check(lowest):
    from openpi_hooks.serving import self_check

    rng = lowest.rng
    self_check.run(lowest, tiny.libero_example(0))  # compares the plain sampler the candidates are drawn with
    assert lowest.rng is rng


def test_score_candidates_steps_each_from_the_same_state(lstm_monitor):
    state = lstm_monitor.init_state()
    state, _ = lstm_monitor.step(lstm_monitor.params, state, jnp.ones(64))
    xs = jax.random.normal(jax.random.key(0), (3, 64)).at[1, 0].set(jnp.nan)
    scored = acting.score_candidates(lstm_monitor, lstm_monitor.params, state, xs, flag_on_error=True)
    for j in (0, 2):
        want_state, want = lstm_monitor.step(lstm_monitor.params, state, xs[j])
        np.testing.assert_allclose(scored.metrics["score"][j], want["score"], rtol=1e-6)
        # float32 rounding only: the vmapped step's matmuls reduce in another order than the single step's
        # (1e-7 absolute on this AMD EPYC's near-zero LSTM cells); a state advanced from another candidate
        # differs by about 0.1
        for a, b in zip(jax.tree.leaves(acting.take(scored.states, j)), jax.tree.leaves(want_state), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    # the non-finite candidate: NaN score, flagged as an error, its state not advanced, never chosen
    assert np.isnan(scored.metrics["score"][1]) and bool(scored.metrics["flag"][1])
    for a, b in zip(jax.tree.leaves(acting.take(scored.states, 1)), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)
    for rule in acting.RESAMPLE_RULES:
        assert int(acting.select_candidate(rule, scored)) != 1


def test_rules_on_known_scores(monitor):
    def scored(scores, *, flag0):
        k = len(scores)
        metrics = {"score": jnp.asarray(scores, jnp.float32), "flag": jnp.asarray([flag0] + [False] * (k - 1)),
                   "valid": jnp.ones(k, bool), "finite": jnp.ones(k, bool)}
        return acting.ScoredCandidates(states=None, metrics=metrics)

    assert int(acting.select_candidate("lowest_score", scored([0.5, 0.2, 0.3], flag0=False))) == 1
    assert int(acting.select_candidate("lowest_increment", scored([0.5, 0.2, 0.3], flag0=False))) == 1
    assert int(acting.select_candidate("only_if_flagged", scored([0.5, 0.2, 0.3], flag0=False))) == 0
    assert int(acting.select_candidate("only_if_flagged", scored([0.5, 0.2, 0.3], flag0=True))) == 1


def test_only_if_flagged_keeps_the_plain_chunk_until_it_would_flag(base_policy, monitor):
    policy = MonitoredPolicy(base_policy, monitor=monitor,
                             on_flag=OnFlagConfig(mode="resample", candidates=3, rule="only_if_flagged"))
    replies = _episode(policy, "flagged", calls=CALLS + 2)
    kept = swapped = 0
    for r in replies:
        scores, chosen = r[wire.ACTING_SCORES], int(r[wire.ACTING_CHOSEN])
        if scores[0] < r[wire.THRESHOLD]:
            assert chosen == 0
            kept += 1
        else:
            assert chosen == int(np.argmin(scores))
            swapped += 1
    assert kept and swapped
    assert policy.metadata[wire.META_ON_FLAG] == {"mode": "resample", "candidates": 3, "rule": "only_if_flagged",
                                                  "hold": False}


@pytest.mark.parametrize("flow_model", ["pi0", "pi05"])
def test_candidate_zero_is_the_plain_draw(flow_model, request):
    """Candidate 0 is drawn with the call's own key: the plain sampler's chunk, up to batched rounding."""
    import flax.nnx as nnx

    model, cfg, state, hook = request.getfixturevalue(flow_model)
    graphdef = nnx.split(model)[0]
    kind = hook_features.model_kind(model)
    observation = tiny.fake_observation(cfg, seed=2)
    rng = jax.random.key(3)
    run = jax.jit(lambda st, r, o: candidate_lib.sample_candidates(kind, nnx.merge(graphdef, st), r, o, 3,
                                                                   {"num_steps": 10}))
    plain, _ = hook(state, rng, observation)
    actions_k, raw_k = run(state, rng, observation)
    np.testing.assert_allclose(np.asarray(actions_k[0]), np.asarray(plain), rtol=1e-5, atol=1e-5)
    assert not np.allclose(np.asarray(actions_k[1]), np.asarray(actions_k[0]))
    assert actions_k.shape[0] == raw_k["pre_velocity"].shape[0] == 3


# ----------------------------------------------------------------------------- halt


@pytest.fixture(scope="module")
def halting(base_policy, monitor):
    return MonitoredPolicy(base_policy, monitor=monitor, on_flag=OnFlagConfig(mode="halt"))


def test_halt_from_the_first_flag_with_the_hold_action_logged_once_per_episode(halting, caplog):
    with caplog.at_level(logging.WARNING, logger="openpi_hooks.serving.on_flag"):
        first = _episode(halting, "h1", calls=CALLS + 1)
        second = _episode(halting, "h2", calls=CALLS + 1)
    for replies in (first, second):
        flags = [bool(r[wire.FLAG]) for r in replies]
        assert any(flags)
        at = flags.index(True)
        assert [bool(r[wire.HALT]) for r in replies] == [False] * at + [True] * (len(replies) - at)
        assert all(wire.HOLD_ACTION not in r for r in replies[:at])
        for i in range(at, len(replies)):  # the server keeps serving a client that goes on
            hold = replies[i][wire.HOLD_ACTION]
            assert hold.shape == replies[i]["actions"].shape == (10, 7) and hold.dtype == np.float32
            np.testing.assert_array_equal(hold, libero_hold(replies[i - 1]["actions"][0] if i else None, 10))
            assert (hold[:, :6] == 0).all()
    halts = [r for r in caplog.records if "halted" in r.getMessage()]
    assert len(halts) == 2 and "episode 0" in halts[0].getMessage() and "episode 1" in halts[1].getMessage()
    assert halting.metadata[wire.META_ON_FLAG]["hold"] is True


def test_libero_hold_keeps_the_gripper_and_opens_without_a_previous_action():
    hold = libero_hold(np.array([0.3, -0.2, 0.1, 0.0, 0.0, 0.5, 1.0]), 4)
    assert hold.shape == (4, 7) and (hold[:, :6] == 0).all() and (hold[:, 6] == 1.0).all()
    assert (libero_hold(None, 2)[:, 6] == -1.0).all()


def test_the_collector_ends_a_halted_episode_and_labels_it(halting, tmp_path):
    from libero_runner.collection.collect import CollectArgs, collect
    from libero_runner.collection.policies import PolicySpec
    from safe_jax.rollouts import store

    args = CollectArgs(out=tmp_path, suite="fake", sim="fake", policy=PolicySpec(url="unused"),
                       tasks="0", episodes="0", episodes_per_task=1, max_steps=60, quiet=True)
    collect(args, policy=halting)
    (rec,) = store.read_manifest(tmp_path)
    meta, arrays = store.read_episode(tmp_path / "episodes" / f"{rec['key']}.npz")
    assert rec["error"] is None and rec["success"] is False
    flags = arrays["monitor/flag"]
    assert rec["halted_at_call"] == len(flags) - 1 == int(np.argmax(flags))  # the first flag is the last call
    assert arrays["acting/halt"].tolist() == [False] * (len(flags) - 1) + [True]
    assert rec["halted_at_env_step"] == int(arrays["env_step"][-1])


# ----------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("argv, needle", [
    (["--on-flag", "resample", "--candidates", "0"], "--candidates K >= 2"),
    (["--on-flag", "resample", "--candidates", "1"], "--candidates K >= 2"),
    (["--on-flag", "halt"], "needs --detector"),
    (["--candidates", "3"], "only for --on-flag resample"),
])
def test_bad_on_flag_options_are_one_line_errors(argv, needle, capsys):
    assert serve_cli.main([*argv, "policy:tiny"]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err


def test_a_greedy_pi0_fast_cannot_resample():
    base = tiny.make_tiny_libero_policy("pi0_fast", seed=0)
    width = hook_features.feature_width(base._model)
    fast_monitor = monitor_lib.Monitor.random("pi0fast/pre_logits:token=mean", width, seed=0, hidden=8)
    with pytest.raises(ConfigError, match="greedily") as e:
        MonitoredPolicy(base, monitor=fast_monitor, on_flag=OnFlagConfig(mode="resample", candidates=3))
    assert "\n" not in str(e.value)


def test_the_in_process_collector_takes_the_same_options():
    from libero_runner.collection.policies import PolicySpec, make_policy

    with pytest.raises(ConfigError, match="--candidates K >= 2"):
        make_policy(PolicySpec(url="tiny:pi0", on_flag="resample", candidates=0))
    with pytest.raises(ConfigError, match="needs --detector"):
        make_policy(PolicySpec(url="tiny:pi0", on_flag="halt"))
