"""``safe-jax organism expert|demos|train|rollouts``: the model organism's stages (tyro CLI).

    safe-jax organism expert --tasks 0-9 --episodes 0-4                  # expert success, no cameras
    safe-jax organism demos --out runs/organism/demos --tasks 0-6 --episodes 0-19 --noise-std 0.1
    safe-jax organism train --demos runs/organism/demos --out runs/organism/pi0 --tasks 0-6
    safe-jax organism rollouts --policy runs/organism/pi0 --out runs/organism/rollouts --episodes-per-task 20
    safe-jax organism summary --stores runs/organism/rollouts --seen 0-6   # per-task success table
    python -m libero_runner.organism.cli ...                              # the same without safe-jax

Every stage resumes: ``demos`` skips the episodes already in its store, ``train`` continues
from its last checkpoint. Long stages are meant for the background::

    nohup safe-jax organism demos ... --log runs/organism/demos.log &

``--log`` writes one line per episode / logging interval to the file; the progress bar goes
to stderr only when it is a terminal.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
import tyro

log = logging.getLogger("organism")


@dataclasses.dataclass(frozen=True)
class Expert:
    """Run the scripted expert without cameras and report its success rate per task."""

    suite: str = "libero_object"
    tasks: str = "0-9"
    """task ids, e.g. '0-9' or '0,3'"""
    episodes: str = "0-4"
    """episode indices (episode i starts from init state i)"""
    noise_std: float = 0.0
    seed: int = 7
    out: Path | None = None
    """store to keep the (image-less) episodes in, so a rerun resumes; default a temporary one"""
    log: Path | None = None


@dataclasses.dataclass(frozen=True)
class Demos:
    """Record expert demonstrations (openpi LIBERO observations at every query step) into a store."""

    out: Path
    suite: str = "libero_object"
    tasks: str = "0-6"
    episodes: str = "0-19"
    """demo indices; demo i starts from init state i % 50 (its noise is seeded by (seed, task, i))"""
    noise_std: float = 0.1
    """Gaussian action noise (action units) on the executed arm actions; labels stay clean"""
    seed: int = 7
    record_every: int = 5
    """observation every this many steps (openpi's replan_steps)"""
    log: Path | None = None


@dataclasses.dataclass(frozen=True)
class Train:
    """Behaviour-clone the small π0 on the successful demos of the seen tasks."""

    demos: Path
    out: Path
    tasks: str = "0-6"
    """seen tasks: only their successful demos are used"""
    suite: str = "libero_object"
    siglip_variant: str = "mu/32"
    action_horizon: int = 10
    batch_size: int = 16
    num_steps: int = 2000
    peak_lr: float = 5e-4
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    augment: bool = False
    train_embedding: bool = False
    seed: int = 0
    save_every: int = 250
    log_every: int = 25
    log: Path | None = None


@dataclasses.dataclass(frozen=True)
class Rollouts:
    """Run the trained π0 (in-process, through openpi_hooks' feature-emitting policy) under
    openpi's LIBERO protocol and collect labelled rollouts with features into a rollout store."""

    policy: Path
    """organism checkpoint directory (from `organism train`)"""
    out: Path
    suite: str = "libero_object"
    tasks: str | None = None
    """task ids (default all: seen and unseen)"""
    episodes_per_task: int = 50
    episodes: str | None = None
    max_steps: int | None = None
    features: tuple[str, ...] | None = None
    """aggregated features to record (default: the model's)"""
    policy_seed: int = 0
    detector: Path | None = None
    """a SAFE checkpoint (`safe-jax train`) to run live inside the policy's jitted step: every
    reply then carries its score, threshold and flag, which the store keeps as monitor/*"""
    seed: int = 7
    video: bool = False
    quiet: bool = False
    log: Path | None = None


@dataclasses.dataclass(frozen=True)
class Summary:
    """Per-task success rates over every episode in one or more (disjoint) stores, as markdown."""

    stores: tuple[Path, ...]
    seen: str = "0-6"
    """the tasks the policy was trained on"""
    title: str = "success per task"
    out: Path | None = None
    """markdown file to write (default: print only)"""


def run_summary(args: Summary) -> int:
    from libero_runner import suites
    from libero_runner.organism import summary as _summary
    from safe_jax.store import StoreError

    try:
        seen = suites.parse_range(args.seen, 10**6, "task")
        text = _summary.markdown(_summary.count_stores(args.stores), seen=seen, title=args.title)
    except (StoreError, ValueError, suites.SuiteError) as e:
        print(f"organism: error: {e}", file=sys.stderr)
        return 1
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)
    return 0


