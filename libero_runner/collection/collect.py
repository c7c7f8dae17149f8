"""Collect labelled rollouts of a policy on a LIBERO suite into a rollout store, resumably.

Work = (task, episode) pairs (:mod:`~libero_runner.collection.planning`); pairs already in the
store are skipped, so a stopped or killed collection continues where it was. Only this process
owns the :class:`~safe_jax.rollouts.store.RolloutWriter` (workers send it their finished
episodes), and every episode is written atomically, so a kill at any moment leaves complete
episodes only. The episodes run in this process, in ``--workers N`` local processes
(:mod:`~libero_runner.collection.parallel`) or in Ray workers (``--backend ray``,
:mod:`~libero_runner.collection.ray_backend`), all through the same
:class:`~libero_runner.collection.episode_runner.EpisodeRunner`.
"""

from __future__ import annotations

from collections.abc import Callable

from libero_runner.collection.config import CollectArgs, CollectError, CollectSummary
from libero_runner.collection.episode_runner import run_items
from libero_runner.collection.parallel import collect_parallel
from libero_runner.collection.planning import pending_work, plan_work, split_work
from libero_runner.collection.policies import PolicyUnreachable, make_policy
from libero_runner.collection.progress import Progress
from libero_runner.collection.ray_backend import collect_on_ray
from safe_jax.rollouts.store import RolloutWriter, StoreError


def collect(
    args: CollectArgs,
    *,
    env_factory: Callable | None = None,
    policy=None,
) -> CollectSummary:
    """Collect (resuming) into ``args.out``. ``env_factory`` / ``policy`` override the simulator
    and policy (single-process only; for tests)."""
    items = plan_work(args)
    try:
        writer = RolloutWriter(args.out, half_precision=args.half_precision)
    except OSError as e:
        raise CollectError(f"cannot create the rollout store {args.out}: {e}") from e
    todo = pending_work(items, writer, retry_errors=args.retry_errors)
    summary = CollectSummary(skipped=len(items) - len(todo))
    if not todo:
        return summary
    on_ray = args.backend == "ray"
    shards = [list(todo)] if on_ray else split_work(todo, args.workers)  # Ray hands out episodes one at a time
    if len(shards) == 1 and policy is None and not on_ray:
        try:  # connect before drawing progress bars: an absent server is then the only output
            policy = make_policy(args.policy)
        except PolicyUnreachable as e:
            raise CollectError(str(e)) from None
    progress = Progress([len(shard) for shard in shards], quiet=args.quiet, names=["ray"] if on_ray else None)

    def write(worker: int, meta: dict, arrays: dict, where: str | None = None) -> None:
        try:
            writer.write_episode(meta, arrays)
        except StoreError as e:
            raise CollectError(f"{e} (the store holds only complete episodes; free space and rerun to resume)") from e
        summary.written += 1
        summary.successes += bool(meta.get("success"))
        summary.errors += bool(meta.get("error"))
        progress.update(worker, meta, where)

    try:
        if on_ray:
            if policy is not None:  # a live policy object cannot be shipped to other processes
                raise CollectError("a policy override needs --backend local; Ray workers build theirs from --policy")
            collect_on_ray(args, todo, lambda meta, arrays: write(0, meta, arrays, meta.get("worker")), summary,
                           env_factory=env_factory)
        elif len(shards) == 1:
            run_items(args, shards[0], lambda item, meta, arrays: write(0, meta, arrays), env_factory=env_factory,
                      policy=policy)
        else:
            if env_factory is not None or policy is not None:  # they cannot cross a process boundary
                raise CollectError("env_factory / policy overrides need workers=1")
            collect_parallel(args, shards, write)
    except KeyboardInterrupt:
        summary.interrupted = True
    except PolicyUnreachable as e:
        raise CollectError(str(e)) from None
    finally:
        progress.close()
    done = writer.done_keys()
    summary.missing = [item.key for item in todo if item.key not in done]
    return summary
