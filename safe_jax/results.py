"""What an evaluation found, as typed values: every detector (SAFE and each baseline) yields the
same row type, so the report reads fields (``row.summary.cp_unseen.tnr``), never formatted keys.

    CPMetrics      rates under the CP band, one value per calibrated α (one seed)
    SeedResult     one task split: chosen config, grid AUCs, ROC-AUC seen/unseen, CP seen/unseen
    CPAtAlpha      the CP rates at one α, mean ± std over seeds
    MethodSummary  mean ± std of the headline numbers, and CP at the operating α
    MethodResult   one table row: a method's per-seed results and their summary

Each has ``to_json()``; nothing here holds arrays or models (those stay in
:class:`safe_jax.evaluate.ProtocolResult`'s artefacts, for plots).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import dataclasses
import math
from typing import Any

from jaxtyping import ArrayLike, Float
import numpy as np

from safe_jax import conformal

# Shapes (jaxtyping; a = calibrated α). Named rather than inline: ruff reads a string inside an
# annotation as a forward reference (F722).
PerAlpha = Float[ArrayLike, " a"]

# The rates measured under a CP band (metrics.cp_metrics), in the order they are written.
CP_RATES = ("tpr", "tnr", "fpr", "bal_acc", "t_det")


@dataclasses.dataclass(frozen=True)
class MeanStd:
    """Mean and (population) std of the finite values among ``n`` seeds; n = 0 shows as "–"."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float | None]) -> MeanStd:
        v = np.asarray([x for x in values if x is not None], np.float64)
        v = v[np.isfinite(v)]
        if not v.size:
            return EMPTY
        return cls(mean=float(v.mean()), std=float(v.std()), n=int(v.size))

    @property
    def empty(self) -> bool:
        return self.n == 0 or not math.isfinite(self.mean)

    def to_json(self) -> dict:
        return {"mean": self.mean, "std": self.std, "n": self.n}


EMPTY = MeanStd(mean=float("nan"), std=float("nan"), n=0)


@dataclasses.dataclass(frozen=True)
class CPMetrics:
    """TPR / TNR / FPR / bal-acc / T-det of one detector on one split, one entry per α of ``alphas``."""

    alphas: tuple[float, ...]
    tpr: tuple[float, ...]
    tnr: tuple[float, ...]
    fpr: tuple[float, ...]
    bal_acc: tuple[float, ...]
    t_det: tuple[float, ...]

    @classmethod
    def from_arrays(cls, alphas: PerAlpha, rates: Mapping[str, PerAlpha]) -> CPMetrics:
        """From :func:`safe_jax.metrics.cp_metrics`' dict of ``[A]`` arrays (extra keys ignored)."""
        as_tuple = (lambda x: tuple(float(v) for v in np.asarray(x, np.float64).reshape(-1)))
        return cls(alphas=as_tuple(alphas), **{k: as_tuple(rates[k]) for k in CP_RATES})

    def index(self, alpha: float) -> int:
        """Row of ``alpha`` (KeyError if it was not calibrated; see :func:`conformal.alpha_index`)."""
        return conformal.alpha_index(self.alphas, alpha)

    def rate(self, name: str, alpha: float) -> float:
        return getattr(self, name)[self.index(alpha)]

    def to_json(self) -> dict:
        return {"alphas": list(self.alphas), **{k: list(getattr(self, k)) for k in CP_RATES}}


@dataclasses.dataclass(frozen=True)
class CPAtAlpha:
    """The CP rates at one α, mean ± std over the seeds that could calibrate."""

    alpha: float
    tpr: MeanStd
    tnr: MeanStd
    fpr: MeanStd
    bal_acc: MeanStd
    t_det: MeanStd

    @classmethod
    def over_seeds(cls, cps: Sequence[CPMetrics], alpha: float) -> CPAtAlpha | None:
        """None when no seed has CP results (e.g. too few calibration successes)."""
        if not cps:
            return None
        return cls(alpha=float(alpha), **{k: MeanStd.of(c.rate(k, alpha) for c in cps) for k in CP_RATES})

    def to_json(self) -> dict:
        return {"alpha": self.alpha, **{k: getattr(self, k).to_json() for k in CP_RATES}}


