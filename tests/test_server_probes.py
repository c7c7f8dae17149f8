"""Probes a bad or hostile client might send to ``safe-jax serve``, each refused clearly, while a
canary client (on its own connection, with the key) is served throughout: its ``safe/step`` keeps
counting 0, 1, 2, ... across all probes. Only 127.0.0.1; every probe bounded in count and time."""

from __future__ import annotations

import threading
import urllib.request
import warnings

import numpy as np
import pytest

pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

from openpi_client import msgpack_numpy, websocket_client_policy  # noqa: E402
import websockets.exceptions  # noqa: E402
import websockets.sync.client  # noqa: E402

from openpi_hooks.serving import factory, recording, self_check  # noqa: E402
from openpi_hooks.serving import serve as serve_cli  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, is_loopback, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from openpi_hooks.small_models.siglip_variant import SiglipVariantPi0  # noqa: E402

monitor_lib = pytest.importorskip("safe_jax.method.monitor")

pytestmark = pytest.mark.openpi

FEATURE = "pi0/pre_velocity:hori=mean,diff=last"
KEY = "probe-key-123"
MAX_MB = 1.0  # a LIBERO observation (2 × 224² × 3 uint8) is 0.3 MB


@pytest.fixture(scope="module")
def policy(base_policy):
    # no idle rule: the canary pauses while probes run, and its episode must keep counting
    return MonitoredPolicy(base_policy, monitor=monitor_lib.Monitor.random(FEATURE, 64, band_len=4, hidden=8),
                           episode_idle_s=None)


@pytest.fixture(scope="module")
def server(policy):
    srv = MonitoredPolicyServer(policy, host="127.0.0.1", port=0, api_key=KEY, max_message_mb=MAX_MB)
    serve_in_thread(srv)
    yield srv
    srv.shutdown()


class Canary:
    """A well-behaved client whose episode must keep counting through every probe."""

    def __init__(self, server):
        self.client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port, api_key=KEY)
        self.calls = 0

    def check(self):
        out = self.client.infer(tiny.libero_example(self.calls))
        assert out["actions"].shape == (10, 7) and int(out["safe/step"]) == self.calls
        self.calls += 1


@pytest.fixture(scope="module")
def canary(server):
    return Canary(server)


def _raw(server, key=KEY):
    ws = websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None,
                                        additional_headers={"Authorization": f"Api-Key {key}"},
                                        open_timeout=30).__enter__()  # held open: entered, closed by the caller
    msgpack_numpy.unpackb(ws.recv(timeout=30))  # metadata
    return ws


def _one_line(text):
    assert isinstance(text, str) and "\n" not in text.strip(), text
    assert "Traceback" not in text and "/work" not in text and ".py" not in text, text
    return text


def test_poisoned_first_request_does_not_lock_anyone_out(server, policy, canary):
    """The first request a fresh server sees has int32 images: one line for it, and correct clients after
    it are served (before, it fixed the compiled signature and every later client was refused)."""
    policy.input_signature.expected = None  # as at start-up, whichever test of this module ran first
    ws = _raw(server)
    poisoned = {**tiny.libero_example(0), "observation/image": np.zeros((224, 224, 3), np.int32)}
    ws.send(msgpack_numpy.Packer().pack(poisoned))
    assert "must be uint8" in _one_line(ws.recv(timeout=120))
    assert policy.input_signature.expected is None
    canary.check()
    ws.close()


def test_malformed_bytes_and_values_get_one_line_and_the_connection_stays(server, canary):
    ws = _raw(server)
    for frame, why in [(b"\xc1\xff not msgpack", "not a msgpack-numpy frame"),
                       (msgpack_numpy.Packer().pack([1, 2, 3]), "encoded dict"),
                       (msgpack_numpy.Packer().pack({**tiny.libero_example(1), "safe/reset": np.arange(3)}),
                        "scalar bool"),
                       (msgpack_numpy.Packer().pack({"prompt": "x"}), "missing key"),
                       ("a text frame", "encoded dict")]:
        ws.send(frame)
        assert why in _one_line(ws.recv(timeout=60))
    # the same connection still gets answers
    ws.send(msgpack_numpy.Packer().pack(tiny.libero_example(2)))
    assert msgpack_numpy.unpackb(ws.recv(timeout=60))["actions"].shape == (10, 7)
    ws.close()
    canary.check()


def test_oversize_frame_closes_only_that_connection(server, canary):
    ws = _raw(server)
    ws.send(b"\0" * int(2 * MAX_MB * 2**20))
    with pytest.raises(websockets.exceptions.ConnectionClosed) as e:
        ws.recv(timeout=30)
    assert e.value.rcvd is not None and e.value.rcvd.code == 1009  # message too big
    canary.check()


@pytest.mark.parametrize("key", [None, "wrong-key"])
def test_missing_or_wrong_api_key_is_http_401_before_the_handshake(server, canary, key):
    with pytest.raises(websockets.exceptions.InvalidStatus) as e:
        websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=server.port, api_key=key)
    assert e.value.response.status_code == 401
    canary.check()


