"""The halt trade-off read from metrics.json: failure time saved is 1 − T-det exactly (the share of each
failure's calls after its first flag, 0 when never flagged), and successes lost is FPR."""

import json

import numpy as np
import pytest

from benchmarks import halt_tradeoff
from safe_jax.evaluation import metrics
from safe_jax.method import conformal


def test_one_minus_t_det_is_the_share_of_failure_calls_a_halt_skips():
    lengths = np.array([8, 5, 6, 7, 4])
    labels = np.array([1, 1, 1, 0, 0])
    t = np.arange(8, dtype=np.float32)
    scores = np.stack([0.5 * (t + 1), np.full(8, 0.1), t + 1, np.zeros(8), np.where(t >= 3, 3.0, 0.0)])
    scores = scores.astype(np.float32)  # failure 1 never flags, success 4 does at its last call
    mask = np.arange(8)[None] < lengths[:, None]
    band = np.full((1, 8), 2.5, np.float32)
    out = metrics.cp_metrics(scores, mask, lengths, labels, band)
    first = np.asarray(conformal.first_flag(scores, mask, band[0], rule="above"))
    saved = [1 - (first[i] + 1) / lengths[i] if first[i] >= 0 else 0.0 for i in range(3)]
    assert first.tolist() == [5, -1, 2, -1, 3]
    assert 1 - float(out["t_det"][0]) == pytest.approx(np.mean(saved), abs=1e-6)
    lost = np.mean([first[i] >= 0 for i in (3, 4)])
    assert float(out["fpr"][0]) == pytest.approx(lost)


def test_the_table_is_the_splits_mean_of_fpr_and_one_minus_t_det(tmp_path):
    def seed(fpr, tpr, t_det):
        return {"cp_unseen": {"alphas": [0.1, 0.2], "fpr": fpr, "tpr": tpr, "t_det": t_det}}

    method = {"name": "SAFE-MLP", "per_seed": [seed([0.1, 0.3], [0.5, 0.9], [0.6, 0.4]),
                                                seed([0.2, 0.5], [0.7, 1.0], [0.8, 0.2])]}
    path = tmp_path / "metrics.json"
    path.write_text(json.dumps({"methods": {"SAFE-MLP": method}, "n_rollouts": 10, "n_failures": 5}))
    figures = halt_tradeoff.main(halt_tradeoff.Args(metrics=path, out=tmp_path, methods=("SAFE-MLP",),
                                                    alphas=(0.2,)))
    np.testing.assert_allclose(figures["SAFE-MLP"]["failure_time_saved"], [[0.4, 0.6], [0.2, 0.8]])
    row = next(line for line in (tmp_path / "halt_tradeoff.md").read_text().splitlines() if "| 0.2 |" in line)
    assert row.split("|")[3:6] == [" 40.00 ± 10.00 ", " 95.00 ± 5.00 ", " 70.00 ± 10.00 "]
    assert (tmp_path / "halt_tradeoff.png").stat().st_size > 1000
    method["per_seed"][1]["cp_unseen"]["alphas"] = [0.1, 0.25]
    path.write_text(json.dumps({"methods": {"SAFE-MLP": method}}))
    with pytest.raises(ValueError, match="different α grids"):
        halt_tradeoff.main(halt_tradeoff.Args(metrics=path, out=tmp_path, methods=("SAFE-MLP",)))
