"""Behaviour cloning of a controller into an actor: a prior for any KReg algorithm, in either space.

:func:`clone_prior` runs a controller (``BipedalHeuristic``, a PID, any ``obs -> action`` callable with an
optional ``reset()``) in an env with Gaussian exploration noise on the executed action, so that the states
it visits cover some of its own mistakes; it labels every visited state with the controller's noise-free
action, optionally adds DAgger rounds (the clone acts, the controller labels), fits an SB3 DDPG/TD3 actor of
the chosen ``net_arch`` by least squares in the normalised action space (all on one torch thread, so the same
command gives the same weights anywhere), and writes the prior file pair
``<name>.pth`` / ``<name>.json`` that ``prior=<path>.pth`` loads (``sb3-kreg clone-prior`` on the command line).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from sb3_kreg.common.action_prior import PriorActor
from sb3_kreg.common.prior_space import space_records
from sb3_kreg.common.regularizer import tensor_hash
from sb3_kreg.evaluation import (
    DEFAULT_EVAL_SEED,
    PRIOR_MASS_SCALES,
    evaluate_score,
    evaluation_machine,
    one_torch_thread,
)
from sb3_kreg.evaluation_defaults import default_score, takes_any_kwargs, takes_mass_scale
from sb3_kreg.priors.export import write_prior_files

__all__ = [
    "CloneController",
    "CloneResult",
    "clone_command",
    "clone_prior",
    "collect_states",
    "flatten_observation",
    "rms_error",
]

CloneResult = dict[str, Any]


def flatten_observation(obs: Any, space: gym.Space) -> np.ndarray:
    """One observation as the actor's input: flattened, and for a Dict its keys' values concatenated in the
    space's order, as SB3's ``CombinedExtractor`` of ``MultiInputPolicy`` does for Box and MultiBinary keys.

    :param obs: the observation.
    :param space: its space.
    """
    if isinstance(space, gym.spaces.Dict):
        return np.concatenate([np.asarray(obs[key], dtype=np.float32).reshape(-1) for key in space.spaces])
    return np.asarray(obs, dtype=np.float32).reshape(-1)


class CloneController:
    """The clone as a :class:`~sb3_kreg.priors.demonstrations.Controller`: its action in the env's units.

    :param network: the clone's actor (actions in [-1, 1]).
    :param observation_space: the env's observation space (a Dict's keys are flattened in its order).
    :param action_space: the env's action space, whose bounds the actions are scaled to.
    """

    def __init__(self, network: PriorActor, observation_space: gym.Space, action_space: gym.spaces.Box) -> None:
        self.network, self.observation_space = network, observation_space
        self.low, self.high = action_space.low, action_space.high

    def reset(self) -> None:
        """Stateless."""

    def __call__(self, obs: Any) -> np.ndarray:
        features = flatten_observation(obs, self.observation_space)
        with th.no_grad():
            scaled = self.network(th.as_tensor(features).reshape(1, -1))[0].numpy()
        return (self.low + 0.5 * (scaled + 1.0) * (self.high - self.low)).astype(np.float32)


def _check_observation_space(space: gym.Space, env_id: str) -> None:
    """A clone is an MLP of the flattened observation: Box or MultiBinary observations, or a Dict of them,
    without images (which an SB3 policy would scale first)."""
    from stable_baselines3.common.preprocessing import is_image_space

    parts = list(space.spaces.values()) if isinstance(space, gym.spaces.Dict) else [space]
    if not all(
        isinstance(part, (gym.spaces.Box, gym.spaces.MultiBinary)) and not is_image_space(part, check_channels=False)
        for part in parts
    ):
        raise ValueError(
            f"clone-prior needs Box or MultiBinary observations (or a Dict of them, as goal envs have) without "
            f"images, {env_id!r} has {space}"
        )


def _normalise(action: np.ndarray, space: gym.spaces.Box) -> np.ndarray:
    return np.clip(2.0 * (np.asarray(action, dtype=np.float64) - space.low) / (space.high - space.low) - 1.0, -1, 1)


def collect_states(
    env: gym.Env,
    controller: Callable[[np.ndarray], Any],
    n_states: int,
    noise_std: float,
    rng: np.random.Generator,
    actor: Callable[[np.ndarray], np.ndarray] | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """
    States an env visits and the controller's (noise-free, normalised) action in each.

    :param env: the env (a Box action space)
    :param controller: ``controller(obs) -> action`` in the env's units (``reset()`` each episode, if it has one)
    :param n_states: how many states to collect
    :param noise_std: std of the Gaussian noise added to the executed action, as a fraction of the half-range
    :param rng: the noise's generator
    :param actor: who acts (DAgger): None for the controller itself; the controller still sees every state
    :param seed: seed of the first episode
    :return: observations ``(n, obs_dim)`` (flattened: :func:`flatten_observation`) and the controller's actions
        in [-1, 1] ``(n, action_dim)``
    """
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    observations: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    episode = 0
    while len(observations) < n_states:
        obs, _ = env.reset(seed=seed + episode)
        if hasattr(controller, "reset"):
            controller.reset()
        episode += 1
        done = False
        while not done and len(observations) < n_states:
            label = np.asarray(controller(obs), dtype=np.float64).reshape(space.shape)
            observations.append(flatten_observation(obs, env.observation_space))
            actions.append(_normalise(label, space))
            act = label if actor is None else actor(obs)
            noise = rng.normal(0.0, noise_std, size=space.shape) * 0.5 * (space.high - space.low)
            obs, _, terminated, truncated, _ = env.step(np.clip(act + noise, space.low, space.high).astype(np.float32))
            done = terminated or truncated
    return np.stack(observations), np.stack(actions).astype(np.float32)


def _fit(
    network: PriorActor, obs: np.ndarray, actions: np.ndarray, epochs: int, batch_size: int, lr: float, seed: int
) -> None:
    generator = th.Generator().manual_seed(seed)
    network.requires_grad_(True)
    optimizer = th.optim.Adam(network.parameters(), lr=lr)
    x, y = th.as_tensor(obs), th.as_tensor(actions)
    for _ in range(epochs):
        order = th.randperm(len(x), generator=generator)
        for start in range(0, len(x), batch_size):
            index = order[start : start + batch_size]
            loss = (network(x[index]) - y[index]).square().sum(dim=1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    network.requires_grad_(False)


def rms_error(network: PriorActor, obs: np.ndarray, actions: np.ndarray) -> float:
    """sqrt(E‖clone(s) − controller(s)‖²) in the normalised action space.

    :param network: the clone's actor.
    :param obs: the states, flattened (one row each).
    :param actions: the controller's actions on them, normalised to [-1, 1].
    """
    with th.no_grad():
        return float((network(th.as_tensor(obs)) - th.as_tensor(actions)).square().sum(dim=1).mean().sqrt())


def _clone(
    env: gym.Env,
    controller: Callable[[np.ndarray], Any],
    net_arch: Sequence[int],
    n_states: int,
    noise_std: float,
    dagger_rounds: int,
    held_out: float,
    epochs: int,
    batch_size: int,
    learning_rate: float,
    seed: int,
) -> tuple[PriorActor, dict[str, Any]]:
    """Collect, split, fit and run the DAgger rounds (see :func:`clone_prior`): the clone and its fit's record."""
    space = env.action_space
    assert isinstance(space, gym.spaces.Box)
    rng = np.random.default_rng(seed)
    obs, actions = collect_states(env, controller, n_states, noise_std, rng, seed=seed)
    n_test = max(1, round(held_out * len(obs)))
    order = rng.permutation(len(obs))
    test_obs, test_actions = obs[order[:n_test]], actions[order[:n_test]]
    train_obs, train_actions = obs[order[n_test:]], actions[order[n_test:]]
    th.manual_seed(seed)
    sizes = [gym.spaces.flatdim(env.observation_space), *[int(n) for n in net_arch], int(np.prod(space.shape))]
    network = PriorActor("deterministic", sizes)
    _fit(network, train_obs, train_actions, epochs, batch_size, learning_rate, seed)
    rounds = [{"states": len(train_obs), "held_out_rms_error": round(rms_error(network, test_obs, test_actions), 5)}]
    for round_index in range(dagger_rounds):
        clone = CloneController(network, env.observation_space, space)
        new_obs, new_actions = collect_states(
            env, controller, n_states, noise_std, rng, actor=clone, seed=seed + 100_000 * (round_index + 1)
        )
        train_obs, train_actions = np.concatenate([train_obs, new_obs]), np.concatenate([train_actions, new_actions])
        _fit(network, train_obs, train_actions, epochs, batch_size, learning_rate, seed + round_index + 1)
        rounds.append(
            {"states": len(train_obs), "held_out_rms_error": round(rms_error(network, test_obs, test_actions), 5)}
        )
    return network, {
        "n_states": len(train_obs) + len(test_obs),
        "n_held_out": len(test_obs),
        "train_rms_error": round(rms_error(network, train_obs, train_actions), 5),
        "held_out_rms_error": rounds[-1]["held_out_rms_error"],
        "rounds": rounds,
    }