def test_the_collector_sends_the_api_key_and_a_wrong_one_is_one_clear_error(server, canary, monkeypatch):
    """``safe-jax collect``'s websocket policy reaches a keyed server (key from --policy.api-key or the
    environment variable serve reads too); a wrong key fails at once, naming the flag, not after retries."""
    from libero_runner.collection.policies import PolicySpec, PolicyUnreachable, make_policy

    monkeypatch.setenv("SAFE_JAX_API_KEY", KEY)
    with warnings.catch_warnings():
        # websockets >= 17.1 deprecates a held bare connect(); the collector's connection must not be one
        warnings.filterwarnings("error", message=r"connect\(\) must be used as a context manager")
        served = make_policy(PolicySpec(url=f"ws://127.0.0.1:{server.port}", connect_attempts=1))
        try:
            reply = served.infer(tiny.libero_example(0))
            assert reply["actions"].shape == (10, 7)
        finally:
            served.close()
    with pytest.raises(PolicyUnreachable, match=r"refused the API key \(HTTP 401\).*--policy.api-key"):
        make_policy(PolicySpec(url=f"ws://127.0.0.1:{server.port}", api_key="wrong-key", connect_attempts=3,
                               retry_backoff_s=30.0))  # a retry would sleep 30 s; the refusal must come first
    canary.check()


def test_health_check_needs_no_key_and_is_answered_during_inference(server, policy, canary):
    """A model call blocked on purpose: /healthz and the handshake still answer (inference is off the loop)."""
    release, entered = threading.Event(), threading.Event()
    real = policy.infer

    def blocked(obs, **kw):  # the server calls policy.infer(obs, session=..., arrived=...)
        entered.set()
        assert release.wait(60)
        return real(obs, **kw)

    policy.infer = blocked
    try:
        done = {}
        t = threading.Thread(target=lambda: done.setdefault("out", canary.client.infer(tiny.libero_example(9))))
        t.start()
        assert entered.wait(60)
        with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/healthz", timeout=10) as r:
            assert r.status == 200
        other = _raw(server)  # a new connection gets its metadata frame while the call is held
        other.close()
        release.set()
        t.join(60)
    finally:
        policy.infer = real
        release.set()
    assert int(done["out"]["safe/step"]) == canary.calls
    canary.calls += 1
    canary.check()


def test_metadata_names_the_detector_not_its_server_path(base_policy):
    mon = monitor_lib.Monitor.random(FEATURE, 64, band_len=4, hidden=8)
    mon = type(mon)(config=mon.config, feature_name=mon.feature_name, alpha=mon.alpha, params=mon.params,
                    source="/srv/secret/detectors/lstm_a")
    meta = MonitoredPolicy(base_policy, monitor=mon).metadata["safe/detector"]
    assert meta["checkpoint"] == "lstm_a"


def test_behaviour_changed_sample_actions_is_refused_at_start(policy, canary):
    """openpi's sample_actions changed in behaviour, not in signature (emulated on the Policy's jitted
    sampler): the self-check compares actions for the same key and refuses, naming the difference."""
    base = policy.base_policy
    real = base._sample_actions
    base._sample_actions = lambda rng, obs, **kw: real(rng, obs, **kw) + 1e-3
    try:
        with pytest.raises(self_check.SelfCheckError, match="differ from openpi's Policy.infer by up to 0.001"):
            self_check.check_actions(policy, tiny.libero_example(0))
    finally:
        base._sample_actions = real
    assert self_check.check_actions(policy, tiny.libero_example(0)) == 0.0  # and the real one passes
    canary.check()


def test_a_subclass_overriding_sample_actions_is_refused():
    class Mine(SiglipVariantPi0):
        def sample_actions(self, rng, observation, *, num_steps=10, noise=None):
            return super().sample_actions(rng, observation, num_steps=num_steps, noise=noise)

    with pytest.raises(self_check.SelfCheckError, match="Mine overrides sample_actions"):
        self_check.check_sampler(object.__new__(Mine))
    # the monitored policy refuses it too (in-process collection included), before any compile
    fake = type("FakePolicy", (), {"_model": object.__new__(Mine), "_input_transform": None, "_output_transform": None,
                                   "_sample_kwargs": {}, "_rng": None, "metadata": {}})()
    with pytest.raises(self_check.SelfCheckError, match="overrides sample_actions"):
        MonitoredPolicy(fake)
    Mine.safe_jax_hook_compatible = True  # declared equivalent: accepted (the actions check still runs)
    self_check.check_sampler(object.__new__(Mine))
    self_check.check_sampler(object.__new__(tiny.TinyPi0FAST))


