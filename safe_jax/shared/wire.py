"""The ``safe/*`` wire protocol: the keys safe-jax adds to openpi's policy-server messages.

openpi's websocket protocol sends a metadata dict on connect, then one observation dict per
request and one reply dict per answer (msgpack-numpy). safe-jax adds namespaced keys to all three;
an unmodified ``openpi_client`` passes them through. This module is the one place those keys are
spelled: the monitored policy server, the LIBERO collector and any client import the constants
below (the core names no package above it). It is pure Python (no numpy, no openpi).

Each key is declared once, by one ``_declare(...)`` call that gives its direction, its value type
and its meaning, and, for a reply key the collector keeps, the episode array it is stored as
(see :mod:`safe_jax.rollouts.store`). Adding a key is adding one such line. ``help(safe_jax.shared.wire)`` shows
the table they make; :func:`describe` returns it as markdown.

Keys ending in ``/`` are prefixes: ``safe/feature/<name>`` carries the feature ``<name>`` and
is stored as ``feature/<name>``.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

PREFIX = "safe/"

Direction = Literal["request", "reply", "metadata", "dataset"]
"""``dataset``: a column (or episode entry) of the LeRobot datasets ``safe-jax export`` writes"""


@dataclasses.dataclass(frozen=True)
class Key:
    key: str
    direction: Direction
    value: str
    """type (and shape) of the value on the wire"""
    meaning: str
    store: str | None = None
    """episode array a collector records this reply key as (a prefix for a prefix key)"""

    @property
    def is_prefix(self) -> bool:
        return self.key.endswith("/")


KEYS: list[Key] = []


def _declare(key: str, direction: Direction, value: str, meaning: str, store: str | None = None) -> str:
    if not key.startswith(PREFIX):
        raise ValueError(f"wire key {key!r} must start with {PREFIX!r}")
    if any(k.key == key for k in KEYS):
        raise ValueError(f"wire key {key!r} declared twice")
    if store is not None and key.endswith("/") != store.endswith("/"):
        raise ValueError(f"wire key {key!r}: a prefix key is stored under a prefix and a plain key under a name")
    KEYS.append(Key(key, direction, value, meaning, store))
    return key


# ----------------------------------------------------------------------------- client -> server (in the observation)

EPISODE_ID = _declare("safe/episode_id", "request", "str", "which episode this call belongs to; a new id starts a "
                      "fresh detector state (the server keeps one per connection)")
RESET = _declare("safe/reset", "request", "bool", "start a fresh detector state at this call, whatever the id")
RETURN_FEATURES = _declare("safe/return_features", "request", "bool", "also send the features, token statistics "
                           "and samples of this call (the keys marked 'with return_features')")
OUTCOME = _declare("safe/outcome", "request", "bool", "with --online-state: the outcome of an episode (True: "
                   "success); sent on the episode's last call, or on the first call of the next one (a call that "
                   "starts an episode reports the previous one)")

# ----------------------------------------------------------------------------- server -> client (in the reply)

SCORE = _declare("safe/score", "reply", "float32 []", "the detector's failure score s_t at this call "
                 "(NaN when the detector could not run)", store="monitor/score")
THRESHOLD = _declare("safe/threshold", "reply", "float32 []", "the CP band's threshold at this call "
                     "(NaN when the detector could not run)", store="monitor/threshold")
FLAG = _declare("safe/flag", "reply", "bool", "score above the threshold: failure predicted; when the detector "
                "cannot run, what --on-monitor-error says", store="monitor/flag")
STEP = _declare("safe/step", "reply", "int32 []", "the detector's timestep within the episode (-1: detector "
                "disabled)", store="monitor/step")
EPISODE = _declare("safe/episode", "reply", "int32 []", "index of the monitor episode this call belongs to on this "
                   "connection (0 first); it grows at an explicit boundary, a prompt change or an idle gap")
EPISODE_START = _declare("safe/episode_start", "reply", "str", "why this call started an episode ('first call', "
                         "'safe/reset', 'new safe/episode_id', 'prompt changed', 'idle …'); '' when it continues one")
ONLINE_MULTIPLIER = _declare("safe/online/multiplier", "reply", "float32 []", "with --online-state: the band "
                             "multiplier w the next episode starts with (1: the checkpoint's band)")
ONLINE_EPISODES = _declare("safe/online/episodes", "reply", "int32 []", "with --online-state: outcomes observed "
                           "so far (all connections, across restarts)")
ERROR = _declare("safe/error", "reply", "str", "why the detector could not run at this call ('' when it ran)")
FEATURE_PREFIX = _declare("safe/feature/", "reply", "float32 [d]", "with return_features: the aggregated feature "
                   "<name> (one key per configured feature)", store="feature/")
TOKEN_LOGPROB = _declare("safe/token/logprob", "reply", "float32 [m]", "with return_features, π0-FAST: log p of "
                         "each generated token", store="token/logprob")
TOKEN_ENTROPY = _declare("safe/token/entropy", "reply", "float32 [m]", "with return_features, π0-FAST: entropy of "
                         "each token's distribution", store="token/entropy")
TOKEN_MASK = _declare("safe/token/mask", "reply", "bool [m]", "with return_features, π0-FAST: valid tokens "
                      "(False after EOS)", store="token/mask")
TOKEN_ACTION_TOP_LOGPROB = _declare("safe/token/action_top_logprob", "reply", "float32 [m]", "with "
                                    "return_features, π0-FAST: log of the top probability of the softmax over the "
                                    "FAST action-token ids only (the SAFE authors' token statistic)",
                                    store="token/action_top_logprob")
TOKEN_ACTION_ENTROPY = _declare("safe/token/action_entropy", "reply", "float32 [m]", "with return_features, "
                                "π0-FAST: entropy of the softmax over the FAST action-token ids only",
                                store="token/action_entropy")
SAMPLES_ACTIONS = _declare("safe/samples/actions", "reply", "float32 [K, H, a]", "with return_features and "
                           "--num-samples K: K extra sampled action chunks", store="samples/actions")
ACTING_CHOSEN = _declare("safe/acting/chosen", "reply", "int32 []", "with --on-flag resample: which of the K "
                        "candidate chunks was sent (0: the plain draw, the chunk --on-flag report sends)",
                        store="acting/chosen")
ACTING_SCORES = _declare("safe/acting/scores", "reply", "float32 [K]", "with --on-flag resample: each "
                         "candidate's next score s_t, all from the same detector state (NaN: it could not be "
                         "scored); safe/score is the chosen one's", store="acting/scores")
HALT = _declare("safe/halt", "reply", "bool", "with --on-flag halt: the detector has flagged in this episode (True "
                "from its first flag on): stop the episode, or execute safe/hold_action", store="acting/halt")
HOLD_ACTION = _declare("safe/hold_action", "reply", "float32 [H, a]", "with --on-flag halt, once halted, where the "
                       "environment defines one: the chunk that holds the robot still (LIBERO: zero OSC_POSE "
                       "deltas, the gripper command of the previous chunk's first row, open if none)")

# ----------------------------------------------------------------------------- server metadata (sent on connect)

META_DETECTOR = _declare("safe/detector", "metadata", "dict or None", "the detector's metadata (kind, "
                         "feature, dim, α, band length, checkpoint); None in collection mode")
META_DETECTOR_ERROR = _declare("safe/detector_error", "metadata", "str", "why the detector cannot run on this "
                               "model ('' when it can)")
META_FEATURES = _declare("safe/features", "metadata", "list[str]", "the feature names a reply with "
                         "return_features carries")
META_FEATURE_DIMS = _declare("safe/feature_dims", "metadata", "dict[str, int]", "each emitted feature's dimension")
META_ON_MONITOR_ERROR = _declare("safe/on_monitor_error", "metadata", "'flag' or 'ignore'", "what safe/flag says "
                                 "when the detector cannot run")
META_NUM_SAMPLES = _declare("safe/num_samples", "metadata", "int", "K of safe/samples/actions (0: none)")
META_SAMPLE_TEMPERATURE = _declare("safe/sample_temperature", "metadata", "float", "the decoding temperature of "
                                   "safe/samples/actions (π0-FAST; flow models' samples differ only by their noise)")
META_ONLINE = _declare("safe/online", "metadata", "dict or None", "online calibration (rule, gamma, state file, "
                       "multiplier, episodes, successes, false_alarms, failures); None without --online-state")
META_ON_FLAG = _declare("safe/on_flag", "metadata", "dict", "what the server does when the detector flags: mode "
                        "('report', 'resample', 'halt'), candidates (K of resample, else 0), rule (resample's), hold "
                        "(whether replies carry safe/hold_action once halted)")
META_MODEL = _declare("safe/model", "metadata", "str", "the model kind: 'pi0', 'pi05' or 'pi0_fast'")
META_DRIFT = _declare("safe/drift", "metadata", "bool", "the server runs the deployment-drift alarm "
                      "(--drift-reference); its state is at GET /status")

# ----------------------------------------------------------------------------- LeRobot datasets (safe-jax export)

DATASET_CALL_INDEX = _declare("safe/call_index", "dataset", "int64", "the policy call (0-based) whose chunk this "
                              "row's action comes from")
DATASET_POLICY_CALL = _declare("safe/policy_call", "dataset", "bool", "True on the row where the policy was called "
                               "(its frame and its action match exactly; the store comes back from these rows)")
DATASET_SUCCESS = _declare("safe/success", "dataset", "bool", "the episode's outcome, on every row")
DATASET_FAILURE_MODE = _declare("safe/failure_mode", "dataset", "str", "the episode's failure mode ('' when none), "
                                "on every row")
DATASET_EPISODE_META = _declare("safe/meta", "dataset", "dict", "in meta/episodes.jsonl: the store episode's "
                                "metadata, so an import restores it exactly")
DATASET_ROWS = _declare("safe/rows", "dataset", "'env_step' or 'policy_call'", "in meta/episodes.jsonl: whether a "
                        "row is one executed env step or one policy call")

REQUEST_KEYS = tuple(k.key for k in KEYS if k.direction == "request")

# ----------------------------------------------------------------------------- authentication (HTTP, before handshake)

# openpi_client's ``api_key=`` sends this header; a server started with --api-key checks it.
AUTH_HEADER = "Authorization"
# Where the server (``--api-key``) and the collector (``--policy.api-key``) read the key by default.
API_KEY_ENV = "SAFE_JAX_API_KEY"

# ----------------------------------------------------------------------------- HTTP paths (GET, before any handshake)

HEALTH_PATH = "/healthz"  # "OK" while the process serves, whatever the drift alarm says; no API key asked
STATUS_PATH = "/status"  # JSON: the model, the detector, the drift alarm and the online band state (API key if set)


def auth_value(api_key: str) -> str:
    """The ``Authorization`` header value for ``api_key`` (openpi_client's spelling)."""
    return f"Api-Key {api_key}"


def feature_key(name: str) -> str:
    """The reply key of feature ``name`` (e.g. ``pi0/pre_velocity:hori=mean,diff=last``)."""
    return FEATURE_PREFIX + name


def is_safe_key(key: str) -> bool:
    """Whether a message key belongs to this protocol (the server strips them before openpi's transforms)."""
    return key.startswith(PREFIX)


def store_key(reply_key: str) -> str | None:
    """The episode array a reply key is recorded as, or None for one the collector does not keep."""
    for k in KEYS:
        if k.direction != "reply" or k.store is None:
            continue
        if k.is_prefix:
            if reply_key.startswith(k.key) and len(reply_key) > len(k.key):  # the bare prefix names nothing
                return k.store + reply_key[len(k.key):]
        elif reply_key == k.key:
            return k.store
    return None


def describe() -> str:
    """The keys as a markdown table (direction, key, value, meaning, stored as)."""
    rows = ["| direction | key | value | meaning | stored as |", "|---|---|---|---|---|"]
    for k in KEYS:
        name = f"{k.key}<name>" if k.is_prefix else k.key
        store = "" if k.store is None else (f"{k.store}<name>" if k.is_prefix else k.store)
        rows.append(f"| {k.direction} | `{name}` | {k.value} | {k.meaning} | {f'`{store}`' if store else ''} |")
    return "\n".join(rows)


if __doc__:  # None under python -OO
    __doc__ = f"{__doc__}\n{describe()}\n"
