"""``safe-jax evaluate``: the paper's protocol (train per task split, mean ± std over splits) into
metrics.json, table.md and plots; or, with ``--detector``, one checkpoint on a store. With
``--shift-stores``, also the three evaluation axes (:mod:`safe_jax.evaluation.axes`: unseen tasks, seen tasks
under unseen perturbations, both) into axes.json, axes.md and axes.png."""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from safe_jax.baselines import harness, registry
from safe_jax.baselines.loading import extras_in_every_episode
from safe_jax.commands.output_targets import check_report_dir
from safe_jax.evaluation import axes, evaluate, metrics, presets, search_backend, splits
from safe_jax.evaluation.axes_input import AxesError, shifted_rollouts
from safe_jax.evaluation.measure_options import MeasureOptions
from safe_jax.evaluation.protocol_config import ProtocolConfig
from safe_jax.method import checkpoint
from safe_jax.reports import axes_report, baselines_report, evaluation_report, plots
from safe_jax.rollouts.store import available_features, load_rollouts
from safe_jax.shared import atomic
from safe_jax.shared.errors import ConfigError
from safe_jax.shared.json_types import to_json_types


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
    search_dir: Path | None = None
    """keep each finished (seed, feature, model) unit of SAFE's search here and load it instead of training it
    again, so an interrupted evaluate resumes where it stopped (default: OUT/search; a unit is reused only for
    the same rollouts, split, configs and library versions)"""
    backend: search_backend.SearchBackend = "local"
    """where SAFE's search units train: 'local' (this process) or 'ray' (one Ray task per unit; the same
    result; the units stay on this machine's --search-dir)"""
    ray_address: str | None = None
    """--backend ray: a running cluster ('auto', or host:port); unset: Ray is started on this machine"""
    shift_stores: tuple[Path, ...] = ()
    """rollout stores of perturbed variants of the base suite (same policy and feature; only read): also
    evaluate on the three axes (unseen tasks / seen tasks shifted / unseen tasks shifted) into axes.*"""
    protocol: Annotated[ProtocolConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=ProtocolConfig)

    def __post_init__(self):
        if self.backend not in search_backend.SEARCH_BACKENDS:
            raise ConfigError(f"--backend must be one of {', '.join(search_backend.SEARCH_BACKENDS)}, "
                              f"got {self.backend!r}")
        if self.ray_address is not None and self.backend != "ray":
            raise ConfigError("--ray-address needs --backend ray")


def run_evaluation(batch, out: Path, protocol_config: ProtocolConfig, *, baselines: bool, store_name: str,
                   features: dict | None = None, baselines_as: str = "paper", shifted: dict | None = None,
                   search_dir: Path | None = None, backend: search_backend.SearchBackend = "local",
                   ray_address: str | None = None):
    """SAFE under ``protocol_config`` (and, with ``baselines``, every Table 1 baseline on the same splits) into
    ``out``. ``features`` ({name: batch}, same episodes as ``batch``) are what a preset searches. ``shifted``
    ({feature: axes_input.ShiftedRollouts}): also the three axes (axes.json / axes.md / axes.png).
    ``search_dir``: where the search's finished units are kept and resumed from (none kept when None);
    ``backend``: where they train (:mod:`safe_jax.evaluation.search_backend`)."""
    with search_backend.runner(backend, address=ray_address) as run:
        results = evaluate.run_protocol(features or batch, protocol_config, search_dir=search_dir, run=run)
    extra, baseline_run, extra_tables = None, None, ""
    if baselines:
        extra_evals = None if shifted is None else [{f: rollouts.batch for f, rollouts in shifted.items()
                                                     if f == batch.feature_name}]
        baseline_run = _baseline_run(batch, out, protocol_config, baselines_as, extra_evals)
        extra = harness.report_rows(baseline_run)
        extra_tables = baselines_report.newer_metrics_table(baseline_run)
    payload = evaluation_report.write_report(out, results, batch, store=store_name, extra_rows=extra,
                                             extra_tables=extra_tables)
    print((out / "table.md").read_text())
    print(f"wrote {out}/metrics.json, table.md and {len(payload['plots'])} plots")
    if shifted is not None:
        payload = {**payload, "axes": write_axes(out, results, batch, shifted, protocol_config, baseline_run)}
    return payload


def write_axes(out: Path, results, batch, shifted: dict, protocol_config: ProtocolConfig,
               baseline_run) -> dict:
    """axes.json (NaN as null), axes.md and axes.png under ``out``; returns the JSON's dict."""
    res = axes.evaluate_axes(results, batch, shifted, protocol_config, baselines=baseline_run)
    paths = axes_report.save_axes(res, out)
    print(paths["table"].read_text())
    print(f"wrote {out}/axes.json, axes.md and axes.png")
    return res