@pytest.mark.parametrize("feature, dim, match", [
    ("pi0fast/encoded:token=last", 64, "cannot produce"),
    (FEATURE, 32, "dim 32"),
    ("pi05/pre_velocity:hori=mean,diff=last", 64, "cannot produce"),
])
def test_mismatched_detector_refuses_to_start(base_policy, feature, dim, match):
    mp = MonitoredPolicy(base_policy, monitor=monitor_lib.Monitor.random(feature, dim, band_len=4, hidden=8))
    args = serve_cli.Args(host="127.0.0.1", port=0, policy=serve_cli.Tiny())
    with pytest.raises(self_check.SelfCheckError, match=match):
        serve_cli.create_server(args, policy=mp)


def test_serve_options_parity_and_refusals(tmp_path, monkeypatch):
    import tyro

    from safe_jax.shared.errors import ConfigError

    args = tyro.cli(serve_cli.Args, args=[])
    assert args.env == serve_cli.EnvMode.ALOHA_SIM and isinstance(args.policy, serve_cli.Default)
    assert serve_cli.DEFAULT_CHECKPOINT[serve_cli.EnvMode.LIBERO][0] == "pi05_libero"
    assert serve_cli.DEFAULT_CHECKPOINT[serve_cli.EnvMode.DROID][0] == "pi05_droid"
    assert serve_cli.DEFAULT_CHECKPOINT[serve_cli.EnvMode.ALOHA][0] == "pi05_aloha"
    assert factory.config_and_checkpoint(args) == ("pi0_aloha_sim", "gs://openpi-assets/checkpoints/pi0_aloha_sim")
    monkeypatch.setenv(serve_cli.API_KEY_ENV, "from-env")
    assert tyro.cli(serve_cli.Args, args=[]).api_key == "from-env"
    assert tyro.cli(serve_cli.Args, args=["--api-key", "flag"]).api_key == "flag"
    with pytest.raises(ConfigError, match="max-message-mb"):
        serve_cli.Args(max_message_mb=0)
    # a PyTorch openpi checkpoint: one clear line, before any model is built
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(ConfigError, match="PyTorch openpi checkpoint"):
        factory.base_policy(factory.PolicyOptions(policy=factory.Checkpoint("pi05_libero", str(tmp_path))))
    # --record never overwrites earlier records
    monkeypatch.chdir(tmp_path)
    (tmp_path / "policy_records").mkdir()
    (tmp_path / "policy_records" / "step_0.npy").write_bytes(b"old")
    with pytest.raises(ConfigError, match="already holds"):
        serve_cli.Args(record=True)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")


def test_record_observer_writes_openpi_policy_records(tmp_path, policy):
    obs = tiny.libero_example(0)
    reply = {"actions": np.ones((10, 7), np.float32), "safe/step": np.int32(0)}
    observe = recording.recorder_observer(str(tmp_path / "rec"))
    observe(0, 0, obs, reply, 0.01)
    data = np.load(tmp_path / "rec" / "step_0.npy", allow_pickle=True).item()
    np.testing.assert_array_equal(data["outputs/actions"], reply["actions"])
    assert data["inputs/prompt"] == obs["prompt"] and int(data["outputs/safe/step"]) == 0


def test_cli_refuses_a_pi0_detector_on_a_pi05_policy_in_one_line(tmp_path, capsys):
    """Through the dispatcher, as a user runs it: one error line, exit 1, nothing served."""
    import logging

    from safe_jax.commands import main as cli
    from safe_jax.evaluation.protocol_config import DEFAULT_ALPHAS
    from safe_jax.method import checkpoint
    from safe_jax.method import detectors as D

    cfg = D.DetectorConfig(kind="mlp", input_dim=64, hidden=4)
    _, params = D.split_params(cfg, 0)
    alphas = np.asarray(DEFAULT_ALPHAS)
    det = checkpoint.save_detector(tmp_path / "pi0_det", cfg, params, feature_name=FEATURE, alphas=alphas,
                                   bands=np.ones((alphas.size, 8), np.float32), alpha=0.15)
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:
        code = cli.entry(["serve", "--host", "127.0.0.1", "--port", "0", "--detector", str(det),
                          "policy:tiny", "--policy.model", "pi05"])
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("safe-jax ")]
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("safe-jax serve: error: detector does not fit this policy")
    assert "pi05" in lines[0] and "pi0/pre_velocity" in lines[0]


def test_browser_origin_is_refused_and_an_open_bind_warns(server, policy, canary, caplog):
    with pytest.raises(websockets.exceptions.InvalidStatus) as e:
        websockets.sync.client.connect(f"ws://127.0.0.1:{server.port}", origin="http://evil.example",
                                       additional_headers={"Authorization": f"Api-Key {KEY}"}, open_timeout=30)
    assert e.value.response.status_code == 403
    canary.check()
    with caplog.at_level("WARNING", logger="openpi_hooks.serving.server"):
        MonitoredPolicyServer(policy, host="0.0.0.0", port=0)  # constructed, never bound
        MonitoredPolicyServer(policy, host="0.0.0.0", port=0, api_key="k")
        MonitoredPolicyServer(policy, host="127.0.0.1", port=0)
    warned = [r.getMessage() for r in caplog.records if "without an API key" in r.getMessage()]
    assert len(warned) == 1 and "0.0.0.0" in warned[0]
