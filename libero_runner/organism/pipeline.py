"""``safe-jax organism pipeline``: the organism v3 as a list of stages that outlives any one machine.

Each stage is a list of ``safe-jax`` commands that already exist (``organism demos | train | compact |
rollouts``, ``evaluate``) with the paths it reads and the paths it makes. Large intermediates (the
demos, full BC checkpoints) go to a cache folder outside the work tree (``--cache``, default
``$SAFE_JAX_CACHE/organism`` or ``~/.cache/safe-jax/organism``); small products go to ``--products``
(default ``organisms/``, committed with the repository, not shipped in the wheel). The rollout
stores are products too, written there episode by episode at half precision and without the
``first_last`` features the store derives from their halves, so the episodes committed so far
survive a new machine. A stage is done when its record ``PRODUCTS/stages/<stage>.json`` exists and every
product it lists is present with the sha256 recorded there; the record also keeps each run's wall
time and load, so a stage that spans several stretches of work says what each cost.

Every command resumes (demos and rollouts per episode, training from its last checkpoint), so a
stopped stage is rerun, not restarted. A lock in the cache keeps to one running stage at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
import contextlib
import dataclasses
import hashlib
import json
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

from libero_runner.sim.suites import parse_range
from openpi_hooks.models import kinds
from safe_jax.evaluation import presets
from safe_jax.rollouts import reading, store
from safe_jax.shared import atomic, output_lock
from safe_jax.shared.errors import ConfigError, OutputBusyError, SafeJaxError

KINDS = kinds.STOCK_NAMES  # one organism per stock model kind
SEEN, UNSEEN = "0-6", "7-9"
# The base suite and the LIBERO-PRO variants the v2 organism was measured on: (suite, tasks, episodes), of a
# LIBERO suite's 10 tasks and 50 fixed initial states per task.
SUITES = (("libero_object", "0-9", "20-39"), ("libero_object_swap", "0-9", "0-3"),
          ("libero_object_temp_x0.3", "0-9", "0-3"), ("libero_object_lan", "0-9", "0-3"),
          ("libero_object_with_mug", "0-9", "0-3"))
NUM_SAMPLES = 10  # K action samples per call, for the sample-consistency rows
# π0-FAST's K samples at the SAFE authors' decoding temperature (its executed chunk stays greedy)
ROLLOUT_ARGS = {"pi0": (), "pi05": (), "pi0_fast": ("--sample-temperature", "0.5")}
# Per kind: the training options beyond the π0 default, and the features its rollouts record (the paper's
# preset search space; π0.5 has no preset, so it gets π0's aggregations of its own source).
TRAIN_ARGS = {"pi0": (), "pi05": ("--kind", "pi05"),
              "pi0_fast": ("--kind", "pi0_fast", "--action-dim", "7", "--max-token-len", "128")}
_PI0_AGGS = (*(f.split(":", 1)[1] for f in presets.get("pi0-libero").features()), "hori=mean,diff=last")
SEARCHED = {"pi0": tuple(f"pi0/pre_velocity:{a}" for a in _PI0_AGGS),
            "pi05": tuple(f"pi05/pre_velocity:{a}" for a in _PI0_AGGS),
            "pi0_fast": presets.get("pi0fast-libero").features()}


def recorded(features: Sequence[str]) -> tuple[str, ...]:
    """What a rollout records of ``features``: not the ``first_last`` ones its store derives from halves it holds."""
    plain = tuple(f for f in features if "first_last" not in f)
    derivable = store.derived_features(plain)
    return tuple(f for f in features if f in plain or f not in derivable)


FEATURES = {kind: recorded(names) for kind, names in SEARCHED.items()}
# What earlier runs of the same commands cost on this project's 2-core CPU (docs/organism.md), shown until a
# stage's own record has a measured figure.
ESTIMATE_MIN = {"demos": 30, "bc": 45, "rollouts:libero_object": 50, "rollouts": 12, "evaluate": 40}


class PipelineError(SafeJaxError, RuntimeError):
    """A stage cannot run (a need not done, a command failed, another stage running); the message says which."""


@dataclasses.dataclass(frozen=True)
class Stage:
    name: str
    commands: tuple[tuple[str, ...], ...]
    """``safe-jax`` argv lists, run in order"""
    inputs: tuple[Path, ...]
    """what it reads: another stage's cache or products"""
    cache: tuple[Path, ...] = ()
    """what it makes in the cache (read by later stages, not committed)"""
    products: tuple[Path, ...] = ()
    """what it makes under --products (committed)"""
    episodes: int = 0
    """the episodes a rollout stage's store (its first product) holds when it is done; 0 for other stages"""

    def episodes_stored(self) -> int | None:
        """The finished episodes in a rollout stage's store so far (None for other stages)."""
        if not self.episodes:
            return None
        root = self.products[0]
        return len(reading.read_manifest(root)) if (root / "manifest.jsonl").is_file() else 0

    @property
    def estimate_min(self) -> float | None:
        """What earlier runs of the same commands took (None for a stage of no such kind)."""
        parts = self.name.split(":")
        return ESTIMATE_MIN.get(f"{parts[0]}:{parts[-1]}", ESTIMATE_MIN.get(parts[0]))


