"""Training SAFE detectors (paper §3.2 and App. "Training Details") as pure jitted programs.

* losses: SAFE-MLP's L1 push (failures towards s_t = t, successes towards 0) and SAFE-LSTM's
  per-step BCE, each averaged over a rollout's valid steps, weighted by inverse class
  frequency w_c = 1/freq_c with freq_c = (n_c + 1) / N, plus λ·Σ‖W‖² over weight matrices
  (leaves named ``kernel``; biases are not penalised, as in the paper and the authors' code);
* initialisation: PyTorch's defaults by default (``TrainConfig.init``, see
  :func:`safe_jax.method.detectors.init_params`), Flax's as an option;
* one run = one ``lax.scan`` over epochs (inner scan over shuffled minibatches of 512 rollouts;
  a training set that fits one minibatch trains on its rows in their given order);
* a grid (lr × λ × seed) = ``jax.vmap`` of that run: one compiled program for all configs.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import functools
import math
from typing import Any

from flax import nnx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float
import numpy as np
import optax
from tqdm.auto import tqdm

from safe_jax.method import detectors as det_lib
from safe_jax.method.detectors import ModelKind
from safe_jax.shared import checks
from safe_jax.shared.array_types import (
    Features,
    GridLosses,
    Mask,
    PerRollout,
    RolloutMask,
    RolloutValues,
    Scalar,
    Scores,
)

# Shapes of this module only (g grid configs); the shared ones come from safe_jax.shared.array_types.
GridScores = Float[Array, "g n t"]


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    epochs: int = 1000
    batch_size: int = 512  # rollouts per step; LIBERO scale (≈210 train rollouts) is full batch
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    init: det_lib.InitRule = "torch"
    """'torch': the authors' (PyTorch-default) initialisation; 'flax': Flax's default"""

    def __post_init__(self):
        checks.train_config(self)  # epochs / batch >= 1, Adam's betas in [0, 1), eps > 0
        if self.init not in det_lib.INIT_RULES:
            raise checks.ConfigError(f"--init must be one of {', '.join(det_lib.INIT_RULES)}, got {self.init!r}")


@dataclasses.dataclass(frozen=True)
class Grid:
    """Hyperparameters as parallel vectors (one entry per config)."""

    lr: tuple[float, ...]
    l2: tuple[float, ...]
    seed: tuple[int, ...]

    def __post_init__(self):
        if not (len(self.lr) == len(self.l2) == len(self.seed)) or not self.lr:
            raise ValueError("Grid needs equally long, non-empty lr / l2 / seed vectors")

    @classmethod
    def product(cls, lrs: Sequence[float], l2s: Sequence[float], seeds: Sequence[int] = (0,)) -> Grid:
        combos = [(a, b, c) for a in lrs for b in l2s for c in seeds]
        return cls(*map(tuple, zip(*combos, strict=False)))

    def __len__(self) -> int:
        return len(self.lr)

    def config(self, i: int) -> dict:
        return {"lr": self.lr[i], "l2": self.l2[i], "seed": self.seed[i]}


def class_weights(labels: PerRollout, valid: RolloutMask) -> RolloutValues:
    """Per-rollout weight 1/freq of its class, freq_c = (n_c + 1) / N (the +1 keeps a missing
    class finite). ``valid`` zeroes the rows that only pad a minibatch."""
    v = valid.astype(jnp.float32)
    n = v.sum()
    n_fail = (labels * v).sum()
    freq_fail = (n_fail + 1.0) / n
    freq_succ = (n - n_fail + 1.0) / n
    return jnp.where(labels == 1, 1.0 / freq_fail, 1.0 / freq_succ) * v


def l2_penalty(params: nnx.State) -> Scalar:
    """Σ‖W‖² over weight matrices only: the leaves whose own name is ``kernel`` (on an nnx State
    the last path entry is ``value`` for every leaf, so the name is looked up above it)."""
    total = jnp.zeros((), jnp.float32)
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        if leaf is None or det_lib.param_name(path) != "kernel":
            continue
        total = total + jnp.sum(jnp.square(leaf))
    return total


def per_rollout_loss(kind: ModelKind, scores: Scores, mask: Mask, labels: PerRollout) -> RolloutValues:
    """The loss of each rollout, averaged over its valid steps."""
    m = mask.astype(jnp.float32)
    y = labels.astype(jnp.float32)[:, None]
    if kind == "mlp":
        t = jnp.arange(1, scores.shape[1] + 1, dtype=jnp.float32)[None, :]  # s_t ≤ t for the cumsum
        step = y * (t - scores) + (1.0 - y) * scores
    else:
        s = jnp.clip(scores, 1e-7, 1.0 - 1e-7)
        step = -(y * jnp.log(s) + (1.0 - y) * jnp.log1p(-s))
    return (step * m).sum(1) / jnp.maximum(m.sum(1), 1.0)


def make_loss(kind: ModelKind, graphdef: nnx.GraphDef):
    def loss_fn(params, x, mask, labels, row_valid, l2):
        scores = det_lib.offline_scores(graphdef, params, x, mask)
        w = class_weights(labels, row_valid)
        data = (w * per_rollout_loss(kind, scores, mask, labels)).sum() / jnp.maximum(row_valid.sum(), 1.0)
        return data + l2 * l2_penalty(params)

    return loss_fn


def _batching(n: int, batch_size: int) -> tuple[int, int]:
    bs = min(batch_size, n)
    return bs, math.ceil(n / bs)


def _scale_by_tree(scales) -> optax.GradientTransformation:
    """Multiply each update leaf by a fixed number (stateless)."""

    def update(updates, state, params=None):
        del params
        return jax.tree_util.tree_map(lambda u, c: u * c, updates, scales), state

    return optax.GradientTransformation(lambda _: optax.EmptyState(), update)


def make_train_fn(det_cfg: det_lib.DetectorConfig, train_cfg: TrainConfig, n_rollouts: int, epochs: int):
    """A pure function ``(params, opt_state, key, lr, l2, x, mask, labels) -> (params, opt_state,
    key, losses[epochs])`` running ``epochs`` epochs as one ``lax.scan``; vmappable over the
    first five arguments (that is how a grid trains in one program)."""
    graphdef = det_lib.abstract_graphdef(det_cfg)
    loss_fn = make_loss(det_cfg.kind, graphdef)
    bs, n_batches = _batching(n_rollouts, train_cfg.batch_size)
    n_pad = bs * n_batches
    full_batch = n_batches == 1  # then bs == n_rollouts: no padding rows

    step_scale = det_lib.bias_step_scale(
        det_cfg, nnx.split(nnx.eval_shape(lambda: det_lib.build(det_cfg, nnx.Rngs(0))))[1], train_cfg.init)

    def optimizer(lr):
        # Adam with a (possibly traced, per-config) learning rate; the per-leaf step scale stands
        # for PyTorch's second LSTM bias vector (detectors.init_params).
        return optax.chain(
            optax.scale_by_adam(b1=train_cfg.b1, b2=train_cfg.b2, eps=train_cfg.eps), _scale_by_tree(step_scale),
            optax.scale(-lr),
        )

    def run(params, opt_state, key, lr, l2, x, mask, labels):
        opt = optimizer(lr)

        def batch_step(c, idx):
            params, opt_state = c
            if idx is None:
                batch = (x, mask, labels, jnp.ones(n_rollouts, bool))
            else:
                valid = idx < n_rollouts
                j = jnp.where(valid, idx, 0)
                batch = (x[j], mask[j], labels[j], valid)
            loss, grads = jax.value_and_grad(loss_fn)(params, *batch, l2)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        def epoch(carry, _):
            params, opt_state, key = carry
            key, sub = jax.random.split(key)
            if full_batch:
                # One minibatch holding every row once: the loss is a sum over rows, so a shuffled
                # order would only change float rounding, and unshuffled rows stay shared by the
                # grid (vmap makes no per-config copy of x and the input projection is one wide matmul).
                (params, opt_state), loss = batch_step((params, opt_state), None)
                return (params, opt_state, key), loss
            # Rows >= n_rollouts pad the last minibatch and carry zero weight.
            order = jax.random.permutation(sub, n_pad).reshape(n_batches, bs)
            (params, opt_state), losses = jax.lax.scan(batch_step, (params, opt_state), order)
            return (params, opt_state, key), losses.mean()

        (params, opt_state, key), losses = jax.lax.scan(epoch, (params, opt_state, key), None, length=epochs)
        return params, opt_state, key, losses

    return run, optimizer


@functools.lru_cache(maxsize=32)
def _compiled(det_cfg: det_lib.DetectorConfig, train_cfg: TrainConfig, n: int, per_chunk: int):
    """(init, step) jitted programs for one problem shape, built once per process (repeated
    runs, e.g. one per split seed or a sequential baseline, must not pay compilation again)."""
    run, optimizer = make_train_fn(det_cfg, train_cfg, n, per_chunk)

    @jax.jit
    def init(seeds, lrs):
        def one(seed, lr):
            key = jax.random.key(seed)
            params = det_lib.init_params(det_cfg, jax.random.fold_in(key, 0), train_cfg.init)
            return params, optimizer(lr).init(params), jax.random.fold_in(key, 1)

        return jax.vmap(one)(seeds, lrs)

    step = jax.jit(jax.vmap(run, in_axes=(0, 0, 0, 0, 0, None, None, None)))
    return init, step


@dataclasses.dataclass(frozen=True)
class TrainResult:
    params: nnx.State  # every leaf with a leading [g] axis (one entry per grid config)
    losses: GridLosses
    grid: Grid
    config: det_lib.DetectorConfig


@dataclasses.dataclass(frozen=True)
class GridState:
    """A grid part-way through training: its params, Adam states and shuffling keys (each leaf with a leading
    [g] axis) after ``epochs`` epochs, so training can go on from there (successive halving does)."""

    params: nnx.State
    opt_state: Any
    keys: jax.Array
    epochs: int

    def to_host(self) -> GridState:
        """The state with numpy arrays and raw key data: picklable, device-free (what crosses a process)."""
        return GridState(to_host(self.params), to_host(self.opt_state), np.asarray(jax.random.key_data(self.keys)),
                         self.epochs)

    def to_device(self) -> GridState:
        """A :meth:`to_host` state made ready to train on (its keys typed again)."""
        keys = self.keys if jnp.issubdtype(self.keys.dtype, jax.dtypes.prng_key) else \
            jax.random.wrap_key_data(jnp.asarray(self.keys))
        return GridState(self.params, self.opt_state, keys, self.epochs)

    def take(self, rows: Sequence[int]) -> GridState:
        """The configs ``rows`` of the grid (in that order)."""
        idx = jnp.asarray(np.asarray(rows, np.int32))
        pick = functools.partial(jax.tree_util.tree_map, lambda a: a[idx])
        return GridState(pick(self.params), pick(self.opt_state), self.keys[idx], self.epochs)


def to_host(tree):
    """Every array leaf of ``tree`` as a numpy array: picklable and device-free."""
    return jax.tree_util.tree_map(np.asarray, tree)


def _inputs(det_cfg: det_lib.DetectorConfig, x, mask, labels):
    x = jnp.asarray(x, jnp.float32)
    if x.ndim != 3 or x.shape[-1] != det_cfg.input_dim:
        raise ValueError(f"features must be [N, T, {det_cfg.input_dim}], got {tuple(x.shape)}")
    if int(x.shape[0]) == 0:
        raise ValueError("no training rollouts")
    return x, jnp.asarray(mask, bool), jnp.asarray(labels, jnp.int32)


def _chunking(epochs: int, chunks: int) -> tuple[int, int]:
    """(calls, epochs per call): at most ``chunks`` calls of one compiled scan, dividing ``epochs`` evenly."""
    chunks = max(1, min(chunks, epochs))
    while epochs % chunks:
        chunks -= 1
    return chunks, epochs // chunks


def init_grid_state(det_cfg: det_lib.DetectorConfig, grid: Grid, n_rollouts: int,
                    train_cfg: TrainConfig | None = None) -> GridState:
    """Every config of ``grid`` at epoch 0: its initial params (from its seed), Adam state and key."""
    train_cfg = TrainConfig() if train_cfg is None else train_cfg
    init, _ = _compiled(det_cfg, train_cfg, int(n_rollouts), 1)
    params, opt_state, keys = init(jnp.asarray(grid.seed, jnp.uint32), jnp.asarray(grid.lr, jnp.float32))
    return GridState(params, opt_state, keys, 0)


def advance_grid(
    det_cfg: det_lib.DetectorConfig,
    grid: Grid,
    state: GridState,
    x: Features,
    mask: Mask,
    labels: PerRollout,
    epochs: int,
    train_cfg: TrainConfig | None = None,
    *,
    chunks: int = 10,
    progress: bool = True,
    desc: str | None = None,
) -> tuple[GridState, GridLosses]:
    """Train every config of ``grid`` (vmapped) ``epochs`` more epochs from ``state``: the same numbers as
    one uninterrupted run of the same epochs in the same calls. Returns the new state and the epochs' losses."""
    train_cfg = TrainConfig() if train_cfg is None else train_cfg
    x, mask, labels = _inputs(det_cfg, x, mask, labels)
    calls, per_chunk = _chunking(epochs, chunks)
    _, step = _compiled(det_cfg, train_cfg, int(x.shape[0]), per_chunk)
    lrs = jnp.asarray(grid.lr, jnp.float32)
    l2s = jnp.asarray(grid.l2, jnp.float32)
    params, opt_state, keys = state.params, state.opt_state, state.keys
    all_losses = []
    bar = tqdm(total=epochs, desc=desc or f"train {det_cfg.kind} x{len(grid)}", disable=not progress, leave=False)
    for _ in range(calls):
        params, opt_state, keys, losses = step(params, opt_state, keys, lrs, l2s, x, mask, labels)
        losses = np.asarray(losses)
        all_losses.append(losses)
        bar.update(per_chunk)
        bar.set_postfix(loss=f"{np.nanmin(losses[:, -1]):.4g}")
    bar.close()
    return GridState(params, opt_state, keys, state.epochs + epochs), np.concatenate(all_losses, axis=1)


