"""Hostile frames against the monitored server, property-based: random msgpack-numpy structures, array headers
with wrong dtypes, shapes and huge declared sizes, observations with one entry broken, keys that collide with
``safe/*``, truncated and bit-flipped frames, text frames. Each gets a one-line error reply naming the bad input
(no case may end in the generic "server error"), a valid reply or a clean close; the server keeps serving, and a
well-formed client between the cases gets bit-identical actions (a greedy π0-FAST: its actions depend on nothing
but the observation). 5000 cases in the slow suite."""

from __future__ import annotations

import os

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
pytest.importorskip("openpi")
pytest.importorskip("openpi_client")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
import msgpack  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402
from websockets.exceptions import ConnectionClosed  # noqa: E402
import websockets.sync.client as ws_client  # noqa: E402

from openpi_hooks.models import features as hook_features  # noqa: E402
from openpi_hooks.serving.policy import MonitoredPolicy  # noqa: E402
from openpi_hooks.serving.server import MonitoredPolicyServer, serve_in_thread  # noqa: E402
from openpi_hooks.small_models import tiny  # noqa: E402
from safe_jax.method import monitor as monitor_lib  # noqa: E402
from safe_jax.shared import wire  # noqa: E402

pytestmark = [pytest.mark.openpi, pytest.mark.slow]

CASES = int(os.environ.get("SAFE_JAX_FUZZ_CASES", "5000"))
PROBE_EVERY = 250
CLEAN_CLOSES = {1000, 1001, 1009}  # normal, going away, frame too big


@pytest.fixture(scope="module")
def server():
    base = tiny.make_tiny_libero_policy("pi0_fast", seed=0)  # greedy decoding: deterministic actions
    width = hook_features.feature_width(base._model)
    mon = monitor_lib.Monitor.random("pi0fast/pre_logits:token=mean", width, seed=0, hidden=8)
    srv = MonitoredPolicyServer(MonitoredPolicy(base, monitor=mon, episode_idle_s=None), host="127.0.0.1", port=0,
                                max_message_mb=2.0)
    serve_in_thread(srv)
    state = {"srv": srv, "ws": None, "cases": 0, "server_errors": []}
    probe = _probe_actions(srv)
    state["probe"] = probe
    yield state
    srv.shutdown()


def _connect(srv):
    ws = ws_client.connect(f"ws://127.0.0.1:{srv.port}", max_size=None, open_timeout=30)
    ws.recv(timeout=30)  # the metadata frame
    return ws


def _probe_actions(srv) -> np.ndarray:
    ws = _connect(srv)
    try:
        ws.send(msgpack_numpy.packb({**tiny.libero_example(7), wire.EPISODE_ID: "probe"}))
        reply = msgpack_numpy.unpackb(ws.recv(timeout=120))
    finally:
        ws.close()
    assert isinstance(reply, dict), reply
    return np.asarray(reply["actions"])


scalars = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats(allow_nan=True)
           | st.text(max_size=20) | st.binary(max_size=64))
structures = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(
    st.text(max_size=12) | st.binary(max_size=12) | st.sampled_from([k.key for k in wire.KEYS]), c, max_size=4),
    max_leaves=12)
dtypes = st.sampled_from(["|u1", "<f4", "<f8", "<i8", "|b1", "<U4", "|O", "|V8", "<c8", ">f4", "not-a-dtype", ""])
shapes = (st.lists(st.integers(-3, 2**40), max_size=4) | st.just([224, 224, 3]) | st.integers(0, 10)
          | st.text(max_size=3))
arrays = st.fixed_dictionaries({b"__ndarray__": st.booleans(), b"data": st.binary(max_size=256), b"dtype": dtypes,
                                b"shape": shapes})
generics = st.fixed_dictionaries({b"__npgeneric__": st.booleans(), b"data": scalars, b"dtype": dtypes})
OBS_KEYS = ("observation/image", "observation/wrist_image", "observation/state", "prompt")


