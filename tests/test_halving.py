"""Successive halving over the protocol's search: the documented rungs, training that goes on from a saved state
as if it had never stopped, a learning rate too small to learn cut at the first rung while the choice stays
among the exhaustive grid's best, and an interrupted search that resumes at its last finished rung with the same
result bit for bit."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest

from safe_jax.evaluation import evaluate, halving
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid
from safe_jax.method import detectors as det_lib
from safe_jax.method import training
from safe_jax.rollouts import store, synthetic
from safe_jax.shared.errors import ConfigError

# 8 configurations (4 lr × 2 λ) with 2 init seeds each: rungs of 10 and 30 epochs keeping 8 and 3;
# lr 1e-6 cannot move an MLP in 10 epochs, so it must not survive the first rung.
GRID = SafeGrid(lrs=(1e-6, 3e-4, 1e-3, 3e-3), l2s=(1e-3, 1e-2), init_seeds=(0, 1))
PCFG = ProtocolConfig(models=("mlp",), seeds=(0, 1), grid=GRID, train=training.TrainConfig(epochs=30), hidden=16,
                      search="halving")


def test_the_rungs_are_the_documented_ones():
    assert halving.schedule(135, 1000, 3) == tuple(halving.Rung(e, n) for e, n in
                                                   ((12, 135), (37, 45), (111, 15), (333, 5), (1000, 2)))
    assert halving.schedule(9, 1000, 3) == tuple(halving.Rung(e, n) for e, n in ((111, 9), (333, 3), (1000, 1)))
    assert halving.schedule(1, 50, 3) == (halving.Rung(50, 1),)  # one configuration: plain training
    assert halving.schedule(8, 30, 3) == (halving.Rung(10, 8), halving.Rung(30, 3))
    # budgets that round to the same epoch merge into one rung that still cuts
    assert halving.schedule(81, 3, 3)[-1] == halving.Rung(3, 1)
    with pytest.raises(ConfigError, match="--halving-eta"):
        halving.schedule(9, 100, 1)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    synthetic.write_store(root, synthetic.SyntheticConfig(episodes_per_task=8, dim=6, min_task_len=10,
                                                          max_task_len=14, signal=1.5))
    return store.load_rollouts(root)


def test_training_goes_on_from_a_saved_state_as_if_it_had_not_stopped(batch):
    cfg = det_lib.DetectorConfig(kind="lstm", input_dim=batch.dim, hidden=8)
    grid = training.Grid.product((1e-3, 3e-3), (1e-2,), (0, 1))
    x, m, y = batch.features, batch.mask, batch.labels
    start = training.init_grid_state(cfg, grid, batch.num)
    whole, losses = training.advance_grid(cfg, grid, start, x, m, y, 12, chunks=12, progress=False)
    part, first = training.advance_grid(cfg, grid, start, x, m, y, 5, chunks=5, progress=False)
    # the survivors only (rows 3 and 1), in another order: each config's numbers are its own
    part = part.take([3, 1])
    sub = training.Grid(*(tuple(getattr(grid, a)[i] for i in (3, 1)) for a in ("lr", "l2", "seed")))
    rest, second = training.advance_grid(cfg, sub, part, x, m, y, 7, chunks=7, progress=False)
    assert rest.epochs == whole.epochs == 12
    np.testing.assert_allclose(np.concatenate([first[[3, 1]], second], 1), losses[[3, 1]], rtol=1e-6)
    for a, b in zip(jax.tree_util.tree_leaves(rest.params), jax.tree_util.tree_leaves(whole.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b)[[3, 1]], rtol=1e-5, atol=1e-7)
    # and train_grid is init + advance: the exhaustive path's numbers
    full = training.train_grid(cfg, grid, x, m, y, training.TrainConfig(epochs=12), chunks=12, progress=False)
    np.testing.assert_array_equal(full.losses, losses)


def _json(res) -> str:
    return json.dumps(res.to_json(), sort_keys=True)


@pytest.fixture(scope="module")
def plain(batch):
    return evaluate.run_protocol(batch, PCFG, progress=False)


def test_a_learning_rate_that_cannot_learn_is_cut_and_the_choice_is_among_the_best(batch, plain):
    row = plain.methods["SAFE-MLP"]
    info = row.search["halving"]
    assert [r["epochs"] for r in info["rungs"]] == [10, 30] and [r["configs"] for r in info["rungs"]] == [8, 3]
    survivors = info["rungs"][1]["kept"]
    assert all(k["lr"] != 1e-6 for k in survivors)
    assert info["config_epochs"] == 8 * 10 + 3 * 20 < info["exhaustive_config_epochs"] == 8 * 30
    chosen = row.per_seed[0].config
    same = {(s.config["lr"], s.config["l2"], s.config["seed"] % 1000) for s in row.per_seed}
    assert chosen["lr"] != 1e-6 and len(same) == 1  # one config for every split (init seeds offset per split)
    # the exhaustive grid's ranking of the same space: halving's choice is in its top 3 of 16 (lr x λ x init)
    exhaustive = evaluate.run_protocol(batch, dataclasses.replace(PCFG, search="exhaustive"),
                                       progress=False).methods["SAFE-MLP"]
    means = exhaustive.search["mean_auc_seen"]
    points = [p.config for p in exhaustive.per_seed[0].grid_auc_seen]
    rank = sorted(range(len(means)), key=lambda i: -means[i]).index(points.index(chosen))
    assert rank < 3, (rank, chosen)


def test_an_interrupted_search_resumes_at_its_last_rung_with_the_same_bits(batch, plain, tmp_path, monkeypatch):
    calls = {"n": 0, "stop_at": 3}  # rung 0 of both splits (2 calls), then killed in rung 1
    real = training.advance_grid

    def advance(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == calls["stop_at"]:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(training, "advance_grid", advance)
    with pytest.raises(KeyboardInterrupt):
        evaluate.run_protocol(batch, PCFG, progress=False, search_dir=tmp_path)
    assert len(list(tmp_path.glob("*rung0-*.npz"))) == 2 and not list(tmp_path.glob("*rung1-*.npz"))
    calls.update(n=0, stop_at=None)
    resumed = evaluate.run_protocol(batch, PCFG, progress=False, search_dir=tmp_path)
    assert calls["n"] == 2  # only rung 1 of the two splits trained
    assert _json(resumed) == _json(plain)
    calls["n"] = 0
    assert _json(evaluate.run_protocol(batch, PCFG, progress=False, search_dir=tmp_path)) == _json(plain)
    assert calls["n"] == 0  # everything loaded


def test_halving_needs_the_mean_selection():
    with pytest.raises(ConfigError, match="--select mean"):
        ProtocolConfig(search="halving", select="per_seed")
    with pytest.raises(ConfigError, match="--search"):
        ProtocolConfig(search="random")
