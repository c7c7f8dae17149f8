"""The monitored policy (fused jitted step) and its websocket server, with an unmodified openpi_client."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

import jax  # noqa: E402
from openpi_client import websocket_client_policy  # noqa: E402

from openpi_hooks.serving import factory  # noqa: E402
from openpi_hooks.serving import serve as serve_cli  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy, ObservationError  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402

monitor_lib = pytest.importorskip("safe_jax.method.monitor")

pytestmark = pytest.mark.openpi

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
BAND_LEN = 4  # the shared detectors' (conftest): short, so an episode runs past the band's end


@pytest.fixture(scope="module")
def policy(base_policy, lstm_monitor):
    return MonitoredPolicy(base_policy, monitor=lstm_monitor)


@pytest.fixture(scope="module")
def server(policy):
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0)
    serve_in_thread(srv)
    yield srv
    srv.shutdown()


def _client(server):
    return websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port)


def _obs(seed=0, **extra):
    return {**tiny.libero_example(seed), **extra}


def test_actions_identical_to_the_plain_openpi_policy(policy, base_policy):
    """Same RNG state -> the same actions as openpi's own Policy.infer, through all transforms: the
    monitored policy snapshots the Policy's RNG at construction, so both take the same first split."""
    monitored = MonitoredPolicy(base_policy, monitor=policy.monitor)
    want = base_policy.infer(_obs(5))["actions"]
    got = monitored.infer(_obs(5))["actions"]
    np.testing.assert_array_equal(got, want)
    assert got.shape == (10, 7) and got.dtype == want.dtype
    # the next call draws a new key: different actions for the same observation
    assert not np.array_equal(monitored.infer(_obs(5))["actions"], got)


def test_client_gets_actions_and_safe_keys(server, lstm_monitor):
    client = _client(server)
    meta = client.get_server_metadata()
    assert meta["safe/detector"]["feature"] == FEATURE
    assert meta["safe/detector"]["alpha"] == pytest.approx(lstm_monitor.alpha)
    assert FEATURE in meta["safe/features"]
    out = client.infer(_obs(episode="e", **{"safe/episode_id": "ep-a", "safe/return_features": True}))
    assert out["actions"].shape == (10, 7)
    assert out["safe/score"].dtype == np.float32 and np.isfinite(out["safe/score"])
    assert out["safe/threshold"].dtype == np.float32
    assert isinstance(out["safe/flag"], np.bool_)
    assert out["safe/step"] == 0 and out["safe/error"] == ""
    feat = out[f"safe/feature/{FEATURE}"]
    assert feat.shape == (64,) and feat.dtype == np.float32
    plain = client.infer(_obs(**{"safe/episode_id": "ep-a"}))
    assert not any(k.startswith("safe/feature/") for k in plain) and plain["safe/step"] == 1


