"""The protocol's search with ``--backend ray`` on a local Ray instance (num_cpus=2) started here: the exhaustive
grid and successive halving give the local result bit for bit, and the driver keeps the units on its disk so a
rerun trains nothing."""

from __future__ import annotations

import dataclasses
import json

import pytest

ray = pytest.importorskip("ray")

from safe_jax.evaluation import evaluate, search_backend  # noqa: E402
from safe_jax.evaluation.protocol_config import ProtocolConfig, SafeGrid  # noqa: E402
from safe_jax.method import training  # noqa: E402
from safe_jax.rollouts import store, synthetic  # noqa: E402

PCFG = ProtocolConfig(models=("mlp", "lstm"), seeds=(0, 1), grid=SafeGrid(lrs=(1e-3, 3e-3), l2s=(1e-3, 1e-2)),
                      train=training.TrainConfig(epochs=9), hidden=8)


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    synthetic.write_store(root, synthetic.SyntheticConfig(episodes_per_task=8, dim=6, min_task_len=10, max_task_len=14))
    return store.load_rollouts(root)


@pytest.fixture(scope="module")
def ray_run():
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=200 * 2**20, logging_level="WARNING")
    with search_backend.runner("ray") as run:  # Ray already runs: used, not started or stopped here
        yield run
    assert ray.is_initialized()
    ray.shutdown()


def _json(res) -> str:
    return json.dumps(res.to_json(), sort_keys=True)


@pytest.mark.parametrize("search", ["exhaustive", "halving"])
def test_ray_gives_the_local_result_bit_for_bit(batch, ray_run, search, tmp_path, monkeypatch):
    pcfg = dataclasses.replace(PCFG, search=search)
    local = evaluate.run_protocol(batch, pcfg, progress=False)
    on_ray = evaluate.run_protocol(batch, pcfg, progress=False, run=ray_run, search_dir=tmp_path)
    assert _json(on_ray) == _json(local)
    assert list(tmp_path.glob("*.npz"))  # the driver saved the units the workers trained
    # a rerun here loads them all: nothing trains
    monkeypatch.setattr(training, "advance_grid", lambda *a, **k: pytest.fail("trained again"))
    assert _json(evaluate.run_protocol(batch, pcfg, progress=False, search_dir=tmp_path)) == _json(local)


def test_an_unknown_backend_is_a_one_line_error():
    from safe_jax.shared.errors import ConfigError

    with pytest.raises(ConfigError, match="--backend"), search_backend.runner("spark"):
        pass
