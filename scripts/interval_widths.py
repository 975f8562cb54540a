"""Percentile bootstrap against Welch t intervals on the Δ cells of sweep reports, as Markdown.

For every arm's difference to the reference on each report metric: the width of the 95 % percentile
bootstrap interval (:func:`~sb3_kreg.studies.statistics.bootstrap_diff_ci`) and of Welch's 95 % t interval, and whether
the bootstrap interval excludes 0 where Welch's does not. With few runs per arm the bootstrap is too narrow.
``make results`` writes ``results/interval-widths.md`` with it.

    python scripts/interval_widths.py results/fig2-cpu results/fig3-cpu --output results/interval-widths.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sb3_kreg.studies.report import DELTA_METRICS, common_metrics
from sb3_kreg.studies.results import load_results
from sb3_kreg.studies.statistics import bootstrap_diff_ci, welch_test


def interval_widths(roots: list[Path]) -> str:
    """The comparison as Markdown.

    :param roots: sweep folders (finished runs only).
    """
    rows, ratios, flips = [], [], 0
    for root in roots:
        results = load_results(root, finished_only=True)
        reference = next((arm for arm in results.arms if arm.name == results.reference), None)
        for arm in results.arms:
            both = common_metrics(arm, reference, results.threshold, results.initial_skip)
            if both is None or min(both[0].n_runs, both[1].n_runs) < 2:
                continue
            for metric in DELTA_METRICS:
                values, ref = getattr(both[0], f"per_run_{metric}"), getattr(both[1], f"per_run_{metric}")
                boot, welch = bootstrap_diff_ci(values, ref), welch_test(values, ref).ci
                width = boot[1] - boot[0]
                ratio = (welch[1] - welch[0]) / width if width > 0 else float("nan")
                flip = (boot[0] > 0 or boot[1] < 0) and not (welch[0] > 0 or welch[1] < 0)
                if width > 0:
                    ratios.append(ratio)
                flips += flip
                rows.append(
                    f"| {root.name} | {arm.label} | {metric} | [{boot[0]:+.3f}, {boot[1]:+.3f}] | "
                    f"[{welch[0]:+.3f}, {welch[1]:+.3f}] | {ratio:.2f} | {'yes' if flip else ''} |"
                )
    return "\n".join(
        [
            "# Percentile bootstrap against Welch t intervals",
            "",
            f"{len(rows)} Δ cells: the Welch interval is {min(ratios):.1f}–{max(ratios):.1f}× as wide as the "
            f"bootstrap interval; the bootstrap interval excludes 0 where Welch's does not in {flips} of them.",
            "",
            "| folder | arm | metric | bootstrap 95 % | Welch 95 % | width ratio | only the bootstrap excludes 0 |",
            "| --- | --- | --- | --- | --- | --- | --- |",
            *rows,
        ]
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("roots", type=Path, nargs="+", help="sweep folders")
    parser.add_argument("--output", type=Path, help="the Markdown file (default: print only)")
    args = parser.parse_args(argv)
    text = interval_widths(args.roots) + "\n"
    print(text, end="")
    if args.output is not None:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
