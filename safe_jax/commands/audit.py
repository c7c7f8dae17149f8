"""``safe-jax audit``: is a deployment still the one its detector was calibrated on? The drift alarm and the
label-free success rate on a store of that deployment's episodes, against the true labels it holds.

    safe-jax audit --detector detectors/pi0_mlp --store rollouts/deployment --out runs/audit

The reference is the detector's calibration deployment: the eval-seen episodes of the store it was trained
on (recorded in the checkpoint), successes and failures, none of which it was trained on. Each episode's
statistic is its largest failure score ``max_t s_t`` (``--statistic max_score``): the band was calibrated
on the reference's successes, so a band-relative statistic of those episodes would not be exchangeable with
new ones; ``--statistic margin`` (``max_t s_t − δ_t``) therefore needs ``--reference-store``, a store of
the calibration deployment's episodes the band never saw. The stream is ``--store``'s episodes in the
order they finished (the detector's own store: its eval-unseen episodes); ``--orderings`` random orders
of the same episodes give the share that ever alarm. Writes audit.json, audit.png and reference.json: the
reference statistics and calibrated flag counts that ``safe-jax serve --drift-reference`` watches a live
deployment against.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import json
from pathlib import Path
from typing import Literal

import jax
import numpy as np
import tyro

from safe_jax.commands.output_targets import check_report_dir
from safe_jax.evaluation import drift_audit, evaluate, splits
from safe_jax.method import checkpoint, conformal, drift, drift_files
from safe_jax.method.monitor import Monitor
from safe_jax.rollouts.store import RolloutBatch, StoreError
from safe_jax.shared import atomic, checks
from safe_jax.shared.errors import ConfigError
from safe_jax.shared.json_types import to_json_types


@dataclasses.dataclass(frozen=True)
class Audit:
    """The drift alarm and the label-free success rate of a deployment store, against its true labels."""

    detector: Path
    store: Path
    """the deployment's rollout store (the detector's own store: its eval-unseen episodes)"""
    out: Path = Path("runs/audit")
    reference_store: Path | None = None
    """the calibration deployment's episodes the band never saw (default: the detector's eval-seen episodes)"""
    statistic: drift.Statistic = "max_score"
    deltas: tuple[float, ...] = (0.01, 0.05)
    """false-alarm levels: the martingale alarms at 1/δ"""
    orderings: int = 1000
    seed: int = 0
    alpha: float | None = None
    """the band's α for the flags (unset: the detector's)"""
    tasks: Literal["all", "seen", "unseen"] | None = None
    """which of the store's episodes are the stream, by the detector's recorded task split: 'seen' (fresh
    episodes of the tasks it was calibrated on: an in-distribution stream), 'unseen' or 'all' (default: 'unseen'
    on the detector's own store, whose seen tasks' episodes trained and calibrated it, 'all' elsewhere)"""

    def __post_init__(self):
        for d in self.deltas:
            checks.alpha(d, name="--deltas")
        checks.at_least(self.orderings, 1, name="--orderings")
        checks.seed(self.seed)
        if self.statistic == "margin" and self.reference_store is None:
            raise ConfigError("--statistic margin needs --reference-store: the detector's eval-seen successes "
                              "calibrated its band, so their margins are not exchangeable with new episodes'")


def _statistic(a: Audit, det, batch: RolloutBatch, rows: np.ndarray, band: np.ndarray):
    """Per episode of ``rows``: the statistic, whether the monitor flagged it under the band, its label."""
    sub = batch.subset(rows)
    s = np.asarray(evaluate.detector_scores(det.config, det.params, batch, rows))
    first = np.asarray(conformal.first_flag(s, sub.mask, band, rule=conformal.MONITOR_FLAG_RULE))
    stat = (drift.episode_margin(s, sub.mask, band) if a.statistic == "margin"
            else np.max(np.where(sub.mask, s, -np.inf), axis=-1))
    return np.asarray(stat, np.float64), first >= 0, sub.labels.astype(bool), sub


def _stream_rows(a: Audit, det, batch: RolloutBatch, *, own: bool) -> np.ndarray:
    """The rows of ``batch`` that form the deployment stream under ``--tasks``."""
    which = a.tasks or ("unseen" if own else "all")
    if which == "all":
        return np.arange(batch.num)
    if own and which == "seen":
        raise ConfigError(f"--tasks seen on {a.store}, the detector's own store: its seen tasks' episodes trained "
                          "and calibrated it; audit fresh episodes of those tasks (another store)")
    recorded = det.meta.get("split")
    split = splits.recorded_split(batch.task_ids, recorded) if own else None
    if not recorded or "seen_tasks" not in recorded or (own and split is None):
        raise checkpoint.CheckpointError(f"{a.detector}: no task split recorded (use safe-jax train)")
    return split.eval_unseen if own else np.flatnonzero(np.isin(batch.task_ids, recorded[f"{which}_tasks"]))


def _rate(x: float | None) -> str:
    return "–" if x is None else f"{x:.3f}"


def run(a: Audit) -> dict:
    check_report_dir(a.out)
    det = checkpoint.load_detector(a.detector)
    alpha = det.alpha if a.alpha is None else a.alpha
    if det.bands is None:
        raise checkpoint.CheckpointError(f"{a.detector}: no CP band recorded (use safe-jax train or calibrate)")
    band = det.bands[conformal.calibrated_alpha(det.alphas, alpha, name="--alpha")]
    home = det.meta.get("store")
    if a.reference_store is not None:
        ref_batch = checkpoint.rollouts_for(det, a.reference_store)
        ref_rows = np.arange(ref_batch.num)
    else:
        if home is None or not Path(home).exists():
            raise ConfigError(f"{a.detector} does not name a store it was trained on that exists here ({home}); "
                              "pass --reference-store")
        ref_batch = checkpoint.rollouts_for(det, home)
        split = splits.recorded_split(ref_batch.task_ids, det.meta.get("split"))
        if split is None:
            raise checkpoint.CheckpointError(f"{a.detector}: no task split recorded (use safe-jax train)")
        ref_rows = split.eval_seen
    batch = checkpoint.rollouts_for(det, a.store)
    stream_rows = _stream_rows(a, det, batch, own=home is not None and Path(a.store).resolve() == Path(home).resolve())
    if len(stream_rows) == 0:
        raise StoreError(f"{a.store}: no episodes to audit")
    ref_z, ref_flag, ref_fail, _ = _statistic(a, det, ref_batch, ref_rows, band)
    z, flagged, failed, sub = _statistic(a, det, batch, stream_rows, band)
    finished = [m.get("finished_at") for m in sub.meta] if sub.meta else []
    order = (np.argsort(np.asarray(finished, dtype=object), kind="stable")
             if finished and all(f is not None for f in finished) else np.arange(len(z)))
    p = drift.conformal_pvalues(ref_z, z[order], jax.random.key(a.seed))
    log_m, log_sr = np.asarray(drift.power_mixture(p)), np.asarray(drift.shiryaev_roberts(p))
    rates = drift_audit.alarm_rates(ref_z, z, deltas=a.deltas, num_orderings=a.orderings, seed=a.seed)
    sr = drift.success_rate_estimate(int(flagged.sum()), len(z), int((ref_flag & ref_fail).sum()),
                                     int(ref_fail.sum()), int((ref_flag & ~ref_fail).sum()), int((~ref_fail).sum()))
    first_alarm = {str(d): int(i) if (i := int(drift.first_crossing(log_m, 1 / d))) >= 0 else None
                   for d in a.deltas}
    out = {
        "detector": str(a.detector), "store": str(a.store), "statistic": a.statistic, "alpha": alpha,
        "reference": {"store": str(a.reference_store or home), "episodes": len(ref_z)},
        "stream": {"episodes": len(z), "tasks": a.tasks or "default",
                   "order": "finished_at" if finished else "store order",
                   "keys": [sub.keys[i] for i in order] if sub.keys else None,
                   # per episode in that order: what the evidence tables recompute from (drift_evidence)
                   "statistic": z[order].tolist(), "flagged": flagged[order].tolist(),
                   "failed": failed[order].tolist()},
        "martingale": {"log_path": log_m.tolist(), "first_alarm": first_alarm},
        "shiryaev_roberts": {"log_path": log_sr.tolist()},
        "orderings": {"n": a.orderings, "seed": a.seed, "deltas": list(rates.deltas),
                      "share_alarmed": list(rates.share),
                      "delay_median_q25_q75": [rates.delay(i) for i in range(len(rates.deltas))]},
        "success_rate": {**dataclasses.asdict(sr), "true": float(1 - failed.mean()) if len(z) else None},
    }
    atomic.write_text(a.out / "audit.json", json.dumps(to_json_types(out, nan_as_null=True), indent=1))
    reference = drift_files.DriftReference(
        statistic=a.statistic, values=tuple(float(np.float32(v)) for v in ref_z),
        counts=drift_files.CalibrationCounts(tp=int((ref_flag & ref_fail).sum()), failures=int(ref_fail.sum()),
                                             fp=int((ref_flag & ~ref_fail).sum()), successes=int((~ref_fail).sum())),
        detector=drift_files.DetectorIdentity.of(Monitor.from_detector(det, alpha=alpha, source=str(a.detector))),
        source=str(a.reference_store or home))
    drift_files.save_reference(a.out / drift_files.REFERENCE_NAME, reference)
    _plot(a.out / "audit.png", log_m, log_sr, failed[order], a.deltas, title=f"{a.store}")
    print(f"audit: {len(z)} episodes against {len(ref_z)} reference ones; martingale first alarm "
          f"{first_alarm}; alarmed orderings {dict(zip(map(str, rates.deltas), rates.share, strict=True))}; "
          f"success rate {sr.estimate:.3f} [{sr.low:.3f}, {sr.high:.3f}] (true {_rate(out['success_rate']['true'])})"
          + (f" ({sr.undefined})" if sr.undefined else "")
          + f"; wrote {a.out}/audit.json, audit.png and {drift_files.REFERENCE_NAME} (serve --drift-reference)")
    return out


def _plot(path: Path, log_m, log_sr, failed, deltas, *, title: str) -> None:
    from safe_jax.reports.plots import plt, save_png

    fig, ax = plt.subplots(figsize=(7, 3.8))
    n = np.arange(1, len(log_m) + 1)
    ax.plot(n, log_m / np.log(10), lw=1.6, label="power-mixture martingale $M_n$")
    ax.plot(n, log_sr / np.log(10), lw=1.0, color="0.5", label="Shiryaev–Roberts $R_n$")
    for d in deltas:
        ax.axhline(np.log10(1 / d), ls="--", lw=1, color="tab:red")
        ax.text(n[-1] if len(n) else 1, np.log10(1 / d), f" 1/δ, δ={d:g}", va="bottom", ha="right", fontsize=7)
    ax.scatter(n[failed], np.full(int(failed.sum()), ax.get_ylim()[0]), marker="|", color="tab:red", s=40,
               label="failed episode (true label)")
    ax.set_xlabel("deployment episode (order finished)")
    ax.set_ylabel("log10")
    ax.set_title(f"drift audit: {title}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    save_png(fig, path)


def main(argv: Sequence[str]) -> dict:
    return run(tyro.cli(Audit, args=list(argv), prog="safe-jax audit"))