def _packb(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


@st.composite
def broken_observation(draw) -> bytes:
    obs = {**tiny.libero_example(draw(st.integers(0, 3))), wire.EPISODE_ID: "fuzz"}
    packed = {k: msgpack_numpy.pack_array(v) if isinstance(v, np.ndarray) else v for k, v in obs.items()}
    key = draw(st.sampled_from([*OBS_KEYS, *(k.key for k in wire.KEYS if k.direction == "request"),
                                *(k.key for k in wire.KEYS if k.direction != "request")]))
    how = draw(st.sampled_from(["replace", "array", "drop", "generic"]))
    if how == "drop":
        packed.pop(key, None)
    elif how == "array":
        packed[key] = draw(arrays)
    elif how == "generic":
        packed[key] = draw(generics)
    else:
        packed[key] = draw(structures)
    return _packb(packed)


@st.composite
def damaged_frame(draw) -> bytes:
    frame = bytearray(msgpack_numpy.packb({**tiny.libero_example(0), wire.EPISODE_ID: "fuzz"}))
    if draw(st.booleans()):
        return bytes(frame[:draw(st.integers(0, len(frame) - 1))])  # truncated
    for _ in range(draw(st.integers(1, 8))):  # bit flips anywhere, the header included
        i = draw(st.integers(0, len(frame) - 1))
        frame[i] ^= 1 << draw(st.integers(0, 7))
    return bytes(frame)


frames = st.one_of(structures.map(_packb), arrays.map(_packb), generics.map(_packb), broken_observation(),
                   damaged_frame(), st.binary(max_size=64), st.text(max_size=64))


def _send(state, frame) -> None:
    srv = state["srv"]
    if state["ws"] is None:
        state["ws"] = _connect(srv)
    ws = state["ws"]
    try:
        ws.send(frame)
        reply = ws.recv(timeout=120)
    except ConnectionClosed as e:
        state["ws"] = None
        code = None if e.rcvd is None else e.rcvd.code
        assert code in CLEAN_CLOSES, f"closed with {code} after {frame[:80]!r}"
        return
    if isinstance(reply, str):  # a one-line error for this client
        assert "\n" not in reply.strip() and "Traceback" not in reply and len(reply) < 2000, reply
        assert reply.startswith(("malformed observation", "server error")), reply
        if reply.startswith("server error"):
            state["server_errors"].append(reply)
    else:  # a frame that happened to be a valid observation: a reply dict
        assert isinstance(msgpack_numpy.unpackb(reply), dict)


@settings(max_examples=CASES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                 HealthCheck.data_too_large, HealthCheck.filter_too_much])
@given(frame=frames)
def test_every_hostile_frame_gets_one_line_or_a_clean_close_and_the_server_goes_on(server, frame):
    _send(server, frame)
    server["cases"] += 1
    if server["cases"] % PROBE_EVERY == 0:
        np.testing.assert_array_equal(_probe_actions(server["srv"]), server["probe"])


def test_the_fuzz_ran_its_cases_and_the_server_still_answers(server):
    assert server["cases"] in (0, CASES)  # every case ran (0: the fuzz test was not selected)
    print(f"{server['cases']} cases; 'server error' replies: {len(server['server_errors'])}")
    assert server["server_errors"] == []  # every refusal named the bad input; none was an unexpected failure
    np.testing.assert_array_equal(_probe_actions(server["srv"]), server["probe"])
    big = {**tiny.libero_example(0), "observation/image": np.zeros((1024, 1024, 3), np.uint8)}  # 3 MB > 2 MB cap
    ws = _connect(server["srv"])
    ws.send(msgpack_numpy.packb(big))
    with pytest.raises(ConnectionClosed) as e:
        ws.recv(timeout=60)
    assert e.value.rcvd.code == 1009
    np.testing.assert_array_equal(_probe_actions(server["srv"]), server["probe"])
