"""Benchmarks run on a small setting and write well-formed results (no timing is asserted)."""

import json

from benchmarks import conformal as bench_cp
from benchmarks import training as bench_train


def test_training_benchmark_writes_figures(tmp_path):
    figs = bench_train.main(bench_train.Args(out=tmp_path, rollouts=12, steps=6, dim=16, epochs=2, grid=3, peak_n=128))
    data = json.loads((tmp_path / "training.json").read_text())
    assert data["machine"]["cores"] >= 1 and data["matmul_peak_gflops"] > 0
    for kind in ("mlp", "lstm"):
        m = data["models"][kind]
        assert m["grid_vmapped_s"] > 0 and m["grid_sequential_s"] > 0 and m["grid_size"] == 3
        assert m["one_run_1000_epochs_s_extrapolated"] == m["one_run_s_per_epoch"] * 1000
    assert "| mlp |" in (tmp_path / "training.md").read_text()
    assert figs["models"].keys() == {"mlp", "lstm"}


def test_conformal_benchmark_writes_figures(tmp_path):
    bench_cp.main(bench_cp.Args(out=tmp_path, rollouts=20, steps=30, alphas=5, reps=2))
    data = json.loads((tmp_path / "conformal.json").read_text())
    assert set(data["timings"]) == {"vmapped", "python_loop"} and data["speedup"] > 0
    assert len(data["timings"]["vmapped"]["samples_ms"]) == 2
