"""The organism v3 stage runner: a stage is done when its committed products match their recorded digests; a
stage whose inputs are missing is refused naming the stage that makes them; a machine that lost its cache
reruns the producer of what the next stage needs; each run's wall time and load are kept; and every command
of the real chain parses with the options of the command it names (a mistyped flag fails here, not hours
into a stretch of work)."""

from __future__ import annotations

import json
from pathlib import Path
import shutil

import numpy as np
import pytest
import tyro

from libero_runner.organism import pipeline as P
from safe_jax.rollouts import store
from safe_jax.rollouts.store import RolloutWriter, read_manifest


def _tiny_store(root: Path) -> Path:
    w = RolloutWriter(root)
    for ep in range(2):
        w.write_episode({"task_id": 0, "task_name": "t0", "episode_index": ep, "init_state_index": ep, "seed": 7,
                         "success": bool(ep), "instruction": "t"},
                        {"env_step": np.arange(3, dtype=np.int32), "actions": np.zeros((3, 2, 7), np.float32)})
    return root


def _chain(tmp_path: Path):
    """source -> (merge) cache/copy -> (merge) products/final: the runner's rules on a cheap core command."""
    src, cache, products = _tiny_store(tmp_path / "src"), tmp_path / "cache", tmp_path / "organisms"
    first = P.Stage("first", (("merge", str(src), "--out", str(cache / "copy")),), inputs=(src,),
                    cache=(cache / "copy",))
    second = P.Stage("second", (("merge", str(cache / "copy"), "--out", str(products / "final")),),
                     inputs=(cache / "copy",), products=(products / "final",))
    return [first, second], cache, products


def _states(chain, products):
    return [P.state_of(s, products) for s in chain]


def test_stages_run_in_order_record_their_cost_and_are_done_by_digest(tmp_path):
    chain, cache, products = _chain(tmp_path)
    first, second = chain
    assert [s.state for s in _states(chain, products)] == ["pending", "pending"]
    assert P.next_pending(_states(chain, products)) is first

    with pytest.raises(P.PipelineError, match=r"run `--run first` first"):
        P.run_stage(second, products, all_stages=chain, log=lambda _: None)

    rec = P.run_stage(first, products, all_stages=chain, log=lambda _: None)
    (run,) = rec["runs"]
    assert run["rc"] == 0 and run["wall_s"] > 0 and {"start", "mean", "max", "end"} <= set(run["load_1m"])
    assert [s.state for s in _states(chain, products)] == ["done", "pending"]
    assert P.next_pending(_states(chain, products)) is second
    P.run_stage(second, products, all_stages=chain, log=lambda _: None)
    assert [s.state for s in _states(chain, products)] == ["done", "done"]
    assert P.next_pending(_states(chain, products)) is None
    assert len(read_manifest(products / "final")) == 2
    table = P.status_markdown(_states(chain, products))
    assert "| second | done |" in table and "every stage is done" in table

    # a committed product that changed is not done
    rec_path = P.record_path(products, second)
    saved = json.loads(rec_path.read_text())
    saved["products"][str(products / "final")] = "0" * 64
    rec_path.write_text(json.dumps(saved))
    assert P.state_of(second, products).state == "stale"


def test_a_new_machine_reruns_the_producer_of_a_lost_cache(tmp_path):
    chain, cache, products = _chain(tmp_path)
    first, second = chain
    P.run_stage(first, products, all_stages=chain, log=lambda _: None)
    shutil.rmtree(cache)  # the machine was replaced: only the repository (the records) came back
    states = _states(chain, products)
    assert [s.state for s in states] == ["done, cache gone", "pending"]
    assert P.next_pending(states) is first  # second needs first's cache: first runs again, resuming
    with pytest.raises(P.PipelineError, match=r"this machine does not have: run `--run first` first"):
        P.run_stage(second, products, all_stages=chain, log=lambda _: None)
    rec = P.run_stage(first, products, all_stages=chain, log=lambda _: None)
    assert len(rec["runs"]) == 2  # both stretches' costs are kept


