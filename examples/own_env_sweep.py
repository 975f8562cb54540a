"""Your own env: rescale a physical parameter and run a λ sweep on it.

Source task: Pendulum-v1 (mass 1). Target task: the same pendulum with ``mass_scale`` 2 (``RescaleMass``
works on MuJoCo envs too). The prior is a DDPG policy trained on the source task; the sweep compares
learning from scratch with λ ∈ {1, 0.1, 0.01}, 2 seeds each, then plots and reports. The experiment is a
plain YAML file, the same format as the shipped ``fig2.yml`` (see docs/sweeps.md); this script writes it
and calls the same code as ``sb3-kreg sweep``, ``sb3-kreg plot`` and ``sb3-kreg report``.

    python examples/own_env_sweep.py            # ~10-20 minutes on 2 cores
    python examples/own_env_sweep.py --tiny     # under a minute, for CI
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch as th
import yaml
from stable_baselines3 import DDPG
from stable_baselines3.common.noise import NormalActionNoise

from sb3_kreg.cli import main as sb3_kreg

NET = [64, 64]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/own_env_sweep")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--tiny", action="store_true", help="tiny budgets, for CI")
    args = parser.parse_args()
    th.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source_steps, target_steps, epoch_steps, net = (8_000, 6_000, 1_000, NET)
    if args.tiny:
        source_steps, target_steps, epoch_steps, net = (300, 400, 200, [16])

    prior = out / "pendulum_source.zip"
    if not prior.exists():
        source = DDPG(
            "MlpPolicy",
            "Pendulum-v1",
            policy_kwargs={"net_arch": net},
            learning_starts=200,
            action_noise=NormalActionNoise(np.zeros(1), 0.1 * np.ones(1)),
            seed=0,
        )
        source.learn(source_steps).save(prior)

    experiment = {
        "name": "pendulum-heavy",
        "description": "λ sweep: Pendulum with twice the mass, prior from the ordinary pendulum",
        "algo": "kreg_ddpg",
        "env": "sb3_kreg/PendulumMass-v0",
        "threshold": 0.8,
        "reference": "reference",
        "hyperparams": {
            "env_kwargs": {"mass_scale": 2.0},
            "n_timesteps": target_steps,
            "policy_kwargs": {"net_arch": net},
            "learning_starts": 200,
            "epoch_steps": epoch_steps,
            "n_eval_episodes": 5 if not args.tiny else 1,
            "prior": str(prior.resolve()),
        },
        "presets": {"default": {"seeds": 2 if not args.tiny else 1}},
        "arms": {
            "reference": {"label": "reference", "prior": None, "kreg_coef": 0.0},
            "kreg-1": {"label": "λ = 1", "kreg_coef": 1.0},
            "kreg-0.1": {"label": "λ = 0.1", "kreg_coef": 0.1},
            "kreg-0.01": {"label": "λ = 0.01", "kreg_coef": 0.01},
        },
    }
    path = out / "experiment.yml"
    path.write_text(yaml.safe_dump(experiment, allow_unicode=True, sort_keys=False))
    root = out / "sweep"
    for command in (
        ["sweep", str(path), "--root", str(root), "--jobs", str(args.jobs)],
        ["plot", str(root)],
        ["report", str(root)],
    ):
        code = sb3_kreg(command)
        if code != 0:
            raise SystemExit(code)


if __name__ == "__main__":
    main()
