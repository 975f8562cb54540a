"""Compare two arms of a sweep folder directly (neither need be the reference), as a Markdown table.

On each metric of the report (initial, mean score, asymptotic, minimum asymptotic): the difference of the
two arms' means over runs, Welch's 95 % t interval and p, the exact permutation p, each p Holm-adjusted
within the comparison's 4 tests. ``make results`` writes the committed comparisons with it.

    python scripts/compare_arms.py results/fig2-cpu kreg-0.01 kreg-0.1 \\
        --output results/fig2-cpu/compare-kreg-0.01-kreg-0.1.md
"""

from __future__ import annotations

import argparse
from pathlib import Path

from sb3_kreg.studies.report import compare_arms_markdown
from sb3_kreg.studies.results import load_results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="the sweep folder")
    parser.add_argument("arm", help="the arm whose mean comes first in the difference (its folder name)")
    parser.add_argument("other", help="the arm it is compared with")
    parser.add_argument("--output", type=Path, help="the Markdown file (default: print only)")
    parser.add_argument("--finished", action="store_true", help="only finished runs")
    args = parser.parse_args(argv)
    text = compare_arms_markdown(load_results(args.root, finished_only=args.finished), args.arm, args.other)
    print(text, end="")
    if args.output is not None:
        args.output.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