@dataclasses.dataclass(frozen=True)
class GridPoint:
    """One searched config and its eval-seen ROC-AUC (the selection criterion)."""

    config: Mapping[str, Any]
    auc_seen: float

    def to_json(self) -> dict:
        return {"config": dict(self.config), "auc": self.auc_seen}


@dataclasses.dataclass(frozen=True)
class SeedResult:
    """One method on one task split (seed): selected on eval-seen, reported on both."""

    seed: int
    config: Mapping[str, Any]  # the selected config
    auc_seen: float  # ROC-AUC of max_{t<T_task} s_t
    auc_unseen: float
    grid_auc_seen: tuple[GridPoint, ...]  # every config that was searched
    cp_unseen: CPMetrics | None  # None: too few eval-seen successes to calibrate
    cp_seen: CPMetrics | None = None  # the baselines report CP on eval-unseen only
    auc_seen_full: float | None = None  # max over the whole rollout (SAFE only)
    auc_unseen_full: float | None = None
    split: Mapping[str, Any] | None = None  # splits.Split.to_json()
    # empirical CP coverage (1 − FPR on successes) at the operating α: {quantile rule: {"seen"/"unseen": value}}
    coverage: Mapping[str, Mapping[str, float]] | None = None

    def to_json(self) -> dict:
        return {
            "seed": self.seed,
            "coverage": None if self.coverage is None else {k: dict(v) for k, v in self.coverage.items()},
            "split": None if self.split is None else dict(self.split),
            "config": dict(self.config),
            "auc_seen": self.auc_seen,
            "auc_unseen": self.auc_unseen,
            "auc_seen_full": self.auc_seen_full,
            "auc_unseen_full": self.auc_unseen_full,
            "n_configs": len(self.grid_auc_seen),
            "grid_auc_seen": [g.to_json() for g in self.grid_auc_seen],
            "cp_seen": None if self.cp_seen is None else self.cp_seen.to_json(),
            "cp_unseen": None if self.cp_unseen is None else self.cp_unseen.to_json(),
        }


@dataclasses.dataclass(frozen=True)
class MethodSummary:
    """Mean ± std over seeds of the headline numbers, and the CP rates at the operating ``alpha``."""

    alpha: float
    auc_seen: MeanStd
    auc_unseen: MeanStd
    auc_seen_full: MeanStd = EMPTY
    auc_unseen_full: MeanStd = EMPTY
    cp_seen: CPAtAlpha | None = None
    cp_unseen: CPAtAlpha | None = None
    # {quantile rule: {"seen"/"unseen": MeanStd}} of SeedResult.coverage (SAFE only; at the α it was computed)
    coverage: Mapping[str, Mapping[str, MeanStd]] | None = None

    @classmethod
    def of(cls, per_seed: Sequence[SeedResult], alpha: float) -> MethodSummary:
        def cps(part: str) -> list[CPMetrics]:
            return [getattr(s, part) for s in per_seed if getattr(s, part) is not None]

        covs = [s.coverage for s in per_seed if s.coverage is not None]
        coverage = None
        if covs:
            coverage = {rule: {part: MeanStd.of(c[rule][part] for c in covs) for part in covs[0][rule]}
                        for rule in covs[0]}

        return cls(
            alpha=float(alpha),
            auc_seen=MeanStd.of(s.auc_seen for s in per_seed),
            auc_unseen=MeanStd.of(s.auc_unseen for s in per_seed),
            auc_seen_full=MeanStd.of(s.auc_seen_full for s in per_seed),
            auc_unseen_full=MeanStd.of(s.auc_unseen_full for s in per_seed),
            cp_seen=CPAtAlpha.over_seeds(cps("cp_seen"), alpha),
            cp_unseen=CPAtAlpha.over_seeds(cps("cp_unseen"), alpha),
            coverage=coverage,
        )

    def to_json(self) -> dict:
        return {
            "alpha": self.alpha,
            **{k: getattr(self, k).to_json() for k in ("auc_seen", "auc_unseen", "auc_seen_full", "auc_unseen_full")},
            "cp_seen": None if self.cp_seen is None else self.cp_seen.to_json(),
            "cp_unseen": None if self.cp_unseen is None else self.cp_unseen.to_json(),
            "coverage": None if self.coverage is None else
            {r: {p: m.to_json() for p, m in v.items()} for r, v in self.coverage.items()},
        }