# The paper's search over a kind's base store (the kinds with a preset): each arm one `evaluate` of the same
# rollouts, which benchmarks.search_halving compares. The whole preset exhaustively for SAFE-MLP (the paper's
# protocol) and by successive halving for both detectors; for SAFE-LSTM, whose exhaustive preset search is
# hours here, both searches on one aggregation (the preset's grid, 15 configurations).
SEARCH_PRESET = {"pi0": "pi0-libero"}
SEARCH_ARMS = {
    "halving": ("--search", "halving", "--models", "mlp", "lstm"),
    "exhaustive": ("--search", "exhaustive", "--models", "mlp"),
    "lstm_one_feature_halving": ("--search", "halving", "--models", "lstm"),
    "lstm_one_feature_exhaustive": ("--search", "exhaustive", "--models", "lstm"),
}

# The feature each model's detectors are evaluated on: the paper's best aggregation for it.
DETECTOR_FEATURE = {"pi0": "pi0/pre_velocity:hori=first,diff=last", "pi05": "pi05/pre_velocity:hori=first,diff=last",
                    "pi0_fast": "pi0fast/pre_logits:token=last"}


def stages(cache: Path, products: Path) -> list[Stage]:
    """The v3 chain: demos -> bc:KIND (every kind, while the demos are in this machine's cache) ->
    rollouts:KIND:SUITE (from the committed compact checkpoint, on any machine, into the committed store
    ``stores/KIND/SUITE``; the base suite's followed by its search:KIND:ARM stages where the kind has a
    preset) -> evaluate:KIND -> detector:KIND -> drift:KIND."""
    demos = cache / "demos"
    logs = products / "logs"
    out = [Stage("demos", (
        ("organism", "demos", "--out", str(demos), "--tasks", SEEN, "--episodes", "0-19", "--noise-std", "0.1",
         "--log", str(cache / "logs" / "demos.log")),
        ("organism", "summary", "--stores", str(demos), "--seen", SEEN, "--out", str(products / "demos.md"))),
        inputs=(), cache=(demos,), products=(products / "demos.md",))]
    for kind in KINDS:
        full, compact = cache / "bc" / kind, products / kind
        out.append(Stage(f"bc:{kind}", (
            ("organism", "train", "--demos", str(demos), "--out", str(full), "--tasks", SEEN, "--num-steps", "6000",
             *TRAIN_ARGS[kind], "--log", str(logs / f"bc_{kind}.log")),
            ("organism", "compact", "--checkpoint", str(full), "--out", str(compact), "--overwrite")),
            inputs=(demos,), cache=(full,), products=(compact, logs / f"bc_{kind}.log")))
    for kind in KINDS:
        suites = [products / "stores" / kind / suite for suite, _, _ in SUITES]
        for where, out_store in zip(SUITES, suites, strict=True):
            out.append(rollouts_stage(kind, out_store, where, products, FEATURES[kind],
                                      ("--num-samples", str(NUM_SAMPLES), *ROLLOUT_ARGS[kind])))
        base, *shifted = suites
        if kind in SEARCH_PRESET:  # right after the base store: the search reads nothing else
            at = next(i for i, s in enumerate(out) if s.products[:1] == (base,)) + 1
            out[at:at] = search_stages(kind, base, cache, products)
        out.append(Stage(f"evaluate:{kind}", (
            ("evaluate", "--store", str(base), "--feature", DETECTOR_FEATURE[kind], "--methods", "all",
             "--shift-stores", *map(str, shifted), "--out", str(products / "eval" / kind)),),
            inputs=tuple(suites), products=(products / "eval" / kind,)))
        out += drift_stages(kind, suites, products)
    return out


