"""``safe-jax evaluate``: the paper's protocol (train per task split, mean ± std over splits) into
metrics.json, table.md and plots; or, with ``--detector``, one checkpoint on a store."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from safe_jax import evaluate


@dataclasses.dataclass(frozen=True)
class Evaluate:
    """Evaluate under the paper's protocol (train per split seed) and write metrics.json,
    table.md and PNG plots; or, with --detector, evaluate one checkpoint."""

    store: Path | None = None
    """the rollout store (required unless --show-preset)"""
    out: Path = Path("runs/evaluate")
    feature: str | None = None
    methods: Literal["safe", "all"] = "safe"
    """'all' adds every baseline of the paper's Table 1"""
    detector: Path | None = None
    """evaluate this checkpoint instead of training (the protocol options are then unused)"""
    baselines_as: Literal["paper", "official"] = "paper"
    """with --methods all: 'official' runs the authors' code's variants where implemented (docs/fidelity.md)"""
    show_preset: bool = False
    """print --preset's search space (and, with --store, which of its features the store has) and exit"""
    protocol: Annotated[evaluate.ProtocolConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=evaluate.ProtocolConfig)


def run_evaluation(batch, out: Path, pcfg: evaluate.ProtocolConfig, *, baselines: bool, store_name: str,
                   features: dict | None = None, baselines_as: str = "paper"):
    """SAFE under ``pcfg`` (and, with ``baselines``, every Table 1 baseline on the same splits) into ``out``.
    ``features`` ({name: batch}, same episodes as ``batch``) are what a preset searches."""
    from safe_jax import report

    results = evaluate.run_protocol(features or batch, pcfg)
    extra = _baseline_rows(batch, pcfg.seeds, pcfg.alpha, out, pcfg.split_rule, baselines_as) if baselines else None
    payload = report.write_report(out, results, batch, alpha=pcfg.alpha, store=store_name, extra_rows=extra)
    print((out / "table.md").read_text())
    print(f"wrote {out}/metrics.json, table.md and {len(payload['plots'])} plots")
    return payload


def _baseline_rows(batch, seeds, alpha: float, out: Path, split_rule: str = "paper", flavour: str = "paper"):
    """Every Table 1 baseline under the same splits; their own report goes to ``out/baselines``."""
    from safe_jax.baselines import harness, registry

    results = harness.run_baselines(batch, seeds=tuple(seeds), methods="all", alpha=alpha, split_rule=split_rule,
                                    options=registry.BaselineOptions(flavour=flavour))
    harness.save_report(results, out / "baselines")
    return harness.report_rows(results, alpha)


def baseline_extras(store: Path) -> tuple[str, ...]:
    """The optional per-step arrays every episode of the store has (what the baselines can use)."""
    from safe_jax.baselines.loading import extras_in_every_episode

    return tuple(extras_in_every_episode(store))


def run(a: Evaluate):
    from safe_jax import presets
    from safe_jax.errors import ConfigError
    from safe_jax.store import available_features, load_rollouts

    if a.show_preset:
        if a.protocol.preset is None:
            raise ConfigError(f"--show-preset needs --preset NAME (one of {', '.join(presets.PRESETS)})")
        have = available_features(a.store) if a.store is not None else None
        text = presets.describe(presets.get(a.protocol.preset), have)
        print(text)
        return text
    if a.store is None:
        raise ConfigError("--store is required (the rollout store to evaluate)")
    if a.detector is not None:
        return _evaluate_checkpoint(a)
    extras = baseline_extras(a.store) if a.methods == "all" else ()
    features = None
    if a.protocol.preset is not None:
        have = available_features(a.store)
        wanted = [f for f in presets.get(a.protocol.preset).features() if f in have]
        if not wanted:
            raise ConfigError(f"preset {a.protocol.preset}: the store has none of its features; it has {have}")
        features = {f: load_rollouts(a.store, f) for f in wanted}
    batch = load_rollouts(a.store, a.feature if features is None else next(iter(features)), extras=extras)
    return run_evaluation(batch, a.out, a.protocol, baselines=a.methods == "all", store_name=str(a.store),
                          features=features, baselines_as=a.baselines_as)


def _evaluate_checkpoint(a: Evaluate) -> dict:
    from safe_jax import atomic, checkpoint, metrics, plots, splits
    from safe_jax.store import load_rollouts

    det = checkpoint.load_detector(a.detector)
    batch = load_rollouts(a.store, det.feature_name)
    if batch.dim != det.feature_dim:
        raise checkpoint.CheckpointError(f"store feature dim {batch.dim} != detector's {det.feature_dim}")
    parts = {"all": np.arange(batch.num)}
    sp = splits.recorded_split(batch.task_ids, det.meta.get("split")) if str(a.store) == det.meta.get("store") else None
    if sp is not None:
        parts = {"seen": sp.eval_seen, "unseen": sp.eval_unseen}
    horizon = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    out = {"detector": str(a.detector), "store": str(a.store), "alpha": det.alpha}
    band = det.band()
    a.out.mkdir(parents=True, exist_ok=True)
    for name, rows in parts.items():
        sub = batch.subset(rows)
        s = evaluate.detector_scores(det.config, det.params, batch, rows)
        cp = metrics.cp_metrics(s, sub.mask, sub.lengths, sub.labels, band[None])
        res = {
            "auc": float(metrics.auc_at_task_horizon(s, sub.mask, sub.labels, horizon[rows])),
            "auc_full": float(metrics.roc_auc(metrics.max_score_until(s, sub.mask), sub.labels)),
            **{k: float(v[0]) for k, v in cp.items()},
        }
        # A part with one outcome only (e.g. a store of failures, to measure TPR) is legitimate, but
        # ROC-AUC and the rates of the missing class are undefined: null with the reason, never NaN
        # (which is not JSON either).
        n_fail = int(sub.labels.sum())
        if n_fail in (0, sub.num):
            missing = ("tnr", "fpr") if n_fail else ("tpr", "t_det")
            res.update(dict.fromkeys(("auc", "auc_full", "bal_acc", *missing)))
            res["undefined"] = (f"{name}: only {'failures' if n_fail else 'successes'} ({sub.num} rollouts): "
                                f"ROC-AUC, bal-acc and {'/'.join(missing)} are undefined")
        out[name] = {k: (v if not isinstance(v, float) or np.isfinite(v) else None) for k, v in res.items()}
        plots.score_curves(a.out / f"scores_{name}.png", s, sub.lengths, sub.labels, band, alpha=det.alpha,
                           title=f"{det.config.kind} detector on {name} rollouts")
    atomic.write_text(a.out / "metrics.json", json.dumps(out, indent=1, allow_nan=False))
    print(json.dumps(out, indent=1))
    return out


def main(argv: Sequence[str]):
    return run(tyro.cli(Evaluate, args=list(argv), prog="safe-jax evaluate"))
