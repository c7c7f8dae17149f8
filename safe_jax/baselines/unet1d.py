"""A small conditional 1-D temporal U-Net over an action chunk (Flax nnx).

The backbone kind FAIL-Detect's RND and LogpZO use (``--baselines-as official``): the chunk's
horizon is the 1-D "time" axis and its action dims are the channels; a conditioning vector (the
VLA feature, plus the flow time for LogpZO) modulates every residual block by FiLM. Written
from the architecture's description, sized for CPU (a few 10 k parameters at the defaults).

Layout, for ``channels = (c0, c1, …)``::

    chunk [B, H, a] ─ level 0: n res blocks (c0) ─┬─ down (stride-2 conv) ─ level 1 … ─ last level (no down)
                                                 skip                                   │
    out [B, H, d_out] ─ 1×1 conv ─ n res blocks (c0) ─ concat ── up (×2 repeat + conv) ─┘

(``n = blocks`` per level, 2 by default as in the usual design; 1 halves the compiled program.)

An odd length is handled without padding: the stride-2 conv rounds up and the upsampled signal
is cropped to its skip's length, so any horizon ≥ 1 works with one compiled shape per horizon.
"""

from __future__ import annotations

from collections.abc import Sequence

from flax import nnx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

Chunk = Float[Array, "b h a"]
ChunkOut = Float[Array, "b h o"]
Cond = Float[Array, "b c"]


def _groups(channels: int) -> int:
    """GroupNorm groups: up to 8, and always a divisor of ``channels``."""
    return next(g for g in (8, 4, 2, 1) if channels % g == 0)


class ConvNormMish(nnx.Module):
    """Conv1d ('same' length) → GroupNorm → Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, *, rngs: nnx.Rngs):
        self.conv = nnx.Conv(c_in, c_out, kernel_size=(kernel,), padding="SAME", rngs=rngs)
        self.norm = nnx.GroupNorm(c_out, num_groups=_groups(c_out), rngs=rngs)

    def __call__(self, x):
        return jax.nn.mish(self.norm(self.conv(x)))


class FiLMResBlock(nnx.Module):
    """Two conv blocks with a FiLM (per-channel scale and shift from the conditioning vector)
    between them, plus a residual path (1×1 conv where the width changes)."""

    def __init__(self, c_in: int, c_out: int, cond_width: int, kernel: int, *, rngs: nnx.Rngs):
        self.first = ConvNormMish(c_in, c_out, kernel, rngs=rngs)
        self.film = nnx.Linear(cond_width, 2 * c_out, rngs=rngs)
        self.second = ConvNormMish(c_out, c_out, kernel, rngs=rngs)
        self.skip = nnx.Conv(c_in, c_out, kernel_size=(1,), rngs=rngs) if c_in != c_out else None

    def __call__(self, x, cond):
        scale, shift = jnp.split(self.film(cond), 2, axis=-1)
        # (1 + scale): a zero FiLM output leaves the block unconditioned rather than silenced
        h = self.first(x) * (1.0 + scale[:, None, :]) + shift[:, None, :]
        h = self.second(h)
        return h + (x if self.skip is None else self.skip(x))


class Upsample(nnx.Module):
    """×2 along time (nearest neighbour) then a 'same' conv, cropped to the skip's length."""

    def __init__(self, channels: int, *, rngs: nnx.Rngs):
        self.conv = nnx.Conv(channels, channels, kernel_size=(3,), padding="SAME", rngs=rngs)

    def __call__(self, x, length: int):
        return self.conv(jnp.repeat(x, 2, axis=1)[:, :length])


class ConditionalUNet1D(nnx.Module):
    """``(chunk [B, H, a], cond [B, c]) -> [B, H, d_out]``.

    ``cond`` is first projected to ``cond_width`` (one Linear + Mish) and shared by every block, so
    a wide VLA feature costs one ``c × cond_width`` matrix rather than one per block."""

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        out_dim: int,
        *,
        channels: Sequence[int] = (16, 32),
        kernel: int = 5,
        cond_width: int = 32,
        blocks: int = 2,
        rngs: nnx.Rngs,
    ):
        if not channels or blocks < 1:
            raise ValueError(f"ConditionalUNet1D needs at least one level and one block per level, got "
                             f"channels={tuple(channels)}, blocks={blocks}")
        self.cond_proj = nnx.Linear(cond_dim, cond_width, rngs=rngs)
        self.down_blocks, self.downsamples = [], []
        c_prev = action_dim
        for i, c in enumerate(channels):
            self.down_blocks.append([FiLMResBlock(c_prev if j == 0 else c, c, cond_width, kernel, rngs=rngs)
                                     for j in range(blocks)])
            if i < len(channels) - 1:
                self.downsamples.append(nnx.Conv(c, c, kernel_size=(3,), strides=(2,), padding=((1, 1),),
                                                 rngs=rngs))
            c_prev = c
        self.upsamples, self.up_blocks = [], []
        for c_skip in reversed(channels[:-1]):  # from the second-deepest level back to the top
            self.upsamples.append(Upsample(c_prev, rngs=rngs))
            self.up_blocks.append([FiLMResBlock(c_prev + c_skip if j == 0 else c_skip, c_skip, cond_width, kernel,
                                                rngs=rngs) for j in range(blocks)])
            c_prev = c_skip
        self.head = nnx.Conv(c_prev, out_dim, kernel_size=(1,), rngs=rngs)

    def __call__(self, x: Chunk, cond: Cond) -> ChunkOut:
        c = jax.nn.mish(self.cond_proj(cond))
        skips = []
        h = x
        for i, level in enumerate(self.down_blocks):
            for block in level:
                h = block(h, c)
            if i < len(self.downsamples):
                skips.append(h)
                h = self.downsamples[i](h)
        for up, level in zip(self.upsamples, self.up_blocks, strict=True):
            s = skips.pop()
            h = jnp.concatenate([up(h, s.shape[1]), s], axis=-1)
            for block in level:
                h = block(h, c)
        return self.head(h)


def n_params(model: nnx.Module) -> int:
    """Number of trainable scalars in ``model``."""
    return sum(int(p.size) for p in jax.tree.leaves(nnx.state(model, nnx.Param)))
