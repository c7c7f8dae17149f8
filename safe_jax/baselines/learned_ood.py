"""Learned OOD baselines (paper §"Failure Detection Baselines", after FAIL-Detect): RND and LogpZO.

Two density proxies are trained, one on the train steps of successful rollouts and one on those
of failed rollouts; a step scores ``f_succ(e) − f_fail(e)``. The original method uses 1-D
U-Nets on (observation, action) inputs; here the inputs are single VLA feature vectors, so
the networks are small MLPs (Flax nnx).

* **RND**: a frozen random target MLP ``g`` and a trained predictor ``f``; OOD score
  ``mean_j (f(x) − g(x))_j²``. The target is shared by the two sides so their errors are on
  one scale.
* **LogpZO**: flow matching with ``x0 = data``, ``x1 ~ N(0, I)``, ``x_t = (1−t) x0 + t x1``;
  ``v(x_t, t)`` regresses ``x1 − x0``. OOD score ``‖x + v(x, 0)‖²`` (for in-distribution x the
  optimal ``v(x, 0) = E[x1] − x = −x``).

Training is one jitted ``lax.scan`` over optimisation steps, vmapped over the members of the
grid (2 sides × learning rates). Minibatches are drawn uniformly from each side's **valid**
steps only (an index table per side), so padding never enters a loss. Inputs are standardised
with the train split's per-dimension mean / std.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import functools

from flax import nnx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from safe_jax.baselines.common import DEFAULT_CHUNK, EvalSteps, TrainSide, TrainSteps, map_chunks

METHODS = ("rnd", "logpzo")


@dataclasses.dataclass(frozen=True)
class OODConfig:
    """Network and optimisation settings (not grid-searched in the paper)."""

    hidden: int = 256
    rnd_out: int = 128  # RND embedding width
    steps: int = 1000
    batch_size: int = 256
    seed: int = 0


class MLP(nnx.Module):
    """in -> hidden -> hidden -> out with ReLU."""

    def __init__(self, d_in: int, hidden: int, d_out: int, *, rngs: nnx.Rngs):
        self.l1 = nnx.Linear(d_in, hidden, rngs=rngs)
        self.l2 = nnx.Linear(hidden, hidden, rngs=rngs)
        self.l3 = nnx.Linear(hidden, d_out, rngs=rngs)

    def __call__(self, x):
        return self.l3(jax.nn.relu(self.l2(jax.nn.relu(self.l1(x)))))


def _time_features(t):
    """Scalar flow time -> a few sinusoidal features (shape [..., 9])."""
    freqs = jnp.asarray([1.0, 2.0, 4.0, 8.0]) * jnp.pi
    ang = t[..., None] * freqs
    return jnp.concatenate([t[..., None], jnp.sin(ang), jnp.cos(ang)], axis=-1)


N_TIME_FEATURES = 9


def _nets(method: str, d: int, cfg: OODConfig):
    """(trained net factory, its input width) for the method."""
    if method == "rnd":
        return lambda key: MLP(d, cfg.hidden, cfg.rnd_out, rngs=nnx.Rngs(key))
    if method == "logpzo":
        return lambda key: MLP(d + N_TIME_FEATURES, cfg.hidden, d, rngs=nnx.Rngs(key))
    raise ValueError(f"unknown learned OOD method {method!r}; expected one of {METHODS}")


def _ood_score(method, graphdef, params, target, x):
    """Per-row OOD score of standardised ``x [c, d]`` under one trained member."""
    net = nnx.merge(graphdef, params)
    if method == "rnd":
        return ((net(x) - target(x)) ** 2).mean(-1)
    t0 = jnp.broadcast_to(_time_features(jnp.zeros(())), x.shape[:-1] + (N_TIME_FEATURES,))
    v = net(jnp.concatenate([x, t0], -1))
    return ((x + v) ** 2).sum(-1)


def _loss(method, graphdef, params, target, xb, key):
    net = nnx.merge(graphdef, params)
    if method == "rnd":
        return ((net(xb) - jax.lax.stop_gradient(target(xb))) ** 2).mean()
    k_t, k_n = jax.random.split(key)
    t = jax.random.uniform(k_t, xb.shape[:1])
    x1 = jax.random.normal(k_n, xb.shape)
    xt = (1.0 - t[:, None]) * xb + t[:, None] * x1
    v = net(jnp.concatenate([xt, _time_features(t)], -1))
    return ((v - (x1 - xb)) ** 2).mean()


def side_index_tables(side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[2, M_max]`` row indices of each side's steps (padded by repeating) and their counts."""
    idx = [np.nonzero(side == s)[0] for s in (0, 1)]
    counts = np.array([len(i) for i in idx], np.int32)
    if counts.min() == 0:
        raise ValueError(
            f"learned OOD baselines need train steps of both successes and failures; got {counts.tolist()}")
    m = counts.max()
    table = np.stack([np.resize(i, m) for i in idx]).astype(np.int32)
    return table, counts


