"""ActProbe (Huang et al., 2026): a per-call failure probability from the executed action chunks alone,
read from the authors' code (air-embodied-brain/actprobe, ``benchmarks/pi0_libero``), re-derived here,
nothing copied.

Two features per call ``t`` of a rollout, from the chunk ``a_t [H, a]`` (every action dimension, gripper
included, in the store's units):

* **TCE**, temporal-consistency error: the mean square, over the overlap and every dimension, of the two
  plans consecutive chunks make for the same env steps, ``TCE_t = (1 / ((H − s_t) a)) Σ_{j<H−s_t} Σ_d
  (a_t[j, d] − a_{t−1}[s_t + j, d])²``, ``s_t = e_t − e_{t−1}`` the executed steps (the store's ``env_step``
  deltas; the authors' fixed ``replan_steps``, equal in openpi's LIBERO loop); 0 at a rollout's first call
  and without overlap.
* **ACM**, action-chunk magnitude: the RMS of the chunk's executed part, ``ACM_t = sqrt(mean_{j<r, d}
  a_t[j, d]²)``, ``r`` the store's ``replan_steps`` (the manifest's, else the most common stride).

Input per call: the two features z-scored by the fit episodes' mean / std (over every valid call), and the
call index / 100 (``x_t ∈ R³``). Network (their ``ActProbeNet``): the task vector ``ℓ`` goes through
``z = ReLU(W ℓ + b)`` (16 wide) to the LSTM's initial state ``h₀ = W_h z + b_h``, ``c₀ = W_c z + b_c`` (32
wide); one LSTM layer (32, PyTorch's gate order and initialisation) over ``x``; dropout 0.4 on its outputs
while training; ``p_t = σ(MLP([h_t, x_t]))`` with the MLP 35 → 16 → 8 → 1 (ReLU). ``p_t`` is the score.

Task conditioning: the authors embed the task's instruction (Qwen3, 1024-d). The stores hold no prompt
embedding, only task ids, so ``ℓ`` is the one-hot of the rollout's task among the fit split's tasks
(``conditioning="task"``; the manifest's ``base_task_id`` where recorded, so a perturbed variant is
conditioned as its base task) and a task the fit split never saw gets the uniform mixture ``1/C``;
``conditioning="none"`` gives every rollout the zero vector (an unconditioned probe). Both are in the grid.

Training (their ``train_actprobe.py``): the harness's train split is split again per task and label
(seeded), 70 % fit / 30 % validation (their seen-task split); BCE of ``p_t`` against the rollout's label at
every valid call, averaged over the minibatch's valid calls; minibatches of 64 rollouts, AdamW (lr 1e-3,
weight decay 1e-4), cosine decay per epoch over 400 epochs (to 0), gradient norm clipped at 1, at most 400
epochs; every 5 epochs the validation ROC-AUC of ``max_{t < c_i} p_t`` with ``c_i = min(⌈0.25 T_max(task)⌉,
T_i)`` (their "taskmax" q-AUC at q = 0.25, ``T_max`` the task's longest validation rollout); the weights of
the best validation AUC (an improvement must exceed 1e-4) are kept, and training stops after 50 epochs
without one. Everything is jitted: the epochs run in a ``lax.while_loop`` (early stopping), the minibatches
and the LSTM's time axis in ``lax.scan``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import dataclasses
import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax

from safe_jax.baselines.action_consistency import strides_from_env_steps
from safe_jax.baselines.common import BaselineInputError
from safe_jax.baselines.store_keys import STORE_ACTIONS

Conditioning = Literal["task", "none"]
CONDITIONING: tuple[str, ...] = ("task", "none")
HIDDEN, BOTTLENECK, DROPOUT = 32, 16, 0.4
MLP_WIDTHS = (16, 8)
TIME_SCALE = 100.0  # the call index enters as t / 100
N_FEAT = 2  # ACM, TCE


@dataclasses.dataclass(frozen=True)
class ActProbeConfig:
    """Their training settings (``train_actprobe.py``, π0 + LIBERO)."""

    batch_size: int = 64  # rollouts per minibatch
    lr: float = 1e-3
    weight_decay: float = 1e-4
    cosine_epochs: int = 400  # CosineAnnealingLR's T_max, stepped per epoch
    epochs: int = 400
    eval_every: int = 5
    patience: int = 50  # epochs without a validation improvement
    min_improvement: float = 1e-4
    clip_norm: float = 1.0
    fit_fraction: float = 0.7  # per task and label, the rest validates
    val_quantile: float = 0.25
    seed: int = 0


# ----------------------------------------------------------------------------- features


@jax.jit
def _features(actions, strides, step_ok, replan):  # [n, T, H, a], [n, T], [n, T], scalar -> [n, T, 2]
    horizon, dim = actions.shape[-2], actions.shape[-1]
    prev = jnp.concatenate([jnp.zeros_like(actions[:, :1]), actions[:, :-1]], axis=1)
    j = jnp.arange(horizon)

    def one(cur, prv, s):
        overlap = j < horizon - s
        aligned = jnp.take(prv, jnp.minimum(j + s, horizon - 1), axis=0)  # prev[s + j]
        sq = jnp.where(overlap[:, None], (cur - aligned) ** 2, 0.0).sum()
        n = overlap.sum() * dim
        tce = jnp.where(n > 0, sq / jnp.maximum(n, 1), 0.0)
        executed = j < jnp.minimum(replan, horizon)
        acm = jnp.sqrt(jnp.where(executed[:, None], cur**2, 0.0).sum() / (jnp.maximum(executed.sum(), 1) * dim))
        return jnp.stack([acm, tce])

    out = jax.vmap(jax.vmap(one))(actions, prev, strides)
    return jnp.stack([out[..., 0], jnp.where(step_ok, out[..., 1], 0.0)], axis=-1)


def chunk_features(actions: np.ndarray, env_steps: np.ndarray, mask: np.ndarray, replan: int) -> np.ndarray:
    """``[n, T, 2]``: ACM and TCE per call (module docstring), 0 at padding."""
    actions = np.asarray(actions, np.float32)
    if actions.ndim != 4:
        raise BaselineInputError(f"ActProbe needs the executed chunks {STORE_ACTIONS} [N, T, H, a], "
                                 f"got {actions.shape}")
    mask = np.asarray(mask, bool)
    strides = strides_from_env_steps(env_steps, mask)
    step_ok = np.zeros(mask.shape, bool)
    step_ok[:, 1:] = mask[:, 1:] & mask[:, :-1]
    out = np.asarray(_features(jnp.asarray(actions), jnp.asarray(strides), jnp.asarray(step_ok), jnp.int32(replan)))
    return out * mask[..., None]


def replan_stride(batch) -> int:
    """The executed steps per chunk: the manifest's ``replan_steps`` when every record agrees, else the most
    common positive env-step stride (1 when there is none)."""
    recorded = {m.get("replan_steps") for m in batch.meta} if batch.meta else {None}
    if len(recorded) == 1 and (r := next(iter(recorded))) is not None:
        return int(r)
    s = strides_from_env_steps(batch.env_steps, batch.mask)
    s = s[s > 0]
    return int(np.bincount(s).argmax()) if s.size else 1


def inputs(feats: np.ndarray, mask: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """``x [n, T, 3]``: the z-scored features (their ``(f − μ) / (σ + 1e-7)``, ``σ`` with 1e-8 added) and
    ``t / 100``."""
    t = np.broadcast_to(np.arange(feats.shape[1], dtype=np.float32)[None, :, None] / TIME_SCALE,
                        feats.shape[:2] + (1,))
    x = np.concatenate([(feats - mean) / (std + 1e-7), t], axis=-1).astype(np.float32)
    return x * np.asarray(mask, bool)[..., None]


def tasks_of(batch) -> np.ndarray:
    """Each rollout's task: the manifest's ``base_task_id`` when every record has one, else ``task_ids``."""
    if batch.meta and all(m.get("base_task_id") is not None for m in batch.meta):
        return np.array([int(m["base_task_id"]) for m in batch.meta], np.int32)
    return np.asarray(batch.task_ids, np.int32)


def task_vectors(fit_tasks: Sequence[int], tasks: np.ndarray, conditioning: Conditioning) -> np.ndarray:
    """``ℓ [n, C]``: one-hot over the fit split's ``C`` tasks, ``1/C`` for a task outside them; zeros for
    ``conditioning="none"``."""
    known = sorted({int(t) for t in fit_tasks})
    out = np.zeros((len(tasks), len(known)), np.float32)
    if conditioning == "none":
        return out
    if conditioning != "task":
        raise ValueError(f"conditioning must be 'task' or 'none', got {conditioning!r}")
    col = {t: i for i, t in enumerate(known)}
    for i, t in enumerate(np.asarray(tasks).tolist()):
        if t in col:
            out[i, col[t]] = 1.0
        else:
            out[i] = 1.0 / len(known)
    return out


# ----------------------------------------------------------------------------- the network


def _uniform(key, shape, fan_in):
    bound = 1.0 / np.sqrt(fan_in)
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def _linear(key, d_in, d_out):
    kw, kb = jax.random.split(key)
    return {"w": _uniform(kw, (d_in, d_out), d_in), "b": _uniform(kb, (d_out,), d_in)}


def init_params(key, lang_dim: int) -> dict:
    """PyTorch's default initialisation: U(±1/√fan_in) for the linear layers, U(±1/√hidden) for the LSTM."""
    ks = jax.random.split(key, 9)
    d_x = N_FEAT + 1
    widths = (HIDDEN + d_x, *MLP_WIDTHS, 1)
    return {
        "lang": _linear(ks[0], lang_dim, BOTTLENECK),
        "h0": _linear(ks[1], BOTTLENECK, HIDDEN),
        "c0": _linear(ks[2], BOTTLENECK, HIDDEN),
        "lstm": {"w_ih": _uniform(ks[3], (d_x, 4 * HIDDEN), HIDDEN),
                 "w_hh": _uniform(ks[4], (HIDDEN, 4 * HIDDEN), HIDDEN),
                 "b_ih": _uniform(ks[5], (4 * HIDDEN,), HIDDEN), "b_hh": _uniform(ks[6], (4 * HIDDEN,), HIDDEN)},
        "mlp": [_linear(k, a, b) for k, a, b in zip(jax.random.split(ks[7], 3), widths[:-1], widths[1:], strict=True)],
    }