def test_a_failed_command_is_one_error_and_leaves_the_stage_not_done(tmp_path):
    products = tmp_path / "organisms"
    bad = P.Stage("bad", (("merge", str(tmp_path / "absent"), "--out", str(tmp_path / "x")),), inputs=(),
                  products=(tmp_path / "x",))
    with pytest.raises(P.PipelineError, match=r"exited 1; rerun the stage to resume"):
        P.run_stage(bad, products, all_stages=[bad], log=lambda _: None)
    rec = P.read_record(products, bad)
    assert rec["runs"][0]["rc"] == 1 and "products" not in rec
    assert P.state_of(bad, products).state == "started"  # its runs are kept; it resumes when rerun
    # a stopped run measured part of the stage, not the whole: it is not quoted as the stage's cost
    table = P.status_markdown([P.state_of(bad, products)])
    assert "as bad measured" not in table and "next: bad (not measured yet; 0 min run so far" in table


def test_a_started_rollout_stage_counts_its_stored_episodes(tmp_path):
    products = tmp_path / "organisms"
    out = products / "stores" / "k" / "suite"
    stage = P.Stage("rollouts:k:suite", (("merge", str(tmp_path / "absent"), "--out", str(out)),), inputs=(),
                    products=(out,), episodes=5)
    assert stage.episodes_stored() == 0
    _tiny_store(out)  # a stopped run left 2 finished episodes
    P.record_path(products, stage).parent.mkdir(parents=True)
    P.record_path(products, stage).write_text(json.dumps({"stage": stage.name, "runs": []}))
    assert "| rollouts:k:suite | started (2 of 5 episodes) |" in P.status_markdown([P.state_of(stage, products)])
    # a finished stage of the same command on another suite is not quoted as this one's cost
    other = P.Stage("rollouts:k:other", (), inputs=(), products=(tmp_path / "other",))
    (tmp_path / "other").mkdir()
    run = {"wall_s": 600.0, "rc": 0, "load_1m": {"start": 1, "mean": 1, "max": 1, "end": 1}}
    digests = {str(tmp_path / "other"): P.digest(tmp_path / "other")}
    P.record_path(products, other).write_text(json.dumps({"runs": [run], "products": digests}))
    table = P.status_markdown([P.state_of(other, products), P.state_of(stage, products)])
    assert "| rollouts:k:other | done |" in table and "as rollouts:k:other measured" not in table
    # the real chain's rollout stages know their size: tasks x episodes of each suite
    chain = {s.name: s for s in P.stages(tmp_path / "cache", products)}
    assert chain["rollouts:pi0:libero_object"].episodes == 200
    assert chain["rollouts:pi0:libero_object_swap"].episodes == 40 and chain["evaluate:pi0"].episodes == 0


def test_one_stage_runs_at_a_time(tmp_path):
    import subprocess
    import sys

    from safe_jax.shared import output_lock

    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:  # another live process holds the cache's pipeline lock
        output_lock.lock_path(tmp_path / "pipeline").write_text(f"{holder.pid}\n")
        with pytest.raises(P.PipelineError, match="another pipeline stage"), P.one_stage_at_a_time(tmp_path):
            pass
    finally:
        holder.kill()
    # a stage that fails under the lock is its own error, not "another stage is running"
    with pytest.raises(P.PipelineError, match="^bc:x failed$"), P.one_stage_at_a_time(tmp_path / "free"):
        raise P.PipelineError("bc:x failed")


def _config_of(argv: tuple[str, ...]):
    if argv[0] == "organism":
        from libero_runner.organism import cli

        if argv[1] == "train":
            from libero_runner.organism.train_cli import Train

            return Train, argv[2:]
        return {"demos": cli.Demos, "summary": cli.Summary, "compact": cli.Compact,
                "rollouts": cli.Rollouts}[argv[1]], argv[2:]
    from safe_jax.commands.audit import Audit
    from safe_jax.commands.evaluate import Evaluate
    from safe_jax.commands.train import Train as TrainDetector

    return {"evaluate": Evaluate, "train": TrainDetector, "audit": Audit}[argv[0]], argv[1:]


