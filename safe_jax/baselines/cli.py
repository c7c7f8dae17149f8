"""``safe-jax baselines``: every Table-1 baseline on a rollout store, written as a report.

    safe-jax baselines --store runs/rollouts --out runs/baselines --seeds 0 1 2

writes ``results.json``, ``table.md`` and ``cp_curves.png`` under ``--out``. With several
``--features`` (e.g. the same source under different aggregations), the feature is one more
grid axis of the embedding baselines, as in the paper's appendix tables.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from safe_jax import store
from safe_jax.baselines import harness, registry
from safe_jax.baselines.learned_ood import OODConfig


def extras_in_every_episode(root: str | os.PathLike, wanted: Sequence[str] = registry.BASELINE_EXTRAS) -> list[str]:
    """Which of ``wanted`` every episode file of the store holds (reads only the archive index)."""
    recs = [r for r in store.read_manifest(root) if not r.get("error")]  # as load_rollouts reads it
    if not recs:
        raise store.StoreError(f"store {root} holds no (error-free) episodes")
    common = set(wanted)
    for r in recs:
        with np.load(Path(root) / store.EPISODE_DIR / f"{r['key']}.npz", allow_pickle=False) as z:
            common &= set(z.files)
        if not common:
            break
    return [k for k in wanted if k in common]


def load_for_baselines(root: str | os.PathLike, features: Sequence[str] = ()) -> dict[str, store.RolloutBatch]:
    """One batch per feature (all of the store's features by default); the first also carries
    whatever per-step extras the baselines use (token stats, sampled chunks, actions)."""
    names = list(features) or store.available_features(root)
    extras = extras_in_every_episode(root)
    out = {}
    for i, name in enumerate(names):
        out[name] = store.load_rollouts(root, name, extras=extras if i == 0 else ())
    return out


@dataclasses.dataclass(frozen=True)
class BaselinesArgs:
    store: str
    """Rollout store directory."""
    out: str = "runs/baselines"
    """Report directory (results.json, table.md, cp_curves.png)."""
    features: tuple[str, ...] = ()
    """Features to search over (default: every feature in the store)."""
    methods: str = "all"
    """'all' or comma-separated keys of safe_jax.baselines.registry.BY_KEY (e.g. mahalanobis,knn_cosine)."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Task-split seeds."""
    alphas: tuple[float, ...] = harness.DEFAULT_ALPHAS
    """CP significance levels for the bal-acc / T-det curves."""
    ood_steps: int = OODConfig.steps
    """Optimisation steps of RND / LogpZO."""
    chunk: int = registry.BaselineOptions.chunk
    """Eval rows per distance block (memory vs speed)."""


def run(args: BaselinesArgs) -> dict:
    batches = load_for_baselines(args.store, args.features)
    opts = registry.BaselineOptions(chunk=args.chunk, ood=dataclasses.replace(OODConfig(), steps=args.ood_steps))
    results = harness.run_baselines(batches, seeds=args.seeds, methods=args.methods, alphas=args.alphas, options=opts)
    paths = harness.save_report(results, args.out)
    print(harness.format_table(results))
    print("wrote " + ", ".join(str(p) for p in paths.values()))
    return results


def main(argv: Sequence[str] | None = None) -> dict:
    import tyro

    return run(tyro.cli(BaselinesArgs, args=argv))


if __name__ == "__main__":
    main()
