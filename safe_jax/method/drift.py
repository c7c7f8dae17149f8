"""Deployment drift: an anytime-valid alarm that this deployment is no longer the one the detector was calibrated on.

One label-free statistic per finished episode (e.g. its largest margin ``max_t (s_t − δ_t)`` over the band,
:func:`episode_margin`) is turned into a smoothed conformal p-value against the reference episodes (the
calibration deployment's, which the detector was not trained on) **and every earlier deployment
episode**::

    p_n = ( #{i < N+n : z_i > z_n} + θ_n · (#{i < N+n : z_i = z_n} + 1) ) / (N + n),    θ_n ~ U(0, 1)

with the N reference statistics first in the sequence. When reference and deployment episodes are
exchangeable, these p-values are independent and uniform (Vovk, Gammerman & Shafer, *Algorithmic
Learning in a Random World*, §7), so any product of calibrators of them is a test martingale.

* **Alarm** (:func:`power_mixture`): the simple mixture of the power calibrators ε p^(ε−1) over ε uniform
  on (0, 1), ``M_n = ∫ Π_{k≤n} ε p_k^(ε−1) dε``, computed on a grid of ε. A mixture because a fixed ε bets
  on one strength of drift; the mixture loses only a slowly growing factor to the best ε in hindsight.
  By Ville's inequality, a deployment exchangeable with the reference raises ``M_n ≥ 1/δ`` at any n,
  however long it runs, with probability at most δ.
* **Change point** (:func:`shiryaev_roberts`): ``R_n = (1 + R_{n−1}) · f(p_n)`` with the mixture calibrator
  ``f(p) = ∫ ε p^(ε−1) dε``, for a deployment that was healthy for a long time before it changed (the
  mixture martingale would first have to climb back from its long healthy stretch). ``R_n − n`` is a
  martingale under exchangeability, so an alarm at ``R_n ≥ A`` comes after at least A episodes on
  average (average run length to a false alarm ≥ A); it bounds no probability of ever alarming.
* **Success rate without labels** (:func:`success_rate_estimate`): from the flag rate p̂ of the deployment
  and the calibrated TPR and FPR, ``SR = (TPR − p̂) / (TPR − FPR)``, with an interval that propagates
  all three counts' uncertainty.

Everything here is pure jnp; the statistics' order is the order the episodes finished in. The batch functions
(:func:`conformal_pvalues`, :func:`power_mixture`, :func:`shiryaev_roberts`) score a recorded stream at once;
:class:`Stream` with :func:`pvalue` and :func:`stream_update` adds one finished episode at a time (the server),
with the same tie-breaking draws (:func:`tie_break`), so both give one path for one stream.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int
import numpy as np

from safe_jax.shared.array_types import Mask, Scores

Reference = Float[ArrayLike, " m"]
EpisodeValues = Float[ArrayLike, " n"]
PValues = Float[Array, "*b n"]
LogPath = Float[Array, "*b n"]
EPS_GRID = 100  # ε points of the power mixture (midpoints of (0, 1)); the log martingale is exact to ~1e-4 here
Statistic = Literal["max_score", "margin"]
"""an episode's label-free statistic: its largest failure score ``max_t s_t``, or its largest ``s_t − δ_t``"""
STATISTICS: tuple[Statistic, ...] = ("max_score", "margin")


def episode_margin(scores: Scores, mask: Mask, band: ArrayLike) -> Float[Array, " n"]:
    """Per episode, its largest ``s_t − δ_t`` over the calls it ran (the band's last value past its end)."""
    scores = jnp.asarray(scores, jnp.float32)
    band = jnp.asarray(band, jnp.float32)
    b = band[jnp.minimum(jnp.arange(scores.shape[-1]), band.shape[-1] - 1)]
    return jnp.max(jnp.where(jnp.asarray(mask, bool), scores - b, -jnp.inf), axis=-1)


