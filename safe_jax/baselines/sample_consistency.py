"""Sample-consistency baselines (paper §"Uncertainty Quantification Baselines").

Inputs are the K action chunks sampled per policy call, ``samples [M, K, H, a]`` (compacted
valid steps). Each step is scored by

* **total variation** ``trace(cov({A^k}))`` of the flattened chunk, i.e. the sum over every
  horizon step and action dimension of the across-sample variance (ddof=1, ``np.cov``'s
  convention). The translation / rotation / gripper variants restrict the action dimensions
  to one group (LIBERO's 7-D layout: xyz, axis-angle, gripper) but keep **all** H horizon
  steps — not just the first one. :func:`official_total_variation` is the authors' code's
  variant (``--baselines-as official``), which reads the groups off the flattened chunk.
* **cluster entropy**: agglomerative clustering of the K flattened chunks with Ward linkage,
  cut at distance threshold δ, and the entropy (nats) of the resulting label histogram.

Why cluster entropy is in JAX and not scipy: with K ≈ 10 samples per step, Ward clustering is
K−1 greedy merges on a K×K Lance–Williams distance matrix — a fixed-length ``fori_loop``
that vmaps over all steps at once. Ward is monotone (merge heights never decrease), so cutting
at δ is the same as applying exactly the merges of height ≤ δ, which gives every δ of the grid
from one pass. scipy (``linkage(..., 'ward')`` + ``fcluster(criterion='distance')``) is used
only in the tests, as the reference.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from safe_jax.baselines.common import EvalScores, GridEvalScores, StepSamples

# LIBERO / openpi 7-D end-effector actions: [dx, dy, dz, droll, dpitch, dyaw, gripper]
ACTION_GROUPS = {
    "action": None,
    "trans": slice(0, 3),
    "rot": slice(3, 6),
    "gripper": slice(6, 7),
}
GROUPED_ACTION_DIM = 7


def _checked(samples: StepSamples, group: str, groups: dict) -> tuple[np.ndarray, slice | None]:
    """``samples`` as float32 [M, K, H, a] and ``group``'s slice in ``groups``, or one ValueError line."""
    samples = np.asarray(samples, np.float32)
    if samples.ndim != 4:
        raise ValueError(f"samples must be [M, K, H, a], got {samples.shape}")
    if group not in groups:
        raise ValueError(f"unknown action group {group!r}; expected one of {tuple(groups)}")
    return samples, groups[group]


def total_variation(samples: StepSamples, group: str = "action") -> EvalScores:
    """``trace(cov)`` over the K samples of each step for one action group."""
    samples, sl = _checked(samples, group, ACTION_GROUPS)
    if sl is not None:
        if samples.shape[-1] != GROUPED_ACTION_DIM:
            raise ValueError(f"the {group} group needs {GROUPED_ACTION_DIM}-D actions, got a={samples.shape[-1]}")
        samples = samples[..., sl]
    return np.asarray(_total_var(jnp.asarray(samples)))


# The authors' code slices the covariance of the flattened chunk ``[H*a]`` (horizon-major) with the
# per-step group bounds: xyz and rotation become horizon step 0's only, and "gripper" (``6:``) is step
# 0's gripper plus every dimension of steps 1..H-1. Same bounds as ACTION_GROUPS, on the flat axis.
OFFICIAL_FLAT_GROUPS = {
    "action": None,
    "trans": slice(0, 3),
    "rot": slice(3, 6),
    "gripper": slice(6, None),
}


def official_total_variation(samples: StepSamples, group: str = "action") -> EvalScores:
    """The authors' code's ``trace(cov)`` of one group: :data:`OFFICIAL_FLAT_GROUPS` on the flattened
    chunk, so translation / rotation use horizon step 0 only and "gripper" is the rest of the chunk
    (the paper's variant, :func:`total_variation`, keeps every horizon step of each group)."""
    samples, sl = _checked(samples, group, OFFICIAL_FLAT_GROUPS)
    flat = samples.reshape(*samples.shape[:2], -1)
    if sl is not None:
        if samples.shape[-1] != GROUPED_ACTION_DIM:
            raise ValueError(f"the {group} group needs {GROUPED_ACTION_DIM}-D actions, got a={samples.shape[-1]}")
        flat = flat[..., sl]
    return np.asarray(_total_var(jnp.asarray(flat)))


