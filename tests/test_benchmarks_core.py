"""Benchmarks run on a small setting and write well-formed results (no timing is asserted)."""

import json

import jax
import pytest

from benchmarks import common, training_bound, xla_versions
from benchmarks import conformal as bench_cp
from benchmarks import training as bench_train


def test_training_benchmark_writes_figures(tmp_path):
    figs = bench_train.main(bench_train.Args(out=tmp_path, sizes=("paper",), grid=2, paper_grid=2, epochs=1,
                                             paper_epochs=1, reps=2, paper_rollouts=6, paper_steps=4, paper_dim=8,
                                             settle_s=0.0))
    data = json.loads((tmp_path / "training.json").read_text())
    assert data["machine"]["cores"] >= 1
    for kind in ("mlp", "lstm"):
        r = data["results"][f"paper/{kind}"]
        assert r["jax"]["median_s"] > 0 and r["torch"]["median_s"] > 0 and len(r["jax"]["samples_s"]) == 2
        assert r["torch_over_jax_ci95"][0] <= r["torch_over_jax_ci95"][1]
        assert isinstance(r["torch_over_jax_within_noise"], bool) and len(r["load_avg"]) == 3
    md = (tmp_path / "training.md").read_text()
    assert "| mlp |" in md and "load (1/5/15 min)" in md
    assert figs["results"].keys() == {"paper/mlp", "paper/lstm"}


def test_conformal_benchmark_writes_figures(tmp_path):
    bench_cp.main(bench_cp.Args(out=tmp_path, rollouts=20, steps=30, alphas=5, reps=2))
    data = json.loads((tmp_path / "conformal.json").read_text())
    assert set(data["timings"]) == {"vmapped", "python_loop"} and data["speedup"] > 0
    assert len(data["timings"]["vmapped"]["samples_ms"]) == 2
    assert data["speedup_ci95"][0] <= data["speedup_ci95"][1] and isinstance(data["speedup_within_noise"], bool)
    assert len(data["load_avg"]) == 3 and "load (1/5/15 min)" in (tmp_path / "conformal.md").read_text()


def test_noise_helpers_mark_an_interval_holding_the_null_as_within_noise():
    control = [10.0, 11.0, 9.0, 10.5, 9.5]
    slower = common.paired_difference([c + 5.0 for c in control], control)
    assert slower["median_ms"] == pytest.approx(5.0) and slower["ci95_ms"] == pytest.approx([5.0, 5.0])
    assert not slower["within_noise"] and slower["pct"] == pytest.approx(50.0)
    noisy = common.paired_difference([11.0, 9.0, 10.0, 12.0, 8.0], control)
    assert noisy["within_noise"]
    assert common.paired_ratio([20.0, 22.0, 18.0], [10.0, 11.0, 9.0])["ci95"] == pytest.approx([2.0, 2.0])
    assert common.paired_ratio([20.0, 22.0, 18.0], [10.0, 11.0, 9.0])["within_noise"]  # too few rounds
    assert not common.paired_ratio([20.0, 22.0, 18.0, 21.0, 19.0], [10.0, 11.0, 9.0, 10.5, 9.5])["within_noise"]
    assert common.effect_text(1.05, (0.9, 1.2), noise=True, signed=False).startswith("within noise")
    assert common.effect_text(2.0, (1.8, 2.2), noise=False, unit="×", signed=False) == "2.00 [1.80, 2.20]×"
    slowdown = common.unpaired_difference([20.0, 21.0, 22.0, 20.5, 21.5], [10.0, 11.0, 12.0, 10.5, 11.5])
    assert not slowdown["within_noise"] and slowdown["median_ms"] == pytest.approx(10.0)
    assert len(common.load_average()) == 3


def test_interleaved_pauses_untimed_before_every_timed_call_and_never_in_warmup(monkeypatch):
    pauses, order = [], []
    monkeypatch.setattr(common.time, "sleep", lambda s: (pauses.append(s), order.append("pause")))
    fns = {"a": lambda: order.append("a"), "b": lambda: order.append("b")}
    common.interleaved(fns, warmup=1, reps=3, settle_s=0.25)
    assert pauses == [0.25] * 6
    assert order == ["a", "b"] + ["pause", "a", "pause", "b"] * 3
    pauses.clear()
    common.interleaved(fns, warmup=1, reps=2)
    assert pauses == []


