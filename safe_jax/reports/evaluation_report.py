"""Writes what an evaluation found: metrics.json, a markdown table, PNG plots."""

from __future__ import annotations

from collections.abc import Mapping
import json
import os
from pathlib import Path
import platform

import jax
import numpy as np

from safe_jax.evaluation import early, metrics
from safe_jax.evaluation.evaluate import ProtocolResult
from safe_jax.evaluation.results import MethodResult
from safe_jax.evaluation.summaries import fmt
from safe_jax.method import conformal
from safe_jax.reports import early_tables, plots
from safe_jax.rollouts.store import RolloutBatch
from safe_jax.rollouts.synthetic import is_synthetic
from safe_jax.shared import atomic
from safe_jax.shared.json_types import to_json_types

SYNTHETIC_BANNER = "SYNTHETIC DATA: planted-signal rollouts generated in code, not robot rollouts"


def _at(row: MethodResult, alpha: float) -> MethodResult:
    """``row`` summarised at ``alpha`` (re-summarised from its seeds if it was summarised elsewhere)."""
    return row if row.summary.alpha == float(alpha) else row.at_alpha(alpha)


def markdown_table(rows: Mapping[str, MethodResult], *, alpha: float, data_note: str) -> str:
    lines = [f"_{data_note}_", ""] if data_note else []
    fractions = early.FRACTIONS  # the early-detection AUCs, appended after the paper's columns
    lines += [
        "| Method | ROC-AUC seen | ROC-AUC unseen | bal-acc unseen @α | T-det unseen @α "
        "| TPR unseen @α | TNR unseen @α | " + " | ".join(early_tables.fraction_header(fractions)) + " |",
        "|---|---|---|---|---|---|---|" + "---|" * len(fractions),
    ]
    for name, row in rows.items():
        s = _at(row, alpha).summary
        cp = s.cp_unseen
        lines.append(
            f"| {name} | {fmt(s.auc_seen)} | {fmt(s.auc_unseen)} | {fmt(cp and cp.bal_acc)} "
            f"| {fmt(cp and cp.t_det, 1.0)} | {fmt(cp and cp.tpr)} | {fmt(cp and cp.tnr)} | "
            + " | ".join(early_tables.fraction_cells(s.early_unseen, fractions)) + " |"
        )
    n_seeds = max((len(r.per_seed) for r in rows.values()), default=0)
    lines += [
        "",
        f"ROC-AUC of max_{{t<T_task}} s_t (T_task = the task's shortest rollout), ×100, mean ± std over "
        f"{n_seeds} task splits (30% of tasks unseen). CP columns at α = {alpha:g}: bal-acc, TPR, TNR ×100; "
        "T-det = (first step with s_t > δ_t, +1) / the rollout's own length over failures (1 = never flagged). "
        "AUC unseen @f T_task: ROC-AUC ×100 of the max score over the first ceil(f·T_task) calls "
        "(@100% = ROC-AUC unseen).",
    ]
    return "\n".join(lines) + "\n"


