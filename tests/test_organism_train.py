"""Behaviour cloning of the organism's π0 on a tiny synthetic demo store (no simulator):
the demo -> sample pipeline, a loss that falls, an exact resume, openpi-readable checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("openpi")
pytestmark = pytest.mark.openpi

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from libero_runner.organism import dataset as D  # noqa: E402
from libero_runner.organism import train as T  # noqa: E402
from libero_runner.organism.demos import DEMO_KIND  # noqa: E402
from openpi_hooks.small_models import organism_checkpoint as C  # noqa: E402
from openpi_hooks.small_models import organism_model as M  # noqa: E402
from safe_jax.rollouts.store import RolloutWriter  # noqa: E402

SPEC = M.ModelSpec()
INSTRUCTIONS = {
    0: "pick up the alphabet soup and place it in the basket",
    1: "pick up the butter and place it in the basket",
    2: "pick up the milk and place it in the basket",
}


def _write_demo(writer, task_id, episode, *, success=True, T_rec=6, R=5, seed=0):
    """A demo in the recorder's format whose actions depend on the task and the state, and whose
    images carry the task (a task-coloured square)."""
    rng = np.random.default_rng(seed)
    n = T_rec * R - 3  # the last block is partial
    state = rng.normal(size=(T_rec, 8)).astype(np.float32)
    steps = np.zeros((T_rec * R, 7), np.float32)
    for i in range(T_rec * R):
        steps[i, :3] = 0.5 * np.tanh(state[min(i // R, T_rec - 1), :3]) + 0.3 * (task_id - 0.5)
        steps[i, 6] = 1.0 if i > n // 2 else -1.0
    steps[n:] = steps[n - 1]
    img = rng.integers(0, 40, (T_rec, 224, 224, 3), dtype=np.uint8)
    img[:, 80:140, 80:140, task_id % 3] = 255
    meta = {"kind": DEMO_KIND, "task_id": task_id, "task_name": f"t{task_id}", "instruction": INSTRUCTIONS[task_id],
            "episode_index": episode, "init_state_index": episode, "seed": 7, "success": success, "error": None,
            "num_policy_steps": n}
    arrays = {"env_step": 10 + R * np.arange(T_rec, dtype=np.int32), "image": img, "wrist_image": img[:, ::-1].copy(),
              "state": state, "actions": steps.reshape(T_rec, R, 7), "expert_actions": steps.reshape(T_rec, R, 7),
              "phase": np.zeros((T_rec, R), np.int8)}
    writer.write_episode(meta, arrays)
    return steps[:n], state


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("demos")
    w = RolloutWriter(root)
    raw = {0: _write_demo(w, 0, 0, seed=1), 1: _write_demo(w, 1, 0, seed=2)}
    _write_demo(w, 1, 1, success=False, seed=3)  # a failed demo: never a training sample
    _write_demo(w, 2, 0, seed=4)  # an unseen task: excluded by tasks=(0, 1)
    return root, raw


def test_action_chunks_repeat_the_last_action_past_the_end():
    steps = np.arange(7, dtype=float)[:, None] * np.ones((1, 2))
    chunks = D.action_chunks(steps, np.array([0, 5]), horizon=4)
    np.testing.assert_array_equal(chunks[0, :, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(chunks[1, :, 0], [5, 6, 6, 6])


def test_training_set_holds_only_successful_seen_demos_through_openpi_transforms(store):
    root, raw = store
    data = D.load_training_set(root, SPEC, tasks=(0, 1))
    assert sorted(data.episode_keys) == ["task000_ep0000", "task001_ep0000"]
    assert len(data) == 12 and sorted(set(data.task_ids.tolist())) == [0, 1]
    assert data.images["base_0_rgb"].shape == (12, 224, 224, 3) and data.images["base_0_rgb"].dtype == np.uint8
    assert data.actions.shape == (12, SPEC.action_horizon, SPEC.action_dim)
    assert data.state.shape == (12, SPEC.action_dim)
    # un-normalising gives back the expert's clean action chunks (7-D, zero-padded to 8)
    st = data.norm_stats["actions"]
    first = data.actions[data.task_ids == 0][0]
    np.testing.assert_allclose(first[:, :7] * (st.std + 1e-6) + st.mean, raw[0][0][: SPEC.action_horizon], atol=1e-5)
    np.testing.assert_array_equal(first[:, 7], 0.0)
    # the prompt is tokenised once per task: equal within a task, different across tasks
    tok = {t: data.tokens[data.task_ids == t] for t in (0, 1)}
    assert all((v == v[0]).all() for v in tok.values()) and not np.array_equal(tok[0][0], tok[1][0])
    with pytest.raises(D.DatasetError, match="no successful expert demos"):
        D.load_training_set(root, SPEC, tasks=(5,))


def _params_of(out):
    o = C.load(out)
    return o.state, o.graphdef, o.step


OPTIM = T.OptimConfig(batch_size=4, num_steps=12, peak_lr=2e-3, warmup_steps=1, seed=0)


def _train_kwargs(root):
    return {"store": root, "tasks": (0, 1), "spec": SPEC, "optim": OPTIM, "save_every": 100, "log_every": 100,
            "progress": False}


@pytest.fixture(scope="module")
def trained(store, tmp_path_factory):
    """12 uninterrupted steps (the compile of the train step dominates)."""
    out = tmp_path_factory.mktemp("organism") / "full"
    return out, T.train(out=out, **_train_kwargs(store[0]))


@pytest.mark.slow  # one train-step compile (without the persistent cache) + one eval compile
def test_training_lowers_the_loss_and_resumes_exactly(store, trained, tmp_path):
    root, _ = store
    kw = _train_kwargs(root)
    full_dir, full = trained
    assert full.step == 12 and len(full.losses) == 12 and all(np.isfinite(full.losses))

    calls = {"n": 0}

    def stop_after_5():
        calls["n"] += 1
        return calls["n"] > 5

    part = T.train(out=tmp_path / "resumed", should_stop=stop_after_5, **kw)
    assert part.step == 5  # stopped, and saved what it had
    rest = T.train(out=tmp_path / "resumed", **kw)
    assert rest.step == 12 and len(rest.losses) == 7
    np.testing.assert_allclose(part.losses + rest.losses, full.losses, rtol=1e-5)
    a, graphdef, _ = _params_of(full_dir)
    b, _, _ = _params_of(tmp_path / "resumed")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-7)

    # the flow-matching loss on the training set (fixed noise and times) fell
    data = D.load_training_set(root, SPEC, tasks=(0, 1))
    batch = jax.tree.map(jnp.asarray, data.batch(np.arange(len(data))))
    _, init_frozen, init_params = M.split_model(M.make_model(SPEC, seed=0), train_embedding=False)
    _, trained_frozen, trained_params = M.split_model(_merge(graphdef, a), train_embedding=False)
    rng = jax.random.key(123)
    eval_loss = T.compiled_eval_loss(SPEC)
    before = float(eval_loss(init_params, init_frozen, batch, rng))
    after = float(eval_loss(trained_params, trained_frozen, batch, rng))
    assert after < 0.8 * before, (before, after)

    # openpi's own loader reads the params; the embedding (frozen by default) is saved too
    from openpi.models import model as openpi_model

    params = openpi_model.restore_params(full_dir / "checkpoints" / "12" / "params", restore_type=np.ndarray)
    assert params["PaliGemma"]["llm"]["embedder"]["input_embedding"].shape[0] == 257152
    cfg = json.loads((full_dir / C.CONFIG_FILE).read_text())
    assert cfg["tasks"] == [0, 1] and cfg["model"]["siglip_variant"] == "mu/32"
    assert (full_dir / "assets" / "libero_object" / "norm_stats.json").exists()

    # a different model in the same directory is refused (resuming would mix two runs)
    with pytest.raises(T.TrainError, match="different model"):
        T.train(out=full_dir, **{**kw, "spec": M.ModelSpec(action_horizon=5)})


def _merge(graphdef, state):
    import flax.nnx as nnx

    return nnx.merge(graphdef, state)


def assert_compact_answers_as_full(full_dir, out):
    """Writes the compact checkpoint of ``full_dir`` to ``out``; its policy's actions equal the full one's, bit
    for bit, on three prompts (the frozen embedding rebuilt from the seed, the trained parameters from the npz)."""
    from openpi_hooks.small_models import tiny

    C.write_compact(full_dir, out)
    assert C.is_compact(out) and not (out / "checkpoints").exists()
    # openpi's own Policy.infer is compiled without JAX's persistent cache here: a sampler loaded from that
    # cache on XLA:CPU can return other draws (openpi_hooks.models.jax_cache), which would hide what this checks
    with tiny.persistent_cache_disabled():
        full, compact = C.load_policy(full_dir, seed=3), C.load_policy(out, seed=3)
        for prompt in INSTRUCTIONS.values():
            a = full.infer(tiny.libero_example(prompt=prompt))["actions"]
            b = compact.infer(tiny.libero_example(prompt=prompt))["actions"]
            np.testing.assert_array_equal(a, b)
    for x, y in zip(jax.tree.leaves(C.load(full_dir).state), jax.tree.leaves(C.load(out).state), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    return out


def served_as_policy_organism(compact, *, step: int = 12, horizon: int = SPEC.action_horizon):
    """`safe-jax serve policy:organism --policy.dir DIR` (its start-up self-check included) answers openpi's
    stock client, and `collect --policy organism:DIR` builds the same policy in-process."""
    from openpi_client import websocket_client_policy

    from libero_runner.collection.policies import PolicySpec, make_policy
    from openpi_hooks.serving import serve as serve_cli
    from openpi_hooks.serving.server import serve_in_thread
    from openpi_hooks.small_models import tiny

    example = tiny.libero_example(prompt=INSTRUCTIONS[0])
    server = serve_cli.create_server(serve_cli.Args(host="127.0.0.1", port=0,
                                                    policy=serve_cli.Organism(dir=compact)))
    serve_in_thread(server)
    try:
        client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)
        assert client.get_server_metadata()["organism_step"] == step
        reply = client.infer(example)
        assert reply["actions"].shape == (horizon, 7) and np.isfinite(reply["actions"]).all()
    finally:
        server.shutdown()
    in_process = make_policy(PolicySpec(url=f"organism:{compact}"))
    assert in_process.infer(example)["actions"].shape == (horizon, 7)


@pytest.mark.slow  # a model init per load (the 257k-row embedding) and a sampler compile per policy
def test_a_compact_checkpoint_answers_bit_identically_and_refuses_what_it_cannot_rebuild(trained, tmp_path):
    full_dir, _ = trained
    out = assert_compact_answers_as_full(full_dir, tmp_path / "compact")
    params_mb = (out / C.COMPACT_PARAMS).stat().st_size / 1e6
    assert params_mb < 5, params_mb  # the full checkpoint holds the 16.5 M-parameter embedding besides
    cfg = json.loads((out / C.CONFIG_FILE).read_text())
    assert cfg["compact"]["step"] == 12 and cfg["compact"]["frozen_seed"] == OPTIM.seed

    served_as_policy_organism(out)

    with pytest.raises(C.OrganismCheckpointError, match="compact already"):
        C.write_compact(out, tmp_path / "again")
    from safe_jax.shared.atomic_dir import OutputExistsError

    with pytest.raises(OutputExistsError):  # nothing is written over without --overwrite
        C.write_compact(full_dir, out)
    with pytest.raises(C.OrganismCheckpointError, match="step 12 only"):
        C.load(out, step=5)

    # another seed would rebuild another embedding: refused in one line, not served with wrong weights
    cfg["compact"]["frozen_seed"] = 1
    (out / C.CONFIG_FILE).write_text(json.dumps(cfg))
    with pytest.raises(C.OrganismCheckpointError, match="differ from the ones it was trained with"):
        C.load(out)
    with pytest.raises(C.OrganismCheckpointError, match="not an organism checkpoint"):
        C.load(tmp_path)


@pytest.mark.slow
@pytest.mark.libero
def test_trained_organism_runs_in_libero_and_its_rollouts_load(trained, tmp_path):
    """The checkpoint as an openpi policy (LIBERO request -> 7-D action chunk) and through the
    feature-emitting policy + the runner: a short real episode lands in a store safe_jax reads."""
    pytest.importorskip("libero")
    from libero_runner.organism.cli import main
    from libero_runner.organism.policy import load_policy
    from openpi_hooks.small_models import tiny
    from safe_jax.rollouts.store import available_features, load_rollouts, read_manifest

    out_dir, _ = trained
    reply = load_policy(out_dir).infer(tiny.libero_example(prompt=INSTRUCTIONS[0]))
    assert reply["actions"].shape == (SPEC.action_horizon, 7) and np.all(np.isfinite(reply["actions"]))

    with pytest.raises(SystemExit) as e:
        main(["rollouts", "--policy", str(out_dir), "--out", str(tmp_path / "roll"), "--tasks", "0",
              "--episodes-per-task", "1", "--max-steps", "10", "--quiet"])
    assert e.value.code == 0
    (rec,) = read_manifest(tmp_path / "roll")
    assert rec["error"] is None and rec["num_env_steps"] == 20 and rec["policy"].endswith(str(out_dir.resolve()))
    (feature,) = available_features(tmp_path / "roll")
    batch = load_rollouts(tmp_path / "roll", feature)
    assert batch.features.shape == (1, 2, 64) and np.isfinite(batch.features).all()


@pytest.mark.slow  # a sampler compile per policy
def test_other_norm_stats_replace_the_checkpoints_own_and_bad_ones_are_refused(trained, tmp_path):
    import shutil

    from openpi_hooks.small_models import tiny

    full_dir, _ = trained
    own = next((full_dir / "assets").glob("*/norm_stats.json")).parent
    same, broken = tmp_path / "same", tmp_path / "broken"
    shutil.copytree(own, same)
    shutil.copytree(own, broken)
    stats = json.loads((own / "norm_stats.json").read_text())
    state = stats["norm_stats"]["state"]  # the state normalised 2 std off: a broken deployment's inputs
    state["mean"] = [m + 2 * s for m, s in zip(state["mean"], state["std"], strict=True)]
    (broken / "norm_stats.json").write_text(json.dumps(stats))
    example = tiny.libero_example(prompt=INSTRUCTIONS[0])
    with tiny.persistent_cache_disabled():
        plain = C.load_policy(full_dir, seed=3).infer(example)["actions"]
        policy = C.load_policy(full_dir, seed=3, norm_stats=same)
        np.testing.assert_array_equal(policy.infer(example)["actions"], plain)  # the same stats: the same actions
        assert policy.metadata["organism_norm_stats"] == str(same.resolve())
        assert not np.allclose(C.load_policy(full_dir, seed=3, norm_stats=broken).infer(example)["actions"], plain)
    with pytest.raises(C.OrganismCheckpointError, match="no norm_stats.json there"):
        C.load_policy(full_dir, norm_stats=tmp_path)
    state["mean"] = state["mean"][:3]
    (broken / "norm_stats.json").write_text(json.dumps(stats))
    with pytest.raises(C.OrganismCheckpointError, match="'state' statistics do not match"):
        C.load_policy(full_dir, norm_stats=broken)