def test_fused_scores_equal_offline_detector_scores(server, lstm_monitor):
    """Scores the server reports over an episode == the offline streaming detector run over the
    features the server returned (including steps past the band's end)."""
    client = _client(server)
    n = BAND_LEN + 2
    replies = [client.infer(_obs(t, **{"safe/episode_id": "offline", "safe/return_features": True})) for t in range(n)]
    feats = np.stack([r[f"safe/feature/{FEATURE}"] for r in replies])
    offline = jax.device_get(monitor_lib.run_stream(lstm_monitor, feats))
    np.testing.assert_allclose([r["safe/score"] for r in replies], offline["score"], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal([r["safe/threshold"] for r in replies], offline["threshold"])
    np.testing.assert_array_equal([r["safe/flag"] for r in replies], offline["flag"])
    assert [int(r["safe/step"]) for r in replies] == list(range(n))
    # and the carry matters: the same features fed from a fresh state give other scores after step 0
    assert len({float(r["safe/score"]) for r in replies}) > 1


def test_concurrent_clients_keep_separate_episode_state(server):
    a, b = _client(server), _client(server)
    steps_a = [int(a.infer(_obs(**{"safe/episode_id": "same-id"}))["safe/step"]) for _ in range(3)]
    # b uses the same episode id on its own connection: it must start from scratch
    assert int(b.infer(_obs(**{"safe/episode_id": "same-id"}))["safe/step"]) == 0
    assert int(a.infer(_obs(**{"safe/episode_id": "same-id"}))["safe/step"]) == 3
    assert steps_a == [0, 1, 2]
    # a new id or safe/reset starts over
    assert int(a.infer(_obs(**{"safe/episode_id": "next"}))["safe/step"]) == 0
    assert int(a.infer(_obs(**{"safe/episode_id": "next", "safe/reset": True}))["safe/step"]) == 0


def test_malformed_observation_errors_for_that_client_only(server):
    bad, good = _client(server), _client(server)
    missing = _obs()
    del missing["observation/image"]
    with pytest.raises(RuntimeError, match="malformed observation: missing key 'observation/image'"):
        bad.infer(missing)
    with pytest.raises(RuntimeError, match="'state' has shape"):
        bad.infer(_obs(**{"observation/state": np.zeros(12, np.float32)}))
    # the other client, and the same one, keep being served
    assert good.infer(_obs())["actions"].shape == (10, 7)
    assert bad.infer(_obs())["actions"].shape == (10, 7)


def test_nan_feature_fails_safe(server, policy):
    client = _client(server)
    client.infer(_obs(**{"safe/episode_id": "nan"}))
    nan_state = _obs(**{"safe/episode_id": "nan", "observation/state": np.full(8, np.nan, np.float32)})
    out = client.infer(nan_state)
    assert out["actions"].shape == (10, 7)
    assert "not finite" in out["safe/error"] and FEATURE in out["safe/error"]
    assert bool(out["safe/flag"]) is True and np.isnan(out["safe/score"])
    # the bad call did not advance the detector: the next good call is step 1
    assert int(client.infer(_obs(**{"safe/episode_id": "nan"}))["safe/step"]) == 1
    # with --on-monitor-error ignore the flag stays down (in-process, same base policy)
    ignoring = MonitoredPolicy(policy.base_policy, monitor=policy.monitor, on_monitor_error="ignore")
    assert bool(ignoring.infer(nan_state)["safe/flag"]) is False


def test_mismatched_detector_and_collection_mode(base_policy):
    wrong_dim = monitor_lib.Monitor.random(FEATURE, 32, kind="mlp", band_len=BAND_LEN, hidden=8)
    mp = MonitoredPolicy(base_policy, monitor=wrong_dim)
    out = mp.infer(_obs(**{"safe/return_features": True}))
    assert out["actions"].shape == (10, 7)
    assert "dim 32" in out["safe/error"] and bool(out["safe/flag"]) is True
    assert "dim 32" in mp.metadata["safe/detector_error"]
    assert out[f"safe/feature/{FEATURE}"].shape == (64,)
    collect = MonitoredPolicy(base_policy, monitor=None,
                              features=(FEATURE, "pi0/pre_velocity:hori=first_last,diff=mean"))
    out = collect.infer(_obs(**{"safe/return_features": True}))
    assert "safe/score" not in out and "safe/error" not in out
    assert out["safe/feature/pi0/pre_velocity:hori=first_last,diff=mean"].shape == (128,)
    assert collect.metadata["safe/detector"] is None
    with pytest.raises(ObservationError, match="missing key"):
        collect.infer({"prompt": "x"})


def test_fast_policy_emits_token_keys_and_samples():
    base = tiny.make_tiny_libero_policy("pi0_fast", seed=0)
    mon = monitor_lib.Monitor.random("pi0fast/encoded:token=last", 64, kind="mlp", band_len=BAND_LEN, hidden=8)
    mp = MonitoredPolicy(base, monitor=mon, num_samples=2)
    # no cache workaround here: MonitoredPolicy itself compiles FAST programs past the CPU persistent
    # cache (a cached loop would return all-zero tokens and an all-False mask)
    out = mp.infer(_obs(**{"safe/return_features": True, "safe/episode_id": "f"}))
    assert out["actions"].shape == (4, 7) and out["actions"].dtype == np.float32
    assert set(mp.feature_set.names) == {"pi0fast/pre_logits:token=mean", "pi0fast/encoded:token=last"}
    for name in mp.feature_set.names:
        assert out[f"safe/feature/{name}"].shape == (64,)
    m = out["safe/token/mask"]
    assert m.dtype == np.bool_ and m.shape == (16,) and m[0]
    assert out["safe/token/logprob"].shape == out["safe/token/entropy"].shape == (16,)
    assert np.all(out["safe/token/logprob"][m] <= 0)
    assert out["safe/samples/actions"].shape == (2, 4, 7)
    assert out["safe/error"] == "" and np.isfinite(out["safe/score"])


def test_serve_cli_parses_openpi_style_flags(tmp_path):
    import tyro

    args = tyro.cli(
        serve_cli.Args,
        args=["--port", "0", "--detector", str(tmp_path), "--on-monitor-error", "ignore",
              "--features", FEATURE, "policy:checkpoint", "--policy.config", "pi0_libero", "--policy.dir", "CKPT"],
    )
    assert isinstance(args.policy, serve_cli.Checkpoint) and args.policy.config == "pi0_libero"
    assert args.detector == tmp_path and args.on_monitor_error == "ignore" and args.features == (FEATURE,)
    tiny_args = tyro.cli(serve_cli.Args, args=["policy:tiny", "--policy.model", "pi0_fast"])
    assert isinstance(tiny_args.policy, serve_cli.Tiny) and tiny_args.policy.model == "pi0_fast"
    assert isinstance(tyro.cli(serve_cli.Args, args=[]).policy, serve_cli.Default)
    pi05 = tyro.cli(serve_cli.Args, args=["policy:tiny", "--policy.model", "pi05"])
    assert pi05.policy.model == "pi05"
    ckpt = tyro.cli(serve_cli.Args, args=["policy:checkpoint", "--policy.config", "pi05_libero", "--policy.dir", "C"])
    # the self-check's example for a LIBERO config is openpi's LIBERO example observation
    assert set(factory.example_observation(ckpt)) >= {"observation/image", "observation/wrist_image",
                                                         "observation/state", "prompt"}
    assert "cam_high" in factory.example_observation(tyro.cli(serve_cli.Args, args=[]))["images"]  # ALOHA_SIM's