def _setup_logging(path: Path | None) -> None:
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(path))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", handlers=handlers, force=True)
    for noisy in ("absl", "robosuite_logs", "OpenGL.acceleratesupport", "jax._src.xla_bridge"):
        logging.getLogger(noisy).setLevel(logging.WARNING)  # orbax logs every file it renames


def _show_bar() -> bool:
    return sys.stderr.isatty()


class _StopFlag:
    """First Ctrl-C / SIGTERM: finish the current episode or step, save, exit; second: abort."""

    def __init__(self):
        self.stop = False

    def __enter__(self):
        self._old = {s: signal.signal(s, self._handle) for s in (signal.SIGINT, signal.SIGTERM)}
        return self

    def _handle(self, signum, frame):
        if self.stop:
            raise KeyboardInterrupt
        self.stop = True
        log.info("stopping after the current episode / step (again to abort)")

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)

    def __call__(self) -> bool:
        return self.stop


def _demo_spec(args, *, cameras: bool, record_every: int = 5):
    from libero_runner import suites
    from libero_runner.organism.demos import DemoSetSpec

    n_tasks = len(suites.suite_tasks(args.suite))
    tasks = tuple(suites.parse_range(args.tasks, n_tasks, "task"))
    episodes = tuple(suites.parse_range(args.episodes, 10**6, "episode"))
    return DemoSetSpec(suite=args.suite, tasks=tasks, episodes=episodes, seed=args.seed,
                       noise_std=args.noise_std, record_every=record_every, cameras=cameras)


def _report(counts: list, what: str) -> str:
    """``counts``: :class:`~libero_runner.organism.summary.TaskCount` per task."""
    lines = [f"{what}: per task (successes / episodes)"]
    for c in counts:
        mean_steps = f", mean {sum(c.success_steps) / len(c.success_steps):.0f} steps" if c.success_steps else ""
        lines.append(f"  task {c.task_id}: {c.successes}/{c.episodes}{mean_steps}" + (f" ({c.errors} errors)" if c.errors else ""))
    tot_s, tot_n = sum(c.successes for c in counts), sum(c.episodes for c in counts)
    lines.append(f"  all: {tot_s}/{tot_n} = {tot_s / max(tot_n, 1):.0%}")
    return "\n".join(lines)


