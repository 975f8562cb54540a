"""Copy the small result files of a sweep (or run) folder into results/, for committing.

Copies, for every run folder below the source, ``config.yml``, ``scores.csv``, ``best.json`` and ``done``,
and the sweep's ``sweep.yml``, ``experiment.yml`` and ``robustness.csv``; never models, replay buffers or
TensorBoard events. Rerun it as runs finish; `make results` then redraws every figure and table from
results/ alone.

    python scripts/collect_results.py runs/fig2-cpu results/fig2-cpu
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

SMALL = ("config.yml", "scores.csv", "best.json", "done", "sweep.yml", "experiment.yml", "robustness.csv")


def collect(source: Path, target: Path) -> int:
    """Copy the small files; return how many were copied."""
    copied = 0
    for path in sorted(source.rglob("*")):
        if path.name in SMALL and path.is_file() and "checkpoints" not in path.parts:
            destination = target / path.relative_to(source)
            destination.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, destination)
            copied += 1
    return copied


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path)
    parser.add_argument("target", type=Path)
    args = parser.parse_args()
    print(f"copied {collect(args.source, args.target)} files into {args.target}")


if __name__ == "__main__":
    main()