def train_grid(
    det_cfg: det_lib.DetectorConfig,
    grid: Grid,
    x: Features,
    mask: Mask,
    labels: PerRollout,
    train_cfg: TrainConfig | None = None,
    *,
    chunks: int = 10,
    progress: bool = True,
    desc: str | None = None,
) -> TrainResult:
    """Train every config of ``grid`` at once (vmapped), ``train_cfg.epochs`` epochs each.

    The epochs run as ``chunks`` calls of one compiled scan so that a progress bar can move;
    the program is compiled once and the result is identical to a single scan."""
    train_cfg = TrainConfig() if train_cfg is None else train_cfg
    x, mask, labels = _inputs(det_cfg, x, mask, labels)
    state = init_grid_state(det_cfg, grid, int(x.shape[0]), train_cfg)
    state, losses = advance_grid(det_cfg, grid, state, x, mask, labels, train_cfg.epochs, train_cfg, chunks=chunks,
                                 progress=progress, desc=desc)
    if not np.isfinite(losses[:, -1]).any():
        raise FloatingPointError("every config's training loss is NaN/inf: check the features' scale")
    return TrainResult(params=state.params, losses=losses, grid=grid, config=det_cfg)


@functools.lru_cache(maxsize=32)
def _grid_scorer(det_cfg: det_lib.DetectorConfig):
    graphdef = det_lib.abstract_graphdef(det_cfg)
    return jax.jit(jax.vmap(lambda p, x, m: det_lib.offline_scores(graphdef, p, x, m), in_axes=(0, None, None)))


def scores_for_grid(det_cfg: det_lib.DetectorConfig, params: nnx.State, x: Features, mask: Mask) -> GridScores:
    """Offline scores of every grid member."""
    return _grid_scorer(det_cfg)(params, jnp.asarray(x, jnp.float32), jnp.asarray(mask, bool))


def index_params(params: nnx.State, i: int) -> nnx.State:
    """Grid member ``i`` of a stacked params pytree."""
    return jax.tree_util.tree_map(lambda a: a[i], params)
