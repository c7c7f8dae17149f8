"""Functional conformal prediction: the one-sided time-varying band SAFE takes from FAIL-Detect
(adaptive modulation, Diquigiovanni et al.), calibrated on *successful* rollouts.

For calibration scores y_i(t), i = 1..n (padded to a common length by repeating each
rollout's last value), split D1 = first ⌊0.3·n⌋ (after a seeded shuffle), D2 = the rest:

    μ(t)  = mean_{i∈D1} y_i(t)
    e_i   = max_t |y_i(t) − μ(t)|                      (i ∈ D1)
    k     = ⌈(n1 + 1)(1 − α)⌉                         (exact: see :func:`cp_rank`)
    h(t)  = max_{i∈D1} |y_i(t) − μ(t)|                 if k > n1
          = max_{i∈D1: e_i ≤ γ} |y_i(t) − μ(t)|,  γ = k-th smallest e_i   otherwise
    h(t) += 1e-8
    R_j   = max_t (y_j(t) − μ(t)) / h(t)               (j ∈ D2)
    w     = quantile(R, 1 − α)  (linear interpolation; ``quantile="authors"``, the default)
          = R_(k2), k2 = ⌈(n2 + 1)(1 − α)⌉-th smallest, +inf if k2 > n2   (``quantile="conservative"``)
    band(t) = μ(t) + w·h(t)

The authors' code (and this module's default) takes numpy's interpolated quantile; the paper's
coverage guarantee P(new success inside the band) ≥ 1 − α needs the finite-sample index
(``"conservative"``): at n2 = 28, α = 0.15 the interpolated band covers ≈ 0.82 in expectation.

The flag rule is one comparison, :func:`flags`, which everything that decides a flag calls (the live
monitor, the metrics, early detection, the plots, the baselines): ``"above"`` is the paper's s_t > δ_t
(§4; the evaluation's default, :data:`PAPER_FLAG_RULE`), ``"at_or_above"`` is s_t ≥ δ_t, the authors'
code's and the live monitor's (:data:`MONITOR_FLAG_RULE`, so offline replays of the monitor agree with
it bit for bit). All α are calibrated in one vmapped call.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from fractions import Fraction
import functools
import math
from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, Int
import numpy as np

from safe_jax.rollouts.batch import RolloutBatch
from safe_jax.shared import checks
from safe_jax.shared.array_types import AlphaGrid, Band, Mask, PerRollout, Rows, Scores
from safe_jax.shared.errors import ConfigError, SafeJaxError

D1_FRACTION = 0.3
H_EPS = 1e-8
QuantileRule = Literal["authors", "conservative"]
FlagRule = Literal["above", "at_or_above"]
FLAG_RULES: tuple[str, ...] = ("above", "at_or_above")
PAPER_FLAG_RULE: FlagRule = "above"
MONITOR_FLAG_RULE: FlagRule = "at_or_above"
QUANTILE_RULES: tuple[str, ...] = ("authors", "conservative")

# Shapes of this module only (jaxtyping; n rollouts, t steps, a calibrated α); the shared ones
# come from safe_jax.shared.array_types.
AnyBands = Float[ArrayLike, "*a t_band"]  # one band, or one per α
ExtendedBands = Float[Array, "*a t"]
Padded = Float[Array, "n t_padded"]
CalibratedAlphas = Float[np.ndarray, " a"]
CalibratedBands = Float[np.ndarray, "a t"]
OneBand = Float[np.ndarray, " t"]
FirstFlags = Int[Array, " n"]
Ranks = Int[np.ndarray, " a"]


def pad_with_last(scores: Scores, lengths: PerRollout, length: int | None = None) -> Padded:
    """[n, T] scores valid up to ``lengths`` → [n, length] with each row's last valid value repeated."""
    T = scores.shape[1] if length is None else length
    t = jnp.arange(T)[None, :]
    idx = jnp.minimum(t, jnp.asarray(lengths)[:, None] - 1)
    idx = jnp.minimum(idx, scores.shape[1] - 1)
    return jnp.take_along_axis(scores, idx, axis=1)


def cp_rank(n: int, alpha: float | Float[ArrayLike, ""]) -> int:
    """k = ⌈(n + 1)(1 − α)⌉, the conformal rank, computed exactly in rational arithmetic.

    α is read as the decimal it stands for, to :data:`ALPHA_TOL` (a grid stored as float32 holds
    0.4 as 0.4000000059604645). In float32 the product misses the integer it should hit on some
    (n, α) pairs (n = 24, α = 0.40 gives 16 for 15), and in float64 on others (n = 9, α = 0.70
    gives 4 for 3); each such miss moves the band by one order statistic."""
    exact = Fraction(repr(round(float(alpha), 6)))
    return math.ceil((n + 1) * (1 - exact))


