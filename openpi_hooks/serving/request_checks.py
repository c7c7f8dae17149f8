"""Checks of a client's request before it reaches the jitted step: the ``safe/*`` request keys, the
observation through openpi's input transforms, and the shapes the step was compiled for. Each refusal is
one :class:`ObservationError` line naming the key, not a traceback from deep inside the model."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from safe_jax.shared import wire
from safe_jax.shared.errors import SafeJaxError

Signature = dict[str, tuple[tuple[int, ...], str]]
"""flattened input path ('image/base_0_rgb') -> (shape, dtype name)"""


class ObservationError(SafeJaxError, ValueError):
    """The client's observation is malformed (missing key, wrong shape / dtype); the message says which."""


def check_keys(obs: dict) -> None:
    """Every key of the observation, and of every dict inside it, is a string: a msgpack map with bytes or
    number keys is refused here, by name, rather than failing inside openpi's transforms or the pytree sort."""
    stack = [("", obs)]
    while stack:
        where, node = stack.pop()
        if isinstance(node, dict):
            for k, v in node.items():
                if not isinstance(k, str):
                    raise ObservationError(f"malformed observation: keys must be strings, got {type(k).__name__} "
                                           f"key {k!r:.40}" + (f" under {where!r:.80}" if where else ""))
                stack.append((f"{where}/{k}" if where else k, v))
        elif isinstance(node, list | tuple):
            stack.extend((where, v) for v in node)


def check_request(request: dict) -> None:
    """The safe/* request keys are scalars; anything else is one clear line (not a traceback)."""
    for key in (wire.RESET, wire.RETURN_FEATURES, wire.OUTCOME):
        if key in request:
            v = request[key]
            if not (isinstance(v, bool | int | np.bool_ | np.integer) or (isinstance(v, np.ndarray) and v.ndim == 0
                                                                          and v.dtype.kind in "bi")):
                raise ObservationError(f"malformed observation: {key} must be a scalar bool, got {type(v).__name__}")
    if wire.EPISODE_ID in request:
        v = request[wire.EPISODE_ID]
        if not isinstance(v, str | int | np.integer) or (isinstance(v, str) and len(v) > 256):
            raise ObservationError(f"malformed observation: {wire.EPISODE_ID} must be a str (<= 256 chars) or an int")


def prompt_of(obs: dict) -> str | None:
    """The observation's prompt as a string (for the prompt-change episode rule), None without one."""
    p = obs.get("prompt")
    if p is None:
        return None
    if isinstance(p, np.ndarray) and p.ndim == 0:
        p = p.item()
    return p if isinstance(p, str) else repr(p)


def transform_inputs(obs: dict, input_transform: Callable[[dict], dict]) -> dict:
    """openpi's input transforms on a copy of ``obs``, batched to 1; their failures as one line."""
    inputs = jax.tree.map(lambda x: x, obs)
    try:
        inputs = input_transform(inputs)
    except KeyError as e:
        raise ObservationError(f"malformed observation: missing key {e} (got keys {sorted(obs)})") from None
    except Exception as e:  # openpi's transforms are plain code over the client's values: any failure is the input's
        first = str(e).splitlines()[0] if str(e) else ""
        raise ObservationError(f"malformed observation: the input transforms failed: {type(e).__name__}: {first}") \
            from None
    try:
        return jax.tree.map(lambda x: jnp.asarray(x)[np.newaxis, ...], inputs)
    except (TypeError, ValueError) as e:
        raise ObservationError(f"malformed observation: a value is not an array: {e}") from None


class InputSignature:
    """The first observation that runs fixes the shapes the step is compiled for; a later one that differs
    is refused (naming the key) instead of silently recompiling or failing deep inside the model."""

    def __init__(self):
        self.expected: Signature | None = None
        """fixed by :meth:`fix` after the first call that ran (None until then)"""

    def check(self, inputs: dict) -> Signature:
        """This call's signature, refused when it differs from the expected one (before one is fixed: when
        the state is not a float array or an image neither uint8 nor float)."""
        flat = {"/".join(str(getattr(k, "key", k)) for k in path): (tuple(x.shape), str(x.dtype))
                for path, x in jax.tree_util.tree_flatten_with_path(inputs)[0]}
        if self.expected is None:
            for k, (_, dtype) in flat.items():
                dt = np.dtype(dtype)
                if k == "state" and not np.issubdtype(dt, np.floating):
                    raise ObservationError(f"malformed observation: state must be a float array, got dtype {dtype}")
                if k.startswith("image/") and not (dt == np.uint8 or np.issubdtype(dt, np.floating)):
                    # openpi maps uint8 to [-1, 1] and passes floats through; anything else is garbage in
                    raise ObservationError(
                        f"malformed observation: {k!r} must be uint8 (0..255) or float in [-1, 1], got dtype {dtype}"
                    )
            return flat
        if flat.keys() != self.expected.keys():
            raise ObservationError(
                f"malformed observation: after the input transforms it has keys {sorted(flat)}, "
                f"expected {sorted(self.expected)}"
            )
        for k, (shape, dtype) in flat.items():
            want = self.expected[k]
            if (shape, dtype) != want:
                raise ObservationError(
                    f"malformed observation: {k!r} has shape {shape} dtype {dtype}, "
                    f"expected shape {want[0]} dtype {want[1]}"
                )
        return flat

    def fix(self, signature: Signature) -> None:
        """Keep the signature of a call that ran, if none is fixed yet (a poisoned first request that
        failed fixes nothing)."""
        if self.expected is None:
            self.expected = signature
