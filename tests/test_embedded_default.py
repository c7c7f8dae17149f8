"""The data `make demo` ships with: real LIBERO rollouts of the model organism, usable as is."""

from __future__ import annotations

import numpy as np
import pytest

from safe_jax import splits
from safe_jax.commands import demo
from safe_jax.store import load_rollouts, read_manifest


@pytest.fixture(scope="module")
def store():
    p = demo.embedded_default()
    if p is None:
        pytest.fail("safe_jax/data/default_store is missing: `make demo` would fall back to synthetic data")
    return p


def test_embedded_store_is_real_libero_rollouts_with_informative_labels(store):
    recs = read_manifest(store)
    assert {r["sim"] for r in recs} == {"libero"} and {r["suite"] for r in recs} == {"libero_object"}
    assert all(not r.get("error") for r in recs)
    batch = load_rollouts(store)
    assert batch.feature_name.startswith("pi0/pre_velocity:")
    rate = 1.0 - batch.labels.mean()
    assert 0.1 < rate < 0.9, f"success rate {rate:.2f}: labels would carry little information"
    assert np.isfinite(batch.features).all()


def test_every_split_can_calibrate_and_evaluate(store):
    # CP needs eval-seen successes; ROC-AUC on unseen tasks needs both outcomes there
    batch = load_rollouts(store)
    for seed in (0, 1, 2):
        sp = splits.task_split(batch.task_ids, seed)
        assert (batch.labels[sp.eval_seen] == 0).sum() >= 8
        assert set(np.unique(batch.labels[sp.eval_unseen])) == {0, 1}


def test_reports_name_the_embedded_data(store):
    name = demo.describe_embedded(store)
    assert name.startswith("embedded default: ") and "π0" in name


def test_real_rollouts_are_not_reported_as_synthetic(store, tmp_path):
    # the collector writes meta['policy'] as a description string; the synthetic set marks itself
    from safe_jax import synthetic

    assert not synthetic.is_synthetic(load_rollouts(store))
    assert synthetic.is_synthetic(load_rollouts(synthetic.write_store(tmp_path / "syn")))
