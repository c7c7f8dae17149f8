"""What the paper's protocol for SAFE is run with: the (lr, λ, init) grid :class:`SafeGrid` and
:class:`ProtocolConfig` (models, seeds, α grid and operating α, CP and metric rules, preset), each
checked when it is built; :func:`safe_jax.evaluation.evaluate.run_protocol` runs it.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from safe_jax.evaluation import early, metrics, presets, splits
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.method import conformal, training
from safe_jax.method.detectors import ModelKind
from safe_jax.shared import checks

SEARCHES = ("exhaustive", "halving")
DEFAULT_ALPHAS = tuple(float(a) for a in np.round(np.arange(0.01, 0.505, 0.01), 2))  # includes 0.15


@dataclasses.dataclass(frozen=True)
class SafeGrid:
    lrs: tuple[float, ...] = (1e-4, 3e-4, 1e-3)
    l2s: tuple[float, ...] = (1e-3, 1e-2, 1e-1)
    init_seeds: tuple[int, ...] = (0,)

    def __post_init__(self):
        checks.safe_grid(self)  # one ConfigError line (empty, non-finite, lr <= 0) before any training

    def grid(self, seed_offset: int = 0) -> training.Grid:
        return training.Grid.product(self.lrs, self.l2s, tuple(s + seed_offset for s in self.init_seeds))


@dataclasses.dataclass(frozen=True)
class ProtocolConfig:
    models: tuple[ModelKind, ...] = ("mlp", "lstm")
    seeds: tuple[int, ...] = (0, 1, 2)
    grid: SafeGrid = dataclasses.field(default_factory=SafeGrid)
    train: training.TrainConfig = dataclasses.field(default_factory=training.TrainConfig)
    lstm_epochs: int | None = None  # override for SAFE-LSTM (its recurrence is the slow part on CPU)
    hidden: int = 256
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    alpha: float = 0.15  # the operating point reported in tables (paper App. C); calibrated even if not in alphas
    cp_seed: int = 0
    split_rule: splits.SplitRule = "paper"
    """'paper': the authors' task split (unseen {0,3,5}/{5,7,8}/{6,8,9} on 10 tasks); 'rng_choice': a
    seeded random choice of the unseen tasks (``default_rng(seed).choice``)"""
    select: Literal["mean", "per_seed"] = "mean"
    """'mean': one configuration by eval-seen ROC-AUC averaged over the seeds (the authors'); 'per_seed'"""
    cp_quantile: conformal.QuantileRule = "authors"
    """the band the CP columns use: 'authors' (interpolated quantile) or 'conservative' (finite-sample)"""
    flag_rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE
    """a flag is s_t > δ_t ('above', the paper's rule) or s_t ≥ δ_t ('at_or_above', the authors' code)"""
    t_det_norm: metrics.TDetNorm = "own"
    """T-det's normaliser: 'own' rollout length (+1), or 'longest' rollout (the authors' first/T_max)"""
    after_end: metrics.AfterEnd = "stop"
    """'stop': test only steps that ran; 'hold_last': the authors' 'by final end'; 'task_horizon': their
    'by earliest stop' (only flags before T_task count)"""
    preset: str | None = None
    """search a paper preset's space (features x lr x λ) instead of --lrs/--l2s on one feature: pi0-libero,
    pi0fast-libero, openvla-libero or pi0star-simplerenv (--show-preset prints its space)"""
    search: Literal["exhaustive", "halving"] = "exhaustive"
    """'exhaustive': every configuration of the search space to the full epochs (the paper's); 'halving':
    successive halving, the best 1/η of each rung trained on (safe_jax.evaluation.halving)"""
    halving_eta: int = 3
    """--search halving: each rung keeps the best 1/η of the configurations"""
    seconds_per_call: float = early.SECONDS_PER_CALL
    """wall time of one policy call, for lead times in seconds: 0.25 s = LIBERO's 5 replanned env steps at 20 Hz"""

    def __post_init__(self):
        checks.protocol(self)  # its own fields; grid and train check themselves
        checks.positive(self.seconds_per_call, name="--seconds-per-call")
        choices = {"split_rule": splits.SPLIT_RULES, "select": ("mean", "per_seed"),
                   "cp_quantile": conformal.QUANTILE_RULES, "t_det_norm": metrics.T_DET_NORMS,
                   "after_end": metrics.AFTER_END_RULES, "flag_rule": conformal.FLAG_RULES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise checks.ConfigError(f"--{name.replace('_', '-')} must be one of {', '.join(allowed)}, "
                                         f"got {getattr(self, name)!r}")
        if self.search not in SEARCHES:
            raise checks.ConfigError(f"--search must be one of {', '.join(SEARCHES)}, got {self.search!r}")
        checks.at_least(self.halving_eta, 2, name="--halving-eta")
        if self.search == "halving" and self.select != "mean":
            raise checks.ConfigError("--search halving ranks configurations by their eval-seen AUC averaged over "
                                     "the seeds: it needs --select mean")
        if self.preset is not None and self.preset not in presets.PRESETS:
            raise checks.ConfigError(f"--preset must be one of {', '.join(presets.PRESETS)}, got {self.preset!r}")

    def measure_options(self, *, modes: tuple[str, ...] = ()) -> MeasureOptions:
        """The protocol's CP options, operating α and seconds per call, to measure ``modes`` with."""
        return MeasureOptions(alpha=self.alpha, flag_rule=self.flag_rule, t_det_norm=self.t_det_norm,
                              after_end=self.after_end,
                              seconds_per_call=self.seconds_per_call, modes=modes)


def train_config_for(pcfg: ProtocolConfig, kind: ModelKind) -> training.TrainConfig:
    if kind == "lstm" and pcfg.lstm_epochs is not None:
        return dataclasses.replace(pcfg.train, epochs=pcfg.lstm_epochs)
    return pcfg.train


def protocol_alphas(pcfg: ProtocolConfig) -> tuple[float, ...]:
    """The α grid CP is calibrated on: ``pcfg.alphas`` plus the operating α if it is not among them."""
    return conformal.with_alpha(pcfg.alphas, pcfg.alpha)
