"""Rollout store: round trip, atomicity/resume, and every bad input's error."""

import json

import numpy as np
import pytest

from safe_jax.rollouts import store as S


def _episode(task=0, ep=0, T=5, d=4, *, success=True, feat="f:token=mean"):
    rng = np.random.default_rng(task * 100 + ep)
    meta = {"task_id": task, "task_name": f"t{task}", "instruction": "do it", "episode_index": ep,
            "init_state_index": ep, "success": success, "seed": 7, "policy": {"name": "test"}}
    arrays = {"env_step": np.arange(T) * 5, "actions": rng.normal(size=(T, 3, 7)).astype(np.float32),
              f"feature/{feat}": rng.normal(size=(T, d)).astype(np.float32)}
    return meta, arrays


def test_round_trip_pads_and_labels(tmp_path):
    w = S.RolloutWriter(tmp_path)
    w.write_episode(*_episode(0, 0, T=5, success=True))
    w.write_episode(*_episode(1, 3, T=8, success=False))
    b = S.load_rollouts(tmp_path, extras=("actions",))
    assert b.features.shape == (2, 8, 4)
    assert b.lengths.tolist() == [5, 8]
    assert b.labels.tolist() == [0, 1]  # 1 = failure
    assert b.task_ids.tolist() == [0, 1]
    assert b.mask.sum() == 13 and not b.mask[0, 5:].any()
    assert np.all(b.features[0, 5:] == 0)
    _, arrays = _episode(1, 3, T=8)
    np.testing.assert_array_equal(b.features[1], arrays["feature/f:token=mean"])
    assert b.extras["actions"].shape == (2, 8, 3, 7)
    assert set(w.done_keys()) == {"task000_ep0000", "task001_ep0003"}
    assert not list(tmp_path.rglob("*.tmp")), "no temp files may survive a successful write"


def test_torn_manifest_line_and_lost_line_are_recovered(tmp_path):
    w = S.RolloutWriter(tmp_path)
    w.write_episode(*_episode(0, 0))
    w.write_episode(*_episode(0, 1))
    lines = (tmp_path / S.MANIFEST).read_text().splitlines()
    # a writer killed mid-append leaves a torn last line, and lost the second line entirely
    (tmp_path / S.MANIFEST).write_text(lines[0] + "\n" + lines[1][:17])
    recs = S.read_manifest(tmp_path)
    assert [r["key"] for r in recs] == ["task000_ep0000", "task000_ep0001"]


def test_listed_but_missing_file_is_not_an_episode(tmp_path):
    w = S.RolloutWriter(tmp_path)
    w.write_episode(*_episode(0, 0))
    w.write_episode(*_episode(0, 1))
    (tmp_path / "episodes" / "task000_ep0001.npz").unlink()
    assert [r["key"] for r in S.read_manifest(tmp_path)] == ["task000_ep0000"]


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    w = S.RolloutWriter(tmp_path)

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(S.np, "savez_compressed", boom)
    with pytest.raises(S.StoreError, match="No space left"):
        w.write_episode(*_episode(0, 0))
    assert not list((tmp_path / "episodes").iterdir())
    assert not (tmp_path / S.MANIFEST).exists()


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda m, a: m.pop("success"), "missing"),
        (lambda m, a: a.pop("actions"), "at least"),
        (lambda m, a: a.__setitem__("actions", np.zeros((4, 3, 7))), "leading axis"),
        (lambda m, a: a.__setitem__("feature/f:token=mean", np.zeros((5, 2, 2))), r"\[T, d\]"),
        (lambda m, a: m.__setitem__("key", "bad key!"), "may contain only"),
    ],
)
def test_bad_episode_is_refused(tmp_path, mutate, match):
    meta, arrays = _episode()
    mutate(meta, arrays)
    with pytest.raises(S.StoreError, match=match):
        S.RolloutWriter(tmp_path).write_episode(meta, arrays)


