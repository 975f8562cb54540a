"""Draw the learning-speed probe (results/probe/*/scores.csv) into results/probe/probe.png."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sb3_kreg.figures import pyplot
from sb3_kreg.metrics import read_score_csv

ROOT = Path(__file__).resolve().parent.parent / "results" / "probe"


def main() -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for csv_path in sorted(ROOT.glob("*/scores.csv")):
        curves = read_score_csv(csv_path)
        steps = np.array([int(line.split(",")[1]) for line in csv_path.read_text().splitlines()[1:]])
        ax.fill_between(steps / 1000, curves.min, curves.max, alpha=0.2)
        ax.plot(steps / 1000, curves.mean, marker="o", label=csv_path.parent.name)
    ax.set(
        xlabel="env steps (thousands)", ylabel="score (5 episodes)", ylim=(0, 1), title="reference arm, learning speed"
    )
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(ROOT / "probe.png", dpi=100)
    print(f"wrote {ROOT / 'probe.png'}")


if __name__ == "__main__":
    main()