@functools.partial(jax.jit, static_argnames=("method", "graphdef", "tgraph", "steps", "batch_size"))
def _train(method, graphdef, tgraph, params0, tparams, x, table, counts, sides, lrs, keys, *, steps, batch_size):
    """Train every member (vmapped) with Adam for ``steps`` minibatch steps."""
    tx = optax.scale_by_adam()

    def train_one(params, side, lr, key):
        target = nnx.merge(tgraph, tparams)
        opt = tx.init(params)

        def step(carry, k):
            params, opt = carry
            k_idx, k_loss = jax.random.split(k)
            rows = table[side][jax.random.randint(k_idx, (batch_size,), 0, counts[side])]
            loss, grads = jax.value_and_grad(lambda p: _loss(method, graphdef, p, target, x[rows], k_loss))(params)
            upd, opt = tx.update(grads, opt, params)
            params = jax.tree.map(lambda p, u: p - lr * u, params, upd)
            return (params, opt), loss

        (params, _), losses = jax.lax.scan(step, (params, opt), jax.random.split(key, steps))
        return params, losses

    return jax.vmap(train_one)(params0, sides, lrs, keys)


def learned_ood_scores(
    method: str,
    train_x: TrainSteps,
    train_side: TrainSide,
    eval_x: EvalSteps,
    lrs: Sequence[float] = (1e-3,),
    cfg: OODConfig | None = None,
    *,
    chunk: int = DEFAULT_CHUNK,
    return_losses: bool = False,
):
    """``f_succ − f_fail`` per eval step for each learning rate -> ``[len(lrs), M_eval]``
    (and the per-member training losses ``[2·len(lrs), steps]`` if ``return_losses``)."""
    cfg = OODConfig() if cfg is None else cfg
    train_x = np.asarray(train_x, np.float32)
    table, counts = side_index_tables(np.asarray(train_side))
    mean = train_x.mean(0)
    std = train_x.std(0) + 1e-6
    x = jnp.asarray((train_x - mean) / std)
    d = x.shape[1]
    make = _nets(method, d, cfg)
    root = jax.random.PRNGKey(cfg.seed)
    n_lr = len(lrs)
    # members: (side, lr) pairs, side-major: member g = side * n_lr + lr_index
    sides = jnp.repeat(jnp.arange(2, dtype=jnp.int32), n_lr)
    lr_arr = jnp.tile(jnp.asarray(lrs, jnp.float32), 2)
    keys = jax.random.split(jax.random.fold_in(root, 1), 2 * n_lr)
    graphdef = nnx.split(make(jax.random.PRNGKey(0)))[0]
    params0 = jax.vmap(lambda k: nnx.split(make(k))[1])(keys)
    target = MLP(d, cfg.hidden, cfg.rnd_out, rngs=nnx.Rngs(jax.random.fold_in(root, 2)))
    tgraph, tparams = nnx.split(target)
    train_keys = jax.random.split(jax.random.fold_in(root, 3), 2 * n_lr)
    params, losses = _train(
        method, graphdef, tgraph, params0, tparams, x, jnp.asarray(table), jnp.asarray(counts), sides, lr_arr,
        train_keys, steps=cfg.steps, batch_size=cfg.batch_size,
    )

    def rows_fn(rows, params, tparams, mean, std):  # [c, D] -> [c, G]
        z = (rows - mean) / std
        target = nnx.merge(tgraph, tparams)
        return jax.vmap(lambda p: _ood_score(method, graphdef, p, target, z))(params).T

    s = map_chunks(rows_fn, np.asarray(eval_x, np.float32), params, tparams, jnp.asarray(mean), jnp.asarray(std),
                   chunk=chunk)
    s = s.T  # [G, M]
    out = s[:n_lr] - s[n_lr:]
    return (out, np.asarray(losses)) if return_losses else out
