"""Score the shipped priors again on this machine and record the scores in their sidecars' ``rescored`` list.

A walker's score repeats only on the CPU and torch release that measured it
(:func:`sb3_kreg.evaluation.evaluation_machine`), so the slow test of the shipped priors
(``tests/test_shipped_priors.py``) compares against the scores of the machine it runs on. This adds them for
this machine (once: a machine already recorded is left as it is). The sidecar's own ``scores_by_mass_scale``,
which the docs quote, is never changed. The weights are not touched: their ``sha256`` stays valid.

    python scripts/rescore_priors.py                 # every shipped prior
    python scripts/rescore_priors.py walker-original-mass-strong
"""

from __future__ import annotations

import argparse
import json
from datetime import date

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.common.prior import SHIPPED_PRIORS_DIR, shipped_priors
from sb3_kreg.priors.export import rescore_prior, scores_for_this_machine


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="shipped prior names (default: all)")
    names = parser.parse_args().names or shipped_priors()
    for name in names:
        sidecar = SHIPPED_PRIORS_DIR / f"{name}.json"
        record = json.loads(sidecar.read_text(encoding="utf-8"))
        if scores_for_this_machine(record) is not None:
            print(f"{name}: this machine's scores are recorded already")
            continue
        entry = {**rescore_prior(SHIPPED_PRIORS_DIR / f"{name}.pth"), "rescored_at": date.today().isoformat()}
        record.setdefault("rescored", []).append(entry)
        atomic_write_text(sidecar, json.dumps(record, indent=1, ensure_ascii=False) + "\n")
        shown = _scores(entry["scores_by_mass_scale"])
        print(f"{name}: {shown} here (recorded in its sidecar: {_scores(record['scores_by_mass_scale'])})")


def _scores(by_scale: dict[str, dict[str, float]]) -> str:
    return ", ".join(f"mass {scale}: {summary['score_mean']:.3f}" for scale, summary in by_scale.items())


if __name__ == "__main__":
    main()