def test_lstm_flop_count_matches_the_hand_count():
    # embedded rows [66, 56, 64], H = 256: recurrent product forward + input and weight gradients
    # (3 × 2·66·56·256·1024) and the input projection forward + weight gradient (2 × 2·66·56·64·1024).
    assert training_bound.lstm_flops_per_config_epoch(66, 56, 64) == 5_813_305_344 + 968_884_224


def test_training_bound_writes_both_parts(tmp_path, monkeypatch):
    monkeypatch.setattr(training_bound, "SHAPES", (("tiny", 2, 4, 8, 16), ("tiny unbatched", 0, 4, 8, 16)))
    figs = training_bound.main(training_bound.Args(out=tmp_path, reps=2, sample_gflop=1e-6, grids=(2,), epochs=1,
                                                   grid_reps=1, settle_s=0.0))
    data = json.loads((tmp_path / "training_bound.json").read_text())
    assert set(data["matmuls"]) == {"tiny", "tiny unbatched"} and data["matmuls"]["tiny"]["calls"] == 1
    assert all(v["gflops"]["jax"] > 0 and v["gflops"]["torch"] > 0 for v in data["matmuls"].values())
    assert set(data["grid"]) >= {"jax × 2", "PyTorch × 1", "flops_per_config_epoch"}
    assert data["grid"]["rows"] == [66, 56, 64] and figs["grid"]["jax × 2"]["configs"] == 2
    assert "| jax × 2 | 2 |" in (tmp_path / "training_bound.md").read_text()


def test_xla_versions_appends_one_line_per_run_and_tables_them_all(tmp_path, monkeypatch):
    monkeypatch.setattr(xla_versions, "SIZES", {"embedded": (2, 3, 4, 5, 1)})
    xla_versions.main(["--out", str(tmp_path), "--reps", "1"])
    text = xla_versions.main(["--out", str(tmp_path), "--reps", "1"])
    lines = (tmp_path / "xla_versions.jsonl").read_text().splitlines()
    assert len(lines) == 2 and json.loads(lines[0])["shape"] == [2, 3, 4, 5, 1]
    assert text.count(f"| {jax.__version__} | embedded [2, 3, 4, 5, 1] |") == 2


def test_search_halving_benchmark_writes_both_arms_and_their_comparison(tmp_path):
    from benchmarks import search_halving
    from safe_jax.rollouts import synthetic

    store = tmp_path / "store"
    synthetic.write_store(store, synthetic.SyntheticConfig(episodes_per_task=8, dim=6, min_task_len=10,
                                                           max_task_len=14))
    res = search_halving.main(search_halving.Args(store=store, preset=None, epochs=9, out=tmp_path / "out",
                                                  name="sh"))
    arms = res["models"]["mlp"]  # 3 lr x 3 λ: rungs of 1, 3 and 9 epochs for 9, 3 and 1 configurations
    assert arms["exhaustive"]["config_epochs"] == 9 * 9 > arms["halving"]["config_epochs"] == 9 + 3 * 2 + 6
    assert 1 <= arms["compare"]["rank_of_halving_choice"] <= 9
    data = json.loads((tmp_path / "out" / "sh.json").read_text())
    assert data["machine"]["cores"] >= 1 and "| mlp | halving |" in (tmp_path / "out" / "sh.md").read_text()


