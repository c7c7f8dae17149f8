"""``collect --backend ray``: the same episodes as the local collector, run by Ray workers.

Each worker is a Ray actor holding one simulator and one policy client (the local collector's
:class:`~libero_runner.collection.episode_runner.EpisodeRunner`), reused across episodes. The
driver hands out one episode at a time, in task order, and is the store's only writer: a worker
returns a finished episode, the driver writes it atomically, so resume and kill-safety are the
local collector's. A worker that dies mid-episode (kill -9, out of memory, its node lost) loses
only that episode: the driver starts a replacement worker and re-runs the episode, at most
``--max-attempts`` times, then stores it as an error naming the reason.

Ray is an optional dependency (the ``ray`` extra); it is imported only here.
"""

from __future__ import annotations

import collections
from collections.abc import Callable, Sequence
import dataclasses
import logging
import os
import platform

from libero_runner.collection.config import CollectArgs, CollectError, CollectSummary
from libero_runner.collection.episode_runner import EpisodeRunner, episode_meta, error_result, error_streak
from libero_runner.collection.planning import WorkItem
from libero_runner.collection.video import write_video
from safe_jax.evaluation.search_backend import JAX_ENV_VARS
from safe_jax.shared.errors import SafeJaxError

log = logging.getLogger(__name__)

# Set in every worker's runtime env from the driver's environment (rendering backend, JAX on CPU,
# the compile cache): a worker on another node must render and compile the way the driver asked.
WORKER_ENV_VARS = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "MUJOCO_EGL_DEVICE_ID", *JAX_ENV_VARS)


def worker_env_vars(environ: dict[str, str] | None = None) -> dict[str, str]:
    """The runtime-env variables of a worker: the driver's values, with headless EGL rendering by default."""
    environ = os.environ if environ is None else environ
    env = {k: environ[k] for k in WORKER_ENV_VARS if k in environ}
    env.setdefault("MUJOCO_GL", "egl")
    env.setdefault("PYOPENGL_PLATFORM", env["MUJOCO_GL"] if env["MUJOCO_GL"] in ("egl", "osmesa") else "egl")
    return env


def _import_ray():
    try:
        import ray
    except ImportError:
        raise CollectError("--backend ray needs Ray: pip install 'safe-jax[ray]' (driver and nodes)") from None
    return ray


class CollectWorker:
    """One Ray worker: a simulator and a policy client, built on its first episode and kept."""

    def __init__(self, index: int, args: CollectArgs, env_factory: Callable | None = None):
        self.index = index
        self.args = dataclasses.replace(args, policy=args.policy.for_worker(index))  # spread over --policy.servers
        self._env_factory = env_factory
        self._runner: EpisodeRunner | None = None

    def identity(self) -> dict:
        import ray

        return {"pid": os.getpid(), "node": ray.util.get_node_ip_address(), "host": platform.node()}

    def run(self, item: WorkItem) -> tuple[dict, dict, list]:
        if self._runner is None:  # connect lazily: an unreachable server surfaces in the first episode's reply
            self._runner = EpisodeRunner(self.args, env_factory=self._env_factory)
        meta, arrays, frames = self._runner.run(item)
        who = self.identity()
        meta.update(worker=f"ray worker {self.index} pid {who['pid']} on {who['node']}", worker_pid=who["pid"],
                    worker_node=who["node"], policy_server=self.args.policy.describe())
        return meta, arrays, frames

    def close(self) -> None:
        if self._runner is not None:
            self._runner.close()
            self._runner = None


@dataclasses.dataclass
class _Slot:
    """A worker position: its current actor (replaced when the actor dies) and what it is running."""

    index: int
    actor: object
    item: WorkItem | None = None