@jax.jit
def conformal_pvalues(reference: Reference, stream: EpisodeValues, key: jax.Array) -> Float[Array, " n"]:
    """Smoothed conformal p-values of ``stream`` (in arrival order) against ``reference`` plus every earlier
    element of ``stream`` (module docstring); a larger statistic is stranger."""
    ref = jnp.asarray(reference, jnp.float32)
    z = jnp.asarray(stream, jnp.float32)
    theta = jax.vmap(lambda i: tie_break(key, i))(jnp.arange(z.shape[0]))
    n = jnp.arange(z.shape[0])
    earlier = n[None, :] < n[:, None]  # [n, j]: j came before n
    above = jnp.sum(ref[None, :] > z[:, None], 1) + jnp.sum(earlier & (z[None, :] > z[:, None]), 1)
    ties = jnp.sum(ref[None, :] == z[:, None], 1) + jnp.sum(earlier & (z[None, :] == z[:, None]), 1) + 1
    return (above + theta * ties) / (ref.shape[0] + n + 1)


def tie_break(key: jax.Array, n: int | Int[ArrayLike, ""]) -> Float[Array, ""]:
    """θ_n ~ U(0, 1), the tie-breaking draw of the stream's n-th episode (0-based): one draw per index, so a
    stream scored all at once and one episode at a time get the same p-values."""
    return jax.random.uniform(jax.random.fold_in(key, n))


def pvalue(before: Float[ArrayLike, " k"], z: float | Float[ArrayLike, ""], theta: float | Float[ArrayLike, ""]
           ) -> float:
    """The smoothed conformal p-value of ``z`` against every statistic before it (the reference, then the
    stream's earlier episodes): the one-episode form of :func:`conformal_pvalues`, with its float32 arithmetic.
    On the host (numpy), not jnp: ``before`` grows by one each episode, and an eager jnp op compiles (and keeps)
    a program for every new length."""
    before = np.asarray(before, np.float32)
    z = np.float32(z)
    above = np.float32(np.count_nonzero(before > z))
    ties = np.float32(np.count_nonzero(before == z) + 1)
    return float((above + np.float32(theta) * ties) / np.float32(before.size + 1))


def _eps() -> jax.Array:
    return (jnp.arange(EPS_GRID, dtype=jnp.float32) + 0.5) / EPS_GRID


def _log_power_bets(p: Float[ArrayLike, "*b"]) -> Float[Array, "*b e"]:
    """log(ε p^(ε−1)) on the ε grid: each power calibrator's log factor for the p-value ``p``."""
    eps = _eps()
    logp = jnp.log(jnp.clip(jnp.asarray(p, jnp.float32), 1e-30, 1.0))
    return jnp.log(eps) + (eps - 1.0) * logp[..., None]


@jax.jit
def power_mixture(p: PValues) -> LogPath:
    """log M_n of the simple power-mixture martingale over the p-values so far (last axis: time)."""
    per_eps = jnp.cumsum(_log_power_bets(p), axis=-2)  # [..., n, ε]
    return jax.nn.logsumexp(per_eps, axis=-1) - math.log(EPS_GRID)


def mixture_calibrator_log(p: ArrayLike) -> Array:
    """log f(p), f(p) = ∫₀¹ ε p^(ε−1) dε = (1 − p + p ln p) / (p (ln p)²): a calibrator (∫₀¹ f = 1)."""
    p = jnp.clip(jnp.asarray(p, jnp.float32), 1e-30, 1.0 - 1e-6)
    lp = jnp.log(p)
    return jnp.log1p(-p + p * lp) - lp - 2.0 * jnp.log(-lp)


@jax.jit
def shiryaev_roberts(p: PValues) -> LogPath:
    """log R_n of the Shiryaev–Roberts procedure ``R_n = (1 + R_{n−1}) f(p_n)``, R_0 = 0 (last axis: time)."""
    logf = mixture_calibrator_log(p)

    def step(log_r, lf):
        nxt = jnp.logaddexp(0.0, log_r) + lf
        return nxt, nxt

    moved = jnp.moveaxis(logf, -1, 0)
    _, path = jax.lax.scan(step, jnp.full(moved.shape[1:], -jnp.inf), moved)
    return jnp.moveaxis(path, 0, -1)


