"""The three evaluation axes' report: :func:`safe_jax.evaluation.axes.evaluate_axes`' dict as axes.md
(methods × axes, per shifted variant, per failure mode), axes.png (ROC-AUC vs fraction of T_task, one
panel per axis, a line per method, mean ± std over splits; SAFE and the best baseline in colour, the other
baselines in gray) and axes.json (NaN as null)."""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
from pathlib import Path

import numpy as np

from safe_jax.evaluation.axes_input import AXES, SHIFTED_AXES
from safe_jax.evaluation.axes_measure import RATES
from safe_jax.evaluation.summaries import MeanStd
from safe_jax.reports.plots import plt, save_png
from safe_jax.shared import atomic
from safe_jax.shared.formatting import NOT_APPLICABLE, mean_std
from safe_jax.shared.json_types import to_json_types

# how the CP rates' flag rule (ProtocolConfig.flag_rule) reads in the table's caption
FLAG_TEXT = {"above": "strict s_t > δ_t", "at_or_above": "s_t ≥ δ_t"}


def _cell(stats: Mapping | None, scale: float = 100.0) -> str:
    """A MeanStd's JSON as a cell, with its n when it was measured on fewer seeds than the run had."""
    if not stats or stats.get("n", 0) == 0 or stats.get("mean") is None or not math.isfinite(stats["mean"]):
        return NOT_APPLICABLE
    return (mean_std(stats["mean"], stats["std"], scale=scale, digits=1)
            + (f" (n={stats['n']})" if stats.get("n_of") else ""))


def _with_n(stats: Mapping, n_seeds: int) -> Mapping:
    """Mark a cell measured on fewer seeds than the run had."""
    return {**stats, "n_of": stats.get("n", 0) not in (0, n_seeds)}


def auc_fraction_cells(summary: Mapping, k: int) -> list[Mapping]:
    """An axis summary's AUC-at-fraction cells (empty cells where it had no rollouts)."""
    return (summary.get("early") or {}).get("auc_fraction") or [MeanStd.of(()).to_json()] * k


def _ordered(res: Mapping) -> list[str]:
    """SAFE first, then the best baseline, then the other baselines."""
    names = list(res["methods"])
    safe = [n for n in names if res["methods"][n]["key"].startswith("safe_")]
    best = [res["best_baseline"]] if res.get("best_baseline") in names else []
    return safe + best + [n for n in names if n not in safe and n not in best]