@jax.jit
def _total_var(s):  # [M, K, H, g] or [M, K, F] -> [M]
    k = s.shape[1]
    flat = s.reshape(s.shape[0], k, -1)
    var = ((flat - flat.mean(1, keepdims=True)) ** 2).sum(1) / max(k - 1, 1)
    return var.sum(-1)


def _ward_heights_and_labels(x: jnp.ndarray):
    """Ward clustering of one step's K points ``[K, F]``.

    Returns the K−1 merge heights (scipy's Ward distance: sqrt of the Lance–Williams update
    on squared Euclidean distances) and ``labels [K, K]``: row j = cluster id of every point
    after the first j merges."""
    k = x.shape[0]
    # Gram-matrix distances avoid a [K, K, F] temporary per step; centring first keeps them
    # accurate in float32 (the points are close together relative to their norm)
    x = x - x.mean(0)
    sq = (x * x).sum(-1)
    d2 = jnp.maximum(sq[:, None] + sq[None, :] - 2.0 * x @ x.T, 0.0)
    big = jnp.inf
    eye = jnp.eye(k, dtype=bool)
    d2 = jnp.where(eye, big, d2)
    size = jnp.ones((k,), d2.dtype)
    active = jnp.ones((k,), bool)
    label = jnp.arange(k)
    labels = jnp.zeros((k, k), jnp.int32).at[0].set(label)
    heights = jnp.zeros((k - 1,), d2.dtype)

    def merge(step, carry):
        d2, size, active, label, labels, heights = carry
        flat = jnp.argmin(d2)
        i, j = jnp.minimum(flat // k, flat % k), jnp.maximum(flat // k, flat % k)
        dij = d2[i, j]
        ni, nj = size[i], size[j]
        # Lance–Williams for Ward: new squared distance from the merged cluster (kept in slot i)
        n = ni + nj + size
        new = ((ni + size) * d2[i] + (nj + size) * d2[j] - size * dij) / n
        alive = active & (jnp.arange(k) != i) & (jnp.arange(k) != j)
        new = jnp.where(alive, new, big)
        d2 = d2.at[i, :].set(new).at[:, i].set(new)
        d2 = d2.at[j, :].set(big).at[:, j].set(big)
        size = size.at[i].set(ni + nj)
        active = active.at[j].set(False)
        label = jnp.where(label == label[j], label[i], label)
        return d2, size, active, label, labels.at[step + 1].set(label), heights.at[step].set(jnp.sqrt(dij))

    carry = (d2, size, active, label, labels, heights)
    _, _, _, _, labels, heights = jax.lax.fori_loop(0, k - 1, merge, carry)
    return heights, labels


@jax.jit
def _cluster_entropy(x: jnp.ndarray, deltas: jnp.ndarray) -> jnp.ndarray:
    """``x [M, K, F]``, ``deltas [G]`` -> entropy of the cluster labels ``[G, M]``."""
    heights, labels = jax.vmap(_ward_heights_and_labels)(x)  # [M, K-1], [M, K, K]
    k = x.shape[1]
    # merges applied at threshold δ: those with height <= δ (heights are non-decreasing)
    n_merges = (heights[None] <= deltas[:, None, None]).sum(-1)  # [G, M]
    lab = jnp.take_along_axis(labels[None], n_merges[..., None, None], axis=2)[:, :, 0]  # [G, M, K]
    counts = jax.nn.one_hot(lab, k).sum(-2)  # [G, M, K]
    p = counts / k
    return -(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0)).sum(-1)


def cluster_entropy(samples: StepSamples, deltas: Sequence[float]) -> GridEvalScores:
    """Entropy of Ward clusters of the K flattened chunks at each threshold (one row per delta)."""
    samples = np.asarray(samples, np.float32)
    if samples.ndim != 4 or samples.shape[1] < 2:
        raise ValueError(f"samples must be [M, K>=2, H, a], got {samples.shape}")
    flat = samples.reshape(samples.shape[0], samples.shape[1], -1)
    return np.asarray(_cluster_entropy(jnp.asarray(flat), jnp.asarray(deltas, jnp.float32)))
