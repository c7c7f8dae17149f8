"""``collect`` / ``merge``: LIBERO rollouts into rollout stores (tyro CLI).

    python -m libero_runner.cli collect --suite libero_10 --policy ws://127.0.0.1:8000 --out rollouts/pi0_l10
    python -m libero_runner.cli collect --suite libero_10 --policy.config pi0_libero --policy.dir CKPT --out ...
    python -m libero_runner.cli collect ... --tasks 0-4 --episodes 0-24 --workers 2
    python -m libero_runner.cli merge --out rollouts/all rollouts/shard0 rollouts/shard1
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import tyro

from libero_runner.collect import CollectArgs, CollectError, collect
from libero_runner.policies import PolicyUnreachable
from libero_runner.suites import SuiteError
from safe_jax.store import StoreError, merge_stores

EXIT_INTERRUPTED = 130


@dataclasses.dataclass(frozen=True)
class MergeArgs:
    """Join disjoint rollout stores (e.g. shards) into one; a duplicate episode is an error."""

    sources: Annotated[tuple[Path, ...], tyro.conf.Positional]
    out: Path
    features: tuple[str, ...] | None = None
    """keep only these features (default all), e.g. to ship a small store"""


def run_collect(args: CollectArgs) -> int:
    try:
        s = collect(args)
    except (CollectError, SuiteError, StoreError, PolicyUnreachable, ValueError) as e:
        print(f"collect: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # before any episode ran (e.g. while connecting)
        print("collect: interrupted before collecting; nothing was written", file=sys.stderr)
        return EXIT_INTERRUPTED
    ok = s.written - s.errors
    print(
        f"collect: {s.written} episode(s) written to {args.out} ({s.successes}/{ok} successes, "
        f"{s.errors} with errors), {s.skipped} already there",
        file=sys.stderr,
    )
    if s.interrupted:
        print(f"collect: interrupted; {len(s.missing)} episode(s) left, rerun the same command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    if s.missing:
        print(f"collect: {len(s.missing)} episode(s) missing: {s.missing[:5]}...; rerun to resume", file=sys.stderr)
        return 1
    return 0


def run_merge(args: MergeArgs) -> int:
    if not args.sources:  # e.g. `--features A B src` reads src as a feature: sources go first
        print("merge: error: no source stores given (put them before --features)", file=sys.stderr)
        return 1
    try:
        n = merge_stores(list(args.sources), args.out, features=args.features)
    except (StoreError, OSError) as e:
        print(f"merge: error: {e}", file=sys.stderr)
        return 1
    print(f"merge: {n} episode(s) from {len(args.sources)} store(s) into {args.out}", file=sys.stderr)
    return 0


def _exit_on_failure(code: int) -> int:
    # a failed or interrupted run must reach the shell as a non-zero status whoever dispatches us
    if code:
        raise SystemExit(code)
    return 0


def collect_main(argv: Sequence[str] | None = None) -> int:
    """`safe-jax collect ...`: returns 0, or raises SystemExit(1 | 130)."""
    return _exit_on_failure(run_collect(tyro.cli(CollectArgs, args=argv)))


def merge_main(argv: Sequence[str] | None = None) -> int:
    """`safe-jax merge ...`: returns 0, or raises SystemExit(1)."""
    return _exit_on_failure(run_merge(tyro.cli(MergeArgs, args=argv)))


def main(argv: Sequence[str] | None = None) -> None:
    args = tyro.extras.subcommand_cli_from_dict({"collect": CollectArgs, "merge": MergeArgs}, args=argv)
    code = run_collect(args) if isinstance(args, CollectArgs) else run_merge(args)
    raise SystemExit(code)


if __name__ == "__main__":
    main()
