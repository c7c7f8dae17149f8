"""Writes what an evaluation found: metrics.json, a markdown table, PNG plots."""

from __future__ import annotations

import json
import math
import platform
from pathlib import Path

import numpy as np

from safe_jax import metrics, plots
from safe_jax.store import RolloutBatch, json_default
from safe_jax.synthetic import is_synthetic

SYNTHETIC_BANNER = "SYNTHETIC DATA: planted-signal rollouts generated in code, not robot rollouts"


def _fmt(ms: dict, scale: float = 100.0) -> str:
    if not ms or ms.get("n", 0) == 0 or not math.isfinite(ms.get("mean", float("nan"))):
        return "–"
    return f"{ms['mean'] * scale:.2f} ± {ms['std'] * scale:.2f}"


def markdown_table(results: dict, *, alpha: float, data_note: str) -> str:
    lines = [f"_{data_note}_", ""] if data_note else []
    lines += [
        "| Method | ROC-AUC seen | ROC-AUC unseen | bal-acc unseen @α | T-det unseen @α | TPR unseen @α | TNR unseen @α |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        s = r["summary"]
        a = f"@{alpha:g}"
        lines.append(
            f"| {name} | {_fmt(s['auc_seen'])} | {_fmt(s['auc_unseen'])} | {_fmt(s.get('cp_unseen_bal_acc' + a, {}))} "
            f"| {_fmt(s.get('cp_unseen_t_det' + a, {}), 1.0)} | {_fmt(s.get('cp_unseen_tpr' + a, {}))} "
            f"| {_fmt(s.get('cp_unseen_tnr' + a, {}))} |"
        )
    n_seeds = max((len(r.get("per_seed", [])) for r in results.values()), default=0)
    lines += [
        "",
        f"ROC-AUC of max_{{t<T_task}} s_t (T_task = the task's shortest rollout), ×100, mean ± std over "
        f"{n_seeds} task splits (30% of tasks unseen). CP columns at α = {alpha:g}: bal-acc, TPR, TNR ×100; "
        "T-det = first flag / rollout length over failures (1 = never flagged).",
    ]
    return "\n".join(lines) + "\n"


def machine() -> dict:
    """CPU model, cores, load, Python / jax versions and devices: stated with every figure."""
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {
        "cpu_model": cpu,
        "cores": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    try:
        import jax

        info["jax"] = jax.__version__
        info["jax_devices"] = [f"{d.platform}:{getattr(d, 'device_kind', '')}" for d in jax.devices()]
    except Exception as e:  # pragma: no cover - a broken jax install still gets a report
        info["jax_devices"] = f"unavailable: {e}"
    return info


def write_report(out_dir, results: dict, batch: RolloutBatch, *, alpha: float, store: str = "", extra_rows: dict | None = None) -> dict:
    """``results`` from :func:`safe_jax.evaluate.run_protocol`; ``extra_rows`` (baselines) are
    merged into the table with the same summary layout."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    synthetic = is_synthetic(batch)
    note = SYNTHETIC_BANNER if synthetic else f"rollouts: {store} ({batch.num} episodes)"
    rows = dict(results["models"])
    if extra_rows:
        rows.update(extra_rows)
    table = markdown_table(rows, alpha=alpha, data_note=note)
    proto = results.get("protocol")
    if proto:
        ep = proto["train"]["epochs"]
        lstm_ep = proto.get("lstm_epochs") or ep
        table += (f"\nSAFE training: {ep} epochs (LSTM {lstm_ep}; the paper uses 1000), grid lr {list(proto['grid']['lrs'])} "
                  f"× λ {list(proto['grid']['l2s'])}, selected on eval-seen ROC-AUC.\n")
    (out / "table.md").write_text(table)
    payload = {
        "synthetic": synthetic,
        "store": store,
        "feature": batch.feature_name,
        "n_rollouts": batch.num,
        "n_failures": int(batch.labels.sum()),
        "alpha": alpha,
        "protocol": results.get("protocol"),
        "machine": machine(),
        "methods": rows,
    }
    (out / "metrics.json").write_text(json.dumps(payload, indent=1, default=_default))
    pngs = []
    raw = results.get("_raw", {})
    curves_ba = {}
    for name, seeds in raw.items():
        r0 = seeds[0]
        split, bands = r0["split"], r0["bands"]
        ai = int(np.argmin(np.abs(bands.alphas - alpha)))
        for part, rows_idx in (("unseen", split.eval_unseen), ("seen", split.eval_seen)):
            sub = batch.subset(rows_idx)
            pngs.append(plots.score_curves(
                out / f"scores_{name}_{part}.png", r0["scores"][part], sub.lengths, sub.labels, bands.upper[ai],
                alpha=float(bands.alphas[ai]), title=f"{name}: eval-{part} rollouts (split seed {split.seed})",
                note=SYNTHETIC_BANNER if synthetic else "",
            ))
        horizon = metrics.task_min_lengths(batch.lengths, batch.task_ids)
        curves = {}
        for part, rows_idx in (("seen", split.eval_seen), ("unseen", split.eval_unseen)):
            sub = batch.subset(rows_idx)
            mx = np.asarray(metrics.max_score_until(r0["scores"][part], sub.mask, horizon[rows_idx]))
            curves[f"eval-{part}"] = (mx, sub.labels)
        pngs.append(plots.roc_curves(out / f"roc_{name}.png", curves, title=f"{name} ROC (split seed {split.seed})",
                                     note=SYNTHETIC_BANNER if synthetic else ""))
        cp = r0["summary"]["cp_unseen"]
        curves_ba[name] = (np.asarray(cp["t_det"]), np.asarray(cp["bal_acc"]))
    for name, r in (extra_rows or {}).items():
        cp = r.get("cp_unseen_curve")
        if cp:
            curves_ba[name] = (np.asarray(cp["t_det"]), np.asarray(cp["bal_acc"]))
    if curves_ba:
        pngs.append(plots.balacc_vs_tdet(out / "balacc_vs_tdet.png", curves_ba, note=SYNTHETIC_BANNER if synthetic else ""))
    payload["plots"] = [p.name for p in pngs]
    (out / "metrics.json").write_text(json.dumps(payload, indent=1, default=_default))
    return payload


def _default(o):
    try:
        return json_default(o)
    except TypeError:
        return str(o)  # e.g. paths in a protocol config: a report must not fail on them