def _dense(p, x):
    return x @ p["w"] + p["b"]


def lstm_step(p, carry, x):
    """One LSTM step (gates in PyTorch's order i, f, g, o): ``(h, c), x -> (h', c')``."""
    h, c = carry
    gates = x @ p["w_ih"] + p["b_ih"] + h @ p["w_hh"] + p["b_hh"]
    i, f, g, o = jnp.split(gates, 4, axis=-1)
    c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
    return jax.nn.sigmoid(o) * jnp.tanh(c), c


def forward(params, x, lang, key=None):
    """Per-call failure probability ``[B, T]`` of inputs ``x [B, T, 3]`` and task vectors ``lang [B, C]``;
    ``key``: dropout (training) when given."""
    z = jax.nn.relu(_dense(params["lang"], lang))
    carry = (_dense(params["h0"], z), _dense(params["c0"], z))

    def step(carry, xt):
        carry = lstm_step(params["lstm"], carry, xt)
        return carry, carry[0]

    _, hs = jax.lax.scan(step, carry, jnp.swapaxes(x, 0, 1))  # over time
    hs = jnp.swapaxes(hs, 0, 1)  # [B, T, HIDDEN]
    if key is not None:
        keep = jax.random.bernoulli(key, 1.0 - DROPOUT, hs.shape)
        hs = jnp.where(keep, hs / (1.0 - DROPOUT), 0.0)
    y = jnp.concatenate([hs, x], axis=-1)
    for layer in params["mlp"][:-1]:
        y = jax.nn.relu(_dense(layer, y))
    return jax.nn.sigmoid(_dense(params["mlp"][-1], y)[..., 0])


