"""The paper's Table 1 baselines as pure JAX/numpy scorers plus one evaluation harness.

Public API (the report: :mod:`safe_jax.reports.baselines_report`)::

    from safe_jax.baselines import BASELINES, run_baselines
    from safe_jax.reports.baselines_report import format_table, save_report
    results = run_baselines(batch, seeds=(0, 1, 2), methods="all")
    print(format_table(results))
"""

from safe_jax.baselines.harness import BaselineRun, report_rows, run_baselines
from safe_jax.baselines.registry import BASELINE_EXTRAS, BASELINES, BY_KEY, Baseline, BaselineOptions, select

__all__ = [
    "BASELINES", "BASELINE_EXTRAS", "BY_KEY", "Baseline", "BaselineOptions", "BaselineRun",
    "report_rows", "run_baselines", "select",
]
