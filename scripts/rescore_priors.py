"""Score the shipped priors again on this machine and record the scores in their sidecars' ``rescored`` list.

A walker's score repeats only on the CPU and the torch and Box2D releases that measured it
(:func:`sb3_kreg.evaluation.evaluation_machine`), so the slow test of the shipped priors
(``tests/test_shipped_priors.py``) compares against the scores of the machine it runs on. This adds them for
this machine (once: a machine already recorded is left as it is). The sidecar's own ``scores_by_mass_scale``,
which the docs quote, is never changed, nor are the weights: their ``sha256`` stays valid.

    python scripts/rescore_priors.py                 # every shipped prior
    python scripts/rescore_priors.py walker-original-mass-strong
"""

from __future__ import annotations

import argparse
from pathlib import Path

import sb3_kreg
from sb3_kreg import shipped_priors
from sb3_kreg.priors.export import add_rescored

PRIORS = Path(sb3_kreg.__file__).resolve().parent / "priors"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="shipped prior names (default: all)")
    names = parser.parse_args(argv).names or shipped_priors()
    for name in names:
        added = add_rescored(PRIORS / f"{name}.pth")
        if added is None:
            print(f"{name}: this machine's scores are recorded already")
            continue
        entry, recorded = added
        print(f"{name}: {_scores(entry['scores_by_mass_scale'])} here (recorded in its sidecar: {_scores(recorded)})")
    return 0


def _scores(by_scale: dict[str, dict[str, float]]) -> str:
    return ", ".join(f"mass {scale}: {summary['score_mean']:.3f}" for scale, summary in by_scale.items())


if __name__ == "__main__":
    raise SystemExit(main())