def coverage_table(rows: Mapping[str, MethodResult], *, alpha: float) -> str:
    """Empirical CP coverage (1 − FPR on successes) at ``alpha`` under both quantile rules, against
    the nominal 1 − α. Eval-seen successes are the calibration set itself (D1 ∪ D2); eval-unseen
    successes are held out (and come from other tasks)."""
    covered = {n: r for n, r in rows.items() if _at(r, alpha).summary.coverage}
    if not covered:
        return ""
    head = f"CP coverage at α = {alpha:g} (nominal 1 − α = {100 * (1 - alpha):.1f}), ×100, mean ± std over splits:"
    lines = ["", head,
             "", "| Method | authors' quantile, eval-seen | authors', eval-unseen | conservative, eval-seen "
             "| conservative, eval-unseen |", "|---|---|---|---|---|"]
    for name, row in covered.items():
        c = _at(row, alpha).summary.coverage
        cells = [fmt(c.get(rule, {}).get(part)) for rule in ("authors", "conservative") for part in ("seen", "unseen")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def search_table(rows: Mapping[str, MethodResult]) -> str:
    """Each SAFE model's chosen configuration and the full search (seed-mean eval-seen AUC per candidate)."""
    out = []
    for name, row in rows.items():
        if row.search is None or not row.per_seed:
            continue
        srch = row.search
        chosen = {json.dumps(dict(s.config), sort_keys=True) for s in row.per_seed}
        out += ["", f"{name}: selection '{srch['select']}' over {len(srch['mean_auc_seen'])} candidates; chosen "
                + "; ".join(sorted(chosen))]
        if srch.get("features_not_in_store"):
            absent = ", ".join(srch["features_not_in_store"])
            out.append(f"  preset features not in this store (not searched): {absent}")
        out += ["", "| candidate | eval-seen ROC-AUC, mean over splits |", "|---|---|"]
        for point, mean in zip(row.per_seed[0].grid_auc_seen, srch["mean_auc_seen"], strict=True):
            cfg = {k: v for k, v in point.config.items() if k != "seed"}
            out.append(f"| {', '.join(f'{k}={v}' for k, v in cfg.items())} | {100 * mean:.2f} |")
    return "\n".join(out) + ("\n" if out else "")


def machine() -> dict:
    """CPU model, cores, load, Python / jax versions and devices: stated with every figure."""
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
    info["jax"] = jax.__version__
    try:
        info["jax_devices"] = [f"{d.platform}:{getattr(d, 'device_kind', '')}" for d in jax.devices()]
    except Exception as e:  # pragma: no cover - a broken jax install still gets a report
        info["jax_devices"] = f"unavailable: {e}"
    return info


def write_report(
    out_dir,
    results: ProtocolResult,
    batch: RolloutBatch,
    *,
    store: str = "",
    extra_rows: Mapping[str, MethodResult] | None = None,
    extra_tables: str = "",
) -> dict:
    """``results`` from :func:`safe_jax.evaluation.evaluate.run_protocol`, reported at their operating α;
    ``extra_rows`` (baselines, from :func:`safe_jax.baselines.harness.report_rows`) join the same table;
    ``extra_tables`` (markdown) end table.md. Returns what metrics.json holds."""
    out = Path(out_dir)
    alpha = results.alpha
    synthetic = is_synthetic(batch)
    banner = SYNTHETIC_BANNER if synthetic else ""
    note = SYNTHETIC_BANNER if synthetic else f"rollouts: {store} ({batch.num} episodes)"
    rows = {name: _at(row, alpha) for name, row in {**results.methods, **(extra_rows or {})}.items()}
    table = markdown_table(rows, alpha=alpha, data_note=note)
    table += early_tables.auc_table(rows) + early_tables.mode_tables(rows, alpha=alpha)
    proto = results.protocol
    if proto:
        ep = proto["train"]["epochs"]
        lstm_ep = proto.get("lstm_epochs") or ep
        space = (f"preset {proto['preset']}" if proto.get("preset") else
                 f"grid lr {list(proto['grid']['lrs'])} × λ {list(proto['grid']['l2s'])}")
        sel = "averaged over the splits" if proto.get("select", "mean") == "mean" else "per split"
        table += (f"\nSAFE training: {ep} epochs (LSTM {lstm_ep}; the paper uses 1000), init "
                  f"{proto['train'].get('init', 'torch')}, {space}, selected on eval-seen ROC-AUC {sel}; "
                  f"task splits '{proto.get('split_rule', 'paper')}', CP band '{proto.get('cp_quantile', 'authors')}' "
                  f"quantile.\n")
        table += coverage_table(rows, alpha=alpha) + search_table(rows)
    atomic.write_text(out / "table.md", table + extra_tables)
    pngs = []
    horizon = metrics.task_min_lengths(batch.lengths, batch.task_ids)
    for name, seeds in results.artefacts.items():
        r0 = seeds[0]
        split, band = r0.split, r0.bands.at(alpha)
        parts = {"seen": split.eval_seen, "unseen": split.eval_unseen}
        for part in ("unseen", "seen"):
            sub = batch.subset(parts[part])
            pngs.append(plots.score_curves(
                out / f"scores_{name}_{part}.png", r0.scores[part], sub.lengths, sub.labels, band, alpha=alpha,
                rule=(proto or {}).get("flag_rule", conformal.PAPER_FLAG_RULE),
                title=f"{name}: eval-{part} rollouts (split seed {split.seed})", note=banner,
            ))
        curves = {}
        for part, rows_idx in parts.items():
            sub = batch.subset(rows_idx)
            mx = np.asarray(metrics.max_score_until(r0.scores[part], sub.mask, horizon[rows_idx]))
            curves[f"eval-{part}"] = (mx, sub.labels)
        pngs.append(plots.roc_curves(out / f"roc_{name}.png", curves, title=f"{name} ROC (split seed {split.seed})",
                                     note=banner))
    if (modes_png := _failure_modes_plot(out, results, batch, alpha=alpha, note=banner)) is not None:
        pngs.append(modes_png)
    auc_f = {name: (e.fractions, [m.mean for m in e.auc_fraction], [m.std for m in e.auc_fraction])
             for name, row in rows.items() if (e := row.summary.early_unseen) is not None}
    if auc_f:
        pngs.append(plots.auc_vs_fraction(out / "auc_vs_fraction.png", auc_f, note=banner))
    # every row's eval-unseen curve is its mean over seeds, so SAFE and the baselines compare alike
    curves_ba = {name: (c[0].t_det, c[0].bal_acc) for name, row in rows.items()
                 if (c := row.cp_unseen_curve()) is not None}
    if curves_ba:
        pngs.append(plots.balacc_vs_tdet(out / "balacc_vs_tdet.png", curves_ba, note=banner))
    payload = {
        "synthetic": synthetic,
        "store": store,
        "feature": batch.feature_name,
        "n_rollouts": batch.num,
        "n_failures": int(batch.labels.sum()),
        "alpha": alpha,
        "protocol": proto,
        "machine": machine(),
        "methods": {name: row.to_json() for name, row in rows.items()},
        "plots": [p.name for p in pngs],
    }
    atomic.write_text(out / "metrics.json", json.dumps(payload, indent=1, default=_default))
    return payload


MODE_PLOT_FAILURES = ("drop", "wrong_object")
"""the failure modes failure_modes.png shows first (others, in early.MODE_ORDER, only if these are absent)"""


def pick_mode_episodes(meta, keys, modes: tuple[str, ...]) -> dict[str, int]:
    """{mode: row} of one episode per mode to plot: two failure modes (:data:`MODE_PLOT_FAILURES`
    first) and success, each the first by key among the rows with that mode (deterministic)."""
    fails = [m for m in (*MODE_PLOT_FAILURES, *modes) if m in modes and m != "success"]
    wanted = [*dict.fromkeys(fails)][:2] + (["success"] if "success" in modes else [])
    order = sorted(range(len(meta)), key=lambda i: (str(keys[i]) if keys else "", i))
    picked = {}
    for m in wanted:
        row = next((i for i in order if meta[i].get("failure_mode") == m), None)
        if row is not None:
            picked[m] = row
    return picked


def _failure_modes_plot(out: Path, results: ProtocolResult, batch: RolloutBatch, *, alpha: float, note: str):
    """failure_modes.png for the first seed of SAFE-MLP (else the first model): one episode per mode
    (eval-unseen where that mode occurs, else eval-seen) against its CP band; None without modes."""
    modes = early.mode_names(batch.meta)
    if not modes or not results.artefacts:
        return None
    name = "SAFE-MLP" if "SAFE-MLP" in results.artefacts else next(iter(results.artefacts))
    r0 = results.artefacts[name][0]
    parts = {"unseen": r0.split.eval_unseen, "seen": r0.split.eval_seen}
    episodes, found = [], set()
    for part, rows in parts.items():
        sub = batch.subset(rows)
        for mode, i in pick_mode_episodes(sub.meta, sub.keys, modes).items():
            if mode in found:
                continue
            found.add(mode)
            m, L = sub.meta[i], int(sub.lengths[i])
            where = f"{m.get('key', sub.keys[i] if sub.keys else i)}, eval-{part}"
            episodes.append((mode, f"{mode} ({where})", r0.scores[part][i, :L], m.get("failure_event_call")))
    if not episodes:
        return None
    rank = {m: k for k, m in enumerate((*MODE_PLOT_FAILURES, *early.MODE_ORDER))}
    episodes.sort(key=lambda e: (e[0] == "success", rank.get(e[0], len(rank))))
    spc = results.protocol.get("seconds_per_call") if results.protocol else None
    return plots.failure_mode_curves(
        out / "failure_modes.png", [e[1:] for e in episodes], r0.bands.at(alpha), alpha=alpha,
        seconds_per_call=spc, title=f"{name}: one episode per failure mode (split seed {r0.split.seed})", note=note,
        rule=(results.protocol or {}).get("flag_rule", conformal.PAPER_FLAG_RULE))


def _default(o):
    converted = to_json_types(o, nan_as_null=False)
    return str(o) if converted is o else converted  # e.g. paths in a protocol config: a report must not fail on them
