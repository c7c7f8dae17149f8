"""``safe-jax baselines``: every Table-1 baseline on a rollout store, written as a report.

    safe-jax baselines --store runs/rollouts --out runs/baselines --seeds 0 1 2

writes ``results.json``, ``table.md`` and ``cp_curves.png`` under ``--out``. With several
``--features`` (e.g. the same source under different aggregations), the feature is one more
grid axis of the embedding baselines, as in the paper's appendix tables.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from pathlib import Path
from typing import Literal

import tyro

from safe_jax.baselines import harness, registry
from safe_jax.baselines.learned_ood import OODConfig
from safe_jax.baselines.loading import extras_in_every_episode, load_for_baselines
from safe_jax.commands.output_targets import check_report_dir
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import DEFAULT_ALPHAS
from safe_jax.method import conformal
from safe_jax.reports.baselines_report import format_table, save_report
from safe_jax.shared import checks
from safe_jax.shared.errors import ConfigError

# extras_in_every_episode is the library helper, reachable from this command's module too
__all__ = ["BaselinesArgs", "extras_in_every_episode", "load_for_baselines", "main", "run"]


@dataclasses.dataclass(frozen=True)
class BaselinesArgs:
    store: str
    """Rollout store directory."""
    out: str = "runs/baselines"
    """Report directory (results.json, table.md, cp_curves.png)."""
    features: tuple[str, ...] = ()
    """Features to search over (none given: every feature in the store)."""
    methods: str = "all"
    """'all' or comma-separated keys of safe_jax.baselines.registry.BY_KEY (e.g. mahalanobis,knn_cosine)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Task-split seeds."""
    alphas: tuple[float, ...] = DEFAULT_ALPHAS
    """CP significance levels for the bal-acc / T-det curves."""
    ood_steps: int = OODConfig.steps
    """Optimisation steps of RND / LogpZO."""
    chunk: int = registry.BaselineOptions.chunk
    """Eval rows per distance block (memory vs speed)."""
    baselines_as: Literal["paper", "official"] = "paper"
    """'paper': the methods as the paper describes them; 'official': the authors' code's variants (docs/fidelity.md)"""
    flag_rule: conformal.FlagRule = conformal.PAPER_FLAG_RULE
    """a flag is s_t > δ_t ('above', the paper's rule) or s_t ≥ δ_t ('at_or_above', the authors' code)"""

    def __post_init__(self):
        checks.seeds(self.seeds)
        checks.alphas(self.alphas)
        checks.at_least(self.ood_steps, 1, name="--ood-steps")
        checks.at_least(self.chunk, 1, name="--chunk")
        if self.methods != "all":  # before any store is read; registry.select would say it only after
            named = [m.strip() for m in self.methods.split(",") if m.strip()]
            unknown = [m for m in named if m not in registry.BY_KEY]
            if not named or unknown:
                what = f"unknown --methods {unknown}" if unknown else "--methods names no method"
                raise ConfigError(f"{what}; 'all' or comma-separated keys of: {', '.join(registry.BY_KEY)}")


def run(args: BaselinesArgs) -> harness.BaselineRun:
    check_report_dir(Path(args.out))
    batches = load_for_baselines(args.store, args.features)
    opts = registry.BaselineOptions(chunk=args.chunk, ood=dataclasses.replace(OODConfig(), steps=args.ood_steps),
                                    baselines_as=args.baselines_as)
    results = harness.run_baselines(batches, seeds=args.seeds, methods=args.methods, alphas=args.alphas, options=opts,
                                    measure=MeasureOptions(flag_rule=args.flag_rule))
    paths = save_report(results, args.out)
    print(format_table(results))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return results


def main(argv: Sequence[str] | None = None) -> dict:
    return run(tyro.cli(BaselinesArgs, args=argv, prog="safe-jax baselines"))


if __name__ == "__main__":
    main()