# The base suite again at initial states no other store holds: the same deployment drawn later, whose episodes
# of the detector's seen tasks are the in-distribution stream (its calibration episodes are the reference).
FRESH = ("libero_object", "0-9", "40-49")
# A deliberately broken deployment: the same policy with its state normalised 2 std off (BROKEN_NORM_STATS,
# committed; docs/organism.md says how it was made), 50 episodes of the base suite.
BROKEN = ("libero_object", "0-9", "40-44")
BROKEN_NORM_STATS = "broken/{kind}_state_off_2std"


def drift_stages(kind: str, suites: Sequence[Path], products: Path) -> list[Stage]:
    """detector:KIND (SAFE-MLP on the base store, split seed 0: the detector the drift audits and the acting
    table use, committed) -> rollouts:KIND:libero_object_fresh and rollouts:KIND:libero_object_broken_norm_stats
    (the detector's feature only) -> drift:KIND (``audit`` against the detector's eval-seen episodes: the fresh
    store's seen tasks, its unseen tasks, the broken deployment, the base store's unseen tasks and every shifted
    store)."""
    base = suites[0]
    detector = products / "detectors" / f"{kind}_mlp"
    fresh = products / "stores" / kind / f"{FRESH[0]}_fresh"
    broken = products / "stores" / kind / f"{BROKEN[0]}_broken_norm_stats"
    norm_stats = products / BROKEN_NORM_STATS.format(kind=kind)
    streams = [(fresh, "seen"), (fresh, "unseen"), (broken, None), *((s, None) for s in suites)]
    audits = [products / "drift" / kind / (f"{store.name}_{which}" if which else store.name)
              for store, which in streams]
    return [
        Stage(f"detector:{kind}", (
            ("train", "--store", str(base), "--feature", DETECTOR_FEATURE[kind], "--model", "mlp", "--out",
             str(detector), "--overwrite"),), inputs=(base,), products=(detector,)),
        # the drift streams: the detector's feature only, no K samples; the broken one with the wrong norm stats
        rollouts_stage(kind, fresh, FRESH, products, (DETECTOR_FEATURE[kind],), ROLLOUT_ARGS[kind]),
        rollouts_stage(kind, broken, BROKEN, products, (DETECTOR_FEATURE[kind],),
                       (*ROLLOUT_ARGS[kind], "--norm-stats", str(norm_stats)), needs=(norm_stats,)),
        Stage(f"drift:{kind}", tuple(
            ("audit", "--detector", str(detector), "--store", str(store), *(("--tasks", which) if which else ()),
             "--out", str(audit)) for (store, which), audit in zip(streams, audits, strict=True)),
            inputs=(detector, fresh, broken, *suites), products=tuple(audits)),
    ]


def rollouts_stage(kind: str, out: Path, where: tuple[str, str, str], products: Path, features: Sequence[str],
                   options: Sequence[str] = (), *, needs: Sequence[Path] = ()) -> Stage:
    """rollouts:KIND:NAME: the committed compact checkpoint of ``kind`` on ``where`` (suite, tasks, episodes)
    into the committed half-precision store ``out``, recording ``features``; ``options`` go to the command,
    ``needs`` are inputs beside the checkpoint."""
    suite, tasks, episodes = where
    log = products / "logs" / f"rollouts_{kind}_{out.name}.log"
    return Stage(f"rollouts:{kind}:{out.name}", (
        ("organism", "rollouts", "--policy", str(products / kind), "--out", str(out), "--half-precision",
         "--suite", suite, "--tasks", tasks, "--episodes", episodes, *options, "--quiet",
         "--features", *features, "--log", str(log)),),
        inputs=(products / kind, *needs), products=(out, log), episodes=episode_count(tasks, episodes))


