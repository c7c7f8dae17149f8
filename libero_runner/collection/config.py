"""``safe-jax collect``'s options (:class:`CollectArgs`), its result record and its error.

The options check their own ranges on construction, so the Python API and the command line refuse
the same values with the same one-line :class:`~safe_jax.shared.errors.ConfigError`, before any
simulator, server or store is touched.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

from libero_runner.collection.policies import PolicySpec
from safe_jax.shared import checks
from safe_jax.shared.errors import SafeJaxError


class CollectError(SafeJaxError, RuntimeError):
    """Collection cannot go on (bad arguments, server unreachable, store not writable ...)."""


@dataclasses.dataclass(frozen=True)
class CollectArgs:
    """Run a policy on a LIBERO suite and record every episode into a rollout store."""

    out: Path
    """Rollout store directory (created; an existing store is resumed)."""
    suite: str = "libero_10"
    """Any suite in LIBERO's benchmark dict (base: libero_spatial | libero_object | libero_goal | libero_10 |
    libero_90; LIBERO-PRO variants such as libero_object_swap run under their base suite's step budget)."""
    policy: PolicySpec = dataclasses.field(default_factory=PolicySpec)
    episodes_per_task: int = 50
    """Episodes per task, each from one of the task's fixed initial states (openpi: 50)."""
    tasks: str | None = None
    """Task ids to run, e.g. '0-4' or '0,3,7' (inclusive); default all."""
    episodes: str | None = None
    """Episode indices to run within 0..episodes_per_task-1, e.g. '0-24'; default all (for sharding)."""
    max_steps: int | None = None
    """Policy-controlled steps per episode; default the suite's (libero_10: 520)."""
    num_steps_wait: int = 10
    """Dummy (open-gripper, no-motion) steps while objects settle, before the first query."""
    replan_steps: int = 5
    """Actions executed from each chunk before the policy is queried again."""
    seed: int = 7
    """Env seed (openpi's default; it still moves objects despite the fixed init states)."""
    resize: int = 224
    """Side of the images sent to the policy (resize with zero padding)."""
    resolution: int = 256
    """Camera resolution rendered by the simulator."""
    video: bool = False
    """Also write <out>/videos/<key>.mp4 (agentview | wrist, the frames the policy saw)."""
    workers: int = 1
    """Simulator processes (each builds its own env and policy client); with --backend ray, Ray workers."""
    backend: Literal["local", "ray"] = "local"
    """'local': worker processes on this machine. 'ray': Ray workers (one simulator each, on any node of the
    cluster); this process stays the store's only writer."""
    ray_address: str | None = None
    """Ray cluster to join ('auto', 'host:6379', 'ray://host:10001'); default: start Ray on this machine."""
    ray_worker_cpus: float = 1.0
    """CPUs Ray reserves per worker (one simulator; its rendering is single-threaded)."""
    max_attempts: int = 3
    """Ray: runs of an episode whose worker died (kill -9, OOM, node lost) before it is stored as an error."""
    return_features: bool = True
    """Ask the server for its aggregated features (``safe/return_features``)."""
    retry_errors: bool = False
    """Re-run episodes stored with an error instead of skipping them."""
    half_precision: bool = False
    """Store the features, action chunks and K samples as float16 (about half the bytes; read back as
    float32, each value within a relative 2**-11 of what the policy returned)."""
    max_consecutive_errors: int = 5
    """Stop when this many episodes in a row end in an error (a broken setup, not bad luck)."""
    render_every_step: bool = False
    """Render the cameras on every step, like openpi's example (slower; same observations)."""
    sim: Literal["libero", "fake"] = "libero"
    """'fake': a deterministic stand-in simulator, for testing the collector without MuJoCo."""
    sim_step_delay_s: float = 0.0
    """Fake sim only: seconds per step (makes interrupt tests deterministic)."""
    quiet: bool = False
    """No progress bars."""

    def __post_init__(self):
        # Ranges tyro cannot express.
        checks.positive(self.resize, name="--resize")
        checks.positive(self.resolution, name="--resolution")
        checks.at_least(self.episodes_per_task, 1, name="--episodes-per-task")
        checks.at_least(self.workers, 1, name="--workers")
        checks.at_least(self.replan_steps, 1, name="--replan-steps")
        checks.at_least(self.num_steps_wait, 0, name="--num-steps-wait")
        checks.at_least(self.max_consecutive_errors, 1, name="--max-consecutive-errors")
        checks.at_least(self.max_attempts, 1, name="--max-attempts")
        checks.seed(self.seed)
        if self.max_steps is not None:
            checks.at_least(self.max_steps, 1, name="--max-steps")


@dataclasses.dataclass
class CollectSummary:
    """What one collection did; ``missing`` are the selected episodes still not in the store."""

    written: int = 0
    successes: int = 0
    errors: int = 0
    skipped: int = 0
    retried: int = 0  # episodes re-run because their worker died (Ray backend)
    interrupted: bool = False
    missing: list[str] = dataclasses.field(default_factory=list)