# ----------------------------------------------------------------------------- training


def _roc_auc(scores, labels):
    """Mann–Whitney ROC-AUC (ties count ½), 0.5 with one class only."""
    pos, neg = labels == 1, labels == 0
    d = scores[:, None] - scores[None, :]
    wins = jnp.where(pos[:, None] & neg[None, :], (d > 0) + 0.5 * (d == 0), 0.0).sum()
    pairs = pos.sum() * neg.sum()
    return jnp.where(pairs > 0, wins / jnp.maximum(pairs, 1), 0.5)


def taskmax_cutoffs(lengths: np.ndarray, tasks: np.ndarray, q: float) -> np.ndarray:
    """Per rollout ``min(⌈q · T_max(task)⌉, T_i)`` (at least 1), ``T_max`` the longest rollout of its task."""
    lengths, tasks = np.asarray(lengths), np.asarray(tasks)
    longest = {t: int(lengths[tasks == t].max()) for t in np.unique(tasks)}
    cut = np.array([max(1, int(np.ceil(q * longest[t]))) for t in tasks.tolist()], np.int32)
    return np.minimum(cut, lengths).astype(np.int32)


def _bce(p, y, m):
    p = jnp.clip(p, 1e-7, 1 - 1e-7)
    return -(y * jnp.log(p) + (1 - y) * jnp.log(1 - p)) * m


