"""The shipped priors score what their sidecars say (slow: 10 walker episodes per mass and prior).

Run with ``make slow`` (``pytest -m slow``): it rebuilds each prior's policy from its ``.pth`` file and
scores it again on the sidecar's evaluation episodes, with the sidecar's number of torch threads. The walker
is chaotic: the reassociation of a matrix product across thread counts changes actions in their last bits,
and that changes episodes (``walker-original-mass`` scores 0.259 with 2 threads, 0.202 with 1, on the same
10 episodes). Sidecars written before the thread count was recorded were scored with 2 threads. For the same
reason the scores repeat only on the CPU and torch release that measured them (the sidecar's
``evaluation.machine``, :func:`~sb3_kreg.evaluation.evaluation_machine`); on a machine with no recorded scores
the test is skipped, naming it. The shipped sidecars were scored before the machine was recorded; their
``rescored`` entries (``scripts/rescore_priors.py``) hold the scores of the machines they were scored on since.
Their weights are checked on every load (the sidecar's ``sha256``), on any machine.
"""

from __future__ import annotations

import json

import pytest

import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ env ids)
from sb3_kreg.common.prior import SHIPPED_PRIORS_DIR, shipped_priors
from sb3_kreg.evaluation import evaluation_machine
from sb3_kreg.priors.export import rescore_prior, scores_for_this_machine


@pytest.mark.slow
@pytest.mark.parametrize("name", shipped_priors())
def test_shipped_prior_scores_what_its_sidecar_says(name):
    record = json.loads((SHIPPED_PRIORS_DIR / f"{name}.json").read_text())
    expected = scores_for_this_machine(record)
    if expected is None:
        pytest.skip(f"no scores recorded on {evaluation_machine()}: add them with scripts/rescore_priors.py")
    scored = rescore_prior(SHIPPED_PRIORS_DIR / f"{name}.pth")["scores_by_mass_scale"]
    assert sorted(scored) == sorted(expected)
    for mass_scale, summary in scored.items():
        assert summary["score_mean"] == pytest.approx(expected[mass_scale]["score_mean"], abs=1e-4), mass_scale
        assert summary["length_mean"] == pytest.approx(expected[mass_scale]["length_mean"], abs=1e-4), mass_scale
