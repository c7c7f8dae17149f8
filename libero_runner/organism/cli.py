"""``safe-jax organism expert|demos|train|rollouts``: the model organism's stages (tyro CLI).

    safe-jax organism expert --tasks 0-9 --episodes 0-4                  # expert success, no cameras
    safe-jax organism demos --out runs/organism/demos --tasks 0-6 --episodes 0-19 --noise-std 0.1
    safe-jax organism train --demos runs/organism/demos --out runs/organism/pi0 --tasks 0-6
    safe-jax organism rollouts --policy runs/organism/pi0 --out runs/organism/rollouts --episodes-per-task 20
    safe-jax organism summary --stores runs/organism/rollouts --seen 0-6   # per-task success table
    safe-jax organism summary --stores runs/organism/v2/* --by-mode       # episodes by suite variant × failure mode
    python -m libero_runner.organism.cli ...                              # the same without safe-jax

Every stage resumes: ``demos`` skips the episodes already in its store, ``train`` continues
from its last checkpoint. Long stages are meant for the background::

    nohup safe-jax organism demos ... --log runs/organism/demos.log &

``--log`` writes one line per episode / logging interval to the file; the progress bar goes
to stderr only when it is a terminal. Each stage imports only what it needs (``summary`` no
openpi; ``train``'s options come from the library's ``ModelSpec`` / ``OptimConfig``, see
:mod:`libero_runner.organism.train_cli`). Errors follow :mod:`safe_jax.commands.main`'s convention.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import logging
from pathlib import Path
import signal
import sys
import tempfile
import time

from tqdm import tqdm
import tyro

from libero_runner.collection.collect import collect
from libero_runner.collection.config import CollectArgs, CollectError
from libero_runner.collection.policies import PolicySpec
from libero_runner.organism import demos as _demos
from libero_runner.organism import summary as _summary
from libero_runner.organism.commands import ORGANISM
from libero_runner.organism.demos import DemoSetSpec
from libero_runner.sim import suites
from safe_jax.commands import Command
from safe_jax.commands import main as dispatcher
from safe_jax.rollouts.store import RolloutWriter, StoreError, episode_key
from safe_jax.shared import checks
from safe_jax.shared.errors import ConfigError, SafeJaxError

log = logging.getLogger("organism")

EXIT_INTERRUPTED = 130  # stopped by Ctrl-C / SIGTERM after saving: rerun the same command to resume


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

    def __post_init__(self):
        _check_noise_and_seed(self)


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

    def __post_init__(self):
        _check_noise_and_seed(self)
        checks.at_least(self.record_every, 1, name="--record-every")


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
    num_samples: int = 0
    """extra action samples per call, kept as samples/actions (the sample-consistency baselines read them)"""
    sample_temperature: float = 1.0
    """π0-FAST decoding temperature of those samples"""
    detector: Path | None = None
    """a SAFE checkpoint (`safe-jax train`) to run live inside the policy's jitted step: every
    reply then carries its score, threshold and flag, which the store keeps as monitor/*"""
    norm_stats: Path | None = None
    """a directory holding openpi's norm_stats.json to normalise with instead of the checkpoint's own (a wrong
    one makes the deliberately broken deployment the drift alarm is measured on)"""
    seed: int = 7
    video: bool = False
    half_precision: bool = False
    """store the features, action chunks and K samples as float16 (`safe-jax collect --half-precision`)"""
    quiet: bool = False
    log: Path | None = None

    def __post_init__(self):
        checks.at_least(self.episodes_per_task, 1, name="--episodes-per-task")
        if self.max_steps is not None:
            checks.at_least(self.max_steps, 1, name="--max-steps")
        checks.seed(self.seed)
        checks.seed(self.policy_seed, name="--policy-seed")
        checks.at_least(self.num_samples, 0, name="--num-samples")
        if not self.sample_temperature >= 0:
            raise ConfigError(f"--sample-temperature must be >= 0, got {self.sample_temperature}")


@dataclasses.dataclass(frozen=True)
class Compact:
    """Write the compact checkpoint of a trained organism: its trained parameters, the seed that rebuilds the
    frozen ones, its norm stats, tokenizer and (π0-FAST) codec; a few MB, small enough to commit."""

    checkpoint: Path
    """the full checkpoint directory `organism train` wrote"""
    out: Path
    step: int | None = None
    """which saved step (default the latest)"""
    overwrite: bool = False
    """replace an earlier compact checkpoint at --out (never a directory safe-jax did not write)"""


@dataclasses.dataclass(frozen=True)
class Summary:
    """Per-task success rates over every episode in one or more (disjoint) stores, as markdown."""

    stores: tuple[Path, ...]
    seen: str = "0-6"
    """the tasks the policy was trained on"""
    title: str | None = None
    """table title (default: 'success per task', or 'episodes by suite variant × failure mode' with --by-mode)"""
    out: Path | None = None
    """markdown file to write (default: print only)"""
    by_mode: bool = False
    """episodes by suite variant × failure mode (the labels the collector stored) instead of success per task"""


def _check_noise_and_seed(args: Expert | Demos) -> None:
    if not args.noise_std >= 0:
        raise ConfigError(f"--noise-std must be >= 0, got {args.noise_std}")
    checks.seed(args.seed)


def run_summary(args: Summary) -> int:
    try:
        if args.by_mode:
            title = args.title or "episodes by suite variant × failure mode"
            text = _summary.mode_markdown(_summary.count_stores_by_mode(args.stores), title=title)
        else:
            seen = suites.parse_range(args.seen, 10**6, "task")
            text = _summary.markdown(_summary.count_stores(args.stores), seen=seen,
                                     title=args.title or "success per task")
    except SafeJaxError:
        raise
    except ValueError as e:  # count_stores: an episode in two of the stores
        raise StoreError(str(e)) from e
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)
    return 0


def setup_logging(path: Path | None) -> None:
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(path))
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", handlers=handlers, force=True)
    for noisy in ("absl", "robosuite_logs", "OpenGL.acceleratesupport", "jax._src.xla_bridge"):
        logging.getLogger(noisy).setLevel(logging.WARNING)  # orbax logs every file it renames


def show_bar() -> bool:
    return sys.stderr.isatty()


class StopFlag:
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
        errors = f" ({c.errors} errors)" if c.errors else ""
        lines.append(f"  task {c.task_id}: {c.successes}/{c.episodes}{mean_steps}{errors}")
    tot_s, tot_n = sum(c.successes for c in counts), sum(c.episodes for c in counts)
    lines.append(f"  all: {tot_s}/{tot_n} = {tot_s / max(tot_n, 1):.0%}")
    return "\n".join(lines)


def run_demos(args: Demos | Expert) -> int:
    setup_logging(args.log)
    is_expert = isinstance(args, Expert)
    spec = _demo_spec(args, cameras=not is_expert, record_every=getattr(args, "record_every", 5))
    out = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="organism_expert_"))
    total = len(spec.tasks) * len(spec.episodes)
    have = RolloutWriter(out).done_keys()
    todo = sum(episode_key(t, e) not in have for t in spec.tasks for e in spec.episodes)
    log.info("%s: %d of %d episodes to run into %s", "expert" if is_expert else "demos", todo, total, out)
    bar = None
    if show_bar():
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

    with StopFlag() as stop:
        try:
            summary = _demos.record_demos(spec, out, on_episode=on_episode, should_stop=stop)
        finally:
            if bar is not None:
                bar.close()
    elapsed = time.perf_counter() - stats["t"]
    if stats["n"]:
        log.info("%d episodes in %.0f s (%.1f s per episode, env creation included)", stats["n"], elapsed,
                 elapsed / stats["n"])
    print(_report(summary, "expert" if is_expert else f"demos in {out}"), file=sys.stderr)
    if stop():
        print("organism: interrupted; rerun the same command to resume", file=sys.stderr)
        return EXIT_INTERRUPTED
    return 0


def run_rollouts(args: Rollouts) -> int:
    from libero_runner.organism import policy as _policy

    setup_logging(args.log)
    try:
        policy = _policy.load_feature_policy(args.policy, features=args.features, seed=args.policy_seed,
                                             detector=args.detector, num_samples=args.num_samples,
                                             sample_temperature=args.sample_temperature, norm_stats=args.norm_stats)
    except SafeJaxError:  # OrganismCheckpointError (a bad --policy), CheckpointError (a bad --detector)
        raise
    except ValueError as e:  # openpi_hooks.models.features: a --features name the model cannot emit
        raise ConfigError(str(e)) from e
    cargs = CollectArgs(
        out=args.out, suite=args.suite, tasks=args.tasks, episodes_per_task=args.episodes_per_task,
        episodes=args.episodes, max_steps=args.max_steps, seed=args.seed, video=args.video,
        half_precision=args.half_precision, quiet=args.quiet or not show_bar(),
        policy=PolicySpec(config="organism", dir=str(Path(args.policy).resolve())),
    )
    t0 = time.perf_counter()
    s = collect(cargs, policy=policy)
    log.info("rollouts: %d written (%d successes, %d errors), %d already there, %.0f s",
             s.written, s.successes, s.errors, s.skipped, time.perf_counter() - t0)
    if s.interrupted:
        return EXIT_INTERRUPTED
    if s.missing:
        raise CollectError(f"{len(s.missing)} episode(s) missing: {s.missing[:5]}...; rerun to resume")
    return 0


def run_compact(args: Compact) -> int:
    from openpi_hooks.small_models import organism_checkpoint

    out = organism_checkpoint.write_compact(args.checkpoint, args.out, step=args.step, overwrite=args.overwrite)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"organism compact: {out} ({size / 1e6:.1f} MB)", file=sys.stderr)
    return 0


def _stage(run_stage, config):
    """``argv -> int``: parse one stage's options with tyro, then run it."""

    def main(argv: Sequence[str]) -> int:
        name = config.__name__.lower()
        return run_stage(tyro.cli(config, args=list(argv), prog=f"safe-jax organism {name}"))

    return main


expert_main = _stage(run_demos, Expert)
demos_main = _stage(run_demos, Demos)
rollouts_main = _stage(run_rollouts, Rollouts)
summary_main = _stage(run_summary, Summary)
compact_main = _stage(run_compact, Compact)

# Stages as records, so `organism --help` and `summary` import nothing heavy (train's configs pull openpi).
STAGES = {c.name: c for c in (
    Command("expert", "run the scripted expert without cameras and report its success per task",
            "libero_runner.organism.cli:expert_main"),
    Command("demos", "record expert demonstrations (openpi LIBERO observations) into a store",
            "libero_runner.organism.cli:demos_main"),
    Command("train", "behaviour-clone the small π0 on the successful demos of the seen tasks",
            "libero_runner.organism.train_cli:main"),
    Command("rollouts", "run the trained π0 under openpi's LIBERO protocol into a rollout store with features",
            "libero_runner.organism.cli:rollouts_main"),
    Command("compact", "write a trained organism's compact checkpoint (a few MB: commit it, serve it)",
            "libero_runner.organism.cli:compact_main"),
    Command("pipeline", "the organism v3 chain: which stages are done (--status), run the next (--run next)",
            "libero_runner.organism.pipeline:main"),
    Command("summary", "per-task success rates (or, --by-mode, episodes by suite variant × failure mode), as markdown",
            "libero_runner.organism.cli:summary_main"),
)}


def run(argv: Sequence[str]) -> int:
    """``safe-jax organism STAGE ...``: 0 done, 130 interrupted (rerun to resume); raises the project's errors."""
    return dispatcher.main(argv, commands=STAGES, prog="safe-jax organism",
                           description="The model organism's stages; each resumes where a stopped run left off.")


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m libero_runner.organism.cli ...``: what ``safe-jax organism ...`` does; exits with its status."""
    raise SystemExit(dispatcher.entry(["organism", *(sys.argv[1:] if argv is None else argv)],
                                      commands={"organism": ORGANISM}))


if __name__ == "__main__":
    main()