def episode_count(tasks: str, episodes: str) -> int:
    """How many episodes a rollout stage's ``--tasks`` × ``--episodes`` ranges make."""
    return len(parse_range(tasks, 10, "task")) * len(parse_range(episodes, 50, "episode"))


def search_stages(kind: str, base: Path, cache: Path, products: Path) -> list[Stage]:
    """search:KIND:ARM, one per :data:`SEARCH_ARMS`: the paper's search over ``base``. The search units (the
    resumable part) are kept in the cache, the reports under ``PRODUCTS/search/KIND/ARM``."""
    preset = presets.get(SEARCH_PRESET[kind])
    out = []
    for arm, options in SEARCH_ARMS.items():
        space = ("--preset", preset.name)
        if arm.startswith("lstm_one_feature"):
            space = ("--feature", DETECTOR_FEATURE[kind], "--lrs", *map(str, preset.lstm.lrs),
                     "--l2s", *map(str, preset.lstm.l2s))
        report = products / "search" / kind / arm
        out.append(Stage(f"search:{kind}:{arm}", (
            ("evaluate", "--store", str(base), *space, *options, "--search-dir", str(cache / "search" / kind / arm),
             "--out", str(report)),), inputs=(base,), products=(report,)))
    return out


def producer(path: Path, all_stages: Sequence[Stage]) -> Stage | None:
    return next((s for s in all_stages if path in (*s.cache, *s.products)), None)


# ----------------------------------------------------------------------------- records


def digest(path: Path) -> str:
    """sha256 over a file, or over a directory's files (relative path and content, sorted; lock and temp
    files aside), so a product that changed reads as not done."""
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        if f.name.endswith((".lock", ".tmp")) or any(part.startswith(".") for part in f.relative_to(path.parent).parts):
            continue
        h.update(str(f.relative_to(path.parent) if path.is_dir() else f.name).encode() + b"\0")
        with f.open("rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def record_path(products: Path, stage: Stage) -> Path:
    return products / "stages" / f"{stage.name.replace(':', '_')}.json"


def read_record(products: Path, stage: Stage) -> dict | None:
    path = record_path(products, stage)
    return json.loads(path.read_text()) if path.is_file() else None


@dataclasses.dataclass(frozen=True)
class StageState:
    stage: Stage
    state: str
    """'done', 'done, cache gone' (its committed products hold; a later stage that needs the cache reruns
    it), 'stale' (a product differs from its record), 'started' (outputs exist, no record), 'pending'"""
    record: dict | None

    @property
    def wall_s(self) -> float | None:
        runs = (self.record or {}).get("runs", [])
        return sum(r["wall_s"] for r in runs) if runs else None


def state_of(stage: Stage, products: Path, *, check_digests: bool = True) -> StageState:
    rec = read_record(products, stage)
    if rec is None or "products" not in rec:  # no run yet, or only runs that stopped before the end
        started = rec is not None or any(p.exists() for p in (*stage.cache, *stage.products))
        return StageState(stage, "started" if started else "pending", rec)
    recorded = rec.get("products", {})
    for p in stage.products:
        if not p.exists() or (check_digests and recorded.get(str(p)) != digest(p)):
            return StageState(stage, "stale", rec)
    return StageState(stage, "done" if all(p.exists() for p in stage.cache) else "done, cache gone", rec)


# ----------------------------------------------------------------------------- running


class _LoadSampler:
    """The 1-minute load average, sampled every ``every_s`` while a stage runs."""

    def __init__(self, every_s: float = 30.0):
        self.samples = [os.getloadavg()[0]]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(every_s,), daemon=True)

    def _run(self, every_s):
        while not self._stop.wait(every_s):
            self.samples.append(os.getloadavg()[0])

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self.samples.append(os.getloadavg()[0])