def to_markdown(res: Mapping) -> str:
    """axes.md: methods × axes (AUC at fractions of T_task, CP at α), per variant, per failure mode."""
    n_seeds = len(res["seeds"])
    alpha = res["alpha"]
    names = _ordered(res)
    best = res.get("best_baseline")
    label = {n: n + (" (best baseline)" if n == best else "") for n in names}
    pcts = [f"AUC@{round(100 * f)}%" for f in res["fractions"]]
    lines = [
        "# Evaluation on three axes",
        "",
        f"Detectors trained on the base store's seen tasks (feature `{res['feature']}`), per task split "
        f"(seeds {res['seeds']}); mean ± std over splits of the finite values (n = splits, shown when fewer than "
        f"{n_seeds}). ROC-AUC ×100 of max s_t up to a fraction of T_task; TPR / TNR / bal-acc ×100 and T-det at "
        f"α = {alpha} ({FLAG_TEXT[res.get('flag_rule', 'above')]}). {res['t_task']}. "
        f"Best baseline: {res['best_baseline_rule']}.",
        "",
        f"Shifted rollouts: {res['shifted']['n']} from {', '.join(res['shifted']['stores'])}; variants "
        + ", ".join(f"{v} ({c})" for v, c in res["shifted"]["variants"].items()) + ".",
        "",
        "## ROC-AUC at T_task (×100)",
        "",
        "| Method | " + " | ".join(AXES.values()) + " |",
        "|---|" + "---|" * len(AXES),
    ]
    for n in names:
        summary = res["methods"][n]["summary"]
        lines.append(f"| {label[n]} | " + " | ".join(_cell(_with_n(summary[a]["auc"], n_seeds)) for a in AXES) + " |")
    notes = []
    for axis, title in AXES.items():
        lines += ["", f"## {title}", "", "| Method | rollouts (fail) | " + " | ".join(pcts)
                  + " | TPR | TNR | bal-acc | T-det |", "|---|---|" + "---|" * (len(pcts) + 4)]
        for n in names:
            summary = res["methods"][n]["summary"][axis]
            counts = "/".join(str(x) for x in sorted(set(summary["n_rollouts"])))
            fails = "/".join(str(x) for x in sorted(set(summary["n_fail"])))
            cells = [_cell(_with_n(x, n_seeds)) for x in auc_fraction_cells(summary, len(pcts))]
            cells += [_cell(_with_n(summary[k], n_seeds), 1.0 if k == "t_det" else 100.0) for k in RATES]
            lines.append(f"| {label[n]} | {counts} ({fails}) | " + " | ".join(cells) + " |")
            notes += [f"- {n}, {title}: {x}" for x in summary["notes"]]
    # the per-variant and per-mode tables: SAFE and the best baseline (axes.json has every method)
    head = [n for n in names if res["methods"][n]["key"].startswith("safe_") or n == best]
    lines += ["", "## Per shifted variant: ROC-AUC at T_task / TPR / TNR at α (×100)", ""]
    lines += ["| Axis | Variant | " + " | ".join(label[n] for n in head) + " |", "|---|---|" + "---|" * len(head)]
    for axis in SHIFTED_AXES:
        variants = list(dict.fromkeys(v for n in head for v in res["methods"][n]["variants"][axis]))
        for v in variants:
            cells = []
            for n in head:
                variant = res["methods"][n]["variants"][axis].get(v)
                cells.append(NOT_APPLICABLE if variant is None else " / ".join(
                    _cell(_with_n(variant[k], n_seeds)) for k in ("auc", "tpr", "tnr")))
            lines.append(f"| {AXES[axis][:3]} | {v} | " + " | ".join(cells) + " |")
    modes = res["modes"]
    if modes:
        unit = "s" if res.get("seconds_per_call") else "calls"
        field = "lead_s" if unit == "s" else "lead_calls"
        lines += ["", f"## Per failure mode at α = {alpha}: flag rate ×100 / mean lead time ({unit}; > 0 = before "
                  "the event). The success mode's flag rate is its FPR.", "",
                  "| Method | Axis | " + " | ".join(modes) + " |", "|---|---|" + "---|" * len(modes)]
        for n in head:
            for axis in AXES:
                per_mode = (res["methods"][n]["summary"][axis]["early"] or {}).get("modes", {})
                cells = []
                for m in modes:
                    pm = per_mode.get(m)
                    cells.append(NOT_APPLICABLE if pm is None else f"{_cell(_with_n(pm['flag_rate'], n_seeds))} / "
                                 f"{_cell(_with_n(pm[field], n_seeds), 1.0)}")
                lines.append(f"| {label[n]} | {AXES[axis][:3]} | " + " | ".join(cells) + " |")
    if res.get("not_on_axes"):
        lines += ["", "Not measured on the axes:", *[f"- {n}: {r}" for n, r in res["not_on_axes"].items()]]
    if notes:
        lines += ["", "Undefined cells:", *notes]
    return "\n".join(lines) + "\n"


def plot_axes(res: Mapping, path: Path) -> Path:
    """:func:`safe_jax.evaluation.axes.evaluate_axes`' result as a PNG at ``path``."""
    x = np.asarray(res["fractions"]) * 100
    fig, panels = plt.subplots(1, len(AXES), figsize=(5 * len(AXES), 4), sharey=True)
    for ax, (axis, title) in zip(np.atleast_1d(panels), AXES.items(), strict=True):
        for name, method in res["methods"].items():
            cells = auc_fraction_cells(method["summary"][axis], len(x))
            mean = np.asarray([c["mean"] if c["n"] else np.nan for c in cells], float)
            std = np.asarray([c["std"] if c["n"] else np.nan for c in cells], float)
            highlight = method["key"].startswith("safe_") or name == res.get("best_baseline")
            label = name + (" (best baseline)" if name == res.get("best_baseline") else "")
            style = {"marker": "o", "label": label} if highlight else {"color": "0.75", "linewidth": 0.8}
            ax.errorbar(x, mean, yerr=std if highlight else None, capsize=3, **style)
        ax.axhline(0.5, color="0.5", linestyle=":", linewidth=0.8)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("% of T_task")
        ax.grid(alpha=0.3)
    np.atleast_1d(panels)[0].set_ylabel("ROC-AUC (mean ± std over splits; gray: other baselines)")
    np.atleast_1d(panels)[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    return save_png(fig, path)


def save_axes(res: Mapping, out_dir: Path) -> dict[str, Path]:
    """:func:`safe_jax.evaluation.axes.evaluate_axes`' result as the three files under ``out_dir``."""
    out = Path(out_dir)
    paths = {"json": out / "axes.json", "table": out / "axes.md", "plot": out / "axes.png"}
    atomic.write_text(paths["json"], json.dumps(to_json_types(res, nan_as_null=True), indent=1, allow_nan=False))
    atomic.write_text(paths["table"], to_markdown(res))
    plot_axes(res, paths["plot"])
    return paths
