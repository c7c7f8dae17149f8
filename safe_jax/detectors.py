"""SAFE detectors (paper §3.2, App. A): SAFE-MLP and SAFE-LSTM as flax.nnx modules.

Both expose two views of the same computation:
  * offline ``__call__(x [B,T,D], mask [B,T]) -> scores [B,T]`` for training / evaluation,
  * streaming ``init_carry() / step(carry, x [D]) -> (carry, score)``, what the online monitor
    runs once per policy call; equal to the offline scores step by step.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
from flax import nnx

ModelKind = Literal["mlp", "lstm"]


@dataclasses.dataclass(frozen=True)
class DetectorConfig:
    kind: ModelKind = "mlp"
    input_dim: int = 0
    hidden: int = 256  # the paper's width for both backbones

    def __post_init__(self):
        if self.kind not in ("mlp", "lstm"):
            raise ValueError(f"unknown detector kind {self.kind!r}; expected 'mlp' or 'lstm'")
        if self.input_dim <= 0:
            raise ValueError(f"input_dim must be positive, got {self.input_dim}")


class SafeMLP(nnx.Module):
    """Per-step probe g: Linear(D→256)→ReLU→Linear(256→1); score s_t = Σ_{τ≤t} σ(g(e_τ)).

    The cumulative sum makes the score monotone in t: a failure is evidence that accumulates."""

    def __init__(self, input_dim: int, hidden: int = 256, *, rngs: nnx.Rngs):
        self.hidden_layer = nnx.Linear(input_dim, hidden, rngs=rngs)
        self.out = nnx.Linear(hidden, 1, rngs=rngs)

    def step_prob(self, x: jax.Array) -> jax.Array:
        return jax.nn.sigmoid(self.out(jax.nn.relu(self.hidden_layer(x)))[..., 0])

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        return jnp.cumsum(self.step_prob(x) * mask, axis=-1)

    def init_carry(self) -> jax.Array:
        return jnp.zeros((), jnp.float32)

    def step(self, carry: jax.Array, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        s = carry + self.step_prob(x)
        return s, s


class SafeLSTM(nnx.Module):
    """1-layer LSTM (hidden 256) over the feature stream, Linear head, sigmoid: s_t ∈ (0, 1).

    The gates are two fused matmuls (input D→4H with bias, recurrent H→4H) rather than eight
    small ones: offline, the input projection of all T steps is one big matmul outside the
    recurrence, which is most of the FLOPs at D=2048."""

    def __init__(self, input_dim: int, hidden: int = 256, *, rngs: nnx.Rngs):
        self.hidden = hidden
        self.input_proj = nnx.Linear(input_dim, 4 * hidden, rngs=rngs)
        self.recurrent = nnx.Linear(hidden, 4 * hidden, use_bias=False, rngs=rngs)
        self.out = nnx.Linear(hidden, 1, rngs=rngs)

    def init_carry(self, batch_shape: tuple[int, ...] = ()) -> tuple[jax.Array, jax.Array]:
        z = jnp.zeros((*batch_shape, self.hidden), jnp.float32)
        return (z, z)

    def _cell(self, carry, gates_in):
        c, h = carry
        i, f, g, o = jnp.split(gates_in + self.recurrent(h), 4, axis=-1)
        c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
        h = jax.nn.sigmoid(o) * jnp.tanh(c)
        return (c, h), jax.nn.sigmoid(self.out(h)[..., 0])

    def step(self, carry, x):
        return self._cell(carry, self.input_proj(x))

    def __call__(self, x: jax.Array, mask: jax.Array) -> jax.Array:
        # Padding sits at the end of each row, so steps past a rollout's length never feed
        # back into its valid steps; they are computed and ignored (static shapes).
        del mask
        gates_in = jnp.moveaxis(self.input_proj(x), -2, 0)  # [T, ..., 4H]
        _, s = jax.lax.scan(self._cell, self.init_carry(x.shape[:-2]), gates_in)
        return jnp.moveaxis(s, 0, -1)


def build(config: DetectorConfig, rngs: nnx.Rngs) -> nnx.Module:
    cls = SafeMLP if config.kind == "mlp" else SafeLSTM
    return cls(config.input_dim, config.hidden, rngs=rngs)


def split_params(config: DetectorConfig, seed: int | jax.Array = 0):
    """(graphdef, params) of a freshly initialised detector. ``seed`` may be traced (vmap)."""
    return nnx.split(build(config, nnx.Rngs(seed)))


def abstract_graphdef(config: DetectorConfig):
    """The module structure without allocating weights (for merging params loaded from disk)."""
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: build(config, nnx.Rngs(0))))
    return graphdef


def offline_scores(graphdef, params, x, mask):
    return nnx.merge(graphdef, params)(x, mask)


def stream_init(graphdef, params):
    return nnx.merge(graphdef, params).init_carry()


def stream_step(graphdef, params, carry, x):
    """One streaming step; pure in (params, carry, x) so it can be fused into the policy's jit."""
    return nnx.merge(graphdef, params).step(carry, x)
