"""The commands hold the library's own configs: the documented defaults are exactly the ones the
commands had when they re-listed the fields, and the old flag names still set them."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import tyro

from safe_jax.commands.demo import Demo
from safe_jax.commands.evaluate import Evaluate
from safe_jax.commands.train import Train
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid
from safe_jax.method import training


def test_demo_defaults_are_the_protocol_make_demo_always_ran():
    # what `safe-jax demo` built by hand before (README's table comes from it)
    before = ProtocolConfig(
        models=("mlp", "lstm"), seeds=(0, 1, 2), grid=SafeGrid(lrs=(1e-3, 3e-3), l2s=(1e-2,)),
        train=training.TrainConfig(epochs=300), alpha=0.15, lstm_epochs=60)
    assert tyro.cli(Demo, args=[]).protocol == before
    assert Demo().protocol == before and Demo().baselines and Demo().out == Path("runs/demo")


def test_evaluate_and_train_defaults_are_the_papers_protocol():
    assert tyro.cli(Evaluate, args=["--store", "s"]).protocol == ProtocolConfig()
    t = tyro.cli(Train, args=["--store", "s", "--out", "o"])
    assert t.protocol() == ProtocolConfig(models=("mlp",), seeds=(0,))
    assert t.grid.lrs == (1e-4, 3e-4, 1e-3) and t.grid.l2s == (1e-3, 1e-2, 1e-1) and t.train.epochs == 1000


def test_the_old_flag_names_set_the_nested_configs():
    e = tyro.cli(Evaluate, args=["--store", "s", "--models", "mlp", "--seeds", "0", "1", "--lrs", "1e-3", "--l2s",
                                 "0.1", "--epochs", "5", "--lstm-epochs", "3", "--alpha", "0.1"])
    p = e.protocol
    assert (p.models, p.seeds, p.grid.lrs, p.grid.l2s, p.train.epochs, p.lstm_epochs, p.alpha) == (
        ("mlp",), (0, 1), (1e-3,), (0.1,), 5, 3, 0.1)
    d = tyro.cli(Demo, args=["--seeds", "0", "--epochs", "7", "--lstm-epochs", "2", "--no-baselines"])
    assert (d.protocol.seeds, d.protocol.train.epochs, d.protocol.lstm_epochs, d.baselines) == ((0,), 7, 2, False)
    assert d.protocol.grid == Demo().protocol.grid  # untouched fields keep the demo's values
    t = tyro.cli(Train, args=["--store", "s", "--out", "o", "--model", "lstm", "--seed", "2", "--epochs", "9",
                              "--lrs", "1e-3", "--batch-size", "64", "--overwrite"])
    assert (t.model, t.seed, t.train.epochs, t.train.batch_size, t.grid.lrs, t.overwrite) == (
        "lstm", 2, 9, 64, (1e-3,), True)


@pytest.mark.skipif(importlib.util.find_spec("openpi") is None, reason="the organism's configs import openpi")
def test_organism_train_takes_model_spec_and_optim_config_with_their_flag_names():
    from libero_runner.organism.train import OptimConfig
    from libero_runner.organism.train_cli import Train as OrganismTrain
    from openpi_hooks.small_models.organism_model import ModelSpec

    default = tyro.cli(OrganismTrain, args=["--demos", "d", "--out", "o"])
    # the values the hand-built ModelSpec / OptimConfig of the old CLI had
    assert default.model == ModelSpec(siglip_variant="mu/32", action_horizon=10)
    assert default.optim == OptimConfig(batch_size=16, num_steps=2000, peak_lr=5e-4, warmup_steps=100,
                                        weight_decay=1e-4, augment=False, train_embedding=False, seed=0)
    a = tyro.cli(OrganismTrain, args=["--demos", "d", "--out", "o", "--siglip-variant", "S/16", "--action-horizon",
                                      "5", "--batch-size", "4", "--num-steps", "10", "--peak-lr", "1e-3",
                                      "--warmup-steps", "2", "--weight-decay", "0", "--augment", "--train-embedding",
                                      "--seed", "3", "--clip-norm", "0.5"])
    assert (a.model.siglip_variant, a.model.action_horizon) == ("S/16", 5)
    assert (a.optim.batch_size, a.optim.num_steps, a.optim.peak_lr, a.optim.warmup_steps, a.optim.weight_decay,
            a.optim.augment, a.optim.train_embedding, a.optim.seed, a.optim.clip_norm) == (
        4, 10, 1e-3, 2, 0.0, True, True, 3, 0.5)
