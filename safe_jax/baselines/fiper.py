"""FIPER (Römer et al., NeurIPS 2025): two failure indicators, each calibrated on successful rollouts by
conformal prediction over a short window, and an alarm only when both fire (their AND rule).

* **RND-OE**: random network distillation on the observation embedding, here the VLA's last-layer
  feature of the call. A frozen random MLP ``g`` and a trained MLP ``f`` (:class:`learned_ood.MLP`);
  ``r_t = mean_j (f(x_t) − g(x_t))_j²`` on features standardised by the fit set's mean / std. ``f`` is
  fit on the calls of successful rollouts only (no failure data).
* **ACE**, action-chunk entropy of the K chunks sampled at the call: per horizon step ``h`` a Gaussian
  KDE (bandwidth ``b``, actions scaled per dimension by the train split's std) over the K samples and
  its resubstitution entropy ``Ĥ_h = −(1/K) Σ_i log((1/K) Σ_j N(a_i,h; a_j,h, b² I))``; ``e_t = mean_h Ĥ_h``.
* **Window**: each score is averaged over the last ``w`` calls (fewer at the start of a rollout).
* **Calibration**: the train split's successes are split by rollout (seeded) in two halves; ``f`` is fit
  on one, and each windowed score's threshold is the split-conformal quantile (the ⌈(n+1)(1−α)⌉-th
  smallest; the largest when that exceeds n) of the other half's per-rollout maxima, so a new success
  raises that indicator with probability ≤ α.
* **AND rule**: alarm at call t when ``r̄_t > q_r`` and ``ē_t > q_e``. As a score for the harness (which
  ranks by ``max_t`` and calibrates its own band) the rule becomes ``min(m_r, m_e)`` with the margins
  ``m = (s̄_t − q) / σ`` (σ: std of the calibration half's windowed scores): it is > 0 exactly when both
  indicators fire. :func:`alarm` gives the binary rule itself (``rule="or"`` only for comparison).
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
from safe_jax.baselines.store_keys import STORE_SAMPLES
from safe_jax.method.conformal import conservative_quantile, flags

Signal = Literal["rnd", "ace", "and"]
SIGNALS: tuple[str, ...] = ("rnd", "ace", "and")
WINDOWS = (1, 4)  # calls; FIPER aggregates over "short time windows"
ACE_BANDWIDTHS = (0.5, 1.0)  # in units of the per-dimension action std
ALPHAS = (0.05, 0.1)  # the indicators' calibration level (matters for the AND rule only)
RND_LR = 1e-3


# ----------------------------------------------------------------------------- the two indicators


@functools.partial(jax.jit, static_argnames=("steps", "batch_size", "hidden", "width"))
def _fit_rnd(x, key, *, steps, batch_size, hidden, width):
    """Train the predictor on rows of standardised ``x [m, d]``; returns (graphdef-free) params of f and g."""
    k_f, k_g, k_train = jax.random.split(key, 3)
    graph, params = nnx.split(MLP(x.shape[1], hidden, width, rngs=nnx.Rngs(k_f)))
    target = MLP(x.shape[1], hidden, width, rngs=nnx.Rngs(k_g))
    opt = optax.adam(RND_LR)

    def loss(p, rows):
        return ((nnx.merge(graph, p)(rows) - jax.lax.stop_gradient(target(rows))) ** 2).mean()

    def step(carry, k):
        p, state = carry
        rows = x[jax.random.randint(k, (batch_size,), 0, x.shape[0])]
        grads = jax.grad(loss)(p, rows)
        upd, state = opt.update(grads, state, p)
        return (optax.apply_updates(p, upd), state), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(k_train, steps))
    return params, nnx.split(target)[1]


def rnd_scores(fit_x: np.ndarray, eval_x: np.ndarray, cfg: OODConfig, *, chunk: int) -> np.ndarray:
    """RND error ``[e]`` of each eval row after fitting the predictor on ``fit_x [m, d]``."""
    fit_x = np.asarray(fit_x, np.float32)
    mean, std = fit_x.mean(0), fit_x.std(0) + 1e-6
    sizes = {"hidden": cfg.hidden, "width": cfg.rnd_out}
    params, tparams = _fit_rnd(jnp.asarray((fit_x - mean) / std), jax.random.PRNGKey(cfg.seed), steps=cfg.steps,
                               batch_size=cfg.batch_size, **sizes)
    graph = nnx.graphdef(MLP(fit_x.shape[1], cfg.hidden, cfg.rnd_out, rngs=nnx.Rngs(0)))

    def rows_fn(rows, params, tparams, mean, std):
        z = (rows - mean) / std
        return ((nnx.merge(graph, params)(z) - nnx.merge(graph, tparams)(z)) ** 2).mean(-1)

    return map_chunks(rows_fn, np.asarray(eval_x, np.float32), params, tparams, jnp.asarray(mean), jnp.asarray(std),
                      chunk=chunk)


@jax.jit
def _ace(samples, bandwidth):  # [m, K, H, a] (scaled), scalar -> [m]
    k, a = samples.shape[1], samples.shape[-1]
    x = jnp.moveaxis(samples, 2, 1)  # [m, H, K, a]
    d2 = ((x[..., :, None, :] - x[..., None, :, :]) ** 2).sum(-1)  # [m, H, K, K]
    log_norm = 0.5 * a * jnp.log(2.0 * jnp.pi * bandwidth**2)
    log_density = jax.nn.logsumexp(-d2 / (2.0 * bandwidth**2), axis=-1) - jnp.log(k) - log_norm  # [m, H, K]
    return -log_density.mean(-1).mean(-1)


def ace_scores(samples: np.ndarray, scale: np.ndarray, bandwidth: float) -> np.ndarray:
    """ACE ``[m]`` of ``samples [m, K, H, a]`` with actions divided by ``scale [a]``."""
    samples = np.asarray(samples, np.float32)
    if samples.ndim != 4 or samples.shape[1] < 2:
        raise ValueError(f"ACE needs samples [M, K>=2, H, a], got {samples.shape}")
    return np.asarray(_ace(jnp.asarray(samples / np.asarray(scale, np.float32)), jnp.float32(bandwidth)))


# ----------------------------------------------------------------------------- window, calibration, the rule


def window_mean(scores: np.ndarray, mask: np.ndarray, window: int) -> np.ndarray:
    """Mean of each call's score and its ``window − 1`` predecessors (as many as exist), 0 at padding."""
    mask = np.asarray(mask, bool)
    csum = np.cumsum(np.where(mask, scores, 0.0), axis=1, dtype=np.float64)
    lagged = np.zeros_like(csum)
    lagged[:, window:] = csum[:, :-window]
    count = np.minimum(np.arange(1, mask.shape[1] + 1), window)[None]
    return ((csum - lagged) / count * mask).astype(np.float32)


