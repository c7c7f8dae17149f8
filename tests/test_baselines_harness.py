"""The evaluation harness: protocol (select on eval-seen, report eval-unseen), the Table-1
report (markdown + JSON + CP plot), and "–" for methods the data does not support."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from safe_jax import metrics, splits
from safe_jax.baselines import harness, planted, registry
from safe_jax.baselines.learned_ood import OODConfig

FAST = registry.BaselineOptions(ood=OODConfig(steps=100, hidden=32, batch_size=64), kmeans_iters=10)


@pytest.fixture(scope="module")
def batch():
    return planted.planted_batch(n_tasks=10, per_task=10, signal=1.0)


@pytest.fixture(scope="module")
def full_run(batch):
    return harness.run_baselines(batch, seeds=(0, 1), methods="all", options=FAST, log=None)


def test_full_run_reports_every_row(full_run, tmp_path):
    rows = full_run["methods"]
    assert list(rows) == [b.key for b in registry.BASELINES]
    assert all(r["applies"] for r in rows.values())
    table = harness.format_table(full_run)
    for b in registry.BASELINES:
        assert f"| {b.name}" in table
        row = rows[b.key]
        assert len(row["per_seed"]) == 2 and row["seen"]["n"] == 2
        assert 0.0 <= row["seen"]["mean"] <= 1.0 and 0.0 <= row["unseen"]["mean"] <= 1.0
        # the selected config is one of the method's grid points (+ cumsum where searched)
        for r in row["per_seed"]:
            assert set(r["config"]) == set(b.full_grid)
            assert r["n_configs"] == len(r["grid_seen_auc"])
            assert r["seen_auc"] == max(g["auc"] for g in r["grid_seen_auc"])
    # every signal is planted; (per-method strength is tested in test_baselines_planted.py)
    assert max(r["seen"]["mean"] for r in rows.values()) > 0.9
    paths = harness.save_report(full_run, tmp_path)
    loaded = json.loads(paths["json"].read_text())
    assert loaded["methods"]["stac"]["cp"]["alphas"] == pytest.approx(list(harness.DEFAULT_ALPHAS))
    assert paths["plot"].stat().st_size > 10_000
    assert paths["table"].read_text() == table


def test_cp_curves_are_valid_rates(full_run):
    for key, row in full_run["methods"].items():
        cp = row["cp"]
        assert len(cp["bal_acc"]) == len(harness.DEFAULT_ALPHAS)
        for k in ("tpr", "tnr", "bal_acc", "t_det"):
            v = np.asarray(cp[k])
            assert ((v >= 0) & (v <= 1)).all(), (key, k, v)
        np.testing.assert_allclose(cp["bal_acc"], 0.5 * (np.asarray(cp["tpr"]) + np.asarray(cp["tnr"])), atol=1e-6)


def test_inapplicable_methods_are_dashes_not_crashes(batch):
    """Features only (π0-like: no tokens, no samples) and one-step chunks (OpenVLA-like)."""
    one_step = {"actions": batch.extras["actions"][:, :, :1]}
    bare = dataclasses.replace(batch, extras=one_step)
    res = harness.run_baselines(bare, seeds=(0,), methods="max_prob,action_var,trans_var,stac,stac_single,mahalanobis",
                                options=FAST, log=None)
    rows = res["methods"]
    assert rows["mahalanobis"]["applies"]
    for key in ("max_prob", "action_var", "trans_var", "stac", "stac_single"):
        assert not rows[key]["applies"] and rows[key]["reason"]
    assert "do not overlap" in rows["stac_single"]["reason"]
    table = harness.format_table(res)
    assert "| Token Unc. | Max prob. | – | – |" in table
    assert "Not applicable to this data:" in table
    # without env_steps the chunk overlap is unknown
    assert "env_steps" in registry.BY_KEY["stac_single"].why_not(dataclasses.replace(batch, env_steps=None))
    # 6-D actions: the grouped variances do not apply, the total one still does
    six = dataclasses.replace(batch, extras={"samples/actions": batch.extras["samples/actions"][..., :6]})
    assert registry.BY_KEY["action_var"].applies(six) and not registry.BY_KEY["rot_var"].applies(six)


def test_config_is_selected_on_seen_and_reported_on_unseen(batch):
    """Config 'seen_only' ranks seen rollouts perfectly and unseen ones backwards; 'unseen_only'
    the reverse. The protocol must pick 'seen_only' and report its (bad) unseen AUC."""
    sp = splits.task_split(batch.task_ids, 0)

    def score_grid(train, evals, opts):
        seen, unseen = evals

        def const(b, sign):
            return (sign * (2.0 * b.labels - 1.0))[:, None] * np.ones(b.mask.shape, np.float32) * b.mask

        return [({"which": "unseen_only"}, [const(seen, -1), const(unseen, 1)]),
                ({"which": "seen_only"}, [const(seen, 1), const(unseen, -1)])]

    fake = registry.Baseline("fake", "Fake", "Test", {"which": ("seen_only", "unseen_only")}, False, False, False,
                             lambda b: None, score_grid)
    t_task = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    r = harness.evaluate_method(fake, {"f": batch}, sp, t_task, (0.1,), FAST)
    assert r["config"] == {"which": "seen_only"}
    assert r["seen_auc"] == pytest.approx(1.0) and r["unseen_auc"] == pytest.approx(0.0)


def test_feature_grid_and_consistency_check(batch):
    other = dataclasses.replace(batch, features=batch.features[..., ::-1].copy(), feature_name="other")
    res = harness.run_baselines({"a": batch, "b": other}, seeds=(0,), methods=["mahalanobis", "max_prob"],
                                options=FAST, log=None)
    assert res["methods"]["mahalanobis"]["per_seed"][0]["n_configs"] == 4  # 2 features x cumsum
    assert res["methods"]["mahalanobis"]["per_seed"][0]["config"]["feature"] in ("a", "b")
    assert "feature" not in res["methods"]["max_prob"]["per_seed"][0]["config"]  # does not use features
    shuffled = batch.subset(np.arange(batch.num)[::-1])
    with pytest.raises(ValueError, match="same rollouts"):
        harness.run_baselines({"a": batch, "b": shuffled}, seeds=(0,), methods="mahalanobis", log=None)


def test_unknown_method_is_a_clear_error(batch):
    with pytest.raises(ValueError, match="unknown baseline"):
        harness.run_baselines(batch, seeds=(0,), methods="mahalanobis,nope", log=None)


def test_add_rows_puts_another_detector_in_the_table(full_run):
    res = dict(full_run, methods=dict(full_run["methods"]))
    harness.add_rows(res, "safe_mlp", "SAFE-MLP", "SAFE (Ours)",
                     [{"seen_auc": 0.9, "unseen_auc": 0.8}, {"seen_auc": 0.7, "unseen_auc": 0.6}])
    table = harness.format_table(res)
    assert "| SAFE (Ours) | SAFE-MLP | 80.00 ± 10.00 | 70.00 ± 10.00 |" in table


def test_cli_on_a_store(tmp_path):
    """Store round trip: two features, token stats but no samples -> sample rows are '–'."""
    from safe_jax.baselines import cli
    from safe_jax.store import RolloutWriter

    b = planted.planted_batch(n_tasks=5, per_task=8, t_min=6, t_max=9, dim=4)
    w = RolloutWriter(tmp_path / "store")
    for i in range(b.num):
        n = int(b.lengths[i])
        arrays = {
            "env_step": b.env_steps[i, :n],
            "actions": b.extras["actions"][i, :n],
            "feature/a:token=mean": b.features[i, :n],
            "feature/a:token=last": b.features[i, :n, ::-1],
            "token/logprob": b.extras["token/logprob"][i, :n],
            "token/entropy": b.extras["token/entropy"][i, :n],
        }
        meta = {"task_id": int(b.task_ids[i]), "task_name": "t", "instruction": "i", "episode_index": i,
                "init_state_index": 0, "success": bool(b.labels[i] == 0), "seed": 0}
        w.write_episode(meta, arrays)
    assert cli.extras_in_every_episode(tmp_path / "store") == ["token/logprob", "token/entropy", "actions"]
    res = cli.main(["--store", str(tmp_path / "store"), "--out", str(tmp_path / "out"), "--seeds", "0",
                    "--methods", "mahalanobis,max_prob,action_var,stac_single"])
    assert res["features"] == ["a:token=last", "a:token=mean"]
    assert res["methods"]["max_prob"]["applies"] and res["methods"]["stac_single"]["applies"]
    assert not res["methods"]["action_var"]["applies"]
    assert res["methods"]["mahalanobis"]["per_seed"][0]["n_configs"] == 4
    assert (tmp_path / "out" / "table.md").read_text().count("| – | – |") == 1


def test_report_rows_feed_the_safe_report_table(full_run, batch):
    from safe_jax import report

    bare = dataclasses.replace(batch, extras={})
    res = harness.run_baselines(bare, seeds=(0,), methods="max_prob,knn_cosine", alpha=0.15, options=FAST, log=None)
    rows = harness.report_rows(res, alpha=0.15)
    assert set(rows) == {"Max prob.", "Cosine dist. k-NN"}
    table = report.markdown_table(rows, alpha=0.15, data_note="")
    assert "| Max prob. | – | – |" in table
    knn = rows["Cosine dist. k-NN"]["summary"]
    assert knn["auc_seen"]["n"] == 1 and "cp_unseen_bal_acc@0.15" in knn
    assert 0.15 in res["alphas"] or any(abs(a - 0.15) < 1e-9 for a in res["alphas"])