class Stream(NamedTuple):
    """The alarm's state after n episodes, to which :func:`stream_update` adds the next p-value."""

    log_bets: Float[Array, " e"]
    """per ε of the grid, Σ_k log(ε p_k^(ε−1)) over the p-values so far"""
    log_sr: Float[Array, ""]
    """log R_n of :func:`shiryaev_roberts` (−inf before the first episode)"""
    n: Int[Array, ""]


def stream_init() -> Stream:
    return Stream(jnp.zeros((EPS_GRID,), jnp.float32), jnp.asarray(-jnp.inf, jnp.float32), jnp.zeros((), jnp.int32))


@jax.jit
def stream_update(s: Stream, p: float | Float[ArrayLike, ""]) -> Stream:
    """The state after one more episode with p-value ``p``: :func:`power_mixture` and :func:`shiryaev_roberts`
    one step at a time."""
    return Stream(s.log_bets + _log_power_bets(p), jnp.logaddexp(0.0, s.log_sr) + mixture_calibrator_log(p), s.n + 1)


def stream_log_martingale(s: Stream) -> Float[Array, ""]:
    """log M_n of the state (0 before the first episode: M_0 = 1)."""
    return jax.nn.logsumexp(s.log_bets) - math.log(EPS_GRID)


def first_crossing(log_path: Float[ArrayLike, "*b n"], level: float) -> Array:
    """Index of the first n with ``path_n ≥ level`` (``log_path`` is a log), or -1 if never (last axis: time)."""
    hit = jnp.asarray(log_path) >= math.log(level)
    return jnp.where(hit.any(-1), jnp.argmax(hit, axis=-1), -1)


@dataclasses.dataclass(frozen=True)
class SuccessRate:
    """The label-free success-rate estimate and its interval; ``undefined`` says why when it has none."""

    estimate: float
    low: float
    high: float
    level: float
    undefined: str | None = None


def _binomial_interval(k: int, n: int, level: float) -> tuple[float, float]:
    """Clopper–Pearson interval of a binomial proportion (exact, so conservative)."""
    from scipy.stats import beta

    a = 1.0 - level
    lo = 0.0 if k == 0 else float(beta.ppf(a / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1 - a / 2, k + 1, n - k))
    return lo, hi


def success_rate_estimate(flagged: int, episodes: int, tp: int, failures: int, fp: int, successes: int, *,
                          level: float = 0.95) -> SuccessRate:
    """SR = (TPR − p̂) / (TPR − FPR) of a deployment with ``flagged`` of ``episodes`` flagged, for a detector
    whose calibration flagged ``tp`` of ``failures`` and ``fp`` of ``successes``.

    The interval takes each of the three proportions' Clopper–Pearson interval at level 1 − (1 − level)/3, so
    all three hold together with probability ≥ ``level`` (Bonferroni), and reports SR's range over that box
    (SR is monotone in each proportion where TPR > FPR). Undefined when the box allows TPR ≤ FPR: the
    detector's calibrated rates do not separate successes from failures well enough to invert."""
    if min(episodes, failures, successes) < 1:
        return SuccessRate(math.nan, math.nan, math.nan, level, "needs at least one deployment episode, one "
                           "calibration failure and one calibration success")
    each = 1.0 - (1.0 - level) / 3.0
    p_hat, tpr, fpr = flagged / episodes, tp / failures, fp / successes
    (p_lo, p_hi), (t_lo, t_hi), (f_lo, f_hi) = (_binomial_interval(k, n, each) for k, n in
                                                 ((flagged, episodes), (tp, failures), (fp, successes)))
    est = (tpr - p_hat) / (tpr - fpr) if tpr > fpr else math.nan
    if t_lo <= f_hi:
        return SuccessRate(est, math.nan, math.nan, level,
                           f"the calibrated TPR {tpr:.3f} and FPR {fpr:.3f} overlap within their intervals "
                           f"(TPR ≥ {t_lo:.3f}, FPR ≤ {f_hi:.3f})")
    corners = np.array([(t - p) / (t - f) for t in (t_lo, t_hi) for f in (f_lo, f_hi) for p in (p_lo, p_hi)])
    clip = (lambda x: float(min(1.0, max(0.0, x))))
    return SuccessRate(clip(est), clip(corners.min()), clip(corners.max()), level)
