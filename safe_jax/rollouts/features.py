"""Feature aggregation over named axes (paper App. A: first / last / mean / first&last),
as pure jnp functions that run inside the policy's jit.

A VLA emits a stack of last-layer vectors per policy call (π0: [flow_steps, horizon, width];
π0-FAST: [tokens, width]); SAFE needs one vector per call. An *aggregation spec* names the
op per axis, e.g. ``hori=mean,diff=last``; the full feature name in a store is
``<source>:<spec>``, e.g. ``pi0/pre_velocity:hori=mean,diff=last``.
"""

from __future__ import annotations

from collections.abc import Mapping
import dataclasses
import re

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float

# Shapes (jaxtyping; "*x" the axes of a stacked source, d the feature width).
Stacked = Float[ArrayLike, "*x d"]
Reduced = Float[Array, "*y e"]  # one axis fewer; e = d times the op's multiplier
PositionMask = Bool[ArrayLike, "*m"]
Aggregated = Float[Array, "*b e"]  # every named axis reduced; leading batch axes kept

OPS = ("first", "last", "mean", "first_last")  # plus "concatK", K evenly spaced vectors
_CONCAT_RE = re.compile(r"^concat(\d+)$")


def _valid_op(op: str) -> str:
    if op in OPS or _CONCAT_RE.match(op):
        return op
    raise ValueError(f"unknown aggregation {op!r}; expected one of {OPS} or 'concatK' (e.g. concat4)")


def output_multiplier(op: str) -> int:
    """How many input vectors the op concatenates (dim multiplier)."""
    _valid_op(op)
    if op == "first_last":
        return 2
    m = _CONCAT_RE.match(op)
    return int(m.group(1)) if m else 1


def aggregate(x: Stacked, op: str, axis: int, mask: PositionMask | None = None) -> Reduced:
    """Reduce ``axis`` of ``x`` with ``op``; the last axis (features) is where vectors concatenate.

    ``mask`` ([x.shape[axis]] or broadcastable to x without the feature axis) marks valid
    positions (e.g. tokens before EOS). "first"/"last" then pick the first/last *valid*
    position and "mean" averages valid positions only. ``axis`` must not be the last axis.
    """
    op = _valid_op(op)
    axis = axis % x.ndim
    if axis == x.ndim - 1:
        raise ValueError("cannot aggregate over the feature (last) axis")
    n = x.shape[axis]
    xm = jnp.moveaxis(x, axis, -2)  # [..., n, d]
    if mask is None:
        valid = jnp.ones(xm.shape[:-1], dtype=bool)
    else:
        m = jnp.asarray(mask, dtype=bool)
        if m.ndim == 1:
            valid = jnp.broadcast_to(m, xm.shape[:-1])
        else:
            valid = jnp.broadcast_to(jnp.moveaxis(m, axis, -1) if m.ndim == x.ndim - 1 else m, xm.shape[:-1])
    idx = jnp.arange(n)
    # first/last valid index; an all-invalid row falls back to position 0 / n-1
    first_i = jnp.min(jnp.where(valid, idx, n), axis=-1)
    first_i = jnp.where(first_i == n, 0, first_i)
    last_i = jnp.max(jnp.where(valid, idx, -1), axis=-1)
    last_i = jnp.where(last_i < 0, n - 1, last_i)

    def take(i):
        return jnp.take_along_axis(xm, i[..., None, None], axis=-2)[..., 0, :]

    if op == "first":
        return take(first_i)
    if op == "last":
        return take(last_i)
    if op == "mean":
        w = valid.astype(x.dtype)[..., None]
        return (xm * w).sum(-2) / jnp.maximum(w.sum(-2), 1)
    if op == "first_last":
        return jnp.concatenate([take(first_i), take(last_i)], axis=-1)
    k = int(_CONCAT_RE.match(op).group(1))
    if k < 1 or k > n:
        raise ValueError(f"{op}: need 1 <= K <= {n} positions")
    # K evenly spaced positions (always including the first and the last when K >= 2)
    pos = jnp.round(jnp.linspace(0, n - 1, k)).astype(jnp.int32)
    return jnp.concatenate([xm[..., p, :] for p in pos.tolist()], axis=-1)


@dataclasses.dataclass(frozen=True)
class FeatureSpec:
    """Which stacked source and which op per named axis make one feature.

    ``axes`` maps the axis name (as the hook documents it, e.g. ``diff``/``hori``/``token``)
    to an op; ops are applied in the order given."""

    source: str
    axes: tuple[tuple[str, str], ...]

    @property
    def name(self) -> str:
        return f"{self.source}:" + ",".join(f"{a}={op}" for a, op in self.axes)

    @classmethod
    def parse(cls, name: str) -> FeatureSpec:
        """Inverse of :attr:`name`: ``'pi0/pre_velocity:hori=mean,diff=last'``."""
        if ":" not in name:
            raise ValueError(f"feature name {name!r} must look like 'source:axis=op,...'")
        source, spec = name.split(":", 1)
        axes = []
        for part in spec.split(","):
            if "=" not in part:
                raise ValueError(f"feature name {name!r}: bad axis spec {part!r} (want axis=op)")
            a, op = part.split("=", 1)
            axes.append((a.strip(), _valid_op(op.strip())))
        return cls(source=source, axes=tuple(axes))

    def apply(
        self, x: Stacked, axis_names: tuple[str, ...], masks: Mapping[str, PositionMask] | None = None
    ) -> Aggregated:
        """Aggregate ``x`` whose leading named axes are ``axis_names`` (the last axis is features;
        extra leading batch axes before them are kept)."""
        names = list(axis_names)
        lead = x.ndim - 1 - len(names)
        if lead < 0:
            raise ValueError(f"array of rank {x.ndim} cannot carry named axes {axis_names} + features")
        for a, op in self.axes:
            if a not in names:
                raise ValueError(f"{self.name}: source has axes {tuple(names)}, not {a!r}")
            i = names.index(a)
            m = None if masks is None else masks.get(a)
            x = aggregate(x, op, lead + i, mask=m)
            names.pop(i)
        if names:
            raise ValueError(f"{self.name}: axes {names} left unaggregated")
        return x

    def dim(self, width: int) -> int:
        d = width
        for _, op in self.axes:
            d *= output_multiplier(op)
        return d

    def halves(self) -> tuple[FeatureSpec, FeatureSpec] | None:
        """The two features this one concatenates, when it is such a pair: its last ``first_last`` axis
        read as ``first``, then as ``last``. Each later op reduces columns one by one, so it keeps that
        split; a later ``concatK`` interleaves the columns, and then (or with no ``first_last``) None."""
        pairs = [i for i, (_, op) in enumerate(self.axes) if op == "first_last"]
        if not pairs or any(output_multiplier(op) > 1 for _, op in self.axes[pairs[-1] + 1:]):
            return None
        i, axis = pairs[-1], self.axes[pairs[-1]][0]

        def with_op(op: str) -> FeatureSpec:
            return dataclasses.replace(self, axes=(*self.axes[:i], (axis, op), *self.axes[i + 1:]))

        return with_op("first"), with_op("last")