@functools.partial(jax.jit, static_argnames=("cfg",))
def _fit(params, fit, val, key, *, cfg: ActProbeConfig):
    """``fit`` / ``val``: (x [n, T, 3], lang [n, C], mask [n, T], labels [n]) (+ cutoffs [n] for ``val``).
    Returns the kept weights and the epochs run."""
    x, lang, mask, y = fit
    vx, vlang, vmask, vy, vcut = val
    n = x.shape[0]
    batch = min(cfg.batch_size, n)
    n_batches = -(-n // batch)

    def lr_at(count):
        epoch = count // n_batches
        return cfg.lr * 0.5 * (1 + jnp.cos(jnp.pi * epoch / cfg.cosine_epochs))

    opt = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), optax.adamw(lr_at, weight_decay=cfg.weight_decay))

    def loss(p, rows, w, k):
        m = mask[rows].astype(jnp.float32) * w[:, None]
        pr = forward(p, x[rows], lang[rows], k)
        return _bce(pr, y[rows].astype(jnp.float32)[:, None], m).sum() / jnp.maximum(m.sum(), 1.0)

    def epoch(carry, _):
        p, state, key = carry
        key, kp, kd = jax.random.split(key, 3)
        perm = jax.random.permutation(kp, n)
        rows = jnp.concatenate([perm, jnp.zeros(n_batches * batch - n, perm.dtype)]).reshape(n_batches, batch)
        w = (jnp.arange(n_batches * batch) < n).astype(jnp.float32).reshape(n_batches, batch)

        def step(c, inp):
            p, state = c
            r, wb, k = inp
            grads = jax.grad(loss)(p, r, wb, k)
            upd, state = opt.update(grads, state, p)
            return (optax.apply_updates(p, upd), state), None

        (p, state), _ = jax.lax.scan(step, (p, state), (rows, w, jax.random.split(kd, n_batches)))
        return (p, state, key), None

    def val_auc(p):
        pr = forward(p, vx, vlang)
        early = jnp.arange(vx.shape[1])[None, :] < vcut[:, None]
        return _roc_auc(jnp.where(early & vmask, pr, -jnp.inf).max(1), vy)

    def period(carry):
        e, p, state, best, best_auc, has_best, idle, key = carry
        (p, state, key), _ = jax.lax.scan(epoch, (p, state, key), None, length=cfg.eval_every)
        auc = val_auc(p)
        better = auc > best_auc + cfg.min_improvement
        best = jax.tree.map(lambda new, old: jnp.where(better, new, old), p, best)
        return (e + cfg.eval_every, p, state, best, jnp.where(better, auc, best_auc), has_best | better,
                jnp.where(better, 0, idle + cfg.eval_every), key)

    def cond(carry):
        return (carry[0] + cfg.eval_every <= cfg.epochs) & (carry[6] < cfg.patience)

    init = (jnp.int32(0), params, opt.init(params), params, jnp.float32(0.0), jnp.zeros((), bool), jnp.int32(0), key)
    e, last, _, best, _, has_best, _, _ = jax.lax.while_loop(cond, period, init)
    kept = jax.tree.map(lambda b, lt: jnp.where(has_best, b, lt), best, last)
    return kept, e


_score = jax.jit(forward)


