"""The paper's task split (§3.1, App. "Benchmark Details"): per seed, 30% of tasks (rounded;
3 of 10) are unseen and all their rollouts are eval-unseen; each seen task's rollouts are split
60% train / 40% eval-seen. Deterministic per seed."""

from __future__ import annotations

import dataclasses

from jaxtyping import Int
import numpy as np

# Row indices into the rollout batch (jaxtyping; named rather than inline: ruff reads a string
# inside an annotation as a forward reference, F722).
Rows = Int[np.ndarray, " rows"]
TaskIds = Int[np.ndarray, " n"]  # one per rollout of the batch

UNSEEN_FRACTION = 0.3
TRAIN_FRACTION = 0.6


@dataclasses.dataclass(frozen=True)
class Split:
    seed: int
    seen_tasks: tuple[int, ...]
    unseen_tasks: tuple[int, ...]
    train: Rows
    eval_seen: Rows
    eval_unseen: Rows

    def to_json(self) -> dict:
        return {
            "seed": self.seed,
            "seen_tasks": list(self.seen_tasks),
            "unseen_tasks": list(self.unseen_tasks),
            "n_train": int(self.train.size),
            "n_eval_seen": int(self.eval_seen.size),
            "n_eval_unseen": int(self.eval_unseen.size),
        }


def task_split(
    task_ids: TaskIds,
    seed: int,
    unseen_fraction: float = UNSEEN_FRACTION,
    train_fraction: float = TRAIN_FRACTION,
) -> Split:
    task_ids = np.asarray(task_ids)
    tasks = np.unique(task_ids)
    if tasks.size < 2:
        raise ValueError(f"a seen/unseen split needs at least 2 tasks, the data has {tasks.size}")
    rng = np.random.default_rng(seed)
    n_unseen = int(np.clip(round(unseen_fraction * tasks.size), 1, tasks.size - 1))
    unseen = np.sort(rng.choice(tasks, size=n_unseen, replace=False))
    seen = np.setdiff1d(tasks, unseen)
    train, eval_seen = [], []
    for t in seen:
        rows = rng.permutation(np.flatnonzero(task_ids == t))
        n_train = int(round(train_fraction * rows.size))
        train.append(rows[:n_train])
        eval_seen.append(rows[n_train:])
    return Split(
        seed=seed,
        seen_tasks=tuple(int(t) for t in seen),
        unseen_tasks=tuple(int(t) for t in unseen),
        train=np.sort(np.concatenate(train)),
        eval_seen=np.sort(np.concatenate(eval_seen)),
        eval_unseen=np.flatnonzero(np.isin(task_ids, unseen)),
    )
