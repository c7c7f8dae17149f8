"""Per-task success rates of a set of rollout stores, as the organism report shows them.

Counts every episode the manifests hold (errors apart, and listed): the rate is over all
episodes run, never a chosen subset.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import dataclasses
from pathlib import Path

from safe_jax.store import read_manifest


@dataclasses.dataclass(frozen=True)
class TaskCount:
    task_id: int
    instruction: str
    episodes: int
    successes: int
    errors: int
    success_steps: tuple[int, ...] = ()
    """``num_policy_steps`` of the successes, where the records have it (expert demos)"""

    @property
    def rate(self) -> float:
        return self.successes / self.episodes if self.episodes else float("nan")


def count_by_task(records: Iterable[dict]) -> list[TaskCount]:
    """One :class:`TaskCount` per task id (sorted); errored episodes count only as errors."""
    acc: dict[int, dict] = {}
    for r in records:
        c = acc.setdefault(
            int(r["task_id"]), {"instruction": r.get("instruction", ""), "n": 0, "s": 0, "e": 0, "steps": []}
        )
        if r.get("error"):
            c["e"] += 1
            continue
        c["n"] += 1
        c["s"] += bool(r["success"])
        if r["success"] and r.get("num_policy_steps") is not None:
            c["steps"].append(int(r["num_policy_steps"]))
    return [TaskCount(t, c["instruction"], c["n"], c["s"], c["e"], tuple(c["steps"])) for t, c in sorted(acc.items())]


def count_stores(stores: Sequence[str | Path]) -> list[TaskCount]:
    recs = [r for s in stores for r in read_manifest(s)]
    keys = [r["key"] for r in recs]
    if len(set(keys)) != len(keys):
        raise ValueError("an episode appears in two of the stores; pass disjoint shards")
    return count_by_task(recs)


def markdown(counts: Sequence[TaskCount], *, seen: Iterable[int], title: str) -> str:
    """A per-task table with one total row per group (tasks the policy trained on / not)."""
    seen = set(seen)
    lines = [f"**{title}**", "", "| task | instruction | group | successes / episodes | rate |",
             "|---|---|---|---|---|"]
    for c in counts:
        group = "seen" if c.task_id in seen else "unseen"
        err = f" ({c.errors} env errors)" if c.errors else ""
        lines.append(f"| {c.task_id} | {c.instruction} | {group} | {c.successes} / {c.episodes}{err} | {c.rate:.0%} |")
    for group, members in (("seen", [c for c in counts if c.task_id in seen]),
                           ("unseen", [c for c in counts if c.task_id not in seen])):
        if members:
            s, n = sum(c.successes for c in members), sum(c.episodes for c in members)
            lines.append(f"| **all {group}** | | | **{s} / {n}** | **{s / max(n, 1):.0%}** |")
    return "\n".join(lines) + "\n"
