"""A detector whose weights or band are NaN/inf must not monitor silently: refused at load (see
test_data_safety_checkpoint), and a non-finite score or threshold at run time is reported through
the monitor's error path (``valid`` False; the policy's ``safe/error`` and ``--on-monitor-error``)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from safe_jax.method import monitor as M

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"


def _poisoned(kind: str, part: str, dim: int = 8) -> M.Monitor:
    m = M.Monitor.random(FEATURE, dim, kind=kind, seed=1, band_len=4, hidden=16)
    params = dict(m.params)
    if part == "weights":
        params["detector"] = jax.tree.map(lambda v: v * jnp.nan, params["detector"])
    else:
        params["band"] = params["band"].at[1].set(jnp.inf)
    return dataclasses.replace(m, params=params)


@pytest.mark.parametrize("kind", ["mlp", "lstm"])
def test_a_nan_score_is_not_a_quiet_no_flag(kind):
    m = _poisoned(kind, "weights")
    step = jax.jit(m.step)
    state, out = step(m.params, m.init_state(), jnp.ones(8))
    assert np.isnan(out["score"]) and not bool(out["valid"]) and not bool(out["flag"])
    assert int(state["t"]) == 0  # the bad call did not advance the detector


def test_an_inf_threshold_is_reported_and_does_not_poison_later_calls():
    m = _poisoned("mlp", "band")
    state = m.init_state()
    valid = []
    for _ in range(3):
        state, out = m.step(m.params, state, jnp.ones(8))
        valid.append(bool(out["valid"]))
    # call 0 uses band[0] (fine), call 1 band[1] = inf: reported, state kept, so call 2 retries step 1
    assert valid == [True, False, False] and int(state["t"]) == 1
    healthy = M.Monitor.random(FEATURE, 8, kind="mlp", seed=1, band_len=4, hidden=16)
    _, out = healthy.step(healthy.params, healthy.init_state(), jnp.ones(8))
    assert bool(out["valid"])


@pytest.mark.openpi
def test_the_policy_reports_a_nan_detector_through_safe_error():
    pytest.importorskip("openpi")
    from openpi_hooks.serving.policy import MonitoredPolicy
    from openpi_hooks.small_models import tiny

    base = tiny.make_tiny_libero_policy("pi0", seed=0)
    dim = 64  # the tiny π0's pre_velocity width
    # Before: safe/score NaN, safe/error "", safe/flag False even under on_monitor_error="flag".
    # (The "ignore" branch is the same code path as for a NaN feature, tested in test_openpi_serving.)
    policy = MonitoredPolicy(base, monitor=_poisoned("lstm", "weights", dim), on_monitor_error="flag")
    out = policy.infer(tiny.libero_example(0))
    assert out["actions"].shape == (10, 7)
    assert "NaN/inf" in out["safe/error"], out["safe/error"]
    assert np.isnan(out["safe/score"]) and bool(out["safe/flag"]) is True
    assert int(policy.infer(tiny.libero_example(1))["safe/step"]) == 0  # the detector did not advance