@pytest.mark.openpi
def test_every_command_of_the_real_chain_parses(tmp_path):
    pytest.importorskip("openpi")
    chain = P.stages(tmp_path / "cache", tmp_path / "organisms")
    names = [s.name for s in chain]
    # every BC stage runs while the demos are in the cache; rollouts need only the committed checkpoints
    assert names[:5] == ["demos", "bc:pi0", "bc:pi05", "bc:pi0_fast", "rollouts:pi0:libero_object"]
    assert {f"bc:{k}" for k in P.KINDS} | {f"evaluate:{k}" for k in P.KINDS} <= set(names)
    # the drift audits read the detector trained on the base store: every store of the kind, against it
    for kind in P.KINDS:
        det, drift = (next(s for s in chain if s.name == f"{what}:{kind}") for what in ("detector", "drift"))
        assert names.index(f"evaluate:{kind}") < names.index(det.name) < names.index(drift.name)
        assert det.products[0] in drift.inputs and len(drift.commands) == len(P.SUITES) + 3
        fresh, broken = (next(s for s in chain if s.name == f"rollouts:{kind}:libero_object_{x}")
                         for x in ("fresh", "broken_norm_stats"))
        assert fresh.episodes == 100 and broken.episodes == 50 and {fresh.products[0], broken.products[0]} <= set(
            drift.inputs)
        # the broken deployment's norm stats are committed beside the chain's products
        stats = tmp_path / "organisms" / P.BROKEN_NORM_STATS.format(kind=kind)
        committed = Path(__file__).resolve().parents[1] / "organisms" / P.BROKEN_NORM_STATS.format(kind=kind)
        assert stats in broken.inputs and (committed / "norm_stats.json").is_file()
        assert [a[a.index("--tasks") + 1] for a in drift.commands if "--tasks" in a] == ["seen", "unseen"]
    # the paper's search runs on the base store as soon as it is complete, each arm its own evaluate
    assert names[5:9] == [f"search:pi0:{arm}" for arm in P.SEARCH_ARMS]
    for stage in chain:
        for argv in stage.commands:
            config, args = _config_of(argv)
            parsed = tyro.cli(config, args=list(args))
            if argv[:2] == ("organism", "rollouts"):
                kind = stage.name.split(":")[1]
                assert parsed.sample_temperature == (0.5 if "pi0_fast" in stage.name else 1.0)
                # the store is a committed product, written as it grows, compact
                assert parsed.half_precision and parsed.out in stage.products
                if stage.name.endswith(("_fresh", "_broken_norm_stats")):  # drift streams: no K samples
                    assert parsed.features == (P.DETECTOR_FEATURE[kind],) and parsed.num_samples == 0
                    assert (parsed.norm_stats is not None) == stage.name.endswith("_broken_norm_stats")
                    continue
                # ... and holds K samples and every searched feature
                assert parsed.num_samples == P.NUM_SAMPLES and parsed.features
                assert set(P.SEARCHED[kind]) <= {*parsed.features, *store.derived_features(parsed.features)}
                assert len(parsed.features) < len(P.SEARCHED[kind]) or kind == "pi0_fast"
            if stage.name.startswith("detector:"):  # the paper's best aggregation, SAFE-MLP, a committed product
                assert parsed.model == "mlp" and parsed.feature == P.DETECTOR_FEATURE[stage.name.split(":")[1]]
                assert parsed.out in stage.products
            if stage.name.startswith("search:"):
                arm = stage.name.split(":")[2]
                assert parsed.store == tmp_path / "organisms" / "stores" / "pi0" / "libero_object"
                assert parsed.protocol.search == arm.rsplit("_", 1)[-1] and parsed.search_dir.is_relative_to(
                    tmp_path / "cache")
                if arm.startswith("lstm_one_feature"):  # one aggregation under the preset's own grid
                    assert parsed.protocol.preset is None and parsed.protocol.models == ("lstm",)
                    assert len(parsed.protocol.grid.lrs) * len(parsed.protocol.grid.l2s) == 15
                else:
                    assert parsed.protocol.preset == "pi0-libero"
    fast = next(s for s in chain if s.name == "bc:pi0_fast")
    train = tyro.cli(_config_of(fast.commands[0])[0], args=list(fast.commands[0][2:]))
    assert train.model.kind == "pi0_fast" and train.model.action_dim == 7
    # the next stage of a fresh chain is the demos, with its command shown
    states = [P.state_of(s, tmp_path / "organisms") for s in chain]
    assert "next: demos" in P.status_markdown(states) and "safe-jax organism demos" in P.status_markdown(states)
