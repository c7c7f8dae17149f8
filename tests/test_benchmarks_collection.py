"""The collection benchmark runs on a tiny setting of the real simulator and writes a well-formed
result (no timing is asserted)."""

import json

import pytest

pytestmark = pytest.mark.libero


def test_collection_benchmark_writes_figures(tmp_path):
    pytest.importorskip("libero")
    from benchmarks import collection

    collection.main(["--out", str(tmp_path), "--suite", "libero_10", "--task", "0", "--max-steps", "10",
                     "--step-samples", "2", "--resets", "1"])
    files = {p.suffix: p for p in tmp_path.iterdir()}
    assert {".json", ".md"} <= set(files), sorted(tmp_path.iterdir())
    data = json.loads(files[".json"].read_text())
    assert data["machine"]["cores"] >= 1 and "cpu_model" in data["machine"]
    assert set(data["episodes"]) == {"render_all", "render_query_steps"}
    assert data["episode_speedup"] > 0
    assert "speed-up" in files[".md"].read_text()