def run_demos(args: Demos | Expert) -> int:
    import tempfile

    from libero_runner.organism import demos as _demos
    from libero_runner.suites import SuiteError

    _setup_logging(args.log)
    is_expert = isinstance(args, Expert)
    try:
        spec = _demo_spec(args, cameras=not is_expert, record_every=getattr(args, "record_every", 5))
    except SuiteError as e:
        print(f"organism: error: {e}", file=sys.stderr)
        return 1
    out = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="organism_expert_"))
    total = len(spec.tasks) * len(spec.episodes)
    from safe_jax.store import RolloutWriter, episode_key

    have = RolloutWriter(out).done_keys()
    todo = sum(episode_key(t, e) not in have for t in spec.tasks for e in spec.episodes)
    log.info("%s: %d of %d episodes to run into %s", "expert" if is_expert else "demos", todo, total, out)
    bar = None
    if _show_bar():
        from tqdm import tqdm

        bar = tqdm(total=todo, desc="expert" if is_expert else "demos", unit="ep", dynamic_ncols=True)
    stats = {"n": 0, "ok": 0, "t": time.perf_counter()}

    def on_episode(meta: dict) -> None:
        stats["n"] += 1
        stats["ok"] += bool(meta["success"])
        log.info("task %d episode %d: success=%s steps=%d regrasps=%d %.1fs%s", meta["task_id"], meta["episode_index"],
                 meta["success"], meta["num_policy_steps"], meta["regrasps"], meta["duration_s"],
                 f" error={meta['error']}" if meta.get("error") else "")
        if bar is not None:
            bar.update(1)
            bar.set_postfix(success=f"{stats['ok']}/{stats['n']}")

    with _StopFlag() as stop:
        try:
            summary = _demos.record_demos(spec, out, on_episode=on_episode, should_stop=stop)
        finally:
            if bar is not None:
                bar.close()
    elapsed = time.perf_counter() - stats["t"]
    if stats["n"]:
        log.info("%d episodes in %.0f s (%.1f s per episode, env creation included)", stats["n"], elapsed, elapsed / stats["n"])
    print(_report(summary, "expert" if is_expert else f"demos in {out}"), file=sys.stderr)
    if stop():
        print("organism: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    return 0


def run_train(args: Train) -> int:
    from libero_runner import suites
    from libero_runner.organism import dataset as _dataset
    from libero_runner.organism import model as _model_lib
    from libero_runner.organism import train as _train

    _setup_logging(args.log)
    try:
        tasks = tuple(suites.parse_range(args.tasks, len(suites.suite_tasks(args.suite)), "task"))
    except suites.SuiteError as e:
        print(f"organism: error: {e}", file=sys.stderr)
        return 1
    spec = _model_lib.ModelSpec(siglip_variant=args.siglip_variant, action_horizon=args.action_horizon)
    optim = _train.OptimConfig(batch_size=args.batch_size, num_steps=args.num_steps, peak_lr=args.peak_lr,
                               warmup_steps=args.warmup_steps, weight_decay=args.weight_decay, augment=args.augment,
                               train_embedding=args.train_embedding, seed=args.seed)
    with _StopFlag() as stop:
        try:
            res = _train.train(store=args.demos, out=args.out, tasks=tasks, spec=spec, optim=optim, suite=args.suite,
                               save_every=args.save_every, log_every=args.log_every, progress=_show_bar(), should_stop=stop)
        except (_train.TrainError, _dataset.DatasetError) as e:
            print(f"organism: error: {e}", file=sys.stderr)
            return 1
    if res.step_times_s:
        import numpy as np

        steady = res.step_times_s[1:] or res.step_times_s
        log.info("ran %d steps to step %d: median %.3f s/step after the first (compile) step of %.1f s; "
                 "%d samples from %d demos; %d parameters (%d trained)", len(res.step_times_s), res.step,
                 float(np.median(steady)), res.step_times_s[0], res.num_samples, res.num_demos, res.num_params, res.num_trainable)
    print(json.dumps({"step": res.step, "last_loss": res.losses[-1] if res.losses else None, "out": str(args.out)}), file=sys.stderr)
    return 130 if stop() else 0


def run_rollouts(args: Rollouts) -> int:
    from libero_runner.collect import CollectArgs, CollectError, collect
    from libero_runner.organism import policy as _policy
    from libero_runner.organism import train as _train
    from libero_runner.policies import PolicySpec

    _setup_logging(args.log)
    try:
        policy = _policy.load_feature_policy(args.policy, features=args.features, seed=args.policy_seed,
                                             detector=args.detector)
    except (_train.TrainError, ValueError) as e:  # CheckpointError (a bad --detector) is a ValueError
        print(f"organism: error: {e}", file=sys.stderr)
        return 1
    cargs = CollectArgs(
        out=args.out, suite=args.suite, tasks=args.tasks, episodes_per_task=args.episodes_per_task,
        episodes=args.episodes, max_steps=args.max_steps, seed=args.seed, video=args.video, quiet=args.quiet or not _show_bar(),
        policy=PolicySpec(config="organism", dir=str(Path(args.policy).resolve())),
    )
    t0 = time.perf_counter()
    try:
        s = collect(cargs, policy=policy)
    except CollectError as e:
        print(f"organism: error: {e}", file=sys.stderr)
        return 1
    log.info("rollouts: %d written (%d successes, %d errors), %d already there, %.0f s",
             s.written, s.successes, s.errors, s.skipped, time.perf_counter() - t0)
    return 130 if s.interrupted else (1 if s.missing else 0)


def main(argv: Sequence[str] | None = None) -> None:
    args = tyro.extras.subcommand_cli_from_dict(
        {"expert": Expert, "demos": Demos, "train": Train, "rollouts": Rollouts, "summary": Summary}, args=argv,
        prog="safe-jax organism",
    )
    if isinstance(args, Summary):
        code = run_summary(args)
    elif isinstance(args, Train):
        code = run_train(args)
    elif isinstance(args, Rollouts):
        code = run_rollouts(args)
    else:
        code = run_demos(args)
    raise SystemExit(code)


if __name__ == "__main__":
    main()