def _safe_jax(argv: Sequence[str]) -> list[str]:
    return [sys.executable, "-m", "safe_jax.commands.main", *argv]


def run_stage(stage: Stage, products: Path, *, all_stages: Sequence[Stage], log=print) -> dict:
    """Run ``stage``'s commands (each resumes), then record its products' digests and this run's cost."""
    missing = [p for p in stage.inputs if not p.exists()]
    if missing:
        makers = sorted({m.name for p in missing if (m := producer(p, all_stages)) is not None})
        raise PipelineError(f"{stage.name} needs {', '.join(map(str, missing))}, which this machine does not have: "
                            f"run `--run {' '.join(makers)}` first")
    rec = read_record(products, stage) or {"stage": stage.name, "runs": []}
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    t0 = time.perf_counter()
    rc = 0
    with _LoadSampler() as load:
        for argv in stage.commands:
            log(f"[{stage.name}] safe-jax {' '.join(argv)}")
            rc = subprocess.run(_safe_jax(argv), check=False).returncode
            if rc != 0:
                break
    run = {"started": started, "wall_s": round(time.perf_counter() - t0, 1), "rc": rc,
           "load_1m": {"start": round(load.samples[0], 2), "mean": round(sum(load.samples) / len(load.samples), 2),
                       "max": round(max(load.samples), 2), "end": round(load.samples[-1], 2)},
           "cpus": os.cpu_count(), "host": os.uname().nodename}
    rec["runs"].append(run)
    if rc == 0:
        rec["commands"] = [["safe-jax", *argv] for argv in stage.commands]
        rec["products"] = {str(p): digest(p) for p in stage.products}
        rec["cache"] = {str(p): digest(p) for p in stage.cache}  # what a rebuilt cache can be compared with
    path = record_path(products, stage)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic.write_text(path, json.dumps(rec, indent=1) + "\n")
    if rc != 0:
        raise PipelineError(f"{stage.name}: `safe-jax {' '.join(argv)}` exited {rc}; rerun the stage to resume "
                            f"(its runs so far: {path})")
    return rec


@contextlib.contextmanager
def one_stage_at_a_time(cache: Path):
    cache.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(output_lock.holding(cache / "pipeline"))
        except OutputBusyError as e:  # only the lock's own refusal: a stage's failure stays its own error
            raise PipelineError(f"another pipeline stage is running on {cache} ({e})") from None
        yield


def next_pending(states: Sequence[StageState]) -> Stage | None:
    """The first stage not done whose inputs exist, or the done stage whose lost cache it needs first."""
    all_stages = [s.stage for s in states]
    by_name = {s.stage.name: s for s in states}
    for s in states:
        if s.state.startswith("done"):
            continue
        missing = [p for p in s.stage.inputs if not p.exists()]
        if not missing:
            return s.stage
        makers = [producer(p, all_stages) for p in missing]
        if all(m is not None and by_name[m.name].state == "done, cache gone" for m in makers):
            return makers[0]
    return None


