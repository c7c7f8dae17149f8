"""A method's per-seed results summarised over seeds, as typed values with ``to_json()``:

    MeanStd        mean ± std of the finite values among the seeds
    CPAtAlpha      the CP rates at one α, mean ± std over seeds
    EarlySummary   :class:`safe_jax.evaluation.seed_results.EarlyMetrics` mean ± std over seeds
    MethodSummary  mean ± std of the headline numbers, and CP at the operating α

and :func:`fmt`, a :class:`MeanStd` as a table cell.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import dataclasses
import math
from typing import Any

import numpy as np

from safe_jax.evaluation.seed_results import (
    CP_RATES,
    MODE_RATES,
    NEWER_METRICS,
    CPMetrics,
    EarlyMetrics,
    SeedResult,
    early_fields_from_json,
    floats_from_json,
)
from safe_jax.method import conformal
from safe_jax.shared.formatting import NOT_APPLICABLE, mean_std


@dataclasses.dataclass(frozen=True)
class MeanStd:
    """Mean and (population) std of the finite values among ``n`` seeds; n = 0 shows as
    :data:`safe_jax.shared.formatting.NOT_APPLICABLE`."""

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

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> MeanStd:
        mean, std = floats_from_json((d["mean"], d["std"]))
        return cls(mean=mean, std=std, n=int(d["n"]))


EMPTY = MeanStd(mean=float("nan"), std=float("nan"), n=0)


def fmt(stats: MeanStd | None, scale: float = 100.0, digits: int = 2, *, sign: bool = False) -> str:
    """A :class:`MeanStd` cell: :func:`safe_jax.shared.formatting.mean_std` of ``stats``, or
    :data:`~safe_jax.shared.formatting.NOT_APPLICABLE` without a value."""
    if stats is None or stats.empty:
        return NOT_APPLICABLE
    return mean_std(stats.mean, stats.std, scale=scale, digits=digits, sign=sign)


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
class EarlySummary:
    """:class:`EarlyMetrics` mean ± std over seeds (NaN skipped; each MeanStd counts the seeds with a
    value). The per-mode block comes from the seeds measured at ``alpha``; ``n_mode`` sums over them."""

    fractions: tuple[float, ...]
    auc_fraction: tuple[MeanStd, ...]
    calls: tuple[int, ...]
    auc_call: tuple[MeanStd, ...]
    alpha: float | None = None
    seconds_per_call: float | None = None
    modes: tuple[str, ...] = ()
    n_mode: tuple[int, ...] = ()
    flag_rate: tuple[MeanStd, ...] = ()
    lead_calls: tuple[MeanStd, ...] = ()
    lead_s: tuple[MeanStd, ...] = ()
    flagged_before_event: tuple[MeanStd, ...] = ()

    @classmethod
    def over_seeds(cls, per_seed: Sequence[EarlyMetrics], alpha: float) -> EarlySummary | None:
        """None without any seed's early metrics; seeds whose band was another α give no per-mode block."""
        if not per_seed:
            return None
        fractions, calls = per_seed[0].fractions, per_seed[0].calls
        if any(e.fractions != fractions or e.calls != calls for e in per_seed):
            raise ValueError("early metrics of different seeds were measured at different fractions / calls")
        at = [e for e in per_seed if e.has_modes and _same_alpha(e.alpha, alpha)]
        modes = tuple(dict.fromkeys(m for e in at for m in e.modes))  # first appearance, seeds in order
        spc = {e.seconds_per_call for e in at}
        return cls(
            fractions=fractions, calls=calls,
            auc_fraction=tuple(MeanStd.of(e.auc_fraction[i] for e in per_seed) for i in range(len(fractions))),
            auc_call=tuple(MeanStd.of(e.auc_call[i] for e in per_seed) for i in range(len(calls))),
            alpha=float(alpha) if at else None,
            seconds_per_call=spc.pop() if len(spc) == 1 else None,
            modes=modes,
            n_mode=tuple(sum(e.n_mode[e.modes.index(m)] for e in at if m in e.modes) for m in modes),
            **{k: tuple(MeanStd.of(e.mode(m, k) for e in at if m in e.modes) for m in modes) for k in MODE_RATES},
        )

    def mode(self, name: str, field: str) -> MeanStd:
        return getattr(self, field)[self.modes.index(name)] if name in self.modes else EMPTY

    def to_json(self) -> dict:
        return {
            "fractions": list(self.fractions), "auc_fraction": [m.to_json() for m in self.auc_fraction],
            "calls": list(self.calls), "auc_call": [m.to_json() for m in self.auc_call],
            "alpha": self.alpha, "seconds_per_call": self.seconds_per_call,
            "modes": {m: {"n": self.n_mode[i], **{k: getattr(self, k)[i].to_json() for k in MODE_RATES}}
                      for i, m in enumerate(self.modes)},
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> EarlySummary:
        modes = d.get("modes") or {}
        return cls(
            **early_fields_from_json(d),
            auc_fraction=tuple(MeanStd.from_json(m) for m in d["auc_fraction"]),
            auc_call=tuple(MeanStd.from_json(m) for m in d["auc_call"]),
            **{k: tuple(MeanStd.from_json(v[k]) for v in modes.values()) for k in MODE_RATES},
        )


def _same_alpha(a: float | None, alpha: float) -> bool:
    if a is None:
        return False
    try:
        conformal.alpha_index((a,), alpha)
        return True
    except KeyError:
        return False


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
    early_seen: EarlySummary | None = None
    early_unseen: EarlySummary | None = None
    brier_unseen: MeanStd = EMPTY  # SeedResult's NEWER_METRICS over the seeds that measured them
    ece_unseen: MeanStd = EMPTY
    twa_unseen: MeanStd = EMPTY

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
            early_seen=EarlySummary.over_seeds([s.early_seen for s in per_seed if s.early_seen is not None], alpha),
            early_unseen=EarlySummary.over_seeds([s.early_unseen for s in per_seed if s.early_unseen is not None],
                                                 alpha),
            **{k: MeanStd.of(getattr(s, k) for s in per_seed) for k in NEWER_METRICS},
        )

    def to_json(self) -> dict:
        return {
            "alpha": self.alpha,
            **{k: getattr(self, k).to_json() for k in ("auc_seen", "auc_unseen", "auc_seen_full", "auc_unseen_full")},
            "cp_seen": None if self.cp_seen is None else self.cp_seen.to_json(),
            "cp_unseen": None if self.cp_unseen is None else self.cp_unseen.to_json(),
            "coverage": None if self.coverage is None else
            {r: {p: m.to_json() for p, m in v.items()} for r, v in self.coverage.items()},
            "early_seen": None if self.early_seen is None else self.early_seen.to_json(),
            "early_unseen": None if self.early_unseen is None else self.early_unseen.to_json(),
            **{k: getattr(self, k).to_json() for k in NEWER_METRICS},
        }