def test_loader_errors(tmp_path):
    with pytest.raises(S.StoreError, match="not a rollout store"):
        S.load_rollouts(tmp_path / "nope")
    S.RolloutWriter(tmp_path / "empty")
    with pytest.raises(S.StoreError, match="no"):
        S.load_rollouts(tmp_path / "empty")

    w = S.RolloutWriter(tmp_path / "a")
    w.write_episode(*_episode(0, 0, d=4))
    w.write_episode(*_episode(0, 1, d=6))
    with pytest.raises(S.StoreError, match="dim 6"):
        S.load_rollouts(tmp_path / "a")
    with pytest.raises(S.StoreError, match="not in every episode"):
        S.load_rollouts(tmp_path / "a", "other:token=last")
    with pytest.raises(S.StoreError, match="no array"):
        S.load_rollouts(tmp_path / "a", "f:token=mean", extras=("token/logprob",))

    w = S.RolloutWriter(tmp_path / "nan")
    meta, arrays = _episode(0, 0)
    arrays["feature/f:token=mean"][2, 1] = np.nan
    w.write_episode(meta, arrays)
    with pytest.raises(S.StoreError, match="NaN/inf .*step 2"):
        S.load_rollouts(tmp_path / "nan")

    w = S.RolloutWriter(tmp_path / "two")
    meta, arrays = _episode(0, 0)
    arrays["feature/g:token=last"] = arrays["feature/f:token=mean"]
    w.write_episode(meta, arrays)
    with pytest.raises(S.StoreError, match="choose one"):
        S.load_rollouts(tmp_path / "two")


def test_one_class_only_is_refused_where_both_are_needed(tmp_path):
    w = S.RolloutWriter(tmp_path)
    for ep in range(3):
        w.write_episode(*_episode(0, ep, success=True))
    b = S.load_rollouts(tmp_path)
    with pytest.raises(S.StoreError, match="no failures"):
        b.require_both_classes("training")


def test_schema_version_mismatch_is_refused(tmp_path):
    w = S.RolloutWriter(tmp_path)
    w.write_episode(*_episode(0, 0))
    m = tmp_path / S.MANIFEST
    rec = json.loads(m.read_text())
    rec["schema_version"] = 99
    m.write_text(json.dumps(rec) + "\n")
    with pytest.raises(S.StoreError, match="schema_version 99"):
        S.read_manifest(tmp_path)


def test_damaged_episode_file_names_the_file(tmp_path):
    w = S.RolloutWriter(tmp_path)
    w.write_episode(*_episode(0, 0))
    p = tmp_path / "episodes" / "task000_ep0000.npz"
    p.write_bytes(p.read_bytes()[:40])
    with pytest.raises(S.StoreError, match="task000_ep0000.npz is unreadable"):
        S.load_rollouts(tmp_path)


def test_env_error_episodes_are_not_outcomes(tmp_path):
    w = S.RolloutWriter(tmp_path)
    w.write_episode(*_episode(0, 0, success=True))
    meta, arrays = _episode(0, 1, success=False)
    meta["error"] = "MujocoException: unstable"
    w.write_episode(meta, arrays)
    assert S.load_rollouts(tmp_path).num == 1
    assert S.load_rollouts(tmp_path, include_errors=True).num == 2


def test_merge_joins_disjoint_shards_and_refuses_duplicates(tmp_path):
    a, b = S.RolloutWriter(tmp_path / "a"), S.RolloutWriter(tmp_path / "b")
    a.write_episode(*_episode(0, 0))
    b.write_episode(*_episode(1, 0))
    assert S.merge_stores([tmp_path / "a", tmp_path / "b"], tmp_path / "m") == 2
    assert S.load_rollouts(tmp_path / "m").num == 2
    b.write_episode(*_episode(0, 0))
    with pytest.raises(S.StoreError, match="duplicate episode task000_ep0000"):
        S.merge_stores([tmp_path / "a", tmp_path / "b"], tmp_path / "m2")


def test_merge_can_keep_only_chosen_features(tmp_path):
    meta, arrays = _episode(0, 0)
    arrays = {**arrays, "feature/extra": np.ones((arrays["env_step"].shape[0], 3), np.float32)}
    S.RolloutWriter(tmp_path / "a").write_episode(meta, arrays)
    kept = sorted(k[len("feature/"):] for k in arrays if k.startswith("feature/") and k != "feature/extra")
    S.merge_stores([tmp_path / "a"], tmp_path / "m", features=kept)
    (rec,) = S.read_manifest(tmp_path / "m")
    assert rec["features"] == kept
    _, got = S.read_episode(tmp_path / "m" / "episodes" / f"{rec['key']}.npz")
    assert "feature/extra" not in got and "actions" in got and "env_step" in got
    with pytest.raises(S.StoreError, match="has no"):
        S.merge_stores([tmp_path / "a"], tmp_path / "m3", features=["nope"])


