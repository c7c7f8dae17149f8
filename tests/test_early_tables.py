"""Early-detection metrics wired into SAFE's and the baselines' rows, metrics.json, table.md and plots.

Planted-mode rollouts: every failure is a ``drop`` or a ``wrong_object`` with an event call, one is
``unlabelled`` (no mode); successes are ``success``. A wrong wiring (another band, another flag rule,
another horizon, modes from the wrong rows) breaks an identity asserted here: the AUC at 100 % of
T_task is the headline AUC bit for bit, and the per-mode flag rates recombine into the CP columns'
TPR / FPR.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from safe_jax.baselines import harness, registry
from safe_jax.evaluation import early, evaluate
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid
from safe_jax.evaluation.results import MethodResult
from safe_jax.evaluation.seed_results import EarlyMetrics
from safe_jax.evaluation.summaries import EarlySummary, fmt
from safe_jax.method import training
from safe_jax.reports import evaluation_report
from safe_jax.reports.baselines_report import format_table
from safe_jax.rollouts.store import RolloutBatch, StoreError
from tests import planted

NAN = float("nan")


def with_modes(batch: RolloutBatch) -> RolloutBatch:
    """``batch`` with failure modes in its metadata: failures alternate drop / wrong_object (event at
    half the rollout), the first failure is unlabelled, successes are 'success'."""
    meta, fails = [], 0
    for i in range(batch.num):
        key = f"t{int(batch.task_ids[i]):02d}_e{i:04d}"
        if batch.labels[i] == 0:
            meta.append({"key": key, "failure_mode": "success", "failure_event_call": None})
            continue
        mode = "unlabelled" if fails == 0 else ("drop", "wrong_object")[fails % 2]
        event = None if mode == "unlabelled" else int(batch.lengths[i]) // 2
        meta.append({"key": key, "failure_mode": mode, "failure_event_call": event})
        fails += 1
    return dataclasses.replace(batch, meta=tuple(meta), keys=tuple(m["key"] for m in meta))


@pytest.fixture(scope="module")
def moded():
    return with_modes(planted.planted_batch(n_tasks=10, per_task=12, dim=8, signal=1.0))


PCFG = ProtocolConfig(models=("mlp",), seeds=(0, 1), hidden=16, grid=SafeGrid(lrs=(3e-3,),
                               l2s=(1e-2,)), train=training.TrainConfig(epochs=60), seconds_per_call=0.5)


@pytest.fixture(scope="module")
def protocol(moded):
    return evaluate.run_protocol(moded, PCFG, progress=False)


def test_mode_names_order_and_bad_metadata():
    recs = [{"failure_mode": m} for m in ("timeout", "zzz", "success", "drop", "unlabelled", None, "aaa")] + [{}]
    assert early.mode_names(recs) == ("success", "drop", "timeout", "aaa", "zzz")
    assert early.mode_names([{}, {"failure_mode": None}]) == ()
    with pytest.raises(StoreError, match="e7: failure_mode must be a string"):
        early.mode_names([{"key": "e7", "failure_mode": 3}])
    for bad in ("5", -2, 1.5, True):
        with pytest.raises(StoreError, match="failure_event_call must be a policy-call index"):
            early.encode_modes([{"failure_mode": "drop", "failure_event_call": bad}], ("drop",))


def test_measure_gives_the_planted_lead_time_per_mode():
    """A detector that rises 3 calls before every drop event and 2 calls after every wrong_object
    event: lead +3 calls (= +1.5 s at 0.5 s/call) for drop, -2 for wrong_object; successes never flag."""
    n, T = 12, 20
    lengths = np.full(n, T, np.int32)
    modes = ["drop", "wrong_object", "success"] * 4
    events = [8, 11, None] * 4
    scores = np.zeros((n, T), np.float32)
    for i, (m, e) in enumerate(zip(modes, events, strict=True)):
        if m != "success":
            scores[i, e - 3 if m == "drop" else e + 2:] = 1.0
    part = RolloutBatch(features=np.zeros((n, T, 1), np.float32), mask=np.ones((n, T), bool), lengths=lengths,
                        labels=np.array([m != "success" for m in modes], np.int32), task_ids=np.zeros(n, np.int32),
                        feature_name="f", meta=tuple({"failure_mode": m, "failure_event_call": e}
                                                     for m, e in zip(modes, events, strict=True)))
    names = early.mode_names(part.meta)
    assert names == ("success", "drop", "wrong_object")
    e = early.measure(scores, part, np.full(n, T), np.full(T, 0.5, np.float32), alpha=0.15, modes=names,
                      seconds_per_call=0.5)
    assert e.mode("drop", "lead_calls") == 3.0 and e.mode("drop", "lead_s") == 1.5
    assert e.mode("wrong_object", "lead_calls") == -2.0 and e.mode("wrong_object", "lead_s") == -1.0
    assert e.flag_rate == (0.0, 1.0, 1.0) and e.n_mode == (4, 4, 4) and e.n_event == (0, 4, 4)
    assert e.mode("drop", "flagged_before_event") == 1.0 and e.mode("wrong_object", "flagged_before_event") == 0.0
    assert np.isnan(e.mode("success", "lead_calls")) and np.isnan(e.mode("knocked_over", "flag_rate"))
    # the drop detector is ahead early: at 50 % of T (10 calls) only drops (flag from call 5) have risen
    assert e.auc_fraction[early.FRACTIONS.index(0.5)] == pytest.approx((4 * 4 + 4 * 4 * 0.5) / (8 * 4))
    # no band -> the AUCs only, never an error
    bare = early.measure(scores, part, np.full(n, T), None, alpha=None, modes=names)
    assert not bare.has_modes and bare.auc_fraction == e.auc_fraction and bare.modes == ()


def _tpr_from_modes(e: EarlyMetrics) -> float:
    fail = [i for i, m in enumerate(e.modes) if m != "success"]
    return sum(e.flag_rate[i] * e.n_mode[i] for i in fail) / sum(e.n_mode[i] for i in fail)


def test_safe_rows_carry_early_metrics_consistent_with_the_headline_and_cp_columns(protocol, moded):
    row = protocol.methods["SAFE-MLP"]
    for s, art in zip(row.per_seed, protocol.artefacts["SAFE-MLP"], strict=True):
        for part, rows in (("seen", art.split.eval_seen), ("unseen", art.split.eval_unseen)):
            e = getattr(s, f"early_{part}")
            assert e.fractions == early.FRACTIONS and e.calls == early.CALLS
            assert e.auc_fraction[-1] == getattr(s, f"auc_{part}")  # 100 % of T_task is the headline, exactly
            assert e.modes == ("success", "drop", "wrong_object") and e.alpha == PCFG.alpha
            assert e.seconds_per_call == 0.5
            cp = getattr(s, f"cp_{part}")
            # every failure has a mode: the per-mode TPRs recombine into the TPR column
            if all(m["failure_mode"] != "unlabelled" for m in moded.subset(rows).meta):
                assert _tpr_from_modes(e) == pytest.approx(cp.rate("tpr", PCFG.alpha), abs=1e-6)
            assert e.mode("success", "flag_rate") == pytest.approx(cp.rate("fpr", PCFG.alpha), abs=1e-6)
            for m in ("drop", "wrong_object"):
                lead, secs = e.mode(m, "lead_calls"), e.mode(m, "lead_s")
                assert np.isnan(lead) == np.isnan(secs) and (np.isnan(lead) or secs == pytest.approx(0.5 * lead))
    summ = row.summary.early_unseen
    assert summ.auc_fraction[-1].mean == pytest.approx(row.summary.auc_unseen.mean)
    assert summ.auc_fraction[-1].n == 2 and summ.modes == ("success", "drop", "wrong_object")
    assert summ.n_mode == tuple(sum(s.early_unseen.n_mode[i] for s in row.per_seed) for i in range(3))


def test_report_tables_plots_and_json_round_trip(protocol, moded, tmp_path):
    payload = evaluation_report.write_report(tmp_path, protocol, moded, store="test")
    table = (tmp_path / "table.md").read_text()
    assert "| AUC unseen @25% T_task | AUC unseen @50% T_task | AUC unseen @75% T_task | AUC unseen @100% T_task |" \
        in table
    row = protocol.methods["SAFE-MLP"]
    e = row.summary.early_unseen
    assert f"| {fmt(e.auc_fraction[0])} | {fmt(e.auc_fraction[1])} |" in table
    assert "Flag rate ×100 per failure mode on eval-unseen at α = 0.15" in table
    assert f"success (n={e.n_mode[0]}) | drop (n={e.n_mode[1]}) | wrong_object (n={e.n_mode[2]}) |" in table
    assert "Lead time per failure mode" in table and "| SAFE-MLP | seen |" in table
    assert {"failure_modes.png", "auc_vs_fraction.png"} <= set(payload["plots"])
    assert (tmp_path / "failure_modes.png").stat().st_size > 10_000
    loaded = json.loads((tmp_path / "metrics.json").read_text())["methods"]["SAFE-MLP"]
    for s, js in zip(row.per_seed, loaded["per_seed"], strict=True):
        for part in ("seen", "unseen"):
            back = EarlyMetrics.from_json(js[f"early_{part}"])
            assert json.dumps(back.to_json()) == json.dumps(getattr(s, f"early_{part}").to_json())
    back = EarlySummary.from_json(loaded["summary"]["early_unseen"])
    assert json.dumps(back.to_json()) == json.dumps(e.to_json())
    assert {"auc_seen", "auc_unseen", "cp_seen", "cp_unseen", "coverage"} <= set(loaded["summary"])  # kept


def test_pick_mode_episodes_is_the_first_by_key():
    meta = [{"failure_mode": m} for m in ("success", "drop", "drop", "timeout", "success")]
    keys = ("e4", "e3", "e1", "e0", "e2")
    assert evaluation_report.pick_mode_episodes(meta, keys, ("success", "drop", "timeout")) == {"drop": 2, "timeout": 3,
                                                                                      "success": 4}


def test_a_store_without_modes_gets_the_aucs_and_no_per_mode_table(moded, tmp_path):
    bare = dataclasses.replace(moded, meta=tuple({"key": m["key"]} for m in moded.meta))
    res = evaluate.run_protocol(bare, dataclasses.replace(PCFG, seeds=(0,)), progress=False)
    s = res.methods["SAFE-MLP"].per_seed[0]
    assert s.early_unseen.modes == () and not s.early_unseen.has_modes
    assert s.early_unseen.auc_fraction[-1] == s.auc_unseen
    payload = evaluation_report.write_report(tmp_path, res, bare, store="v1")
    table = (tmp_path / "table.md").read_text()
    assert "AUC unseen @25% T_task" in table and "per failure mode" not in table
    assert "failure_modes.png" not in payload["plots"] and not (tmp_path / "failure_modes.png").exists()


def test_baseline_rows_measure_early_detection_like_safe(moded):
    run = harness.run_baselines(moded, seeds=(0,), methods="max_prob,knn_cosine", log=None,
                                measure=MeasureOptions(alpha=ProtocolConfig.alpha, seconds_per_call=0.5),
                                options=registry.BaselineOptions())
    table = format_table(run)
    for key in ("max_prob", "knn_cosine"):
        s = run.methods[key].per_seed[0]
        assert s.early_unseen.auc_fraction[-1] == s.auc_unseen and s.early_seen.auc_fraction[-1] == s.auc_seen
        e = s.early_unseen
        assert e.modes == ("success", "drop", "wrong_object") and e.seconds_per_call == 0.5
        assert e.mode("success", "flag_rate") == pytest.approx(s.cp_unseen.rate("fpr", run.alpha), abs=1e-6)
        assert s.early_seen.alpha == run.alpha  # the seen part is measured under the same band
    assert "Early detection: ROC-AUC ×100" in table and "Flag rate ×100 per failure mode" in table
    assert table.startswith("ROC-AUC (×100) of max_(t<T_task) s_t")  # Table 1 first, as before


def test_summary_skips_nan_and_counts_the_seeds_with_a_value():
    def em(auc, lead):
        return EarlyMetrics(fractions=(0.5, 1.0), auc_fraction=(auc, 0.9), calls=(1,), auc_call=(NAN,), alpha=0.15,
                            seconds_per_call=0.25, modes=("success", "drop"), n_mode=(3, 2), n_event=(0, 2),
                            flag_rate=(0.0, 1.0), lead_calls=(NAN, lead), lead_s=(NAN, lead * 0.25),
                            flagged_before_event=(NAN, 1.0))

    s = EarlySummary.over_seeds([em(0.6, 2.0), em(NAN, NAN), em(0.8, 4.0)], 0.15)
    assert s.auc_fraction[0].mean == pytest.approx(0.7) and s.auc_fraction[0].n == 2
    assert s.auc_call[0].n == 0 and s.mode("drop", "lead_calls").mean == pytest.approx(3.0)
    assert s.mode("drop", "lead_calls").n == 2 and s.n_mode == (9, 6)
    other = EarlySummary.over_seeds([em(0.6, 2.0)], 0.2)  # measured at another α: AUCs, no per-mode block
    assert other.modes == () and other.alpha is None and other.auc_fraction[1].mean == pytest.approx(0.9)
    assert MethodResult.of("x", "x", "g", (), 0.15).summary.early_unseen is None


@pytest.mark.parametrize("bad", [0.0, -0.25, float("nan")])
def test_seconds_per_call_must_be_positive(bad):
    from safe_jax.shared.errors import ConfigError

    with pytest.raises(ConfigError, match="--seconds-per-call must be a positive number"):
        ProtocolConfig(seconds_per_call=bad)