def collect_on_ray(
    args: CollectArgs,
    items: Sequence[WorkItem],
    emit: Callable[[dict, dict], None],
    summary: CollectSummary,
    *,
    env_factory: Callable | None = None,
) -> None:
    """Run ``items`` on ``args.workers`` Ray workers; ``emit(meta, arrays)`` each finished episode (in
    finishing order). Counts re-runs in ``summary.retried``. Joins the Ray instance already initialised
    in this process, else ``args.ray_address`` (default: a new local one, shut down afterwards)."""
    if args.policy.servers:
        args.policy.server_urls()  # a malformed list is the user's one-line error here, not a dead worker there
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        try:
            ray.init(address=args.ray_address, include_dashboard=False, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise CollectError(f"cannot reach the Ray cluster at {args.ray_address}: {e}") from e
    remote_worker = ray.remote(CollectWorker).options(
        num_cpus=args.ray_worker_cpus,
        max_restarts=0,  # a dead worker is replaced by the driver, which knows what it was running
        max_task_retries=0,
        runtime_env={"env_vars": worker_env_vars()},
    )

    def spawn(index: int) -> _Slot:
        return _Slot(index, remote_worker.remote(index, args, env_factory))

    queue = collections.deque(items)
    failures: dict[str, list[str]] = collections.defaultdict(list)
    slots = [spawn(i) for i in range(min(_fitting_workers(ray, args), len(items)))]
    inflight: dict[object, _Slot] = {}
    streak = 0
    try:
        while queue or inflight:
            for slot in slots:
                if slot.item is None and queue:
                    slot.item = queue.popleft()
                    inflight[slot.actor.run.remote(slot.item)] = slot
            (ref,), _ = ray.wait(list(inflight), num_returns=1)
            slot = inflight.pop(ref)
            item, slot.item = slot.item, None
            try:
                meta, arrays, frames = ray.get(ref)
            except ray.exceptions.RayTaskError as e:  # the worker raised: a setup problem, not bad luck
                cause = e.cause
                if isinstance(cause, SafeJaxError):  # e.g. PolicyUnreachable
                    raise CollectError(str(cause)) from None
                raise CollectError(f"ray worker {slot.index} crashed on {item.key}: {type(cause).__name__}: {cause}\n"
                                   f"{e}") from None
            except (ray.exceptions.RayActorError, ray.exceptions.WorkerCrashedError, ray.exceptions.OutOfMemoryError,
                    ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError) as e:
                reason = _death_reason(e)
                failures[item.key].append(reason)
                ray.kill(slot.actor, no_restart=True)
                slots[slot.index] = spawn(slot.index)  # a fresh process, placed wherever Ray has room
                if len(failures[item.key]) < args.max_attempts:
                    log.warning("ray worker %d died running %s (%s); re-running it on another worker",
                                slot.index, item.key, reason)
                    summary.retried += 1
                    queue.appendleft(item)
                    continue
                result = error_result(f"{args.suite}/{item.key}#lost",
                                      f"worker: lost {len(failures[item.key])} time(s) running this episode "
                                      f"(--max-attempts {args.max_attempts}); last: {reason}", "worker")
                meta, arrays, frames = episode_meta(args, item, result, None), result.arrays, []
            except ray.exceptions.RayError as e:  # e.g. a runtime env that cannot be set up, no node that fits
                raise CollectError(f"Ray could not run worker {slot.index}: {_death_reason(e)}") from None
            lost = failures.get(item.key, [])
            meta["attempts"] = len(lost) + (meta.get("error_source") != "worker")  # runs, the lost ones included
            if lost:
                meta["worker_failures"] = list(lost)
            write_video(args, item, meta, frames)
            emit(meta, arrays)
            streak = error_streak(streak, meta, args.max_consecutive_errors)
    finally:
        for slot in slots:
            ray.kill(slot.actor, no_restart=True)  # their episodes in flight are dropped; a rerun redoes them
        if started_here:
            ray.shutdown()


def _fitting_workers(ray, args: CollectArgs) -> int:
    """--workers, capped at what the cluster's CPUs hold: a worker Ray cannot place would keep its
    first episode waiting forever (the others would finish everything else, then the run would hang)."""
    cpus = ray.cluster_resources().get("CPU", 0.0)
    fits = int(cpus // args.ray_worker_cpus) if args.ray_worker_cpus > 0 else args.workers
    if fits < 1:
        raise CollectError(f"the Ray cluster has {cpus:g} CPUs; a worker needs --ray-worker-cpus "
                           f"{args.ray_worker_cpus:g}")
    if args.workers > fits:
        log.warning("--workers %d: the Ray cluster's %g CPUs fit %d workers of %g CPUs; running %d",
                    args.workers, cpus, fits, args.ray_worker_cpus, fits)
    return min(args.workers, fits)


def _death_reason(e: Exception) -> str:
    first = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {first}"[:300]
