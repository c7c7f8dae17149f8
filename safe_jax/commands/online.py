"""``safe-jax online``: replay a store's unseen-task episodes as deployment streams and compare the
static CP band with online calibration (safe_jax.method.online): per-episode and cumulative FPR on
successes, TPR, T-det, the table and a running-FPR plot."""

from __future__ import annotations

from collections.abc import Sequence
import csv
import dataclasses
import io
import json
from pathlib import Path

import numpy as np
import tyro

from safe_jax.commands.output_targets import check_output_file, check_report_dir
from safe_jax.evaluation import evaluate, online_replay, splits
from safe_jax.method import checkpoint, conformal
from safe_jax.reports import online_report
from safe_jax.rollouts.store import StoreError, load_rollouts
from safe_jax.shared import atomic, checks
from safe_jax.shared.errors import ConfigError

DEFAULT_METHOD = "quantile"  # chosen on the shifted synthetic streams (benchmarks/online_evidence.sh, docs/online.md)


@dataclasses.dataclass(frozen=True)
class Online:
    """Replay a store as deployment streams: static vs online conformal calibration."""

    detector: tuple[Path, ...]
    """detector checkpoint(s) from `safe-jax train`, one per task split; each streams its split's unseen tasks"""
    store: tuple[Path, ...]
    """the rollout store the detectors were trained on (its eval-seen successes give the starting band):
    one for all detectors, or one per detector"""
    out: Path
    """output directory (episodes.csv, summary.json, table.md, running_fpr.png)"""
    alphas: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2)
    """target false-alarm rates (each must be in the checkpoints' calibrated grid)"""
    shuffles: int = 4
    """seeded shuffled stream orders, besides the collection order"""
    order_seed: int = 0
    gamma_aci: float = 0.2
    """ACI step size of α_k"""
    gamma_quantile: float = 0.5
    """quantile-tracking step size of w (units of the band's width h)"""
    band_only: bool = False
    """start from the checkpoint's band alone (μ = 0, h = band), as a server without calibration rollouts
    would: only quantile tracking runs, and --gamma-quantile is then in units of the whole band"""
    plot: Path | None = None
    """where to write the running-FPR plot (default: OUT/running_fpr.png)"""
    overwrite: bool = False
    """write into a non-empty --out (its files of the same names are replaced)"""

    def __post_init__(self):
        if not self.detector:
            raise ConfigError("--detector: give at least one checkpoint")
        if len(self.store) not in (1, len(self.detector)):
            raise ConfigError(f"--store: give one store or one per detector ({len(self.detector)}), "
                              f"got {len(self.store)}")
        checks.alphas(self.alphas)
        checks.at_least(self.shuffles, 0, name="--shuffles")
        checks.seed(self.order_seed, name="--order-seed")
        for name, g in (("--gamma-aci", self.gamma_aci), ("--gamma-quantile", self.gamma_quantile)):
            if not isinstance(g, int | float) or not 0.0 <= float(g) < 10.0:
                raise ConfigError(f"{name} must be a number in [0, 10), got {g}")


def run(a: Online) -> dict:
    check_report_dir(a.out)
    if a.plot is not None:
        check_output_file(a.plot, option="--plot")
    if a.out.exists() and (not a.out.is_dir() or any(a.out.iterdir())) and not a.overwrite:
        raise ConfigError(f"--out {a.out} exists and is not empty; pass --overwrite to write into it")
    dets = [checkpoint.load_detector(d) for d in a.detector]
    names = {d.feature_name for d in dets}
    if len(names) != 1:
        raise ConfigError(f"--detector: the checkpoints expect different features {sorted(names)}")
    feature = names.pop()
    stores = a.store * len(dets) if len(a.store) == 1 else a.store
    batches = {p: load_rollouts(p, feature) for p in dict.fromkeys(stores)}
    per_split, rows_csv, splits_json = [], [], []
    for path, det, store_path in zip(a.detector, dets, stores, strict=True):
        batch = det.fitting(batches[store_path], store_path)
        T = batch.features.shape[1]
        split = splits.recorded_split(batch.task_ids, det.meta.get("split"))
        if split is None or det.bands is None:
            raise checkpoint.CheckpointError(f"{path}: no task split or CP band recorded (use safe-jax train)")
        idx = [conformal.calibrated_alpha(det.alphas, x) for x in a.alphas]
        calib = split.eval_seen[batch.labels[split.eval_seen] == 0]
        stream = split.eval_unseen
        sub = batch.subset(stream)
        if (only := sub.only_outcome()) is not None:
            raise StoreError(f"{path}: the unseen-task stream of split {split.seed} has only {only}; "
                             "FPR and TPR both need both")
        s_cal = evaluate.detector_scores(det.config, det.params, batch, calib)
        s = evaluate.detector_scores(det.config, det.params, batch, stream)
        orders = online_replay.stream_orders([m.get("finished_at") for m in sub.meta] if sub.meta else [None] * len(
            stream), a.shuffles, a.order_seed)
        methods = online_replay.method_configs(a.gamma_aci, a.gamma_quantile, len(np.unique(sub.task_ids)))
        res = online_replay.replay_scores(s_cal, batch.lengths[calib], s, sub.mask, sub.lengths, sub.labels,
                                          sub.task_ids, a.alphas, orders, methods, length=T,
                                          reference_bands=det.bands[idx], band_only=a.band_only)
        per_split.append(res)
        splits_json.append({"detector": str(path), "store": str(store_path), "split": split.to_json(),
                            "n_calibration": int(calib.size), "n_stream": int(stream.size),
                            "stream_failures": int(sub.labels.sum())})
        for m, r in res.items():
            for i, alpha in enumerate(a.alphas):
                for o, order in enumerate(orders):
                    for pos, row in enumerate(order):
                        rows_csv.append([split.seed, alpha, m, o, pos, sub.keys[row] if sub.keys else int(row),
                                         int(sub.task_ids[row]), int(sub.labels[row]), int(r.first[i, o, pos]),
                                         float(r.w[i, o, pos]), float(r.running_fpr[i, o, pos])])
    combined = online_replay.combine(per_split)
    store_names = ", ".join(map(str, batches))
    note = (f"{len(dets)} split(s) × {a.shuffles + 1} orders (collection order + {a.shuffles} shuffles); "
            f"γ_aci={a.gamma_aci:g}, γ_quantile={a.gamma_quantile:g}{' (band-only)' if a.band_only else ''}; "
            f"store {store_names}")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["split", "alpha", "method", "order", "position", "episode", "task", "label", "first_flag", "w",
                "running_fpr"])
    w.writerows(rows_csv)
    atomic.write_text(a.out / "episodes.csv", buf.getvalue())
    summary = {**online_replay.to_json(combined, a.alphas), "splits": splits_json, "note": note,
               "default_method": DEFAULT_METHOD}
    atomic.write_text(a.out / "summary.json", json.dumps(summary, indent=2, allow_nan=True))
    atomic.write_text(a.out / "table.md", online_report.table(combined, a.alphas, note=note))
    plot = a.plot or a.out / "running_fpr.png"
    online_report.plot_running_fpr(plot, per_split, a.alphas, list(combined),
                                   title=f"online calibration, streams of {store_names}", note=note)
    print(online_report.table(combined, a.alphas, note=note))
    print(f"wrote {a.out}/{{episodes.csv,summary.json,table.md}} and {plot}")
    return summary


def main(argv: Sequence[str]) -> dict:
    return run(tyro.cli(Online, args=list(argv), prog="safe-jax online"))
