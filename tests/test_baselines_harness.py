"""The evaluation harness: protocol (select on eval-seen, report eval-unseen), the Table-1
report (markdown + JSON + CP plot), and "–" for methods the data does not support."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from safe_jax.baselines import harness, registry
from safe_jax.baselines.learned_ood import OODConfig
from safe_jax.evaluation import metrics, splits
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import DEFAULT_ALPHAS
from safe_jax.evaluation.seed_results import SeedResult
from safe_jax.method import conformal
from safe_jax.reports.baselines_report import format_table, save_report
from tests import planted
from tests.baseline_rows import add_rows, evaluate_method

FAST = registry.BaselineOptions(ood=OODConfig(steps=100, hidden=32, batch_size=64), kmeans_iters=10)


@pytest.fixture(scope="module")
def batch():
    return planted.planted_batch(n_tasks=10, per_task=10, signal=1.0)


@pytest.fixture(scope="module")
def full_run(batch):
    return harness.run_baselines(batch, seeds=(0, 1), methods="all", options=FAST, log=None)


def test_full_run_reports_every_row(full_run, tmp_path):
    rows = full_run.methods
    assert list(rows) == [b.key for b in registry.BASELINES]
    # every row applies but per-token LLMD: the planted feature is one vector per call, and its row says so
    assert all(r.applies for k, r in rows.items() if k != "llmd") and "no per-token features" in rows["llmd"].reason
    table = format_table(full_run)
    for b in registry.BASELINES:
        assert f"| {b.name}" in table
        row = rows[b.key]
        if not row.applies:
            continue
        assert len(row.per_seed) == 2 and row.summary.auc_seen.n == 2
        assert 0.0 <= row.summary.auc_seen.mean <= 1.0 and 0.0 <= row.summary.auc_unseen.mean <= 1.0
        # the selected config is one of the method's grid points (+ cumsum where searched)
        for r in row.per_seed:
            assert set(r.config) == set(b.full_grid)
            assert r.auc_seen == max(g.auc_seen for g in r.grid_auc_seen)
    # every signal is planted; (per-method strength is tested in test_baselines_planted.py)
    assert max(r.summary.auc_seen.mean for r in rows.values()) > 0.9
    paths = save_report(full_run, tmp_path)
    loaded = json.loads(paths["json"].read_text())
    stac = loaded["methods"]["stac"]
    assert stac["cp_unseen_curve"]["alphas"] == pytest.approx(list(DEFAULT_ALPHAS))
    assert stac["summary"]["auc_unseen"]["mean"] == pytest.approx(rows["stac"].summary.auc_unseen.mean)
    assert [p["auc_seen"] for p in stac["per_seed"]] == [p.auc_seen for p in rows["stac"].per_seed]
    assert stac["per_seed"][0]["n_configs"] == len(rows["stac"].per_seed[0].grid_auc_seen) == 2  # cumsum on/off
    assert paths["plot"].stat().st_size > 10_000
    assert paths["table"].read_text() == table


def test_cp_curves_are_valid_rates(full_run):
    for key, row in full_run.methods.items():
        if not row.applies:  # per-token LLMD on the planted feature (see test_full_run_reports_every_row)
            continue
        mean, _ = row.cp_unseen_curve()
        assert mean.alphas == pytest.approx(DEFAULT_ALPHAS)
        for k in ("tpr", "tnr", "bal_acc", "t_det"):
            v = np.asarray(getattr(mean, k))
            assert ((v >= 0) & (v <= 1)).all(), (key, k, v)


def _numpy_cp_rates(scores, lengths, labels, band):
    """TPR / TNR / bal-acc / T-det under one band, by loops: flag at the first t with s_t > band(t) (the paper's rule)
    (the band's last value past its end); T-det = (first flag + 1) / length, 1 if never flagged."""
    flagged, rel = [], []
    for s, n in zip(scores, lengths, strict=True):
        b = band[np.minimum(np.arange(n), len(band) - 1)]
        hits = np.flatnonzero(s[:n] > b)
        flagged.append(hits.size > 0)
        rel.append((hits[0] + 1) / n if hits.size else 1.0)
    flagged, rel, fail = np.asarray(flagged), np.asarray(rel), labels == 1
    tpr, tnr = flagged[fail].mean(), (~flagged[~fail]).mean()
    return {"tpr": tpr, "tnr": tnr, "bal_acc": (tpr + tnr) / 2, "t_det": rel[fail].mean()}


def test_cp_is_calibrated_on_eval_seen_successes_and_measured_on_eval_unseen(batch):
    """The harness's CP rates for a known score against a loop-by-loop recomputation: a band
    calibrated on other rollouts (all of eval-seen, or eval-unseen) gives different rates. On the
    split rule this was written on ('rng_choice'): this fixture's paper split 0 is degenerate for the
    known score at α = 0.1 (TPR 0, TNR 1), which could not tell bands apart."""
    sp = splits.task_split(batch.task_ids, 0, rule="rng_choice")

    def score(b):
        return (np.cumsum(b.features[..., 0], axis=1) * b.mask).astype(np.float32)

    fake = registry.Baseline(key="fake", name="Fake", group="Test", grid={}, cumsum=False, uses_features=False,
                             needs_samples=False, why_not=lambda b: None,
                             score_grid=lambda train, evals, opts: [({}, [score(e) for e in evals])])
    alphas = (0.1, 0.2, 0.3)
    t_task = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    cp = evaluate_method(fake, {"f": batch}, sp, t_task, alphas, FAST).cp_unseen
    seen, unseen = batch.subset(sp.eval_seen), batch.subset(sp.eval_unseen)
    ok = seen.labels == 0
    bands = conformal.calibrate(score(seen)[ok], seen.lengths[ok], alphas, seed=sp.seed, length=batch.mask.shape[1])
    for i, a in enumerate(alphas):
        want = _numpy_cp_rates(score(unseen), unseen.lengths, unseen.labels, bands.upper[i])
        for k, v in want.items():
            assert cp.rate(k, a) == pytest.approx(v, abs=1e-6), (a, k)
    assert 0 < cp.tpr[0] < 1 or 0 < cp.tnr[0] < 1, "a degenerate case would not tell bands apart"


def test_inapplicable_methods_are_dashes_not_crashes(batch):
    """Features only (π0-like: no tokens, no samples) and one-step chunks (OpenVLA-like)."""
    one_step = {"actions": batch.extras["actions"][:, :, :1]}
    bare = dataclasses.replace(batch, extras=one_step)
    res = harness.run_baselines(bare, seeds=(0,), methods="max_prob,action_var,trans_var,stac,stac_single,mahalanobis",
                                options=FAST, log=None)
    rows = res.methods
    assert rows["mahalanobis"].applies
    for key in ("max_prob", "action_var", "trans_var", "stac", "stac_single"):
        assert not rows[key].applies and rows[key].reason
        assert rows[key].per_seed == () and rows[key].summary.auc_seen.empty and rows[key].summary.cp_unseen is None
    assert "do not overlap" in rows["stac_single"].reason
    table = format_table(res)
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

    fake = registry.Baseline(key="fake", name="Fake", group="Test", grid={"which": ("seen_only", "unseen_only")},
                             cumsum=False, uses_features=False, needs_samples=False, why_not=lambda b: None,
                             score_grid=score_grid)
    t_task = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    r = evaluate_method(fake, {"f": batch}, sp, t_task, (0.1,), FAST)
    assert r.config == {"which": "seen_only"}
    assert r.auc_seen == pytest.approx(1.0) and r.auc_unseen == pytest.approx(0.0)


def test_feature_grid_and_consistency_check(batch):
    other = dataclasses.replace(batch, features=batch.features[..., ::-1].copy(), feature_name="other")
    res = harness.run_baselines({"a": batch, "b": other}, seeds=(0,), methods=["mahalanobis", "max_prob"],
                                options=FAST, log=None)
    assert len(res.methods["mahalanobis"].per_seed[0].grid_auc_seen) == 4  # 2 features x cumsum
    assert res.methods["mahalanobis"].per_seed[0].config["feature"] in ("a", "b")
    assert "feature" not in res.methods["max_prob"].per_seed[0].config  # does not use features
    shuffled = batch.subset(np.arange(batch.num)[::-1])
    with pytest.raises(ValueError, match="same rollouts"):
        harness.run_baselines({"a": batch, "b": shuffled}, seeds=(0,), methods="mahalanobis", log=None)


def test_unknown_method_is_a_clear_error(batch):
    with pytest.raises(ValueError, match="unknown baseline"):
        harness.run_baselines(batch, seeds=(0,), methods="mahalanobis,nope", log=None)


def test_add_rows_puts_another_detector_in_the_table(full_run):
    def seed(i, seen, unseen):
        return SeedResult(seed=i, config={}, auc_seen=seen, auc_unseen=unseen, grid_auc_seen=(), cp_unseen=None)

    res = add_rows(full_run, "safe_mlp", "SAFE-MLP", "SAFE (Ours)", [seed(0, 0.9, 0.8), seed(1, 0.7, 0.6)])
    table = format_table(res)
    assert "| SAFE (Ours) | SAFE-MLP | 80.00 ± 10.00 | 70.00 ± 10.00 |" in table
    assert "safe_mlp" not in full_run.methods  # a new run, the old one unchanged


def test_cli_on_a_store(tmp_path):
    """Store round trip: two features, token stats but no samples -> sample rows are '–'."""
    from safe_jax.commands import baselines as cli
    from safe_jax.rollouts.store import RolloutWriter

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
    assert res.features == ("a:token=last", "a:token=mean")
    assert res.methods["max_prob"].applies and res.methods["stac_single"].applies
    assert not res.methods["action_var"].applies
    assert len(res.methods["mahalanobis"].per_seed[0].grid_auc_seen) == 4
    assert (tmp_path / "out" / "table.md").read_text().count("| – | – |") == 1
    # the authors' token variant needs the action-id stats this store lacks: a "–" row that says so
    off = cli.main(["--store", str(tmp_path / "store"), "--out", str(tmp_path / "off"), "--seeds", "0",
                    "--methods", "mahalanobis,max_prob", "--baselines-as", "official"])
    assert not off.methods["max_prob"].applies and "action_top_logprob" in off.methods["max_prob"].reason
    assert off.methods["mahalanobis"].applies


def test_an_operating_alpha_outside_the_grid_is_calibrated_and_reported(batch):
    """``alpha`` not in the α grid (0.01 steps): run_baselines must calibrate it, and the report
    must show that band's numbers, not the nearest calibrated one's."""
    from safe_jax.reports import evaluation_report

    alpha = 0.125
    assert min(abs(a - alpha) for a in DEFAULT_ALPHAS) > 1e-3
    bare = dataclasses.replace(batch, extras={})
    res = harness.run_baselines(bare, seeds=(0,), methods="max_prob,knn_cosine", measure=MeasureOptions(alpha=alpha),
                                options=FAST, log=None)
    assert alpha in res.alphas and len(res.alphas) == len(DEFAULT_ALPHAS) + 1
    assert list(res.alphas) == sorted(res.alphas)
    rows = harness.report_rows(res, alpha=alpha)
    assert set(rows) == {"Max prob.", "Cosine dist. k-NN"}
    knn = rows["Cosine dist. k-NN"]
    cp = knn.per_seed[0].cp_unseen
    i = cp.index(alpha)
    assert cp.alphas[i] == pytest.approx(alpha, abs=1e-6)
    assert knn.summary.alpha == alpha and knn.summary.cp_unseen.bal_acc.mean == cp.bal_acc[i]
    table = evaluation_report.markdown_table(rows, alpha=alpha, data_note="")
    assert "| Max prob. | – | – |" in table and "CP columns at α = 0.125:" in table
    s = knn.summary
    assert (f"| Cosine dist. k-NN | {100 * s.auc_seen.mean:.2f} ± 0.00 | {100 * s.auc_unseen.mean:.2f} ± 0.00 "
            f"| {100 * cp.bal_acc[i]:.2f} ± 0.00 | {cp.t_det[i]:.2f} ± 0.00 | {100 * cp.tpr[i]:.2f} ± 0.00 "
            f"| {100 * cp.tnr[i]:.2f} ± 0.00 |") in table
    # an α that was never calibrated is refused, not silently replaced by its nearest neighbour
    with pytest.raises(KeyError, match="not calibrated"):
        harness.report_rows(res, alpha=0.135)


def test_an_official_variant_the_store_cannot_feed_is_a_dash_and_the_rest_still_run(batch):
    """The planted store has the paper's token stats but not the action-id ones the authors' variant
    needs: under --baselines-as official that row says why, and the other methods still run."""
    opts = dataclasses.replace(FAST, baselines_as="official")
    res = harness.run_baselines(batch, seeds=(0,), methods="max_prob,mahalanobis", options=opts, log=None)
    assert not res.methods["max_prob"].applies
    assert "token/action_top_logprob" in res.methods["max_prob"].reason
    assert res.methods["mahalanobis"].applies and np.isfinite(res.methods["mahalanobis"].summary.auc_unseen.mean)
