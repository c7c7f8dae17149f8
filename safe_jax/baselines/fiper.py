"""FIPER (Römer et al., NeurIPS 2025): two failure indicators, each calibrated on successful rollouts by
conformal prediction over a short window, and an alarm only when both fire (their AND rule).

Two readings (``reading=``), compared in docs/newer_detectors.md:

``"authors"`` (the default of the ``fiper_*`` rows): the formulas of the FIPER-derived code of the same lab
(learnsyslab/uq_vla, ``failure_detection/``), re-derived here, nothing copied.

* **ACE**, action-chunk entropy of the K chunks sampled at the call, on **end-effector positions**: per chunk
  index ``h`` the K sampled positions ``p_{k,h} ∈ R³`` are binned into a 3-D histogram whose cells are
  ``c = f · range`` per dimension (``f = 0.03`` :data:`CELL_FACTOR`; ``range`` = max − min of the
  calibration rollouts' positions over every call, sample and index, a zero range replaced by the largest)
  anchored at ``lo = min_k p_{k,h} − 0.01 (max_k p_{k,h} − min_k p_{k,h})``, and the Shannon entropy in
  bits of the cell counts ``Ĥ_h = −Σ_cells (n_c/K) log₂(n_c/K)`` is averaged over the chunk:
  ``e_t = mean_h Ĥ_h``. Empty cells add nothing, so the grid's extent does not matter, only its anchor and
  cell size: a sample's cell is ``⌊(p − lo) / c⌋`` per dimension.
* **Positions from LIBERO's OSC deltas.** The authors' LIBERO config feeds the chunk's translation dimensions
  (action dims 0–2) to the histogram as they are. LIBERO's actions are OSC_POSE *deltas*, so here they are
  integrated first: ``p_{k,h} = p₀ + g Σ_{j≤h} clip(a_{k,j,0:3}, −1, 1)`` with ``g = 0.05`` m per unit
  (:data:`OSC_POS_SCALE`, robosuite's OSC_POSE output range for a [−1, 1] input, the scale this project's
  expert and fake simulator use) and ``p₀`` the end-effector position when the call was made: the store's
  ``observation/state[:3]`` (what new collections record), else ``privileged/eef_pos``, else 0 (positions
  relative to the call's start). This is the commanded path (goal = position + delta, perfect tracking),
  not the achieved one. ``p₀`` shifts a call's K positions together, which leaves its entropy unchanged
  (the grid is anchored at the samples' minimum); it enters only through the calibration range, i.e. the
  cell size. ``positions="raw"`` gives the authors' LIBERO input (the raw dims 0–2) for comparison.
* **Window**: a weighted rolling *sum* over the last ``w ∈ 1..5`` calls, ``s̄_t = Σ_{l<min(w, t+1)}
  β_{w−1−l} s_{t−l}`` with base weights ``β_k`` = 1 (uniform), ``1 + 0.10 k`` (linear) or ``(1 + k)^1.10``
  (exponential), the newest call weighted most; fewer terms (a smaller sum) at a rollout's start.
* **RND-OE**: ``r_t = ‖f(x_t) − g(x_t)‖₂`` (their L2 loss, not the mean square), ``x_t`` the stored VLA
  feature standardised by the fit set's mean / std, ``g`` a frozen random MLP, ``f`` a trained one
  (:class:`learned_ood.MLP` at ``OODConfig`` sizes). Their training recipe: AdamW (lr 1e-4, weight decay
  1e-5, eps 1e-8), cosine decay per epoch to 1e-6 over 250 epochs, minibatches of 256 rows, a random 90/10
  row split, early stopping on the validation loss (patience 7 epochs, the best epoch's weights kept; also
  stop after epoch 20 once validation / train loss > 5).
* **Thresholds**: the empirical ``(1 − α)``-quantile (linear interpolation) of the calibration rollouts'
  per-rollout maxima of the windowed score (their constant ``ct_quantile`` threshold).

``"kde"`` (this implementation's earlier reading of the paper's text, kept for comparison): ACE is the
resubstitution entropy of a Gaussian KDE over the K raw action vectors per horizon step,
``Ĥ_h = −(1/K) Σ_i log((1/K) Σ_j N(a_i,h; a_j,h, b² I))`` (actions divided per dimension by the train
split's std, ``b ∈ {0.5, 1}``), the window a mean over ``w ∈ {1, 4}`` calls, the threshold the conservative
split-conformal quantile (the ⌈(n+1)(1−α)⌉-th smallest maximum, the largest when that exceeds n). RND-OE is
the same in both readings.

Both: the train split's successes are split by rollout (seeded) in halves; ``f`` is fit on one, the other
calibrates (thresholds, σ, and ACE's cell size). **AND rule**: alarm at call t when ``r̄_t > q_r`` and
``ē_t > q_e``; as a harness score (ranked by ``max_t``, re-calibrated by the harness's own band) it is
``min(m_r, m_e)`` with margins ``m = (s̄_t − q) / σ`` (σ: std of the calibration half's windowed scores),
> 0 exactly when both fire. :func:`alarm` gives the binary rule itself (``rule="or"`` only for comparison).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Literal

from flax import nnx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from safe_jax.baselines.common import BaselineInputError, compact, map_chunks, scatter
from safe_jax.baselines.learned_ood import MLP, OODConfig
from safe_jax.baselines.store_keys import STORE_EEF_POS, STORE_SAMPLES, STORE_STATE
from safe_jax.method.conformal import conservative_quantile, flags

Signal = Literal["rnd", "ace", "and"]
Reading = Literal["authors", "kde"]
Positions = Literal["integrated", "raw"]
Weighting = Literal["uniform", "linear", "exponential"]
SIGNALS: tuple[str, ...] = ("rnd", "ace", "and")
READINGS: tuple[str, ...] = ("authors", "kde")
ALPHAS = (0.05, 0.1)  # the indicators' calibration level (matters for the AND rule only)

# the authors' reading
WINDOWS = (1, 2, 3, 4, 5)  # calls (their window_sizes)
WEIGHTINGS: tuple[str, ...] = ("uniform", "linear", "exponential")
LINEAR_SLOPE, EXPONENTIAL_POWER = 0.10, 1.10  # their window_weighting_strategy
CELL_FACTOR = 0.03  # histogram cell = factor × the calibration range per dimension (their cellsize_factor)
OSC_POS_SCALE = 0.05  # m per unit of a LIBERO OSC_POSE translation command (input clipped to [−1, 1])
BIN_BUFFER = 0.01  # the grid starts 1 % of the samples' range below their minimum


@dataclasses.dataclass(frozen=True)
class RNDRecipe:
    """Their RND-OE training (``rnd_parameters.yaml`` with ``rnd_oe.yaml``'s ratio)."""

    epochs: int = 250
    batch_size: int = 256
    lr: float = 1e-4
    lr_min: float = 1e-6
    weight_decay: float = 1e-5
    eps: float = 1e-8
    val_fraction: float = 0.1
    patience: int = 7
    max_val_train_ratio: float = 5.0
    ratio_after_epoch: int = 20


RND_RECIPE = RNDRecipe()

# the earlier ("kde") reading
KDE_WINDOWS = (1, 4)
ACE_BANDWIDTHS = (0.5, 1.0)  # in units of the per-dimension action std


# ----------------------------------------------------------------------------- RND-OE


def _rnd_error(graph, params, tparams, rows):
    diff = nnx.merge(graph, params)(rows) - nnx.merge(graph, tparams)(rows)
    return jnp.sqrt((diff**2).sum(-1))  # ‖f − g‖₂ per row


@functools.partial(jax.jit, static_argnames=("graph", "n_train", "recipe"))
def _fit_rnd(graph, params, tparams, x, order, key, *, n_train: int, recipe: RNDRecipe):
    """Train ``f`` on rows ``x[order[:n_train]]`` with the rest of ``order`` as validation (their recipe);
    returns the best epoch's params and the number of epochs run."""
    batch = min(recipe.batch_size, n_train)
    n_batches = -(-n_train // batch)
    train_rows, val_rows = order[:n_train], order[n_train:]
    has_val = val_rows.shape[0] > 0

    def lr_at(count):  # cosine annealing stepped per epoch (torch's CosineAnnealingLR, T_max = epochs)
        epoch = count // n_batches
        return recipe.lr_min + 0.5 * (recipe.lr - recipe.lr_min) * (1 + jnp.cos(jnp.pi * epoch / recipe.epochs))

    opt = optax.adamw(lr_at, eps=recipe.eps, weight_decay=recipe.weight_decay)

    def batch_loss(p, rows, w):
        return (_rnd_error(graph, p, tparams, x[rows]) * w).sum() / w.sum()

    def epoch_fn(carry):
        e, p, state, best_p, best_val, bad, _, key = carry
        key, k = jax.random.split(key)
        perm = jax.random.permutation(k, train_rows)
        padded = jnp.concatenate([perm, jnp.zeros(n_batches * batch - n_train, perm.dtype)]).reshape(n_batches, batch)
        weights = (jnp.arange(n_batches * batch) < n_train).astype(jnp.float32).reshape(n_batches, batch)

        def step(c, inp):
            p, state = c
            rows, w = inp
            loss, grads = jax.value_and_grad(batch_loss)(p, rows, w)
            upd, state = opt.update(grads, state, p)
            return (optax.apply_updates(p, upd), state), loss

        (p, state), losses = jax.lax.scan(step, (p, state), (padded, weights))
        train_loss = losses.mean()  # the mean of the batch losses, as their epoch loss
        val_loss = _rnd_error(graph, p, tparams, x[val_rows]).mean() if has_val else train_loss
        better = val_loss < best_val
        best_p = jax.tree.map(lambda new, old: jnp.where(better, new, old), p, best_p)
        bad = jnp.where(better, 0, bad + 1)
        stop = (bad >= recipe.patience) | ((e > recipe.ratio_after_epoch) & (val_loss / train_loss
                                                                               > recipe.max_val_train_ratio))
        return e + 1, p, state, best_p, jnp.minimum(val_loss, best_val), bad, stop, key

    def cond(carry):
        return (carry[0] < recipe.epochs) & ~carry[6]

    init = (jnp.int32(0), params, opt.init(params), params, jnp.float32(jnp.inf), jnp.int32(0), jnp.zeros((), bool),
            key)
    e, _, _, best, *_ = jax.lax.while_loop(cond, epoch_fn, init)
    return best, e


def rnd_scores(fit_x: np.ndarray, eval_x: np.ndarray, cfg: OODConfig, *, chunk: int,
               recipe: RNDRecipe = RND_RECIPE) -> np.ndarray:
    """RND error ``‖f − g‖₂ [e]`` of each eval row after fitting ``f`` on ``fit_x [m, d]`` (their recipe)."""
    fit_x = np.asarray(fit_x, np.float32)
    mean, std = fit_x.mean(0), fit_x.std(0) + 1e-6
    k_f, k_g, k_train = jax.random.split(jax.random.PRNGKey(cfg.seed), 3)
    graph, params = nnx.split(MLP(fit_x.shape[1], cfg.hidden, cfg.rnd_out, rngs=nnx.Rngs(k_f)))
    tparams = nnx.split(MLP(fit_x.shape[1], cfg.hidden, cfg.rnd_out, rngs=nnx.Rngs(k_g)))[1]
    m = fit_x.shape[0]
    n_val = int(m * recipe.val_fraction) if m > 1 else 0
    order = np.random.default_rng(cfg.seed).permutation(m)  # validation rows first, as a random choice
    order = np.concatenate([order[n_val:], order[:n_val]]).astype(np.int32)
    params, _ = _fit_rnd(graph, params, tparams, jnp.asarray((fit_x - mean) / std), jnp.asarray(order),
                         k_train, n_train=m - n_val, recipe=recipe)

    def rows_fn(rows, params, tparams, mean, std):
        return _rnd_error(graph, params, tparams, (rows - mean) / std)

    return map_chunks(rows_fn, np.asarray(eval_x, np.float32), params, tparams, jnp.asarray(mean), jnp.asarray(std),
                      chunk=chunk)


# ----------------------------------------------------------------------------- ACE, the authors' reading


def ee_positions(samples: np.ndarray, start: np.ndarray | None = None, *, positions: Positions = "integrated"
                 ) -> np.ndarray:
    """End-effector positions ``[m, K, H, 3]`` of sampled chunks ``[m, K, H, a]`` (module docstring):
    ``start [m, 3]`` (None: 0) plus 0.05 × the running sum of the clipped translation commands, or the raw
    translation dims (``positions="raw"``, the authors' LIBERO input)."""
    samples = np.asarray(samples, np.float32)
    if samples.ndim != 4 or samples.shape[-1] < 3:
        raise ValueError(f"end-effector positions need samples [M, K, H, a>=3], got {samples.shape}")
    if positions == "raw":
        return samples[..., :3]
    if positions != "integrated":
        raise ValueError(f"positions must be 'integrated' or 'raw', got {positions!r}")
    path = OSC_POS_SCALE * np.cumsum(np.clip(samples[..., :3], -1.0, 1.0), axis=2)
    if start is not None:
        path = path + np.asarray(start, np.float32)[:, None, None, :3]
    return path.astype(np.float32)


def cell_size(calibration_positions: np.ndarray, factor: float = CELL_FACTOR) -> np.ndarray:
    """Histogram cell ``[3]``: ``factor`` × the range of the calibration positions ``[..., 3]`` per dimension,
    a zero range replaced by the largest one."""
    flat = np.asarray(calibration_positions, np.float64).reshape(-1, 3)
    ranges = flat.max(0) - flat.min(0)
    ranges = np.where(ranges == 0, ranges.max(), ranges)
    if not ranges.max() > 0:
        raise BaselineInputError("ACE: the calibration positions do not move in any dimension (no cell size)")
    return (ranges * factor).astype(np.float32)


@jax.jit
def _histogram_entropy(pos, cell):  # [m, K, H, 3], [3] -> [m]
    x = jnp.moveaxis(pos, 2, 1)  # [m, H, K, 3]
    top, bottom = x.max(2, keepdims=True), x.min(2, keepdims=True)
    lo = bottom - BIN_BUFFER * (top - bottom)
    idx = jnp.floor((x - lo) / cell).astype(jnp.int32)  # the sample's cell per dimension
    same = (idx[..., :, None, :] == idx[..., None, :, :]).all(-1)  # [m, H, K, K]
    k = x.shape[2]
    share = same.sum(-1) / k  # n_c / K of each sample's cell
    # Σ_c (n_c/K) log₂(n_c/K) = (1/K) Σ_k log₂(n_{c(k)}/K)
    return (-jnp.log2(share).mean(-1)).mean(-1)


def histogram_entropy(positions: np.ndarray, cell: np.ndarray, *, chunk: int = 512) -> np.ndarray:
    """ACE ``[m]`` (bits) of positions ``[m, K, H, 3]`` with histogram cells ``cell [3]``."""
    positions = np.asarray(positions, np.float32)
    if positions.ndim != 4 or positions.shape[1] < 2 or positions.shape[-1] != 3:
        raise ValueError(f"ACE needs positions [M, K>=2, H, 3], got {positions.shape}")
    return map_chunks(_histogram_entropy, positions, jnp.asarray(cell, jnp.float32), chunk=chunk)


def start_positions(batch) -> np.ndarray | None:
    """The end-effector position ``[N, T, 3]`` at each call: ``observation/state[..., :3]``, else
    ``privileged/eef_pos``, else None (positions relative to the call's start)."""
    for key in (STORE_STATE, STORE_EEF_POS):
        v = batch.extras.get(key)
        if v is not None and v.ndim == 3 and v.shape[-1] >= 3:
            return np.asarray(v[..., :3], np.float32)
    return None


# ----------------------------------------------------------------------------- ACE, the earlier reading


@jax.jit
def _ace(samples, bandwidth):  # [m, K, H, a] (scaled), scalar -> [m]
    k, a = samples.shape[1], samples.shape[-1]
    x = jnp.moveaxis(samples, 2, 1)  # [m, H, K, a]
    d2 = ((x[..., :, None, :] - x[..., None, :, :]) ** 2).sum(-1)  # [m, H, K, K]
    log_norm = 0.5 * a * jnp.log(2.0 * jnp.pi * bandwidth**2)
    log_density = jax.nn.logsumexp(-d2 / (2.0 * bandwidth**2), axis=-1) - jnp.log(k) - log_norm  # [m, H, K]
    return -log_density.mean(-1).mean(-1)


def ace_scores(samples: np.ndarray, scale: np.ndarray, bandwidth: float) -> np.ndarray:
    """KDE ACE ``[m]`` of ``samples [m, K, H, a]`` with actions divided by ``scale [a]`` (``reading="kde"``)."""
    samples = np.asarray(samples, np.float32)
    if samples.ndim != 4 or samples.shape[1] < 2:
        raise ValueError(f"ACE needs samples [M, K>=2, H, a], got {samples.shape}")
    return np.asarray(_ace(jnp.asarray(samples / np.asarray(scale, np.float32)), jnp.float32(bandwidth)))


# ----------------------------------------------------------------------------- windows, thresholds, the rule


def window_weights(window: int, weighting: Weighting) -> np.ndarray:
    """Base weights ``β_0 … β_{w−1}`` (``β_{w−1}`` multiplies the newest call)."""
    k = np.arange(window, dtype=np.float64)
    if weighting == "uniform":
        return np.ones(window)
    if weighting == "linear":
        return 1.0 + LINEAR_SLOPE * k
    if weighting == "exponential":
        return (1.0 + k) ** EXPONENTIAL_POWER
    raise ValueError(f"unknown window weighting {weighting!r}; expected one of {WEIGHTINGS}")


def rolling_sum(scores: np.ndarray, mask: np.ndarray, window: int, weighting: Weighting = "uniform") -> np.ndarray:
    """The authors' window: ``Σ_{l<min(w, t+1)} β_{w−1−l} s_{t−l}`` per call (module docstring), 0 at padding."""
    mask = np.asarray(mask, bool)
    s = np.where(mask, scores, 0.0).astype(np.float64)
    beta = window_weights(window, weighting)
    out = np.zeros_like(s)
    for lag in range(min(window, s.shape[1])):  # a static loop over the ≤ 5 lags, vectorised over calls
        out[:, lag:] += beta[window - 1 - lag] * s[:, : s.shape[1] - lag]
    return (out * mask).astype(np.float32)


def window_mean(scores: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """The earlier reading's window: the mean of each call's score and its ``window − 1`` predecessors (as many
    as exist), 0 at padding."""
    mask = np.asarray(mask, bool)
    csum = np.cumsum(np.where(mask, scores, 0.0), axis=1, dtype=np.float64)
    lagged = np.zeros_like(csum)
    lagged[:, window:] = csum[:, :-window]
    count = np.minimum(np.arange(1, mask.shape[1] + 1), window)[None]
    return ((csum - lagged) / count * mask).astype(np.float32)


def threshold(calibration_maxima: np.ndarray, alpha: float, *, rule: Literal["authors", "conformal"] = "authors"
              ) -> float:
    """Threshold of per-rollout maxima: their empirical ``(1 − α)``-quantile (``"authors"``, linear
    interpolation) or the split-conformal one (``"conformal"``; the largest maximum when there are too few)."""
    maxima = np.asarray(calibration_maxima, np.float64)
    if rule == "authors":
        return float(np.quantile(maxima, 1.0 - float(alpha)))
    if rule != "conformal":
        raise ValueError(f"threshold rule must be 'authors' or 'conformal', got {rule!r}")
    q = float(conservative_quantile(jnp.asarray(maxima, jnp.float32), float(alpha)))
    return q if np.isfinite(q) else float(np.max(maxima))


def alarm(rnd: np.ndarray, ace: np.ndarray, mask: np.ndarray, q_rnd: float, q_ace: float, *,
          rule: Literal["and", "or"] = "and") -> np.ndarray:
    """Per call, whether the windowed indicators raise the alarm: both above their thresholds (FIPER's
    AND rule) or, for comparison, either one (``rule="or"``)."""
    if rule not in ("and", "or"):
        raise ValueError(f"rule must be 'and' or 'or', got {rule!r}")
    fire_r, fire_e = (np.asarray(flags(x, q, "above")) for x, q in ((rnd, q_rnd), (ace, q_ace)))
    return ((fire_r & fire_e) if rule == "and" else (fire_r | fire_e)) & np.asarray(mask, bool)


def first_alarm(alarms: np.ndarray) -> np.ndarray:
    """Per rollout, the first alarmed call, −1 when none (what the calibration metrics take)."""
    alarms = np.asarray(alarms, bool)
    return np.where(alarms.any(1), alarms.argmax(1), -1)


# ----------------------------------------------------------------------------- the registry's adapter


@dataclasses.dataclass(frozen=True)
class _Split:
    fit: np.ndarray  # train rollouts the RND predictor is fit on
    cal: np.ndarray  # train rollouts the thresholds are calibrated on


def _success_halves(labels: np.ndarray, seed: int) -> _Split:
    ok = np.flatnonzero(np.asarray(labels) == 0)
    if ok.size < 2:
        raise BaselineInputError(f"FIPER needs at least 2 successful train rollouts (fit + calibration), got {ok.size}")
    ok = np.random.default_rng(seed).permutation(ok)
    return _Split(fit=np.sort(ok[: ok.size // 2]), cal=np.sort(ok[ok.size // 2:]))


def _per_batch(flat: np.ndarray, masks) -> list[np.ndarray]:
    cuts = np.cumsum([int(np.asarray(m).sum()) for m in masks])[:-1]
    return [scatter(v, m) for v, m in zip(np.split(flat, cuts), masks, strict=True)]


def _rnd_raw(train, batches, opts) -> list[np.ndarray]:
    """Per-call RND error ``[n, t]`` of every batch (fit on the first half of the train successes)."""
    fit = train.subset(_success_halves(train.labels, opts.seed).fit)
    x = np.concatenate([compact(b.features, b.mask) for b in batches])
    cfg = dataclasses.replace(opts.ood, seed=opts.seed)
    return _per_batch(rnd_scores(compact(fit.features, fit.mask), x, cfg, chunk=opts.chunk), [b.mask for b in batches])


def _require_samples(batches):
    if any(STORE_SAMPLES not in b.extras for b in batches):
        raise BaselineInputError(f"ACE needs the K sampled chunks ({STORE_SAMPLES}) in the store")


def _positions_of(batch, positions: Positions) -> np.ndarray:
    start = start_positions(batch) if positions == "integrated" else None
    return ee_positions(compact(batch.extras[STORE_SAMPLES], batch.mask),
                        None if start is None else compact(start, batch.mask), positions=positions)


def _ace_histogram_raw(cal, batches, opts, positions: Positions) -> list[np.ndarray]:
    """Per-call histogram ACE of every batch, the cell size from the calibration half's positions."""
    _require_samples([cal, *batches])
    cell = cell_size(_positions_of(cal, positions))
    flat = np.concatenate([histogram_entropy(_positions_of(b, positions), cell, chunk=opts.chunk) for b in batches])
    return _per_batch(flat, [b.mask for b in batches])


def _ace_kde_raw(train, batches, bandwidth: float) -> list[np.ndarray]:
    _require_samples([train, *batches])
    train_chunks = compact(train.extras[STORE_SAMPLES], train.mask)
    scale = train_chunks.reshape(-1, train_chunks.shape[-1]).std(0)
    scale = np.where(scale > 1e-6, scale, 1.0)
    flat = np.concatenate([ace_scores(compact(b.extras[STORE_SAMPLES], b.mask), scale, bandwidth) for b in batches])
    return _per_batch(flat, [b.mask for b in batches])


def _margins(windowed: list[np.ndarray], cal_mask: np.ndarray, alpha: float, rule: str) -> list[np.ndarray]:
    """``(s − q) / σ`` per batch, with q and σ from the first batch (the calibration half)."""
    cal, rest = windowed[0], windowed[1:]
    q = threshold(np.where(cal_mask, cal, -np.inf).max(1), alpha, rule=rule)
    sigma = float(cal[cal_mask].std()) or 1.0
    return [(s - q) / sigma for s in rest]


def grid_of(signal: Signal, reading: Reading = "authors") -> dict[str, tuple]:
    """The registry grid of one variant (what :func:`score_grid_for`'s configs hold)."""
    windows = ({"window": WINDOWS, "weighting": WEIGHTINGS} if reading == "authors" else {"window": KDE_WINDOWS})
    ace = {} if signal == "rnd" or reading == "authors" else {"bandwidth": ACE_BANDWIDTHS}
    return {**windows, **ace, **({"alpha": ALPHAS} if signal == "and" else {})}


def score_grid_for(signal: Signal, reading: Reading = "authors", *, positions: Positions = "integrated"):
    """Registry adapter of one variant: ``"rnd"`` (windowed RND-OE), ``"ace"`` (windowed ACE) or ``"and"``
    (the AND rule's score ``min(m_r, m_e)``), in the authors' reading (default) or the earlier ``"kde"`` one.
    ``positions``: ACE's input in the authors' reading (integrated deltas, or the raw dims 0–2).
    ``opts``: the registry's options (seed, chunk, ood)."""
    if signal not in SIGNALS:
        raise ValueError(f"unknown FIPER signal {signal!r}; expected one of {SIGNALS}")
    if reading not in READINGS:
        raise ValueError(f"unknown FIPER reading {reading!r}; expected one of {READINGS}")
    authors = reading == "authors"
    rule = "authors" if authors else "conformal"
    windows = [(w, g) for w in WINDOWS for g in WEIGHTINGS] if authors else [(w, None) for w in KDE_WINDOWS]

    def windowed(raw, batches, w, g):
        return [rolling_sum(v, b.mask, w, g) if authors else window_mean(v, b.mask, w)
                for v, b in zip(raw, batches, strict=True)]

    def score(train, evals, opts):
        cal = train.subset(_success_halves(train.labels, opts.seed).cal)
        batches = [cal, *evals]
        rnd = _rnd_raw(train, batches, opts) if signal != "ace" else None  # one fit for all configs
        if signal == "rnd":
            ace_variants = [({}, None)]
        elif authors:
            ace_variants = [({}, _ace_histogram_raw(cal, batches, opts, positions))]
        else:
            ace_variants = [({"bandwidth": b}, _ace_kde_raw(train, batches, b)) for b in ACE_BANDWIDTHS]
        out = []
        for ace_cfg, ace in ace_variants:
            raw = {"rnd": rnd, "ace": ace}
            for w, g in windows:
                cfg = {"window": w} | ({"weighting": g} if authors else {}) | ace_cfg
                win = {s: windowed(r, batches, w, g) for s, r in raw.items() if r is not None}
                if signal != "and":
                    out.append((cfg, [v * e.mask for v, e in zip(win[signal][1:], evals, strict=True)]))
                    continue
                for alpha in ALPHAS:
                    m_r, m_e = (_margins(win[s], cal.mask, alpha, rule) for s in ("rnd", "ace"))
                    out.append((cfg | {"alpha": alpha},
                                [np.minimum(a, b) * e.mask for a, b, e in zip(m_r, m_e, evals, strict=True)]))
        return out

    return score
