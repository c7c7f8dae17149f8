"""What a LIBERO suite contains, read from the installed package (never hard-coded).

Only the per-suite step budgets are constants: they are part of openpi's evaluation protocol
(its LIBERO example), not of the LIBERO package, and results are comparable only if they match.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import os
from safe_jax.errors import SafeJaxError

# openpi's LIBERO example: the loop runs while t < max_steps + num_steps_wait.
SUITE_MAX_STEPS = {
    "libero_spatial": 220,
    "libero_object": 280,
    "libero_goal": 300,
    "libero_10": 520,
    "libero_90": 400,
}


class SuiteError(SafeJaxError, ValueError):
    """A suite name, task range or episode range that does not exist; the message says which."""


@dataclasses.dataclass(frozen=True)
class TaskInfo:
    suite: str
    task_id: int
    name: str
    instruction: str
    bddl_file: str  # absolute path
    num_init_states: int


def check_suite(suite: str) -> None:
    if suite not in SUITE_MAX_STEPS:
        raise SuiteError(f"unknown suite {suite!r}; known suites: {sorted(SUITE_MAX_STEPS)}")


def _benchmark(suite: str):
    check_suite(suite)
    from libero.libero import benchmark

    # The benchmark constructor prints an "[info] Applying task order ..." line per call.
    with contextlib.redirect_stdout(io.StringIO()):
        return benchmark.get_benchmark_dict()[suite]()


@functools.lru_cache(maxsize=None)
def suite_tasks(suite: str) -> tuple[TaskInfo, ...]:
    """The suite's tasks in the package's (openpi's) order, with instruction and init-state count."""
    from libero.libero import get_libero_path

    bench = _benchmark(suite)
    tasks = []
    for i in range(bench.get_num_tasks()):
        t = bench.get_task(i)
        bddl = os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file)
        n_init = len(bench.get_task_init_states(i))
        tasks.append(TaskInfo(suite, i, t.name, t.language, bddl, n_init))
    return tuple(tasks)


def init_states(suite: str, task_id: int):
    """The task's fixed initial MuJoCo states, [n, state_dim]."""
    return _benchmark(suite).get_task_init_states(task_id)


def parse_range(spec: str | None, n: int, what: str) -> list[int]:
    """``"0-4"`` / ``"3"`` / ``"0,2,5-7"`` (inclusive) -> sorted indices in [0, n). ``None`` = all."""
    if spec is None or spec == "" or spec == "all":
        return list(range(n))
    out: set[int] = set()
    for part in str(spec).split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo_s, hi_s = part.split("-", 1)
                lo, hi = int(lo_s), int(hi_s)
            else:
                lo = hi = int(part)
        except ValueError:
            raise SuiteError(f"bad {what} range {spec!r}: use e.g. '0-4', '3' or '0,2,5-7'") from None
        if lo > hi:
            raise SuiteError(f"bad {what} range {part!r}: start {lo} is after end {hi}")
        if lo < 0 or hi >= n:
            raise SuiteError(f"{what} range {part!r} is outside 0-{n - 1}")
        out.update(range(lo, hi + 1))
    return sorted(out)