def clone_prior(
    controller: Callable[[np.ndarray], Any],
    env_id: str,
    name: str,
    output: str | Path,
    net_arch: Sequence[int] = (400, 300),
    n_states: int = 50_000,
    noise_std: float = 0.1,
    dagger_rounds: int = 0,
    held_out: float = 0.1,
    epochs: int = 30,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    seed: int = 0,
    env_kwargs: dict[str, Any] | None = None,
    mass_scales: Sequence[float] | None = None,
    n_eval_episodes: int = 10,
    score: str | None = None,
    score_kwargs: dict[str, Any] | None = None,
    provenance: dict[str, Any] | None = None,
) -> tuple[Path, Path, CloneResult]:
    """
    Clone a controller into an SB3 DDPG/TD3 actor and write it as a prior file pair.

    :param controller: ``controller(obs) -> action`` in the env's units (``reset()`` each episode if it has one)
    :param env_id: the env to collect states in (and, with ``mass_scale``, to score the clone on)
    :param name: the prior's file stem
    :param output: the folder to write ``<name>.pth`` and ``<name>.json`` into
    :param net_arch: the actor's hidden layers
    :param n_states: states collected with the controller acting (each DAgger round collects as many again)
    :param noise_std: exploration noise on the executed action, as a fraction of the action half-range
    :param dagger_rounds: rounds in which the clone acts (with the noise) and the controller labels the states
    :param held_out: fraction of the states kept out of the fit to measure its error
    :param epochs: passes over the training states per fit
    :param batch_size: fit minibatch size
    :param learning_rate: Adam's learning rate for the fit
    :param seed: seed of the noise, the episodes and the fit
    :param env_kwargs: kwargs of the collection env
    :param mass_scales: masses to score the clone on (``mass_scale`` env kwarg; default: the prior masses,
        1.0 and 0.5); empty: no scoring. An env without a ``mass_scale`` kwarg (a goal env, say) is scored once,
        as it is, into the record's ``scores``
    :param n_eval_episodes: evaluation episodes per mass
    :param score: score function name (see :func:`~sb3_kreg.evaluation.evaluate_score`; default: the env's,
        ``bipedal`` for walkers)
    :param score_kwargs: its arguments
    :param provenance: anything else to record (the command)
    :return: the two paths and the record written to the sidecar
    """
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"name must be a plain file stem, got {name!r}")
    if not 0 < held_out < 1:
        raise ValueError(f"held_out must be in (0, 1), got {held_out!r}")
    for label, value in (("n_states", n_states), ("epochs", epochs), ("batch_size", batch_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{label} must be an int >= 1, got {value!r}")
    if isinstance(dagger_rounds, bool) or not isinstance(dagger_rounds, int) or dagger_rounds < 0:
        raise ValueError(f"dagger_rounds must be an int >= 0, got {dagger_rounds!r}")
    if not (isinstance(noise_std, (int, float)) and math.isfinite(noise_std) and noise_std >= 0):
        raise ValueError(f"noise_std must be a float >= 0, got {noise_std!r}")
    score = score if score is not None else default_score(env_id)
    if score is None:
        raise ValueError(f"score: {env_id!r} has no default score; name one (e.g. success for a goal env)")
    with_masses = takes_mass_scale(env_id)
    if mass_scales and not with_masses and not takes_any_kwargs(env_id):  # a **kwargs entry point may take it
        raise ValueError(f"mass_scales: env {env_id!r} has no mass_scale kwarg; leave mass_scales out")
    # (key in the record, env kwargs) of each evaluation: by mass, or once on the env as it is
    evaluations: list[tuple[str | None, dict[str, Any]]] = (
        [(str(scale), {"mass_scale": scale}) for scale in (PRIOR_MASS_SCALES if mass_scales is None else mass_scales)]
        if with_masses or mass_scales is not None
        else [(None, {})]
    )
    env = gym.make(env_id, **(env_kwargs or {}))
    space = env.action_space
    if not isinstance(space, gym.spaces.Box):
        raise ValueError(f"clone-prior needs a Box action space, {env_id!r} has {space}")
    _check_observation_space(env.observation_space, env_id)
    with one_torch_thread():  # the same weights from the same command on any machine
        network, fit = _clone(
            env, controller, net_arch, n_states, noise_std, dagger_rounds, held_out, epochs, batch_size,
            learning_rate, seed,
        )  # fmt: skip
    env.close()
    state = {key: value.detach().clone() for key, value in network.state_dict().items()}
    scores: dict[str, dict[str, float]] = {}
    once: dict[str, float] | None = None
    for key, kwargs in evaluations:
        eval_env = gym.make(env_id, **{**(env_kwargs or {}), **kwargs})
        try:
            with one_torch_thread():  # as export-prior scores: the walker is chaotic under reassociation
                summary = evaluate_score(
                    CloneController(network, env.observation_space, space),
                    eval_env,
                    n_episodes=n_eval_episodes,
                    seed=DEFAULT_EVAL_SEED,
                    score_fn=score,
                    score_kwargs=score_kwargs,
                ).summary()
        finally:
            eval_env.close()
        rounded = {name: round(value, 4) for name, value in summary.items()}
        if key is None:
            once = rounded
        else:
            scores[key] = rounded
    record: CloneResult = {
        "name": name,
        "sha256": tensor_hash(state),
        "algo": "behaviour cloning",
        "net_arch": [int(n) for n in net_arch],
        **space_records(env.observation_space, space),
        "controller": getattr(controller, "__qualname__", None) or type(controller).__name__,
        "env": env_id,
        "env_kwargs": env_kwargs or {},
        "clone_kwargs": {
            "n_states": n_states,
            "noise_std": noise_std,
            "dagger_rounds": dagger_rounds,
            "held_out": held_out,
            "epochs": epochs,
            "batch_size": batch_size,
            "learning_rate": learning_rate,
            "seed": seed,
            "torch_threads": 1,
        },
        **fit,
        "evaluation": {
            "env": env_id,
            "n_episodes": n_eval_episodes,
            "eval_seed": DEFAULT_EVAL_SEED,
            "score": score,
            "torch_threads": 1,
            "machine": evaluation_machine(),
        },
        **({"scores": once} if once is not None else {"scores_by_mass_scale": scores}),
        "exported_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        **(provenance or {}),
    }
    weights, meta = write_prior_files(state, record, output, name)
    return weights, meta, record


def clone_command(
    controller: str,
    env_id: str,
    name: str,
    output: str | Path,
    *,
    command: str,
    net_arch: Sequence[int] = (400, 300),
    n_states: int = 50_000,
    noise_std: float = 0.1,
    dagger_rounds: int = 0,
    epochs: int = 30,
    batch_size: int = 256,
    seed: int = 0,
    mass_scales: Sequence[float] | None = None,
    n_eval_episodes: int = 10,
    score: str | None = None,
    score_kwargs: dict[str, Any] | None = None,
) -> int:
    """``sb3-kreg clone-prior``: clone a registered controller (or a trusted ``MODULE:attribute``) into a prior
    file pair (:func:`clone_prior`) and print the fit's error and the clone's scores.

    :param controller: a registered controller's name (``bipedal-heuristic``) or ``MODULE:attribute``.
    :param env_id: the env to collect states in.
    :param name: the prior's file stem.
    :param output: the folder written into.
    :param command: the command line, recorded as the prior's provenance.
    :param net_arch: the actor's hidden layers.
    :param n_states: states collected.
    :param noise_std: exploration noise (fraction of the action half-range).
    :param dagger_rounds: DAgger rounds.
    :param epochs: fit epochs.
    :param batch_size: fit minibatch size.
    :param seed: the seed.
    :param mass_scales: masses to score the clone on (see :func:`clone_prior`).
    :param n_eval_episodes: episodes per mass.
    :param score: the score's name (default: the env's).
    :param score_kwargs: the score's kwargs.
    :return: the exit status, 0.
    :raises ConfigError: for a bad env id, controller or setting.
    """
    from sb3_kreg.config import DEMONSTRATORS, ConfigError, check_env_id
    from sb3_kreg.registry import import_registered

    check_env_id(env_id, "--env")
    registered = controller if ":" in controller else controller.replace("-", "_")
    try:
        factory = import_registered(registered, DEMONSTRATORS, "controller")
        policy = factory() if isinstance(factory, type) else factory
        weights, meta, record = clone_prior(
            policy,
            env_id,
            name,
            output,
            net_arch=net_arch,
            n_states=n_states,
            noise_std=noise_std,
            dagger_rounds=dagger_rounds,
            epochs=epochs,
            batch_size=batch_size,
            seed=seed,
            mass_scales=mass_scales,
            n_eval_episodes=n_eval_episodes,
            score=score,
            score_kwargs=score_kwargs,
            provenance={"command": command},
        )
    except (ValueError, TypeError, ImportError) as error:
        raise ConfigError(str(error)) from None
    print(f"held-out RMS action error {record['held_out_rms_error']} on {record['n_held_out']} states")
    for mass_scale, summary in record.get("scores_by_mass_scale", {}).items():
        print(f"mass {mass_scale}: score {summary.get('score_mean')}")
    if "scores" in record:
        print(f"{env_id}: score {record['scores'].get('score_mean')}")
    print(f"wrote {weights} and {meta}")
    return 0