def status_markdown(states: Sequence[StageState]) -> str:
    lines = ["| stage | state | wall | load (1-min mean / max) | products |", "|---|---|---|---|---|"]
    for s in states:
        runs = (s.record or {}).get("runs", [])
        wall = f"{s.wall_s / 60:.1f} min ({len(runs)} run{'s' * (len(runs) != 1)})" if runs else "–"
        loads = [r["load_1m"] for r in runs]  # a run recorded by hand may have only its start and end
        load = (f"{sum(x.get('mean', (x['start'] + x['end']) / 2) for x in loads) / len(loads):.2f} / "
                f"{max(x.get('max', max(x['start'], x['end'])) for x in loads):.2f}") if runs else "–"
        made = ", ".join(str(p) for p in s.stage.products) or "–"
        state = s.state
        if s.state == "started" and (n := s.stage.episodes_stored()) is not None:
            state += f" ({n} of {s.stage.episodes} episodes)"
        lines.append(f"| {s.stage.name} | {state} | {wall} | {load} | {made} |")
    nxt = next_pending(states)
    by_name = {s.stage.name: s for s in states}
    if nxt is None:
        lines.append("\nevery stage is done" if all(s.state == "done" for s in states)
                     else "\nno stage can run now: each one left needs a stage that is not done")
    else:
        # only a finished stage's wall time measures a whole stage (a stopped one's runs cover part of it), and
        # only one of the same command on the same suite or search arm (another kind's counts)
        measured = [s for s in states if _family(s.stage.name) == _family(nxt.name) and s.wall_s
                    and s.state.startswith("done")]
        cost = (f"{measured[0].wall_s / 60:.0f} min, as {measured[0].stage.name} measured" if measured
                else f"about {nxt.estimate_min:.0f} min (earlier runs of the same commands)" if nxt.estimate_min
                else "not measured yet")
        if (so_far := by_name[nxt.name].wall_s) and not by_name[nxt.name].state.startswith("done"):
            # a rollout stage's episodes are products (committed); other stages resume from the cache
            kept = "its products, which a rerun resumes from" if any(p.is_dir() for p in nxt.products) \
                else "this machine's cache, if it is still there"
            cost += f"; {so_far / 60:.0f} min run so far, kept in {kept}"
        lines.append(f"\nnext: {nxt.name} ({cost}):")
        lines += [f"  safe-jax {' '.join(argv)}" for argv in nxt.commands]
    return "\n".join(lines)


def _family(name: str) -> tuple[str, str]:
    """A stage's command and what it runs on (``rollouts:KIND:SUITE`` -> rollouts, SUITE; ``search:KIND:ARM``)."""
    parts = name.split(":")
    return parts[0], parts[-1]


def resolve(names: Sequence[str], all_stages: Sequence[Stage]) -> list[Stage]:
    by_name = {s.name: s for s in all_stages}
    unknown = [n for n in names if n not in by_name and n not in ("next", "all")]
    if unknown:
        raise ConfigError(f"unknown stage(s) {', '.join(unknown)}; the stages: {', '.join(by_name)}")
    return [by_name[n] for n in names if n in by_name]


# ----------------------------------------------------------------------------- command


@dataclasses.dataclass(frozen=True)
class Pipeline:
    """The organism v3 chain: print which stages are done (the default), or run stages."""

    run: tuple[str, ...] = ()
    """stages to run in order: names from the status table, 'next' (the next pending one) or 'all'"""
    cache: Path = dataclasses.field(default_factory=lambda: default_cache())
    """large intermediates (demos, full checkpoints, raw rollouts): kept outside the work tree"""
    products: Path = Path("organisms")
    """small products and the stage records, committed with the repository"""
    status: bool = False
    """print the status table (also after --run)"""


def default_cache() -> Path:
    return Path(os.environ.get("SAFE_JAX_CACHE") or Path.home() / ".cache" / "safe-jax") / "organism"


def _states(args: Pipeline) -> list[StageState]:
    return [state_of(s, args.products) for s in stages(args.cache, args.products)]


def run_named(args: Pipeline) -> None:
    """``--run``: each named stage, or the next pending one ('next'), or every pending one in order ('all')."""
    all_stages = stages(args.cache, args.products)
    named = {s.name: s for s in resolve(args.run, all_stages)}
    ran: set[str] = set()
    with one_stage_at_a_time(args.cache):
        for name in args.run:
            if name not in ("next", "all"):
                run_stage(named[name], args.products, all_stages=all_stages)
                continue
            while (stage := next_pending(_states(args))) is not None:
                if stage.name in ran:  # it ran and is still not done: its record says why
                    raise PipelineError(f"{stage.name} ran but is not done; see {record_path(args.products, stage)}")
                ran.add(stage.name)
                run_stage(stage, args.products, all_stages=all_stages)
                if name == "next":
                    break


def main(argv: Sequence[str]) -> int:
    import tyro

    args = tyro.cli(Pipeline, args=list(argv), prog="safe-jax organism pipeline")
    if args.run:
        run_named(args)
    if args.status or not args.run:
        print(status_markdown(_states(args)))
        if (pid := output_lock.live_holder(args.cache / "pipeline")) is not None:
            print(f"a stage is running now (pid {pid}); its outputs above are partial until it finishes")
    return 0
