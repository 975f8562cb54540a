"""Draw the learning-speed probe: every ``<root>/*/scores.csv`` (written by ``learning_probe.py``) as one curve
of score against environment steps, into ``<root>/probe.png``. ``make results`` runs it.

    python scripts/plot_probe.py                       # results/probe/*/scores.csv -> results/probe/probe.png
    python scripts/plot_probe.py --root runs/probe
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sb3_kreg.studies.figures import pyplot
from sb3_kreg.studies.metrics import read_score_csv

ROOT = Path(__file__).resolve().parent.parent / "results" / "probe"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=ROOT, help="the probe folder (default: results/probe)")
    args = parser.parse_args(argv)
    paths = sorted(args.root.glob("*/scores.csv"))
    if not paths:
        parser.error(f"{args.root} holds no */scores.csv: expected the folders of learning_probe.py runs")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for csv_path in paths:
        curves = read_score_csv(csv_path)
        steps = np.array([int(line.split(",")[1]) for line in csv_path.read_text().splitlines()[1:]])
        ax.fill_between(steps / 1000, curves.min, curves.max, alpha=0.2)
        ax.plot(steps / 1000, curves.mean, marker="o", label=csv_path.parent.name)
    ax.set(
        xlabel="env steps (thousands)", ylabel="score (5 episodes)", ylim=(0, 1), title="reference arm, learning speed"
    )
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.root / "probe.png", dpi=100)
    print(f"wrote {args.root / 'probe.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
