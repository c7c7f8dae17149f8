"""The three evaluation axes (safe_jax.evaluation.axes, ``safe-jax evaluate --shift-stores``) on synthetic stores
with planted properties: a shifted store's failures are separable along the failure direction the
detector learned on the base suite, except for the tasks whose labels were drawn at random; a variant
whose task ids are permuted is matched to base tasks by ``base_task_id``."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from safe_jax.baselines import harness, registry
from safe_jax.commands import main as cli
from safe_jax.evaluation import axes, evaluate, splits
from safe_jax.evaluation.axes_input import AXES, AxesError, shifted_rollouts
from safe_jax.evaluation.axes_measure import measure
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid
from safe_jax.method import training
from safe_jax.reports.axes_report import to_markdown
from safe_jax.rollouts import store as store_lib
from safe_jax.rollouts import synthetic
from safe_jax.shared.json_types import to_json_types

CFG = synthetic.SyntheticConfig(n_tasks=10, episodes_per_task=16, dim=8, min_task_len=10, max_task_len=16,
                                signal=3.0)
FEATURE = synthetic.FEATURE_NAME
KEY = store_lib.FEATURE_PREFIX + FEATURE
PCFG = ProtocolConfig(models=("mlp",), seeds=(0,), grid=SafeGrid(lrs=(1e-3,), l2s=(1e-2,)),
                               train=training.TrainConfig(epochs=100), hidden=32)
UNSEEN_0 = (0, 3, 5)  # the paper rule's unseen tasks of seed 0 on 10 tasks
REVERSED = {t: 9 - t for t in range(10)}  # the swap variant lists the base tasks in reverse order


def _modes(meta: dict, n_steps: int) -> dict:
    if meta["success"]:
        return {"failure_mode": "success", "failure_event_call": None}
    return {"failure_mode": "timeout", "failure_event_call": n_steps - 1}


def _base_episodes():
    for meta, arrays in synthetic.generate(CFG):
        yield {**meta, "suite": "libero_object", "suite_base": None, "suite_variant": None,
               **_modes(meta, arrays["env_step"].shape[0])}, arrays


def _shifted_episodes(variant: str, task_of: dict[int, int], random_label_tasks=(), seed: int = 1,
                      base_task_key: str | None = "base_task_id"):
    """The base suite's tasks (same failure direction) with more episodes (so other task offsets after
    task 0), feature noise, task ids renamed by ``task_of``; ``random_label_tasks``: outcomes at random."""
    rng = np.random.default_rng(seed)
    for meta, arrays in synthetic.generate(dataclasses.replace(CFG, episodes_per_task=20)):
        base_t = meta["task_id"]
        arrays = {**arrays, KEY: arrays[KEY] + rng.normal(scale=0.3, size=arrays[KEY].shape).astype(np.float32)}
        success = bool(rng.random() < 0.5) if base_t in random_label_tasks else meta["success"]
        m = {**meta, "success": success, "task_id": task_of[base_t], "suite": f"libero_object_{variant}",
             "suite_base": "libero_object", "suite_variant": variant}
        if base_task_key:
            m[base_task_key] = base_t
        yield {**m, **_modes(m, arrays["env_step"].shape[0])}, arrays


def _write(root, episodes):
    w = store_lib.RolloutWriter(root)
    for meta, arrays in episodes:
        w.write_episode(meta, arrays)
    return root


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    d = tmp_path_factory.mktemp("axes")
    identity = {t: t for t in range(10)}
    return {
        "base": _write(d / "base", _base_episodes()),
        "swap": _write(d / "swap", _shifted_episodes("swap", REVERSED, random_label_tasks=UNSEEN_0)),
        "lan": _write(d / "lan", _shifted_episodes("lan", identity, seed=2)),
    }


@pytest.fixture(scope="module")
def loaded(stores):
    base = store_lib.load_rollouts(stores["base"], FEATURE, extras=("token/logprob", "token/entropy"))
    sh = shifted_rollouts(base, {n: store_lib.load_rollouts(stores[n], FEATURE) for n in ("swap", "lan")})
    return base, sh


@pytest.fixture(scope="module")
def protocol(loaded):
    return evaluate.run_protocol(loaded[0], PCFG, progress=False)


@pytest.fixture(scope="module")
def result(loaded, protocol):
    base, sh = loaded
    return axes.evaluate_axes(protocol, base, {FEATURE: sh}, PCFG)


def test_shifted_rows_land_on_the_axis_of_their_base_task(loaded, result):
    base, sh = loaded
    seen = set(range(10)) - set(UNSEEN_0)
    # the swap store's own task ids are reversed: only base_task_id says which base task a row is
    swap = np.asarray([m["suite_variant"] == "swap" for m in sh.batch.meta])
    assert np.array_equal(sh.base_task[swap], [REVERSED[t] for t in sh.batch.task_ids[swap]])
    s = result["methods"]["SAFE-MLP"]["summary"]
    assert s["seen_shifted"]["n_rollouts"] == [int(np.isin(sh.base_task, list(seen)).sum())]
    assert s["unseen_shifted"]["n_rollouts"] == [int(np.isin(sh.base_task, UNSEEN_0).sum())]
    assert s["unseen_tasks"]["n_rollouts"] == [int(np.isin(base.task_ids, UNSEEN_0).sum())]
    v = result["methods"]["SAFE-MLP"]["variants"]["unseen_shifted"]
    assert v["swap"]["n_rollouts"] == [int((swap & np.isin(sh.base_task, UNSEEN_0)).sum())]


def test_planted_signal_is_found_and_random_labels_give_chance(result):
    s = result["methods"]["SAFE-MLP"]["summary"]
    # the learned direction separates failures on unseen base tasks and on every shifted seen task
    assert s["unseen_tasks"]["auc"]["mean"] > 0.9
    assert s["seen_shifted"]["auc"]["mean"] > 0.9
    v = result["methods"]["SAFE-MLP"]["variants"]["unseen_shifted"]
    # the lan variant keeps its true outcomes; the swap variant's unseen tasks were labelled at random.
    # Using task_id instead of base_task_id would put swap's random rows (task ids 9, 6, 4) on (b) and
    # true-outcome rows here. (Pooled over three tasks of different horizons, lan is separable per task,
    # AUC ≈ 1, but less so across them.)
    assert abs(v["swap"]["auc"]["mean"] - 0.5) < 0.2
    assert v["lan"]["auc"]["mean"] > v["swap"]["auc"]["mean"] + 0.15
    fr = [c["mean"] for c in s["seen_shifted"]["early"]["auc_fraction"]]
    assert fr[-1] == pytest.approx(s["seen_shifted"]["auc"]["mean"])  # 100 % of T_task is the headline
    assert fr[0] < fr[-1]  # the drift starts after an onset: a quarter of T_task sees less of it
    for k in ("tpr", "tnr"):
        assert 0.0 <= s["seen_shifted"][k]["mean"] <= 1.0
    modes = s["seen_shifted"]["early"]["modes"]
    # the success mode's flag rate is the FPR under the same band and rule as the TNR column; every
    # failure here is a timeout, so its flag rate is the TPR; the event is the last call: alarms lead it
    assert modes["success"]["flag_rate"]["mean"] == pytest.approx(1 - s["seen_shifted"]["tnr"]["mean"], abs=1e-6)
    assert modes["timeout"]["flag_rate"]["mean"] == pytest.approx(s["seen_shifted"]["tpr"]["mean"], abs=1e-6)
    assert modes["timeout"]["lead_calls"]["mean"] > 0
    assert modes["timeout"]["lead_s"]["mean"] == pytest.approx(PCFG.seconds_per_call * modes["timeout"]["lead_calls"]
                                                               ["mean"], rel=1e-5)


def test_axis_a_is_the_protocols_eval_unseen(protocol, result):
    # the same scores, horizon and band as the main table's unseen columns: the same numbers
    row = protocol.methods["SAFE-MLP"].per_seed[0]
    a = result["methods"]["SAFE-MLP"]["per_seed"][0]["unseen_tasks"]
    assert a["auc"] == pytest.approx(row.auc_unseen, abs=1e-6)
    for k in ("tpr", "tnr", "bal_acc", "t_det"):
        assert a[k] == pytest.approx(row.cp_unseen.rate(k, PCFG.alpha), abs=1e-6), k


def test_t_task_is_the_shortest_rollout_of_its_task_among_the_evaluated_rows(loaded):
    base, _ = loaded
    # one (suite, task): a failure whose score jumps at call 5, two successes; a 3-call rollout of the
    # same task is not evaluated. T_task over the evaluated rows is 8 (the failure's jump is read);
    # over every row it would be 3 and the success with the score-1 start would rank first.
    part = base.subset(np.arange(4))
    lengths = np.array([8, 8, 3, 8], np.int32)
    T = part.mask.shape[1]
    part = dataclasses.replace(part, lengths=lengths, mask=np.arange(T)[None] < lengths[:, None],
                               labels=np.array([1, 0, 0, 0], np.int32))
    scores = np.zeros((4, T), np.float32)
    scores[0, 5:8] = 10.0
    scores[1, 0] = 1.0
    valid = np.array([True, True, False, True])
    m = measure(scores, part, np.zeros(4, np.int32), valid, None, MeasureOptions(alpha=0.15))
    assert m.n == 3 and m.auc == 1.0 and m.early.auc_fraction[-1] == 1.0


def test_an_axis_with_one_outcome_is_nan_with_its_reason(loaded):
    base, _ = loaded
    fails = np.flatnonzero(base.labels == 1)
    sub = base.subset(fails)
    scores = np.random.default_rng(0).normal(size=sub.mask.shape).astype(np.float32)
    band = np.zeros(sub.mask.shape[1], np.float32)
    opts = MeasureOptions(alpha=0.15, modes=("success", "timeout"))
    m = measure(scores, sub, sub.task_ids, np.ones(sub.num, bool), band, opts)
    assert np.isnan(m.auc) and np.isnan(m.tnr) and np.isnan(m.bal_acc) and all(np.isnan(m.early.auc_fraction))
    assert m.early.mode("timeout", "flag_rate") == 1.0  # a failure mode's flag rate is still defined
    assert m.tpr == 1.0  # every failure's scores cross a band at 0 somewhere (scores ~ N(0, 1))
    assert "only failures" in m.note
    empty = measure(scores, sub, sub.task_ids, np.zeros(sub.num, bool), band, opts)
    assert empty.n == 0 and empty.note == "no rollouts"


def test_variant_rows_without_base_task_id_are_one_error(loaded, tmp_path):
    base, _ = loaded
    bad = _write(tmp_path / "bad", _shifted_episodes("swap", REVERSED, base_task_key=None))
    with pytest.raises(AxesError, match="has no base_task_id"):
        shifted_rollouts(base, {"bad": store_lib.load_rollouts(bad, FEATURE)})


def test_harness_scores_extra_evals_at_the_selected_config(loaded):
    base, sh = loaded
    sp = splits.task_split(base.task_ids, 0)
    same_as_unseen = base.subset(sp.eval_unseen)
    run = harness.run_baselines(base, seeds=(0,), methods="mahalanobis,max_prob", log=None,
                                extra_evals=[same_as_unseen, sh.batch])
    for key in ("mahalanobis", "max_prob"):
        if key == "max_prob":  # the shifted stores hold no token stats: the row stays, the axes say why
            assert key not in run.selected and "token" in run.extra_missing[key]
            continue
        sel = run.selected[key][0]
        assert sel.config == run.methods[key].per_seed[0].config
        # the same rows scored as an extra eval batch: bit-identical to the selected eval-unseen scores
        assert np.array_equal(sel.extra[0], sel.unseen)
        assert sel.extra[1].shape == sh.batch.mask.shape
    # without extra_evals nothing is kept
    assert harness.run_baselines(base, seeds=(0,), methods="mahalanobis", log=None).selected == {}


def test_baselines_join_the_axes_and_the_best_is_chosen_on_eval_seen(loaded, protocol):
    base, sh = loaded
    run = harness.run_baselines(base, seeds=(0,), methods="mahalanobis,knn_euclidean,max_prob", log=None,
                                extra_evals=[{FEATURE: sh.batch}],
                                options=registry.BaselineOptions())
    res = axes.evaluate_axes(protocol, base, {FEATURE: sh}, PCFG, baselines=run)
    assert {"SAFE-MLP", "Mahalanobis dist.", "Euclidean dist. k-NN"} <= set(res["methods"])
    assert "Max prob." in res["not_on_axes"]
    seen = {r.name: r.summary.auc_seen.mean for k, r in run.methods.items() if k in run.selected}
    assert res["best_baseline"] == max(seen, key=seen.get)
    for key in run.selected:  # axis (a) of a baseline is its row of the baselines' table
        row, a = run.methods[key], res["methods"][run.methods[key].name]["per_seed"][0]["unseen_tasks"]
        assert a["auc"] == pytest.approx(row.per_seed[0].auc_unseen, abs=1e-6)
        assert a["bal_acc"] == pytest.approx(row.per_seed[0].cp_unseen.rate("bal_acc", PCFG.alpha), abs=1e-6)
    text = to_markdown(res)
    assert "(best baseline)" in text and "Not measured on the axes" in text


def test_cli_writes_axes_files(stores, tmp_path):
    out = tmp_path / "ev"
    rc = cli.entry(["evaluate", "--store", str(stores["base"]), "--shift-stores", str(stores["swap"]),
                    str(stores["lan"]), "--out", str(out), "--models", "mlp", "lstm", "--seeds", "0", "--lrs", "1e-3",
                    "--l2s", "1e-2", "--epochs", "30", "--lstm-epochs", "5", "--hidden", "16"])
    assert rc == 0
    text = (out / "axes.md").read_text()
    for title in AXES.values():
        assert title in text
    assert "| SAFE-MLP |" in text and "| SAFE-LSTM |" in text and "AUC@25%" in text
    assert "swap" in text and "lan" in text and "timeout" in text
    res = json.loads((out / "axes.json").read_text())  # strict JSON: NaN written as null
    assert set(res["methods"]) == {"SAFE-MLP", "SAFE-LSTM"}
    assert (out / "axes.png").stat().st_size > 10_000
    assert (out / "metrics.json").exists()  # the protocol's own report as usual


def _error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.startswith("safe-jax ")]
    assert len(lines) == 1 and lines[0].startswith("safe-jax evaluate: error: "), err
    assert "Traceback" not in err
    return lines[0]


def test_cli_shift_store_without_the_feature_is_one_line(stores, tmp_path, capsys):
    other = tmp_path / "other"
    renamed = (({**m, "suite_base": "libero_object", "base_task_id": m["task_id"]},
                {("feature/other" if k == KEY else k): v for k, v in a.items()})
               for m, a in synthetic.generate(dataclasses.replace(CFG, episodes_per_task=2)))
    _write(other, renamed)
    out = tmp_path / "ev"
    rc = cli.entry(["evaluate", "--store", str(stores["base"]), "--shift-stores", str(other), "--out", str(out),
                    "--models", "mlp", "--seeds", "0", "--epochs", "1"])
    assert rc == 1
    assert "has no feature" in _error_line(capsys)
    assert not out.exists()  # refused before any training or writing


def test_a_shifted_store_of_failures_only_gives_nan_cells_with_the_reason(loaded, protocol):
    base, sh = loaded
    fails = sh.batch.subset(np.flatnonzero(sh.batch.labels == 1))
    only = shifted_rollouts(base, {"fails": fails})
    res = axes.evaluate_axes(protocol, base, {FEATURE: only}, PCFG)
    b = res["methods"]["SAFE-MLP"]["summary"]["seen_shifted"]
    assert b["auc"]["n"] == 0 and b["tnr"]["n"] == 0 and b["tpr"]["n"] == 1
    text = to_markdown(res)
    assert "Undefined cells:" in text and "only failures" in text
    json.dumps(to_json_types(res, nan_as_null=True), allow_nan=False)  # NaN leaves as null
