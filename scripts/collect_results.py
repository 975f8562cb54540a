"""Copy the small result files of a sweep (or run) folder into results/, for committing.

Copies, for every run folder below the source, ``config.yml``, ``scores.csv``, ``best.json`` and ``done``,
and the sweep's ``sweep.yml``, ``experiment.yml`` and ``robustness.csv``; never models, replay buffers or
TensorBoard events. From each run's TensorBoard events it writes ``training.csv`` (the critic's value
estimate, critic loss and distance to the prior per epoch; :mod:`sb3_kreg.training_log`). Rerun it as
runs finish; `make results` then redraws every figure and table from
results/ alone.

    python scripts/collect_results.py runs/fig2-cpu results/fig2-cpu
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import yaml

from sb3_kreg.training_log import TRAINING_LOG, write_training_csv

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
    for scores in sorted(source.rglob("scores.csv")):
        run_dir = scores.parent
        if "checkpoints" in run_dir.relative_to(source).parts or not (run_dir / "config.yml").is_file():
            continue
        epoch_steps = int(yaml.safe_load((run_dir / "config.yml").read_text())["hyperparams"]["epoch_steps"])
        try:
            write_training_csv(run_dir, target / run_dir.relative_to(source) / TRAINING_LOG, epoch_steps)
        except FileNotFoundError as error:  # no TensorBoard events (yet)
            print(f"no {TRAINING_LOG} for {run_dir}: {error}")
            continue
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
