"""Saves a :class:`safe_jax.baselines.harness.BaselineRun`: results.json (NaN as null), table.md and
cp_curves.png."""

from __future__ import annotations

import json
from pathlib import Path

from safe_jax.baselines.harness import BaselineRun
from safe_jax.baselines.plot import plot_cp_curves
from safe_jax.baselines.table import format_table
from safe_jax.shared import atomic
from safe_jax.shared.json_types import to_json_types


def save_report(results: BaselineRun, out_dir: str | Path) -> dict[str, Path]:
    """``results.json`` (NaN as null), ``table.md`` and ``cp_curves.png`` under ``out_dir``."""
    out = Path(out_dir)
    paths = {"json": out / "results.json", "table": out / "table.md", "plot": out / "cp_curves.png"}
    payload = to_json_types(results.to_json(), nan_as_null=True)
    atomic.write_text(paths["json"], json.dumps(payload, indent=1, allow_nan=False))
    atomic.write_text(paths["table"], format_table(results))
    plot_cp_curves(results, paths["plot"])
    return paths