def _baseline_run(batch, out: Path, protocol_config: ProtocolConfig, baselines_as: str = "paper",
                  extra_evals=None):
    """Every Table 1 baseline under the protocol's splits, α and seconds per call; their own report goes
    to ``out/baselines`` (``extra_evals``: also scored at each selected config, for the axes). Every row
    flags by SAFE's --flag-rule; the baselines' T-det keeps cp_metrics' default normalisation and end rule,
    whatever SAFE's --t-det-norm / --after-end."""
    measure = MeasureOptions(alpha=protocol_config.alpha, flag_rule=protocol_config.flag_rule,
                             seconds_per_call=protocol_config.seconds_per_call)
    results = harness.run_baselines(batch, seeds=tuple(protocol_config.seeds), methods="all", measure=measure,
                                    split_rule=protocol_config.split_rule,
                                    options=registry.BaselineOptions(baselines_as=baselines_as),
                                    extra_evals=extra_evals)
    baselines_report.save_report(results, out / "baselines")
    return results


def baseline_extras(store: Path) -> tuple[str, ...]:
    """The optional per-step arrays every episode of the store has (what the baselines can use)."""
    return tuple(extras_in_every_episode(store))


def run(a: Evaluate):
    if a.show_preset:
        if a.protocol.preset is None:
            raise ConfigError(f"--show-preset needs --preset NAME (one of {', '.join(presets.PRESETS)})")
        have = available_features(a.store) if a.store is not None else None
        text = presets.describe(presets.get(a.protocol.preset), have)
        print(text)
        return text
    if a.store is None:
        raise ConfigError("--store is required (the rollout store to evaluate)")
    check_report_dir(a.out)
    if a.detector is not None:
        if a.shift_stores:
            raise ConfigError("--shift-stores evaluates the protocol's detectors; it does not apply with --detector")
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
    shifted = None
    if a.shift_stores:  # checked and loaded before any training: a bad store costs seconds, not the run
        shifted = load_shifted(a.store, a.shift_stores, features or {batch.feature_name: batch}, extras)
    search_dir = a.out / "search" if a.search_dir is None else a.search_dir
    check_report_dir(search_dir, option="--search-dir")
    return run_evaluation(batch, a.out, a.protocol, baselines=a.methods == "all", store_name=str(a.store),
                          features=features, baselines_as=a.baselines_as, shifted=shifted, search_dir=search_dir,
                          backend=a.backend, ray_address=a.ray_address)


def load_shifted(base_store: Path, stores: Sequence[Path], base: dict, extras: Sequence[str]) -> dict:
    """{feature: axes_input.ShiftedRollouts} of ``stores`` for every feature of ``base`` ({feature: base batch});
    a store without the feature, without a base-task mapping, or the base store itself is one error line."""
    for s in stores:
        if Path(s).resolve() == Path(base_store).resolve():
            raise AxesError(f"shift store {s} is the base store: its rollouts are not shifted")
        have = available_features(s)
        for f in base:
            if f not in have:
                raise AxesError(f"shift store {s} has no feature {f!r} (the base store's); it has {have}")
    # the baselines' extras that every shift store has (a method needing another one is marked there)
    common = [k for k in extras if all(k in baseline_extras(s) for s in stores)]
    return {f: shifted_rollouts(b, {str(s): load_rollouts(s, f, extras=common) for s in stores})
            for f, b in base.items()}


def _evaluate_checkpoint(a: Evaluate) -> dict:
    det, batch = checkpoint.load_with_rollouts(a.detector, a.store)
    parts = {"all": np.arange(batch.num)}
    sp = splits.recorded_split(batch.task_ids, det.meta.get("split")) if str(a.store) == det.meta.get("store") else None
    if sp is not None:
        parts = {"seen": sp.eval_seen, "unseen": sp.eval_unseen}
    horizon = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    out = {"detector": str(a.detector), "store": str(a.store), "alpha": det.alpha}
    band = det.band()
    for name, rows in parts.items():
        sub = batch.subset(rows)
        s = evaluate.detector_scores(det.config, det.params, batch, rows)
        cp = metrics.cp_metrics(s, sub.mask, sub.lengths, sub.labels, band[None], rule=a.protocol.flag_rule)
        res = {
            "auc": float(metrics.auc_at_task_horizon(s, sub.mask, sub.labels, horizon[rows])),
            "auc_full": float(metrics.roc_auc(metrics.max_score_until(s, sub.mask), sub.labels)),
            **{k: float(v[0]) for k, v in cp.items()},
        }
        # A part with one outcome only (e.g. a store of failures, to measure TPR) is legitimate, but
        # ROC-AUC and the rates of the missing class are undefined: null with the reason, never NaN
        # (which is not JSON either).
        if (only := sub.only_outcome()) is not None:
            missing = metrics.undefined_with_one_outcome(only)
            res.update(dict.fromkeys(("auc", "auc_full", "bal_acc", *missing)))
            res["undefined"] = (f"{name}: only {only} ({sub.num} rollouts): "
                                f"ROC-AUC, bal-acc and {'/'.join(missing)} are undefined")
        out[name] = to_json_types(res, nan_as_null=True)
        plots.score_curves(a.out / f"scores_{name}.png", s, sub.lengths, sub.labels, band, alpha=det.alpha,
                           rule=a.protocol.flag_rule, title=f"{det.config.kind} detector on {name} rollouts")
    atomic.write_text(a.out / "metrics.json", json.dumps(out, indent=1, allow_nan=False))
    print(json.dumps(out, indent=1))
    return out


def main(argv: Sequence[str]):
    return run(tyro.cli(Evaluate, args=list(argv), prog="safe-jax evaluate"))
