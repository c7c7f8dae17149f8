"""Markdown for the early-detection metrics (:mod:`safe_jax.evaluation.early`), shared by the evaluation's
table.md (:mod:`safe_jax.reports.evaluation_report`) and the baselines' (:mod:`safe_jax.reports.baselines_report`),
so SAFE's rows and the baselines' read alike.

Everything here reads :class:`safe_jax.evaluation.summaries.EarlySummary` fields of already summarised rows;
a row without them (not measured, or not applicable) shows
:data:`safe_jax.shared.formatting.NOT_APPLICABLE`, and the per-mode tables are left
out entirely when no row has a per-mode block (a store without failure modes).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import math

from safe_jax.evaluation.results import MethodResult
from safe_jax.evaluation.summaries import EarlySummary, fmt
from safe_jax.shared.formatting import NOT_APPLICABLE


def _pct(f: float) -> str:
    return f"{100 * f:g}%"


def fraction_header(fractions: Sequence[float], part: str = "unseen") -> list[str]:
    return [f"AUC {part} @{_pct(f)} T_task" for f in fractions]


def fraction_cells(summary: EarlySummary | None, fractions: Sequence[float]) -> list[str]:
    """ROC-AUC ×100 at each of ``fractions`` of T_task (not applicable where this row has none)."""
    if summary is None:
        return [NOT_APPLICABLE] * len(fractions)
    have = dict(zip(summary.fractions, summary.auc_fraction, strict=True))
    return [fmt(have.get(float(f))) for f in fractions]


def _early(row: MethodResult, part: str) -> EarlySummary | None:
    return getattr(row.summary, f"early_{part}")


def _grid(rows: Mapping[str, MethodResult], attr: str) -> tuple:
    """The fractions / calls the rows were measured at (the first row that has any)."""
    for row in rows.values():
        for part in ("unseen", "seen"):
            if (e := _early(row, part)) is not None:
                return getattr(e, attr)
    return ()


def auc_table(rows: Mapping[str, MethodResult]) -> str:
    """One line per (method, split part): ROC-AUC ×100 at fractions of T_task and at fixed calls."""
    fractions, calls = _grid(rows, "fractions"), _grid(rows, "calls")
    if not fractions and not calls:
        return ""
    head = ["Method", "eval", *[f"{_pct(f)} T_task" for f in fractions], *[f"call {c}" for c in calls]]
    lines = ["", "Early detection: ROC-AUC ×100 of the max score up to a fraction of T_task (100% = the headline), "
             "and up to a fixed policy call over the rollouts still running then; mean ± std over splits.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in rows.items():
        for part in ("seen", "unseen"):
            e = _early(row, part)
            if e is None:
                continue
            have_c = dict(zip(e.calls, e.auc_call, strict=True))
            cells = [*fraction_cells(e, fractions), *[fmt(have_c.get(int(c))) for c in calls]]
            lines.append(f"| {name} | {part} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _modes(rows: Mapping[str, MethodResult], part: str) -> tuple[str, ...]:
    return tuple(dict.fromkeys(m for r in rows.values() if (e := _early(r, part)) is not None for m in e.modes))


def mode_tables(rows: Mapping[str, MethodResult], *, alpha: float, part: str = "unseen") -> str:
    """Methods × failure modes on eval-``part`` at the band of ``alpha``: the flag rate (TPR per
    failure mode, FPR for success) and the mean lead time (event call − first flag) in calls and
    seconds. "" when no row has failure modes."""
    modes = _modes(rows, part)
    if not modes:
        return ""
    with_modes = {n: e for n, r in rows.items() if (e := _early(r, part)) is not None and e.modes}
    counts = {m: max((e.n_mode[e.modes.index(m)] for e in with_modes.values() if m in e.modes), default=0)
              for m in modes}
    spc = {e.seconds_per_call for e in with_modes.values()} - {None}
    spc_note = f"{spc.pop():g} s per call" if len(spc) == 1 else "seconds per call as each row was measured"
    head = " | ".join(f"{m} (n={counts[m]})" for m in modes)
    lines = ["", f"Flag rate ×100 per failure mode on eval-{part} at α = {alpha:g} (s_t > δ_t, the CP columns' rule): "
             "TPR of each failure mode, FPR of success; n = that mode's rollouts summed over the splits; "
             "mean ± std over splits.", "",
             f"| Method | {head} |", "|---|" + "---|" * len(modes)]
    for name, e in with_modes.items():
        lines.append(f"| {name} | " + " | ".join(fmt(e.mode(m, "flag_rate")) for m in modes) + " |")
    failing = [m for m in modes if m != "success"]
    if failing:
        lines += ["", f"Lead time per failure mode on eval-{part} at α = {alpha:g}: event call − first flag, in policy "
                  f"calls (> 0: the alarm came before the failure was certain), mean ± std over splits of each split's "
                  f"mean over its flagged rollouts with an event; in brackets the mean in seconds ({spc_note}); "
                  "\"before event\" = fraction ×100 of the mode's rollouts with an event flagged at or before it.", "",
                  "| Method | " + " | ".join(failing) + " |", "|---|" + "---|" * len(failing)]
        for name, e in with_modes.items():
            cells = []
            for m in failing:
                lead, secs, before = e.mode(m, "lead_calls"), e.mode(m, "lead_s"), e.mode(m, "flagged_before_event")
                if lead.empty and before.empty:
                    cells.append(NOT_APPLICABLE)
                    continue
                s = NOT_APPLICABLE if secs.empty or not math.isfinite(secs.mean) else f"{secs.mean:+.2f} s"
                cells.append(f"{fmt(lead, 1.0, 1, sign=True)} ({s}); before event {fmt(before, 100.0, 0)}")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
