"""The shipped priors score what their sidecars say (slow: 10 walker episodes per mass and prior).

Run with ``make slow`` (``pytest -m slow``): it rebuilds each prior's policy from its ``.pth`` file and
scores it again on the sidecar's evaluation episodes, with the sidecar's number of torch threads. The walker
is chaotic: the reassociation of a matrix product across thread counts changes actions in their last bits,
and that changes episodes (``walker-original-mass`` scores 0.259 with 2 threads, 0.202 with 1, on the same
10 episodes). Sidecars written before the thread count was recorded were scored with 2 threads.
"""

from __future__ import annotations

import json

import gymnasium as gym
import pytest
import torch as th

import sb3_kreg.envs  # noqa: F401  (registers the sb3_kreg/ env ids)
from sb3_kreg import KRegDDPG
from sb3_kreg.common.prior import SHIPPED_PRIORS_DIR, shipped_priors
from sb3_kreg.evaluation import evaluate_score


@pytest.mark.slow
@pytest.mark.parametrize("name", shipped_priors())
def test_shipped_prior_scores_what_its_sidecar_says(name):
    record = json.loads((SHIPPED_PRIORS_DIR / f"{name}.json").read_text())
    evaluation = record["evaluation"]
    model = KRegDDPG(
        "MlpPolicy",
        evaluation["env"],
        prior=name,
        init_from_prior=True,
        kreg_coef=0.0,
        policy_kwargs={"net_arch": record["net_arch"]},
        seed=0,
    )
    th.set_num_threads(int(evaluation.get("torch_threads", 2)))  # the conftest fixture restores it
    for mass_scale, expected in record["scores_by_mass_scale"].items():
        env = gym.make(evaluation["env"], mass_scale=float(mass_scale))
        summary = evaluate_score(
            model, env, n_episodes=evaluation["n_episodes"], seed=evaluation["eval_seed"], score_fn=evaluation["score"]
        ).summary()
        env.close()
        assert summary["score_mean"] == pytest.approx(expected["score_mean"], abs=1e-4), mass_scale
        assert summary["length_mean"] == pytest.approx(expected["length_mean"], abs=1e-4), mass_scale
