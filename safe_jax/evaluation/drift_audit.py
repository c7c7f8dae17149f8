"""The drift alarm measured on recorded episodes: how often it alarms over random orderings of a stream, when,
and the naive alternative a team would otherwise run (a binomial test of the recent flag rate after every episode).

* :func:`alarm_rates`: over ``orderings`` random permutations of a stream of per-episode statistics, the share
  whose power-mixture martingale (:mod:`safe_jax.method.drift`) ever reaches 1/δ, per δ, and the first alarm of
  each ordering. On in-distribution episodes that share is the false-alarm rate, at most δ by Ville's
  inequality; on a shifted stream the first alarms give the detection delay.
* :func:`windowed_binomial_alarms`: the naive test: after every episode, the flags of the last ``window``
  episodes against Binomial(window, p0) at level ``level``, with no correction for testing again and again;
  its false-alarm rate grows with the stream's length.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int
import numpy as np

from safe_jax.method import drift

FirstAlarms = Int[np.ndarray, "d k"]  # per δ, per ordering: the episode (0-based) of the first alarm, -1 if none


@dataclasses.dataclass(frozen=True)
class AlarmRates:
    deltas: tuple[float, ...]
    share: tuple[float, ...]  # per δ, the share of orderings that ever alarmed
    first: FirstAlarms

    def delay(self, i: int) -> tuple[float, float, float]:
        """(median, 25 %, 75 %) of the first-alarm episode (1-based) over the orderings that alarmed at δ i."""
        hit = self.first[i][self.first[i] >= 0] + 1
        if hit.size == 0:
            return (float("nan"),) * 3
        q = np.percentile(hit, [50, 25, 75])
        return float(q[0]), float(q[1]), float(q[2])


def orderings(n: int, k: int, key: jax.Array) -> Int[Array, "k n"]:
    """``k`` random permutations of ``range(n)``."""
    return jax.vmap(lambda kk: jax.random.permutation(kk, n))(jax.random.split(key, k))


def seeded_orderings(n: int, k: int, seed: int) -> Int[Array, "k n"]:
    """The ``k`` orderings :func:`alarm_rates` draws from ``seed``: another test run on the same orderings."""
    return orderings(n, k, jax.random.split(jax.random.key(seed))[0])


def alarm_rates(reference: Float[ArrayLike, " m"], stream: Float[ArrayLike, " n"], *, deltas=(0.01, 0.05),
                num_orderings: int = 1000, seed: int = 0) -> AlarmRates:
    """See the module docstring; the orderings (:func:`seeded_orderings`) and each p-value's tie-breaking draw
    come from ``seed``."""
    k_theta = jax.random.split(jax.random.key(seed))[1]
    perm = seeded_orderings(len(np.asarray(stream)), num_orderings, seed)
    z = jnp.asarray(stream, jnp.float32)[perm]
    p = jax.vmap(drift.conformal_pvalues, in_axes=(None, 0, 0))(jnp.asarray(reference, jnp.float32), z,
                                                                  jax.random.split(k_theta, num_orderings))
    log_m = drift.power_mixture(p)
    first = np.stack([np.asarray(drift.first_crossing(log_m, 1.0 / d)) for d in deltas])
    return AlarmRates(tuple(float(d) for d in deltas), tuple(float((f >= 0).mean()) for f in first), first)


def windowed_binomial_alarms(flags: Bool[ArrayLike, "k n"], p0: float, *, window: int = 20,
                             level: float = 0.05) -> Int[np.ndarray, " k"]:
    """Per stream (rows of ``flags``, one per episode in arrival order), the first episode after which the flags
    of the last ``window`` episodes are at least the smallest count c with P(Binomial(window, p0) ≥ c) ≤ level
    (tested after every episode from the ``window``-th on), or -1."""
    from scipy.stats import binom

    counts = np.asarray(flags, np.int32)
    c = int(binom.isf(level, window, p0)) + 1  # the smallest c with P(X >= c) <= level
    csum = np.concatenate([np.zeros((counts.shape[0], 1), np.int32), np.cumsum(counts, axis=1)], axis=1)
    recent = csum[:, window:] - csum[:, :-window]  # [k, n - window + 1]: the window ending at episode window-1+j
    hit = recent >= c
    return np.where(hit.any(1), hit.argmax(1) + window - 1, -1)
