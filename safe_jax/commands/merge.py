"""``safe-jax merge``: join disjoint rollout stores (e.g. collection shards) into one."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
from pathlib import Path
import sys
from typing import Annotated

import tyro

from safe_jax.rollouts.store import StoreError, merge_stores
from safe_jax.shared.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Merge:
    """Join disjoint rollout stores (e.g. shards) into one; a duplicate episode is an error."""

    sources: Annotated[tuple[Path, ...], tyro.conf.Positional]
    out: Path
    features: tuple[str, ...] | None = None
    """keep only these features (unset: all), e.g. to ship a small store"""

    def __post_init__(self):
        if not self.sources:  # e.g. `--features A B src` reads src as a feature: sources go first
            raise ConfigError("no source stores given (put them before --features)")


def run(a: Merge) -> int:
    try:
        n = merge_stores(list(a.sources), a.out, features=a.features)
    except (OSError, StoreError) as e:
        if not (isinstance(e, OSError) or isinstance(e.__cause__, OSError)):
            raise
        # a full disk, a read-only destination: the user's to fix, not a bug
        after = ("the episodes copied so far are kept: rerun to resume" if a.out.exists()
                 else "nothing was left there: free space (or choose another --out) and rerun")
        raise StoreError(f"merging into {a.out}: {e}; {after}") from e
    print(f"merge: {n} episode(s) from {len(a.sources)} store(s) into {a.out}", file=sys.stderr)
    return 0


def main(argv: Sequence[str]) -> int:
    return run(tyro.cli(Merge, args=list(argv), prog="safe-jax merge"))