def cp_ranks(n: int, alphas: AlphaGrid) -> Ranks:
    """:func:`cp_rank` for every α of a grid, as the int32 array a jitted calibration takes."""
    return np.array([cp_rank(n, a) for a in np.atleast_1d(np.asarray(alphas, np.float64))], np.int32)


def _order_statistic(r: jax.Array, k: jax.Array) -> jax.Array:
    """The k-th smallest of ``r`` (1-based), +inf when k exceeds its size."""
    n = r.shape[0]
    return jnp.where(k > n, jnp.inf, jnp.sort(r)[jnp.clip(k - 1, 0, n - 1)])


def conservative_quantile(r: jax.Array, alpha: float | Float[ArrayLike, ""]) -> jax.Array:
    """The ⌈(n + 1)(1 − α)⌉-th smallest of ``r`` (+inf when that index exceeds n): the split-conformal
    quantile under which a new exchangeable ratio is ≤ it with probability ≥ 1 − α."""
    return _order_statistic(r, jnp.int32(cp_rank(r.shape[0], alpha)))


def band_parts(y1: jax.Array, y2: jax.Array, k1: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """μ, h and the D2 ratios R of the module docstring, from D1 = ``y1`` and D2 = ``y2`` and the
    rank ``k1`` = :func:`cp_rank` (n1, α): the steps shared by the static and the online band."""
    n1 = y1.shape[0]
    mu = y1.mean(0)
    dev = jnp.abs(y1 - mu)  # [n1, T]
    e = dev.max(1)  # [n1]
    gamma = jnp.sort(e)[jnp.clip(k1 - 1, 0, n1 - 1)]
    keep = jnp.where(k1 > n1, True, e <= gamma)
    h = jnp.max(jnp.where(keep[:, None], dev, -jnp.inf), axis=0) + H_EPS
    return mu, h, jnp.max((y2 - mu) / h, axis=1)


def _band_one_alpha(y1: jax.Array, y2: jax.Array, alpha: jax.Array, k1: jax.Array, k2: jax.Array,
                    quantile: str = "authors"):
    mu, h, r = band_parts(y1, y2, k1)
    if quantile == "conservative":
        w = _order_statistic(r, k2)
    else:
        w = jnp.quantile(r, 1.0 - alpha)  # numpy's default "linear" method, as the authors
    return mu + w * h


class CalibrationError(SafeJaxError, ValueError):
    """The calibration rollouts cannot give a band (too few, empty, non-finite, α out of range)."""


@dataclasses.dataclass(frozen=True)
class Bands:
    """The calibrated thresholds δ_t, one row per α (μ, h and w stay inside the calibration)."""

    alphas: CalibratedAlphas  # float32, as calibrated
    upper: CalibratedBands  # the thresholds δ_t

    def index(self, alpha: float) -> int:
        """Row of ``alpha`` in this band's α grid (see :func:`alpha_index`)."""
        return alpha_index(self.alphas, alpha)

    def at(self, alpha: float) -> OneBand:
        """The band of ``alpha`` ([t]); KeyError if it was not calibrated."""
        return self.upper[self.index(alpha)]


# α grids are stored as float32 (0.15 → 0.15000000596), so "the same α" means within this.
ALPHA_TOL = 1e-6


def alpha_index(alphas: AlphaGrid, alpha: float) -> int:
    """The one place a calibrated α is looked up: the row of ``alpha`` in ``alphas``.

    Raises ``KeyError`` naming the calibrated grid when ``alpha`` is not in it (within
    :data:`ALPHA_TOL`), or is not a finite number: silently using the nearest band would
    change the false-alarm rate the user asked for."""
    grid = np.asarray(alphas, np.float64).reshape(-1)
    a = float(alpha)
    if grid.size and np.isfinite(a):
        i = int(np.argmin(np.abs(grid - a)))
        if abs(grid[i] - a) <= ALPHA_TOL:
            return i
    shown = [round(float(x), 6) for x in grid]
    raise KeyError(f"alpha {alpha} was not calibrated; calibrated alphas: {shown}")


def calibrated_alpha(calibrated: AlphaGrid, value: float, *, name: str = "--alpha") -> int:
    """``value``'s row in a detector's calibrated grid, for a command-line value: a
    :class:`~safe_jax.shared.errors.ConfigError` naming ``name`` when it is out of (0, 1) or was
    not calibrated (:func:`alpha_index` is the lookup)."""
    checks.alpha(value, name=name)
    try:
        return alpha_index(calibrated, value)
    except KeyError as e:
        raise ConfigError(f"{name}: {e.args[0]}") from None


def with_alpha(alphas: Sequence[float], alpha: float) -> tuple[float, ...]:
    """``alphas`` plus ``alpha`` (sorted in) unless :func:`alpha_index` already finds it: the α a
    table reports must be one that was calibrated."""
    try:
        alpha_index(alphas, alpha)
        return tuple(alphas)
    except KeyError:
        return tuple(sorted([*alphas, float(alpha)]))


def d1_size(n: int) -> int:
    """How many of ``n`` calibration rollouts form D1 (the rest are D2)."""
    return int(np.floor(D1_FRACTION * n))


@functools.partial(jax.jit, static_argnames=("quantile",))
def _calibrate(y: jax.Array, perm: jax.Array, alphas: jax.Array, k1: jax.Array, k2: jax.Array,
               quantile: str = "authors"):
    y = y[perm]
    n1 = d1_size(y.shape[0])
    band = functools.partial(_band_one_alpha, quantile=quantile)
    return jax.vmap(band, in_axes=(None, None, 0, 0, 0))(y[:n1], y[n1:], alphas, k1, k2)


def calibrate(
    scores: Scores, lengths: PerRollout, alphas: AlphaGrid, *, seed: int = 0, length: int | None = None,
    quantile: QuantileRule = "authors",
) -> Bands:
    """Bands for every α from successful calibration rollouts ``scores`` (valid to ``lengths``).

    ``length`` sets the band's horizon (default: the longest calibration rollout); ``quantile``
    picks w's rule (module docstring): a ``"conservative"`` band can be +inf (never flags) when
    D2 is too small for the α."""
    if quantile not in QUANTILE_RULES:
        raise ValueError(f"unknown CP quantile rule {quantile!r}; expected one of {list(QUANTILE_RULES)}")
    scores = np.asarray(scores, np.float32)
    lengths = np.asarray(lengths)
    alphas = np.atleast_1d(np.asarray(alphas, np.float32))
    n = scores.shape[0]
    if n < 4:
        raise CalibrationError(f"functional CP needs at least 4 successful calibration rollouts, got {n}")
    if np.any((alphas <= 0) | (alphas >= 1)):
        raise CalibrationError(f"alphas must lie in (0, 1), got {alphas.tolist()}")
    if np.any(lengths < 1):
        raise CalibrationError("every calibration rollout needs at least one step")
    if not np.isfinite(scores[np.arange(scores.shape[1])[None] < lengths[:, None]]).all():
        raise CalibrationError("calibration scores contain NaN/inf")
    T = int(lengths.max()) if length is None else int(length)
    y = pad_with_last(jnp.asarray(scores), jnp.asarray(lengths), T)
    perm = jax.random.permutation(jax.random.key(seed), n)
    n1 = d1_size(n)
    k1, k2 = cp_ranks(n1, alphas), cp_ranks(n - n1, alphas)
    upper = _calibrate(y, perm, jnp.asarray(alphas), jnp.asarray(k1), jnp.asarray(k2), quantile)
    return Bands(alphas=alphas, upper=np.asarray(upper))


def calibrate_successes(batch: RolloutBatch, rows: Rows, scores: Scores, alphas: AlphaGrid, *, seed: int = 0,
                        quantile: QuantileRule = "authors", length: int | None = None) -> Bands:
    """:func:`calibrate` on the successful rollouts among ``batch``'s ``rows`` (``scores``: the detector's
    scores of ``rows``, in order), the band ``length`` long (default: as long as the batch is padded): a
    detector calibrated on a split's eval-seen successes (``train``, the protocol, ``calibrate``, a
    baseline's selected configuration) or on every success of a store."""
    rows = np.asarray(rows)
    ok = np.asarray(batch.labels)[rows] == 0
    return calibrate(np.asarray(scores)[ok], np.asarray(batch.lengths)[rows][ok], alphas, seed=seed,
                     length=batch.features.shape[1] if length is None else length, quantile=quantile)


def extend_band(band: AnyBands, length: int) -> ExtendedBands:
    """A band defined for T_band steps, used for ``length`` steps: past its end, its last value."""
    band = jnp.asarray(band)
    idx = jnp.minimum(jnp.arange(length), band.shape[-1] - 1)
    return band[..., idx]


def flags(scores: ArrayLike, band: ArrayLike, rule: FlagRule) -> Array:
    """Where a score flags against its band under ``rule``: the project's one definition of a flag."""
    scores, band = jnp.asarray(scores), jnp.asarray(band)
    if rule == "above":
        return scores > band
    if rule == "at_or_above":
        return scores >= band
    raise ValueError(f"unknown flag rule {rule!r}; expected one of {FLAG_RULES}")


def first_flag(scores: Scores, mask: Mask, band: Band, *, rule: FlagRule = MONITOR_FLAG_RULE) -> FirstFlags:
    """Per rollout, the index of the first valid step that flags under ``rule`` (:func:`flags`), or -1 if never."""
    b = extend_band(band, scores.shape[-1])
    hit = flags(scores, b, rule) & mask
    return jnp.where(hit.any(-1), jnp.argmax(hit, axis=-1), -1).astype(jnp.int32)