def fit_val_split(tasks: np.ndarray, labels: np.ndarray, fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of the fit and validation parts: per task and label, a seeded shuffle, the first
    ``int(fraction · n)`` fit (their seen-task split)."""
    rng = np.random.default_rng(seed)
    fit, val = [], []
    for t in np.unique(tasks):
        for lab in (0, 1):
            rows = rng.permutation(np.flatnonzero((tasks == t) & (labels == lab)))
            k = int(rows.size * fraction)
            fit.extend(rows[:k].tolist())
            val.extend(rows[k:].tolist())
    return np.sort(np.asarray(fit, np.int64)), np.sort(np.asarray(val, np.int64))


@dataclasses.dataclass(frozen=True)
class _Prepared:
    x: np.ndarray
    tasks: np.ndarray
    mask: np.ndarray


def actprobe_scores(train, evals: Sequence, conditionings: Sequence[str] = CONDITIONING,
                    cfg: ActProbeConfig | None = None) -> Mapping[str, list[np.ndarray]]:
    """Per conditioning, the failure probability ``[n, T]`` of each eval batch (0 at padding), the probe fit
    on ``train`` (a :class:`RolloutBatch` with executed chunks and env steps)."""
    cfg = ActProbeConfig() if cfg is None else cfg
    train.require_both_classes("ActProbe's train split")
    replan = replan_stride(train)

    def feats(b):
        if STORE_ACTIONS not in b.extras or b.env_steps is None:
            raise BaselineInputError(f"ActProbe needs the executed chunks ({STORE_ACTIONS}) and env steps")
        return chunk_features(b.extras[STORE_ACTIONS], b.env_steps, b.mask, replan)

    f_train, t_train = feats(train), tasks_of(train)
    fit_rows, val_rows = fit_val_split(t_train, np.asarray(train.labels), cfg.fit_fraction, cfg.seed)
    if fit_rows.size == 0 or val_rows.size == 0:
        raise BaselineInputError(f"ActProbe needs fit and validation rollouts, got {fit_rows.size} / {val_rows.size}")
    m_fit = np.asarray(train.mask, bool)[fit_rows]
    valid = f_train[fit_rows][m_fit]
    mean, std = valid.mean(0), valid.std(0) + 1e-8

    def prepared(f, b, tasks):
        return _Prepared(inputs(f, b.mask, mean, std), tasks, np.asarray(b.mask, bool))

    tr = prepared(f_train, train, t_train)
    ev = [prepared(feats(e), e, tasks_of(e)) for e in evals]
    fit_tasks = t_train[fit_rows]
    labels = np.asarray(train.labels, np.int32)
    cut = taskmax_cutoffs(np.asarray(train.lengths)[val_rows], t_train[val_rows], cfg.val_quantile)
    out = {}
    for cond in conditionings:
        lang = task_vectors(fit_tasks, t_train, cond)
        fit = (tr.x[fit_rows], lang[fit_rows], tr.mask[fit_rows], labels[fit_rows])
        val = (tr.x[val_rows], lang[val_rows], tr.mask[val_rows], labels[val_rows], cut)
        key_init, key_fit = jax.random.split(jax.random.PRNGKey(cfg.seed))
        params, _ = _fit(init_params(key_init, lang.shape[1]), jax.tree.map(jnp.asarray, fit),
                         jax.tree.map(jnp.asarray, val), key_fit, cfg=cfg)
        out[cond] = [np.asarray(_score(params, jnp.asarray(e.x), jnp.asarray(task_vectors(fit_tasks, e.tasks, cond))))
                     * e.mask for e in ev]
    return out


def score_grid_for(cfg: ActProbeConfig | None = None):
    """Registry adapter: ``[({"conditioning": c}, [probabilities per eval split])]``, fit on the train split
    (``cfg`` None: :class:`ActProbeConfig`'s defaults, seeded by the registry options' seed)."""

    def score(train, evals, opts):
        run_cfg = dataclasses.replace(ActProbeConfig() if cfg is None else cfg, seed=opts.seed)
        per = actprobe_scores(train, evals, CONDITIONING, run_cfg)
        return [({"conditioning": c}, per[c]) for c in CONDITIONING]

    return score