@dataclasses.dataclass(frozen=True)
class MethodResult:
    """One row of the results table: SAFE-MLP, SAFE-LSTM or a baseline."""

    name: str  # the row label
    key: str
    group: str
    per_seed: tuple[SeedResult, ...]
    summary: MethodSummary
    reason: str | None = None  # why the method does not apply to the data (None: it does)
    needs_samples: bool = False  # needs K sampled action chunks (gray in the paper's plots)
    search_grid: Mapping[str, tuple] | None = None  # the method's hyperparameter grid, as searched
    seconds: float | None = None  # wall time of all seeds (baselines; recorded, never asserted)
    search: Mapping[str, Any] | None = None  # SAFE: the searched space and each candidate's seed-mean eval-seen AUC

    @classmethod
    def of(cls, name: str, key: str, group: str, per_seed: Sequence[SeedResult], alpha: float, **kw) -> MethodResult:
        return cls(name=name, key=key, group=group, per_seed=tuple(per_seed), summary=MethodSummary.of(per_seed, alpha),
                   **kw)

    @classmethod
    def not_applicable(cls, name: str, key: str, group: str, reason: str, alpha: float, **kw) -> MethodResult:
        return cls.of(name, key, group, (), alpha, reason=reason, **kw)

    @property
    def applies(self) -> bool:
        return self.reason is None

    def at_alpha(self, alpha: float) -> MethodResult:
        """The same row summarised at another (calibrated) operating α."""
        return dataclasses.replace(self, summary=MethodSummary.of(self.per_seed, alpha))

    def cp_unseen_curve(self) -> tuple[CPMetrics, CPMetrics] | None:
        """(mean, std) over seeds of the eval-unseen CP rates at every α, or None without CP."""
        cps = [s.cp_unseen for s in self.per_seed if s.cp_unseen is not None]
        if not cps:
            return None
        stacked = {k: np.asarray([getattr(c, k) for c in cps], np.float64) for k in CP_RATES}
        return (CPMetrics.from_arrays(cps[0].alphas, {k: v.mean(0) for k, v in stacked.items()}),
                CPMetrics.from_arrays(cps[0].alphas, {k: v.std(0) for k, v in stacked.items()}))

    def to_json(self) -> dict:
        out: dict[str, Any] = {
            "name": self.name, "key": self.key, "group": self.group, "applies": self.applies,
            "needs_samples": self.needs_samples,
        }
        if self.reason is not None:
            out["reason"] = self.reason
        if self.search_grid is not None:
            out["grid"] = {k: list(v) for k, v in self.search_grid.items()}
        if self.seconds is not None:
            out["seconds"] = self.seconds
        if self.search is not None:
            out["search"] = dict(self.search)
        out["summary"] = self.summary.to_json()
        curve = self.cp_unseen_curve()
        if curve is not None:
            mean, std = curve
            out["cp_unseen_curve"] = {**mean.to_json(), **{f"{k}_std": list(getattr(std, k)) for k in CP_RATES}}
        out["per_seed"] = [s.to_json() for s in self.per_seed]
        return out