def test_search_halving_chain_compares_the_chains_search_reports(tmp_path):
    from benchmarks import search_halving_chain as chain
    from libero_runner.organism import pipeline as P
    from safe_jax.commands import evaluate
    from safe_jax.rollouts import synthetic

    products = tmp_path / "organisms"
    base = products / "stores" / "pi0" / "libero_object"
    synthetic.write_store(base, synthetic.SyntheticConfig(episodes_per_task=8, dim=6, min_task_len=10,
                                                          max_task_len=14))
    stages = {s.name: s for s in P.stages(tmp_path / "cache", products)}
    for arm, wall in (("exhaustive", 60.0), ("halving", 20.0)):  # SAFE-MLP only, 9 epochs: a small stand-in
        stage = stages[f"search:pi0:{arm}"]
        evaluate.main(["--store", str(base), "--search", arm, "--models", "mlp", "--epochs", "9",
                       "--out", str(stage.products[0]), "--search-dir", str(tmp_path / "cache" / arm)])
        run = {"wall_s": wall, "rc": 0, "load_1m": {"start": 1.0, "mean": 1.5, "max": 2.0, "end": 1.0}, "cpus": 2}
        P.record_path(products, stage).parent.mkdir(parents=True, exist_ok=True)
        P.record_path(products, stage).write_text(json.dumps({"runs": [run], "products": {}}))
    res = chain.main(chain.Args(products=products, out=tmp_path / "out"))
    assert set(res["arms"]) == {"exhaustive", "halving"} and not res["projected"]  # no LSTM stage has run
    mlp = res["arms"]["exhaustive"]["models"]["mlp"], res["arms"]["halving"]["models"]["mlp"]
    assert mlp[0]["config_epochs"] == 9 * 9 > mlp[1]["config_epochs"] == 9 + 3 * 2 + 6  # 3 lr x 3 λ
    assert 1 <= res["compare"]["mlp"]["rank_of_halving_choice"] <= 9 and res["compare"]["mlp"]["speedup_wall"] == 3.0
    md = (tmp_path / "out" / "search_halving_organism_pi0.md").read_text()
    assert "| search:pi0:halving | mlp | 0.3 min | 1.5 / 2.0 | 1 |" in md and "mlp: halving's choice ranks" in md


def test_drift_evidence_tables_the_chains_audits_beside_the_windowed_test(tmp_path):
    from benchmarks import drift_evidence
    from safe_jax.commands import main as cli
    from safe_jax.rollouts import store as S
    from safe_jax.rollouts import synthetic

    # one deployment drawn twice (episodes 0-19 train and calibrate, 20-39 come later), and its failures alone
    home, fresh, failing = (S.RolloutWriter(tmp_path / n) for n in ("home", "fresh", "failing"))
    for meta, arrays in synthetic.generate(synthetic.SyntheticConfig(episodes_per_task=40, dim=8, min_task_len=8,
                                                                     max_task_len=12, signal=4.0)):
        (home if meta["episode_index"] < 20 else fresh).write_episode(meta, arrays)
        if meta["episode_index"] >= 20 and not meta["success"]:
            failing.write_episode(meta, arrays)
    det, drift = tmp_path / "det", tmp_path / "organisms" / "drift" / "pi0"
    assert cli.entry(["train", "--store", str(tmp_path / "home"), "--out", str(det), "--epochs", "40",
                      "--lrs", "1e-3", "--l2s", "1e-2"]) == 0
    for name, store, extra in ((drift_evidence.IN_DISTRIBUTION, "fresh", ["--tasks", "seen"]),
                               ("failing", "failing", [])):
        assert cli.entry(["audit", "--detector", str(det), "--store", str(tmp_path / store), "--out",
                          str(drift / name), "--orderings", "200", *extra]) == 0
    res = drift_evidence.main(drift_evidence.Args(products=tmp_path / "organisms", out=tmp_path / "out", streams=300))
    ok, bad = res["streams"][drift_evidence.IN_DISTRIBUTION], res["streams"]["failing"]
    assert ok["orderings"] == bad["orderings"] == 200
    for m in ok["martingale"]:  # in distribution: at most δ within its interval
        assert m["ci95"][0] <= m["delta"] and m["ci95"][0] <= m["share"] <= m["ci95"][1]
    # a stream of failures alone alarms more often, under both tests, and is estimated to succeed less
    assert bad["martingale"][1]["share"] > ok["martingale"][1]["share"] and bad["martingale"][1]["delay"][0] >= 1
    assert bad["windowed"]["share"] > ok["windowed"]["share"] and bad["flag_rate"] > ok["flag_rate"]
    assert bad["success_rate"]["true"] == 0.0 and bad["success_rate"]["estimate"] < ok["success_rate"]["estimate"]
    growth = [g["share"] for g in res["growth"]]
    assert growth[-1] > growth[0] and growth[-1] >= 0.2  # the naive test's false alarms grow with the stream
    md = (tmp_path / "out" / "drift_organism_pi0.md").read_text()
    assert f"| {drift_evidence.IN_DISTRIBUTION} |" in md and "| 1000 |" in md
