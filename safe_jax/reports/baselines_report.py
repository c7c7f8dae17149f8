"""The baselines' report, from a :class:`safe_jax.baselines.harness.BaselineRun`: table.md in the layout
of the paper's Table 1 (group | method | seen | unseen, ROC-AUC × 100, mean ± std over seeds), then the
early-detection tables SAFE's table.md has (:mod:`safe_jax.reports.early_tables`) and the newer detectors'
calibration and alarm metrics (:func:`newer_metrics_table`); cp_curves.png (bal-acc vs T-det over α for
every method); results.json (NaN as null)."""

from __future__ import annotations

import json
from pathlib import Path

from safe_jax.baselines.harness import BaselineRun
from safe_jax.evaluation.results import MethodResult
from safe_jax.evaluation.summaries import MeanStd, fmt
from safe_jax.reports import early_tables
from safe_jax.reports.plots import plt, save_png
from safe_jax.shared import atomic
from safe_jax.shared.formatting import NOT_APPLICABLE
from safe_jax.shared.json_types import to_json_types


def format_table(results: BaselineRun) -> str:
    """Markdown in the layout of Table 1: ROC-AUC × 100, mean ± std over seeds; the best mean of each
    column in bold; an inapplicable method's cells not applicable, with the reason below the table.
    Then the early-detection tables (:mod:`safe_jax.reports.early_tables`) of the applicable methods."""
    rows = list(results.methods.values())

    def cell(row: MethodResult, col: str) -> MeanStd:
        return getattr(row.summary, col)

    best = {}
    for col in ("auc_seen", "auc_unseen"):
        vals = [cell(r, col).mean for r in rows if r.applies and not cell(r, col).empty]
        best[col] = max(vals) if vals else None
    lines = [
        f"ROC-AUC (×100) of max_(t<T_task) s_t, mean ± std over seeds {list(results.seeds)}; "
        "config selected on eval-seen.",
        "",
        "| Group | Method | Seen | Unseen |",
        "|---|---|---|---|",
    ]
    notes, last_group = [], None
    for r in rows:
        group = r.group if r.group != last_group else ""
        last_group = r.group
        cells = []
        for col in ("auc_seen", "auc_unseen"):
            if not r.applies:
                cells.append(NOT_APPLICABLE)
                continue
            text = fmt(cell(r, col))
            cells.append(f"**{text}**" if best[col] is not None and cell(r, col).mean == best[col] else text)
        name = r.name + (" †" if r.needs_samples else "")
        lines.append(f"| {group} | {name} | {cells[0]} | {cells[1]} |")
        if not r.applies:
            notes.append(f"- {r.name}: {r.reason}")
    lines.append("")
    lines.append("† needs K sampled action chunks per policy call.")
    if notes:
        lines += ["", "Not applicable to this data:", *notes]
    # early detection after Table 1 (its layout unchanged): the same tables as SAFE's table.md
    applicable = {r.name: r for r in rows if r.applies}
    early_md = early_tables.auc_table(applicable) + early_tables.mode_tables(applicable, alpha=results.alpha)
    return "\n".join(lines) + "\n" + early_md + newer_metrics_table(results)


def newer_metrics_table(results: BaselineRun) -> str:
    """The newer detectors' metrics of every applicable row on eval-unseen at the run's operating α: Brier
    score and ECE where the score is a per-call failure probability, bal-acc (the CP columns' rate,
    read from the row's summary) and the time-weighted accuracy of the same flags."""
    alpha = results.alpha
    lines = [
        "",
        f"Calibration and alarm metrics on eval-unseen at α = {alpha:g}, mean ± std over splits "
        "(definitions: docs/fidelity.md). Brier score and ECE (12 equal-mass bins) of the per-call failure "
        f"probability, over every valid call; {NOT_APPLICABLE} for a method whose score is not a probability "
        "(a distance, an entropy or an error: only TDQC's and ActProbe's are). Bal-acc ×100 of the CP band's flags "
        "(the CP columns' flag rule), TWA ×100: the same flags, a caught failure counting 1 − t_flag / T.",
        "",
        "| Method | bal-acc @α | TWA @α | Brier / ECE |",
        "|---|---|---|---|",
    ]
    for r in (r for r in results.methods.values() if r.applies):
        s = r.summary
        bal_acc = s.cp_unseen.bal_acc if s.cp_unseen is not None else None
        calibration = NOT_APPLICABLE  # one cell, so a row without a probability shows one marker, not two
        if not (s.brier_unseen.empty and s.ece_unseen.empty):
            calibration = f"{fmt(s.brier_unseen, scale=1.0, digits=3)} / {fmt(s.ece_unseen, scale=1.0, digits=3)}"
        lines.append(f"| {r.name} | {fmt(bal_acc)} | {fmt(s.twa_unseen)} | {calibration} |")
    return "\n".join(lines) + "\n"


def plot_cp_curves(results: BaselineRun, path: str | Path, title: str = "eval-unseen, functional CP over α") -> Path:
    """bal-acc vs T-det (mean over seeds, one point per α) for every method on one PNG;
    methods that need sampled chunks in gray, as in the paper."""
    fig, ax = plt.subplots(figsize=(7, 5))
    curves = {r.name: (r, c[0]) for r in results.methods.values() if (c := r.cp_unseen_curve()) is not None}
    cmap = plt.get_cmap("tab20", max(sum(not r.needs_samples for r, _ in curves.values()), 1))
    colour = 0
    for name, (row, cp) in curves.items():
        if row.needs_samples:
            style = {"color": "0.6", "linestyle": "--"}
        else:
            style = {"color": cmap(colour)}
            colour += 1
        ax.plot(cp.t_det, cp.bal_acc, marker="o", markersize=3, label=name, **style)
    ax.set_xlabel("T-det (relative detection time, lower is earlier)")
    ax.set_ylabel("balanced accuracy")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="lower right")
    fig.tight_layout()
    return save_png(fig, path, dpi=130)


def save_report(results: BaselineRun, out_dir: str | Path) -> dict[str, Path]:
    """``results.json`` (NaN as null), ``table.md`` and ``cp_curves.png`` under ``out_dir``."""
    out = Path(out_dir)
    paths = {"json": out / "results.json", "table": out / "table.md", "plot": out / "cp_curves.png"}
    payload = to_json_types(results.to_json(), nan_as_null=True)
    atomic.write_text(paths["json"], json.dumps(payload, indent=1, allow_nan=False))
    atomic.write_text(paths["table"], format_table(results))
    plot_cp_curves(results, paths["plot"])
    return paths
