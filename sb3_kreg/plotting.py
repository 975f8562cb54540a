"""Results, figures and the Markdown report of a sweep folder, under their former module's names.

The code lives in three modules: :mod:`sb3_kreg.results` (reading a sweep folder: :func:`load_results`),
:mod:`sb3_kreg.figures` (:func:`plot_scores`, :func:`plot_robustness`, :func:`plot_value_estimates`) and
:mod:`sb3_kreg.report` (:func:`report_markdown`, :func:`compare_arms_markdown`, :func:`robustness_markdown`).
Every name importable from ``sb3_kreg.plotting`` before still is.
"""

from sb3_kreg.figures import plot_robustness, plot_scores, plot_value_estimates, pyplot
from sb3_kreg.report import (
    DELTA_METRICS,
    PAPER_HEADING,
    PRIMARY_HEADING,
    ROBUSTNESS_HEADING,
    Comparison,
    adjust_family,
    common_metrics,
    compare_arms_markdown,
    report_markdown,
    robustness_markdown,
)
from sb3_kreg.results import ArmResults, SweepResults, group_robustness, load_results, read_robustness_csv

#: Former private names, kept for scripts that used them: :func:`sb3_kreg.figures.pyplot` and
#: :func:`sb3_kreg.report.common_metrics`.
_pyplot = pyplot
_common_metrics = common_metrics

__all__ = [
    "DELTA_METRICS",
    "PAPER_HEADING",
    "PRIMARY_HEADING",
    "ROBUSTNESS_HEADING",
    "ArmResults",
    "Comparison",
    "SweepResults",
    "adjust_family",
    "common_metrics",
    "compare_arms_markdown",
    "group_robustness",
    "load_results",
    "plot_robustness",
    "plot_scores",
    "plot_value_estimates",
    "pyplot",
    "read_robustness_csv",
    "report_markdown",
    "robustness_markdown",
]
