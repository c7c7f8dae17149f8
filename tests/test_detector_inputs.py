"""A detector's inputs, each taken one way: its store's rollouts (the dimension checked once, for every
command that loads a detector with a store) and its CP band on the successes among given rows."""

import numpy as np
import pytest

from safe_jax.evaluation import splits
from safe_jax.method import checkpoint, conformal
from safe_jax.method import detectors as D
from safe_jax.rollouts import store, synthetic

CFG = synthetic.SyntheticConfig(n_tasks=4, episodes_per_task=8, dim=6, min_task_len=6, max_task_len=9)


@pytest.fixture(scope="module")
def syn_store(tmp_path_factory):
    return synthetic.write_store(tmp_path_factory.mktemp("syn"), CFG)


def _detector(path, input_dim: int):
    cfg = D.DetectorConfig(kind="mlp", input_dim=input_dim, hidden=8)
    _, params = D.split_params(cfg, 0)
    return checkpoint.save_detector(path, cfg, params, feature_name=synthetic.FEATURE_NAME)


def test_a_detector_loads_with_its_stores_rollouts_and_refuses_another_dimension(syn_store, tmp_path):
    det, batch = checkpoint.load_with_rollouts(_detector(tmp_path / "fits", CFG.dim), syn_store)
    assert det.feature_dim == batch.dim == CFG.dim and batch.feature_name == synthetic.FEATURE_NAME
    wrong = _detector(tmp_path / "wrong", CFG.dim + 1)
    with pytest.raises(checkpoint.CheckpointError, match=f"store feature dim {CFG.dim} != detector .*'s {CFG.dim + 1}"):
        checkpoint.load_with_rollouts(wrong, syn_store)
    with pytest.raises(checkpoint.CheckpointError, match="store feature dim"):
        checkpoint.load_detector(wrong).fitting(batch, syn_store)


def test_the_band_is_calibrated_on_the_successes_among_the_rows_over_the_padded_horizon(syn_store):
    batch = store.load_rollouts(syn_store, synthetic.FEATURE_NAME)
    rows = splits.task_split(batch.task_ids, 0).eval_seen
    assert 0 < int(batch.labels[rows].sum()) < rows.size  # failures among the rows: they must be left out
    scores = np.random.default_rng(0).normal(size=(rows.size, batch.features.shape[1])).astype(np.float32)
    ok = batch.labels[rows] == 0
    for seed, quantile in ((0, "authors"), (3, "conservative")):
        got = conformal.calibrate_successes(batch, rows, scores, (0.1, 0.2), seed=seed, quantile=quantile)
        want = conformal.calibrate(scores[ok], batch.lengths[rows][ok], (0.1, 0.2), seed=seed,
                                   length=batch.features.shape[1], quantile=quantile)
        assert got.upper.shape == (2, batch.features.shape[1])
        np.testing.assert_array_equal(got.upper, want.upper)