def threshold(calibration_maxima: np.ndarray, alpha: float) -> float:
    """Split-conformal threshold of per-rollout maxima; the largest one when there are too few for α."""
    q = float(conservative_quantile(jnp.asarray(calibration_maxima, jnp.float32), float(alpha)))
    return q if np.isfinite(q) else float(np.max(calibration_maxima))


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


def _raw_scores(signal: str, train, batches, opts, bandwidth: float) -> list[np.ndarray]:
    """Per-call raw indicator ``[n, t]`` of every batch (RND fit on the first half of the train successes)."""
    masks = [b.mask for b in batches]
    if signal == "rnd":
        halves = _success_halves(train.labels, opts.seed)
        fit = train.subset(halves.fit)
        x = np.concatenate([compact(b.features, m) for b, m in zip(batches, masks, strict=True)])
        cfg = dataclasses.replace(opts.ood, seed=opts.seed)
        flat = rnd_scores(compact(fit.features, fit.mask), x, cfg, chunk=opts.chunk)
    else:
        if any(STORE_SAMPLES not in b.extras for b in (train, *batches)):
            raise BaselineInputError(f"ACE needs the K sampled chunks ({STORE_SAMPLES}) in the store")
        train_chunks = compact(train.extras[STORE_SAMPLES], train.mask)
        scale = train_chunks.reshape(-1, train_chunks.shape[-1]).std(0)
        scale = np.where(scale > 1e-6, scale, 1.0)
        flat = np.concatenate([ace_scores(compact(b.extras[STORE_SAMPLES], m), scale, bandwidth)
                               for b, m in zip(batches, masks, strict=True)])
    cuts = np.cumsum([int(np.asarray(m).sum()) for m in masks])[:-1]
    return [scatter(v, m) for v, m in zip(np.split(flat, cuts), masks, strict=True)]


def _margins(windowed: list[np.ndarray], cal_mask: np.ndarray, alpha: float) -> list[np.ndarray]:
    """``(s − q) / σ`` per batch, with q and σ from the first batch (the calibration half)."""
    cal, rest = windowed[0], windowed[1:]
    q = threshold(np.where(cal_mask, cal, -np.inf).max(1), alpha)
    sigma = float(cal[cal_mask].std()) or 1.0
    return [(s - q) / sigma for s in rest]


def score_grid_for(signal: Signal):
    """Registry adapter of one variant: ``"rnd"`` (windowed RND-OE), ``"ace"`` (windowed ACE) or ``"and"``
    (the AND rule's score ``min(m_r, m_e)``). ``opts``: the registry's options (seed, chunk, ood)."""
    if signal not in SIGNALS:
        raise ValueError(f"unknown FIPER signal {signal!r}; expected one of {SIGNALS}")

    def score(train, evals, opts):
        cal = train.subset(_success_halves(train.labels, opts.seed).cal)
        batches = [cal, *evals]
        rnd = _raw_scores("rnd", train, batches, opts, 0.0) if signal != "ace" else None  # one fit for all configs
        out = []
        for bandwidth in ACE_BANDWIDTHS if signal != "rnd" else (None,):
            raw = {"rnd": rnd} if signal != "ace" else {}
            if bandwidth is not None:
                raw["ace"] = _raw_scores("ace", train, batches, opts, bandwidth)
            for w in WINDOWS:
                windowed = {s: [window_mean(v, b.mask, w) for v, b in zip(r, batches, strict=True)]
                            for s, r in raw.items()}
                cfg = {"window": w} | ({} if bandwidth is None else {"bandwidth": bandwidth})
                if signal != "and":
                    out.append((cfg, [v * e.mask for v, e in zip(windowed[signal][1:], evals, strict=True)]))
                    continue
                for alpha in ALPHAS:
                    m_r, m_e = (_margins(windowed[s], cal.mask, alpha) for s in ("rnd", "ace"))
                    out.append((cfg | {"alpha": alpha},
                                [np.minimum(a, b) * e.mask for a, b, e in zip(m_r, m_e, evals, strict=True)]))
        return out

    return score
