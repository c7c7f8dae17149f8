"""``safe-jax audit`` on a planted store: a deployment of the detector's own task distribution raises no alarm,
a deployment that has turned into failures does, and the label-free success rate lands near the true one;
a band-relative statistic without a reference the band never saw is refused in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from safe_jax.commands import main as cli
from safe_jax.rollouts import store as S
from safe_jax.rollouts import synthetic

FAST = ["--epochs", "40", "--lrs", "1e-3", "--l2s", "1e-2"]


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    root = tmp_path_factory.mktemp("audit")
    base = root / "base"
    synthetic.write_store(base, synthetic.SyntheticConfig(episodes_per_task=20, dim=8, min_task_len=8,
                                                          max_task_len=12, signal=2.0))
    assert cli.entry(["train", "--store", str(base), "--out", str(root / "det"), *FAST]) == 0
    # a deployment whose episodes all fail: every failure of the base store, as a store of its own
    w = S.RolloutWriter(root / "failing")
    for rec in S.read_manifest(base):
        if not rec["success"]:
            meta, arrays = S.read_episode(S.episode_path(base, rec["key"]))
            w.write_episode(meta, arrays)
    return root


def _audit(root, store, out, *extra):
    assert cli.entry(["audit", "--detector", str(root / "det"), "--store", str(store), "--out", str(out),
                      "--orderings", "200", *extra]) == 0
    return json.loads((out / "audit.json").read_text())


def test_a_deployment_turned_to_failures_alarms_and_its_success_rate_is_estimated(planted, tmp_path):
    res = _audit(planted, planted / "failing", tmp_path / "a")
    n = res["stream"]["episodes"]
    assert n == len(S.read_manifest(planted / "failing")) and len(res["martingale"]["log_path"]) == n
    assert len(res["stream"]["statistic"]) == len(res["stream"]["flagged"]) == n and all(res["stream"]["failed"])
    assert res["martingale"]["first_alarm"]["0.05"] is not None
    assert res["orderings"]["share_alarmed"][1] > 0.9  # δ = 0.05, over 200 orderings
    sr = res["success_rate"]
    assert sr["true"] == 0.0 and sr["low"] <= 0.15 and sr["estimate"] <= 0.15
    assert (tmp_path / "a" / "audit.png").stat().st_size > 0


def test_the_detectors_own_unseen_tasks_are_audited_against_its_eval_seen_episodes(planted, tmp_path):
    res = _audit(planted, planted / "base", tmp_path / "b")
    assert res["reference"]["episodes"] > 0 and res["stream"]["episodes"] > 0
    sr = res["success_rate"]
    assert sr["undefined"] is not None or sr["low"] <= sr["true"] + 0.25  # near the truth, or says why not
    assert np.isfinite(res["martingale"]["log_path"]).all()


def test_a_band_relative_statistic_needs_a_reference_the_band_never_saw(planted, tmp_path, capsys):
    rc = cli.entry(["audit", "--detector", str(planted / "det"), "--store", str(planted / "base"),
                    "--out", str(tmp_path / "c"), "--statistic", "margin"])
    err = capsys.readouterr().err
    assert rc != 0 and "needs --reference-store" in err and "Traceback" not in err
    assert not (tmp_path / "c").exists()


def test_the_reference_a_server_watches_against_is_the_audits_own(planted, tmp_path):
    from safe_jax.method import drift_files, monitor

    res = _audit(planted, planted / "failing", tmp_path / "d")
    ref = drift_files.load_reference(tmp_path / "d" / drift_files.REFERENCE_NAME)
    assert len(ref.values) == res["reference"]["episodes"] and ref.statistic == "max_score"
    c = ref.counts
    assert c.failures + c.successes == len(ref.values) and 0 < c.tp <= c.failures and c.fp <= c.successes
    served = monitor.load_monitor(planted / "det")
    assert ref.detector.mismatch(drift_files.DetectorIdentity.of(served)) is None
    assert ref.detector.content_sha256 == served.content_sha256 != ""


def test_fresh_episodes_of_the_calibrated_tasks_are_an_in_distribution_stream(tmp_path, capsys):
    from safe_jax.method import checkpoint

    # one deployment, drawn twice: episodes 0-19 of every task train and calibrate, 20-39 come later
    home, fresh = S.RolloutWriter(tmp_path / "home"), S.RolloutWriter(tmp_path / "fresh")
    for meta, arrays in synthetic.generate(synthetic.SyntheticConfig(episodes_per_task=40, dim=8, min_task_len=8,
                                                                     max_task_len=12, signal=2.0)):
        (home if meta["episode_index"] < 20 else fresh).write_episode(meta, arrays)
    det = tmp_path / "det"
    assert cli.entry(["train", "--store", str(tmp_path / "home"), "--out", str(det), *FAST]) == 0
    seen = set(checkpoint.load_detector(det).meta["split"]["seen_tasks"])
    out = tmp_path / "e"
    assert cli.entry(["audit", "--detector", str(det), "--store", str(tmp_path / "fresh"), "--out", str(out),
                      "--orderings", "200", "--tasks", "seen"]) == 0
    res = json.loads((out / "audit.json").read_text())
    fresh_tasks = [r["task_id"] for r in S.read_manifest(tmp_path / "fresh")]
    assert res["stream"]["tasks"] == "seen" and res["stream"]["episodes"] == sum(t in seen for t in fresh_tasks)
    assert 0 < res["stream"]["episodes"] < len(fresh_tasks)  # exactly the calibrated tasks' later episodes
    assert res["orderings"]["share_alarmed"][1] <= 0.15  # exchangeable with the reference: δ = 0.05 holds
    # on the detector's own store the seen tasks' episodes trained and calibrated it: refused in one line
    rc = cli.entry(["audit", "--detector", str(det), "--store", str(tmp_path / "home"), "--out", str(tmp_path / "f"),
                    "--tasks", "seen"])
    err = capsys.readouterr().err
    assert rc != 0 and "--tasks seen" in err and "its seen tasks' episodes trained" in err and "Traceback" not in err