def test_store_is_readable_with_numpy_alone(tmp_path):
    """The documented format: a foreign writer (plain numpy + json) produces a valid store."""
    (tmp_path / "episodes").mkdir()
    meta = {"task_id": 2, "task_name": "x", "instruction": "y", "episode_index": 0, "init_state_index": 0,
            "success": False, "seed": 0, "schema_version": 1, "key": "robotlog_0001"}
    np.savez_compressed(tmp_path / "episodes" / "robotlog_0001.npz", env_step=np.arange(3),
                        actions=np.zeros((3, 1, 7)), **{"feature/openvla:token=last": np.ones((3, 5))},
                        __meta__=np.array(json.dumps(meta)))
    b = S.load_rollouts(tmp_path)
    assert b.labels.tolist() == [1] and b.dim == 5 and b.feature_name == "openvla:token=last"


def test_half_precision_stores_the_large_arrays_at_float16_and_reads_float32(tmp_path):
    meta, arrays = _episode(0, 0, T=6)
    arrays["samples/actions"] = np.random.default_rng(1).normal(size=(6, 4, 3, 7)).astype(np.float32)
    arrays["observation/state"] = np.random.default_rng(2).normal(size=(6, 8)).astype(np.float32) * 1e6
    S.RolloutWriter(tmp_path, half_precision=True).write_episode(meta, arrays)
    with np.load(tmp_path / "episodes" / "task000_ep0000.npz") as raw:  # on disk
        assert raw["actions"].dtype == raw["samples/actions"].dtype == raw["feature/f:token=mean"].dtype == np.float16
        assert raw["observation/state"].dtype == np.float32 and raw["env_step"].dtype.kind == "i"
    _, back = S.read_episode(tmp_path / "episodes" / "task000_ep0000.npz")
    for k in ("actions", "samples/actions", "feature/f:token=mean"):
        assert back[k].dtype == np.float32
        np.testing.assert_allclose(back[k], arrays[k], rtol=2**-11, atol=2**-24)
        assert not np.array_equal(back[k], arrays[k])  # it was rounded, so the test sees the float16 path
    np.testing.assert_array_equal(back["observation/state"], arrays["observation/state"])
    b = S.load_rollouts(tmp_path, extras=("samples/actions",))
    assert b.features.dtype == b.extras["samples/actions"].dtype == np.float32
    # a value float16 cannot hold is refused before a byte is written, not stored as inf
    meta, arrays = _episode(0, 1)
    arrays["actions"][0, 0, 0] = 7e4
    with pytest.raises(S.StoreError, match="beyond float16's range"):
        S.RolloutWriter(tmp_path, half_precision=True).write_episode(meta, arrays)
    assert not (tmp_path / "episodes" / "task000_ep0001.npz").exists()


def test_first_last_features_are_derived_from_their_halves_bit_for_bit(tmp_path):
    import jax.numpy as jnp

    from safe_jax.rollouts.features import FeatureSpec

    # [diff, hori, d] stacks aggregated by the hook's own code: the reference for every derived name
    stacks = np.random.default_rng(3).normal(size=(2, 7, 5, 4, 6)).astype(np.float32)  # [episode, T, diff, hori, d]
    ops = ("first", "last", "first_last")
    every = [f"src:hori={h},diff={d}" for h in ops for d in ops] + ["src:hori=mean,diff=last"]

    def feature(name, ep):
        return np.asarray(FeatureSpec.parse(name).apply(jnp.asarray(stacks[ep]), ("diff", "hori")))

    plain = [n for n in every if "first_last" not in n]
    w = S.RolloutWriter(tmp_path)
    for ep in range(2):
        meta, arrays = _episode(0, ep, T=7)
        arrays = {k: v for k, v in arrays.items() if not k.startswith("feature/")}
        w.write_episode(meta, {**arrays, **{f"feature/{n}": feature(n, ep) for n in plain}})
    assert S.derived_features(plain) == set(every) - set(plain)
    assert set(S.available_features(tmp_path)) == set(every)
    for name in every:
        b = S.load_rollouts(tmp_path, name)
        for ep in range(2):
            np.testing.assert_array_equal(b.features[ep], feature(name, ep), err_msg=name)
    # a pair needs both halves; a concat after the pair interleaves columns, so it is never derived
    assert S.derived_features(["src:hori=first,diff=last"]) == set()
    assert S.derived_features(["s:a=first,b=concat2", "s:a=last,b=concat2"]) == set()
    assert S.derived_features(["not an aggregation", "s:a=first", "s:a=last"]) == {"s:a=first_last"}
