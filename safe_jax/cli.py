"""`safe-jax`: train, calibrate and evaluate SAFE detectors; `demo` runs the whole path.

The simulator / openpi commands (`serve`, `collect`, `merge`, `organism`) live in their own
packages and are imported only when asked for, so the core CLI needs neither openpi nor LIBERO.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import sys
import time
from pathlib import Path
from typing import Literal

import numpy as np
import tyro

# Subcommands owned by other packages: name -> "module:function(argv)".
LAZY_COMMANDS = {
    "serve": ("openpi_hooks.serve", "main", "the openpi extra: pip install 'safe-jax[openpi]' plus openpi"),
    "collect": ("libero_runner.cli", "collect_main", "the libero extra: pip install 'safe-jax[libero]'"),
    "merge": ("libero_runner.cli", "merge_main", "the libero extra"),
    "organism": ("libero_runner.organism.cli", "main", "the openpi and libero extras"),
    # pure safe_jax, but with its own tyro CLI (every baseline grid over a store)
    "baselines": ("safe_jax.baselines.cli", "main", "nothing beyond safe_jax"),
}


@dataclasses.dataclass(frozen=True)
class Train:
    """Train a detector on one task split (grid search on eval-seen ROC-AUC), calibrate its CP
    band on eval-seen successes, and save an orbax checkpoint."""

    store: Path
    """rollout store directory"""
    out: Path
    """checkpoint directory to write"""
    feature: str | None = None
    """feature name in the store (default: the store's only feature)"""
    model: Literal["mlp", "lstm"] = "mlp"
    seed: int = 0
    """task-split seed (30% of tasks unseen)"""
    lrs: tuple[float, ...] = (1e-4, 3e-4, 1e-3)
    l2s: tuple[float, ...] = (1e-3, 1e-2, 1e-1)
    epochs: int = 1000
    alpha: float = 0.15
    """CP significance level the monitor will use"""


@dataclasses.dataclass(frozen=True)
class Calibrate:
    """(Re)calibrate a checkpoint's CP bands on successful rollouts."""

    detector: Path
    store: Path
    alpha: float | None = None
    """operating α to store (default: keep the checkpoint's)"""
    all_successes: bool = False
    """use every successful rollout of the store (e.g. fresh deployment data) instead of the
    checkpoint's eval-seen split"""


@dataclasses.dataclass(frozen=True)
class Evaluate:
    """Evaluate under the paper's protocol (train per split seed) and write metrics.json,
    table.md and PNG plots; or, with --detector, evaluate one checkpoint."""

    store: Path
    out: Path = Path("runs/evaluate")
    feature: str | None = None
    models: tuple[Literal["mlp", "lstm"], ...] = ("mlp", "lstm")
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: Literal["safe", "all"] = "safe"
    """'all' adds every baseline of the paper's Table 1"""
    lrs: tuple[float, ...] = (1e-4, 3e-4, 1e-3)
    l2s: tuple[float, ...] = (1e-3, 1e-2, 1e-1)
    epochs: int = 1000
    lstm_epochs: int | None = None
    """SAFE-LSTM's epochs if different (its recurrence dominates CPU time)"""
    alpha: float = 0.15
    detector: Path | None = None


@dataclasses.dataclass(frozen=True)
class Demo:
    """Train, calibrate and evaluate SAFE on the embedded default data in a few minutes."""

    out: Path = Path("runs/demo")
    seeds: tuple[int, ...] = (0, 1, 2)
    models: tuple[Literal["mlp", "lstm"], ...] = ("mlp", "lstm")
    epochs: int = 300
    """fewer than the paper's 1000 so the demo fits minutes on 2 CPU cores"""
    lstm_epochs: int = 60
    """SAFE-LSTM's recurrence dominates CPU time; it converges in far fewer epochs here"""
    lrs: tuple[float, ...] = (1e-3, 3e-3)
    l2s: tuple[float, ...] = (1e-2,)
    baselines: bool = True
    data: Path | None = None
    """rollout store to use instead of the embedded default"""


def _load(store: Path, feature: str | None, extras=()):
    from safe_jax.store import load_rollouts

    return load_rollouts(store, feature, extras=extras)


def _protocol(models, seeds, lrs, l2s, epochs, alpha, lstm_epochs=None):
    from safe_jax import evaluate, training

    return evaluate.ProtocolConfig(
        models=tuple(models), seeds=tuple(seeds), grid=evaluate.SafeGrid(lrs=tuple(lrs), l2s=tuple(l2s)),
        train=training.TrainConfig(epochs=epochs), alpha=alpha, lstm_epochs=lstm_epochs,
    )


def cmd_train(a: Train) -> Path:
    from safe_jax import checkpoint, conformal, evaluate, splits

    batch = _load(a.store, a.feature)
    pcfg = _protocol((a.model,), (a.seed,), a.lrs, a.l2s, a.epochs, a.alpha)
    split = splits.task_split(batch.task_ids, a.seed)
    t0 = time.time()
    fit = evaluate.fit_and_select(batch, split, a.model, pcfg)
    ev = batch.subset(split.eval_seen)
    s = evaluate.detector_scores(fit.config, fit.params, batch, split.eval_seen)
    succ = ev.labels == 0
    bands = conformal.calibrate(s[succ], ev.lengths[succ], pcfg.alphas, length=batch.features.shape[1])
    meta = {"store": str(a.store), "split": split.to_json(), "chosen": fit.chosen,
            "eval_seen_auc": float(np.nanmax(fit.grid_auc_seen)), "train_seconds": time.time() - t0,
            "epochs": a.epochs}
    path = checkpoint.save_detector(a.out, fit.config, fit.params, feature_name=batch.feature_name, meta=meta,
                                    alphas=bands.alphas, bands=bands.upper, alpha=a.alpha)
    print(f"saved {a.model} detector to {path} (eval-seen ROC-AUC {meta['eval_seen_auc']:.3f}, chose {fit.chosen})")
    return path


def cmd_calibrate(a: Calibrate) -> Path:
    from safe_jax import checkpoint, conformal, evaluate, splits

    det = checkpoint.load_detector(a.detector)
    batch = _load(a.store, det.feature_name)
    if batch.dim != det.feature_dim:
        raise checkpoint.CheckpointError(f"store feature dim {batch.dim} != detector's {det.feature_dim}")
    if a.all_successes:
        rows = np.flatnonzero(batch.labels == 0)
    else:
        split_seed = (det.meta.get("split") or {}).get("seed")
        if split_seed is None:
            raise SystemExit("the checkpoint records no split; pass --all-successes")
        split = splits.task_split(batch.task_ids, split_seed)
        rows = split.eval_seen[batch.labels[split.eval_seen] == 0]
    s = evaluate.detector_scores(det.config, det.params, batch, rows)
    alphas = det.alphas if det.alphas is not None else np.asarray(evaluate.DEFAULT_ALPHAS)
    bands = conformal.calibrate(s, batch.lengths[rows], alphas, length=batch.features.shape[1])
    alpha = a.alpha if a.alpha is not None else det.alpha
    meta = dict(det.meta)
    meta["calibration"] = {"store": str(a.store), "n_successes": int(rows.size), "all_successes": a.all_successes}
    for k in ("format", "detector", "feature", "alpha", "alphas"):
        meta.pop(k, None)
    checkpoint.save_detector(a.detector, det.config, det.params, feature_name=det.feature_name, meta=meta,
                             alphas=bands.alphas, bands=bands.upper, alpha=alpha, overwrite=True)
    print(f"calibrated {a.detector} on {rows.size} successful rollouts (α={alpha})")
    return a.detector


def _baseline_rows(batch, seeds, alpha, out: Path):
    """Every Table 1 baseline under the same splits; their own report goes to ``out/baselines``."""
    from safe_jax.baselines import harness

    results = harness.run_baselines(batch, seeds=tuple(seeds), methods="all", alpha=alpha)
    harness.save_report(results, out / "baselines")
    return harness.report_rows(results, alpha)


def run_evaluation(batch, out: Path, *, models, seeds, lrs, l2s, epochs, alpha, baselines: bool, store_name: str,
                   lstm_epochs: int | None = None) -> dict:
    from safe_jax import evaluate, report

    pcfg = _protocol(models, seeds, lrs, l2s, epochs, alpha, lstm_epochs)
    results = evaluate.run_protocol(batch, pcfg)
    extra = _baseline_rows(batch, seeds, alpha, out) if baselines else None
    payload = report.write_report(out, results, batch, alpha=alpha, store=store_name, extra_rows=extra)
    print((out / "table.md").read_text())
    print(f"wrote {out}/metrics.json, table.md and {len(payload['plots'])} plots")
    return payload


def cmd_evaluate(a: Evaluate) -> dict:
    if a.detector is not None:
        return _evaluate_checkpoint(a)
    extras = _baseline_extras(a.store) if a.methods == "all" else ()
    batch = _load(a.store, a.feature, extras)
    return run_evaluation(batch, a.out, models=a.models, seeds=a.seeds, lrs=a.lrs, l2s=a.l2s, epochs=a.epochs,
                          alpha=a.alpha, baselines=a.methods == "all", store_name=str(a.store), lstm_epochs=a.lstm_epochs)


def _baseline_extras(store: Path) -> tuple[str, ...]:
    """The optional per-step arrays every episode of the store has (what the baselines can use)."""
    from safe_jax.baselines.cli import extras_in_every_episode

    return tuple(extras_in_every_episode(store))


def _evaluate_checkpoint(a: Evaluate) -> dict:
    from safe_jax import checkpoint, evaluate, metrics, plots, splits

    det = checkpoint.load_detector(a.detector)
    batch = _load(a.store, det.feature_name)
    if batch.dim != det.feature_dim:
        raise checkpoint.CheckpointError(f"store feature dim {batch.dim} != detector's {det.feature_dim}")
    split_seed = (det.meta.get("split") or {}).get("seed")
    parts = {"all": np.arange(batch.num)}
    if split_seed is not None and str(a.store) == det.meta.get("store"):
        sp = splits.task_split(batch.task_ids, split_seed)
        parts = {"seen": sp.eval_seen, "unseen": sp.eval_unseen}
    horizon = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    out = {"detector": str(a.detector), "store": str(a.store), "alpha": det.alpha}
    band = det.band()
    a.out.mkdir(parents=True, exist_ok=True)
    for name, rows in parts.items():
        sub = batch.subset(rows)
        s = evaluate.detector_scores(det.config, det.params, batch, rows)
        cp = metrics.cp_metrics(s, sub.mask, sub.lengths, sub.labels, band[None])
        out[name] = {
            "auc": float(metrics.auc_at_task_horizon(s, sub.mask, sub.labels, horizon[rows])),
            "auc_full": float(metrics.roc_auc(metrics.max_score_until(s, sub.mask), sub.labels)),
            **{k: float(v[0]) for k, v in cp.items()},
        }
        plots.score_curves(a.out / f"scores_{name}.png", s, sub.lengths, sub.labels, band, alpha=det.alpha,
                           title=f"{det.config.kind} detector on {name} rollouts")
    (a.out / "metrics.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out, indent=1))
    return out


def cmd_demo(a: Demo) -> dict:
    from safe_jax import synthetic

    if a.data is not None:
        store, name = a.data, str(a.data)
    else:
        store = embedded_default()
        name = _describe_embedded(store) if store else ""
        if store is None:
            store = a.out / "synthetic_store"
            synthetic.write_store(store)
            name = "embedded synthetic default (safe_jax.synthetic)"
    extras = _baseline_extras(store) if a.baselines else ()
    batch = _load(store, None, extras)
    return run_evaluation(batch, a.out, models=a.models, seeds=a.seeds, lrs=a.lrs, l2s=a.l2s, epochs=a.epochs,
                          alpha=0.15, baselines=a.baselines, store_name=name, lstm_epochs=a.lstm_epochs)


def embedded_default() -> Path | None:
    """A rollout store shipped inside the package (real LIBERO rollouts), if there is one."""
    p = Path(__file__).parent / "data" / "default_store"
    return p if (p / "episodes").is_dir() else None


def _describe_embedded(store: Path) -> str:
    """The first line of the store's ABOUT.md (what the data is), for every report made from it."""
    about = store / "ABOUT.md"
    first = about.read_text().strip().splitlines()[0].lstrip("# ").strip() if about.is_file() else ""
    return f"embedded default: {first}" if first else f"embedded default ({store})"


COMMANDS = {
    "train": (Train, cmd_train),
    "calibrate": (Calibrate, cmd_calibrate),
    "evaluate": (Evaluate, cmd_evaluate),
    "demo": (Demo, cmd_demo),
}


def main(argv: list[str] | None = None):
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in LAZY_COMMANDS:
        mod_name, fn_name, needs = LAZY_COMMANDS[argv[0]]
        try:
            mod = importlib.import_module(mod_name)
        except ImportError as e:
            raise SystemExit(f"`safe-jax {argv[0]}` needs {needs} ({e})") from e
        return getattr(mod, fn_name)(argv[1:])
    args = tyro.extras.subcommand_cli_from_dict({k: v[0] for k, v in COMMANDS.items()}, args=argv,
                                                description=__doc__)
    for _, (cls, fn) in COMMANDS.items():
        if isinstance(args, cls):
            return fn(args)
    raise SystemExit(f"unknown command {argv[:1]}")


def entry() -> int:
    """Console-script entry: run, and exit 0 (main's return value is for Python callers)."""
    main()
    return 0


if __name__ == "__main__":
    entry()
