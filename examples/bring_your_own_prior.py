"""Bring your own prior: (a) an SB3 model trained elsewhere, (b) a hand-written controller cloned into a network.

Source task: Pendulum-v1. Target task: a pendulum with twice the mass (``sb3_kreg/PendulumMass-v0``).

(a) A TD3 model trained with plain SB3 and saved as a .zip is a prior as it is: only its weights are read.
(b) A controller (here an energy-shaping swing-up law) is cloned into an actor of the target architecture
    by regression on states it visits; the actor's state dict is the prior.

    python examples/bring_your_own_prior.py          # a few minutes
    python examples/bring_your_own_prior.py --tiny   # seconds, for CI
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import TD3

from sb3_kreg import KRegDDPG
from sb3_kreg.evaluation import evaluate_score

NET = {"net_arch": [64, 64]}
TARGET = "sb3_kreg/PendulumMass-v0"
SCORE = {"low": -1600.0, "high": -150.0}


def swing_up(obs: np.ndarray) -> np.ndarray:
    """Energy shaping far from the top, a PD law near it; obs = (cos θ, sin θ, θ̇), torque in [-2, 2].

    Pendulum-v1 (m = l = 1, g = 10) follows θ̈ = 15 sin θ + 3u, so E = ½θ̇² + 15(cos θ − 1) (0 upright at rest)
    changes as Ė = 3uθ̇: pushing along θ̇ while E < 0 pumps energy in.
    """
    cos, sin, speed = obs
    angle = np.arctan2(sin, cos)
    if cos > 0.95:
        torque = -10.0 * angle - 2.0 * speed
    else:
        energy = 0.5 * speed**2 + 15.0 * (cos - 1.0)
        torque = -2.0 * energy * (1.0 if speed >= 0 else -1.0)
    return np.clip([torque], -2.0, 2.0).astype(np.float32)


def clone_controller(steps: int, epochs: int) -> dict[str, th.Tensor]:
    """Behaviour cloning: fit an actor of the target architecture to the controller's actions."""
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(0)
    states, actions = [], []
    obs, _ = env.reset(seed=0)
    for _ in range(steps):
        action = swing_up(obs)
        states.append(obs)
        actions.append(action)
        noisy = np.clip(action + rng.normal(0, 0.3, size=1), -2, 2).astype(np.float32)  # visit nearby states
        obs, _, terminated, truncated, _ = env.step(noisy)
        if terminated or truncated:
            obs, _ = env.reset()
    student = KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, policy_kwargs=NET, seed=0)
    actor = student.actor
    x = th.as_tensor(np.array(states))
    y = th.as_tensor(np.array(actions)) / 2.0  # the actor outputs actions scaled to [-1, 1]
    optimizer = th.optim.Adam(actor.parameters(), lr=3e-3)
    for _ in range(epochs):
        for batch in th.randperm(len(x)).split(256):
            loss = th.nn.functional.mse_loss(actor(x[batch]), y[batch])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    print(f"cloned controller: final regression loss {loss.item():.4f}")
    return {name: tensor.detach().clone() for name, tensor in actor.state_dict().items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/bring_your_own_prior")
    parser.add_argument("--tiny", action="store_true", help="tiny budgets, for CI")
    args = parser.parse_args()
    th.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source_steps, target_steps, clone_steps, clone_epochs = (5_000, 5_000, 20_000, 30)
    if args.tiny:
        source_steps, target_steps, clone_steps, clone_epochs = (300, 300, 500, 2)
    target_env = gym.make(TARGET, mass_scale=2.0)

    # (a) an SB3 model trained elsewhere
    td3 = TD3("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, learning_starts=100, seed=0).learn(source_steps)
    td3.save(out / "td3_pendulum.zip")
    # (b) a controller cloned into a network
    th.save(clone_controller(clone_steps, clone_epochs), out / "cloned_controller.pth")

    for prior in (out / "td3_pendulum.zip", out / "cloned_controller.pth"):
        model = KRegDDPG(
            "MlpPolicy", target_env, prior=prior, kreg_coef=0.1, policy_kwargs=NET, learning_starts=100, seed=0
        )
        prior_score = evaluate_score(
            KRegDDPG("MlpPolicy", target_env, prior=prior, init_from_prior=True, kreg_coef=0.0, policy_kwargs=NET),
            gym.make(TARGET, mass_scale=2.0),
            n_episodes=3,
            score_fn="normalized_return",
            score_kwargs=SCORE,
        ).summary()["score_mean"]
        model.learn(target_steps)
        score = evaluate_score(
            model, gym.make(TARGET, mass_scale=2.0), n_episodes=3, score_fn="normalized_return", score_kwargs=SCORE
        ).summary()["score_mean"]
        print(f"prior {prior.name}: the prior itself scores {prior_score:.2f} on the heavy pendulum; ")
        print(f"  KRegDDPG (λ = 0.1) after {target_steps} steps: {score:.2f}; prior_info {model.prior_info}")


if __name__ == "__main__":
    main()
