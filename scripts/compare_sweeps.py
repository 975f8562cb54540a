"""Compare the same arms of two sweep folders (e.g. a population rerun against the single runs), as Markdown.

Per arm and endpoint (mean score over the epochs, asymptotic score): the difference of the arm means
(first folder minus second), Welch's 95 % and 90 % t intervals, a 95 % bootstrap interval, the exact
permutation p and Welch's p, the p-values Holm-adjusted over the whole family (arms × endpoints), and a
verdict against an equivalence margin: "equivalent" when the 90 % Welch interval lies inside ±margin (two
one-sided tests at 5 %), "different" when the Holm-adjusted permutation p is below 0.05, else "not shown
either way". ``make results`` compares the population reruns with it.

    python scripts/compare_sweeps.py results/fig2-population-cpu results/fig2-cpu \\
        --arms reference kreg-0.1 --margin 0.10 --output results/fig2-population-cpu/compare-fig2-cpu.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sb3_kreg.studies.metrics import TransferMetrics
from sb3_kreg.studies.results import SweepResults, load_results
from sb3_kreg.studies.statistics import bootstrap_diff_ci, holm, permutation_test, welch_test

ENDPOINTS = {"mean_score": "per_run_mean_score", "asymptotic": "per_run_asymptotic"}


def _arm_metrics(results: SweepResults, arm: str, n_epochs: int | None) -> TransferMetrics:
    by_name = {a.name: a for a in results.arms}
    if arm not in by_name:
        raise SystemExit(f"{results.root} has no arm {arm!r}; it has {sorted(by_name)}")
    metrics = by_name[arm].metrics(results.threshold, n_epochs=n_epochs)
    if metrics is None or metrics.n_runs < 2:
        raise SystemExit(f"{results.root}/{arm} needs at least 2 runs with epochs")
    return metrics


def compare(first: SweepResults, second: SweepResults, arms: list[str], margin: float) -> str:
    """The Markdown table of :mod:`this script <compare_sweeps>` for ``arms`` of both folders."""
    rows = []
    for arm in arms:
        a_arm = {a.name: a for a in first.arms}.get(arm)
        b_arm = {a.name: a for a in second.arms}.get(arm)
        n_epochs = min(a_arm.n_epochs if a_arm else 0, b_arm.n_epochs if b_arm else 0) or None
        a, b = _arm_metrics(first, arm, n_epochs), _arm_metrics(second, arm, n_epochs)
        for endpoint, field in ENDPOINTS.items():
            x, y = np.asarray(getattr(a, field)), np.asarray(getattr(b, field))
            rows.append(
                {
                    "arm": arm,
                    "endpoint": endpoint,
                    "n": (x.size, y.size),
                    "epochs": a.n_epochs,
                    "means": (float(x.mean()), float(y.mean())),
                    "w95": welch_test(x, y, 0.95),
                    "w90": welch_test(x, y, 0.90),
                    "boot": bootstrap_diff_ci(x, y),
                    "perm": permutation_test(x, y),
                }
            )
    adjusted = holm([row["perm"] for row in rows])
    lines = [
        f"Comparison of `{first.root}` (A) with `{second.root}` (B): A − B per arm; equivalence margin ±{margin:g}.",
        "",
        "| arm | endpoint | runs A, B | epochs | mean A | mean B | A − B | Welch 95 % | Welch 90 % "
        "| bootstrap 95 % | Welch p | permutation p | Holm p | verdict |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for row, p_holm in zip(rows, adjusted, strict=True):
        w95, w90 = row["w95"], row["w90"]
        if -margin < w90.ci[0] and w90.ci[1] < margin:
            verdict = "equivalent"
        elif p_holm < 0.05:
            verdict = "different"
        else:
            verdict = "not shown either way"
        lines.append(
            f"| {row['arm']} | {row['endpoint']} | {row['n'][0]}, {row['n'][1]} | {row['epochs']} "
            f"| {row['means'][0]:.3f} | {row['means'][1]:.3f} | {w95.diff:+.3f} "
            f"| [{w95.ci[0]:+.3f}, {w95.ci[1]:+.3f}] | [{w90.ci[0]:+.3f}, {w90.ci[1]:+.3f}] "
            f"| [{row['boot'][0]:+.3f}, {row['boot'][1]:+.3f}] | {w95.p_value:.3f} | {row['perm']:.3f} "
            f"| {p_holm:.3f} | {verdict} |"
        )
    lines += [
        "",
        f"Family: {len(rows)} tests (arms × endpoints), Holm-adjusted two-sided permutation p-values. Runs are cut",
        "to the epochs both folders' runs of an arm have.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("first", type=Path, help="sweep folder A")
    parser.add_argument("second", type=Path, help="sweep folder B")
    parser.add_argument("--arms", nargs="+", required=True, help="arms (folder names) both folders have")
    parser.add_argument("--margin", type=float, default=0.10, help="equivalence margin on the score (default 0.10)")
    parser.add_argument("--finished", action="store_true", help="only finished runs")
    parser.add_argument("--output", type=Path, help="the Markdown file (default: print only)")
    args = parser.parse_args(argv)
    if not args.margin > 0:
        raise SystemExit(f"--margin must be positive, got {args.margin!r}")
    first = load_results(args.first, finished_only=args.finished)
    second = load_results(args.second, finished_only=args.finished)
    text = compare(first, second, args.arms, args.margin)
    print(text, end="")
    if args.output is not None:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
