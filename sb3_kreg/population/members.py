"""What the members of a :class:`~sb3_kreg.population.Population` must share, and their batches stacked.

A population trains K KRegDDPG/KRegTD3 models by one batched update: they must agree on everything that update
runs once for all (:func:`shared_settings`) and on what it covers (:func:`check_members`). Their Adam states are
stacked into the population's optimizers (:func:`stacked_adam`) and copied back (:func:`write_adam_back`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_kreg.common.keep_prior import KEEP_PRIOR_KEYS
from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.common.regularizer import evaluate_kreg_coef
from sb3_kreg.population.stacked import StackedMLP
from sb3_kreg.population.tail import AdamSettings

__all__ = [
    "SHARED_ATTRIBUTES",
    "adam_state",
    "check_member",
    "check_members",
    "draw_batches_",
    "kreg_coefs",
    "prior_or_placeholder",
    "shared_settings",
    "stack_batches",
    "stacked_adam",
    "write_adam_back",
]

#: Settings all members of a population must share (the batched update runs one of each).
SHARED_ATTRIBUTES = (
    "gamma",
    "tau",
    "batch_size",
    "policy_delay",
    "target_policy_noise",
    "target_noise_clip",
    "critic_loss",
    "huber_delta",
    "precision",
    "learning_starts",
    "gradient_steps",
    "train_freq",
    "device",
)


def shared_settings(model: KRegBase) -> dict[str, Any]:
    """What a model must share with the other members of its population: algorithm, shapes, hyperparameters.

    :param model: a KRegDDPG or KRegTD3
    :return: comparable values (two models can share a population iff these are equal)
    """
    kernels = model._kernels
    shapes = None
    if kernels is not None:
        nets = [kernels.actor, kernels.actor_target, *kernels.critics, *kernels.critic_targets]
        shapes = [(net.activation, net.squash, [tuple(p.shape) for p in net.parameters]) for net in nets]
    settings: dict[str, Any] = {name: getattr(model, name) for name in SHARED_ATTRIBUTES}
    settings["device"] = str(settings["device"])
    settings["algo"] = model.kreg_algo
    settings["step"] = model.step
    settings["shapes"] = shapes
    settings["observation_space"] = repr(model.observation_space)
    settings["action_space"] = repr(model.action_space)
    for net in ("actor", "critic"):
        group = getattr(model, net).optimizer.param_groups[0]
        settings[f"{net}_adam"] = (type(getattr(model, net).optimizer).__name__, group["betas"], group["eps"])
        settings[f"{net}_adam"] += (group["weight_decay"], group["amsgrad"], group.get("maximize", False))
    settings["lr_schedule"] = [float(model.lr_schedule(p)) for p in (1.0, 0.5, 0.0)]
    return settings


def prior_or_placeholder(member: KRegBase) -> list[th.Tensor]:
    """θᴷ of a member, or its own actor weights for a member without a prior (trained with λ = 0)."""
    if member.kreg is not None:
        return member.kreg.prior_tensors
    return [param.detach() for param in member.actor.parameters()]


def stack_batches(batches: Sequence[ReplayBufferSamples]) -> ReplayBufferSamples:
    """One batch per member, stacked along a leading member axis (SB3's plain replay fields)."""
    if any(batch.discounts is not None for batch in batches):
        raise ValueError("a population trains on plain replay batches (no n-step discounts)")
    fields = zip(*(batch[:5] for batch in batches), strict=True)
    return ReplayBufferSamples(*(th.stack(field) for field in fields))


def check_member(index: int, member: KRegBase) -> None:
    """What the batched update needs beyond :func:`shared_settings`: plain replay, flat float observations."""
    buffer = member.replay_buffer
    if type(buffer) is not ReplayBuffer or buffer.optimize_memory_usage or member._vec_normalize_env is not None:
        raise ValueError(
            f"member {index}: a population samples plain replay buffers (SB3's ReplayBuffer without "
            f"optimize_memory_usage or VecNormalize), got {type(buffer).__name__}"
        )
    space = member.observation_space
    if not isinstance(space, spaces.Box) or is_image_space(space):
        raise ValueError(f"member {index}: a population needs a non-image Box observation space, got {space}")


def check_members(members: Sequence[KRegBase]) -> None:
    """
    Check that models can form one population: they share :func:`shared_settings` and their update count, run
    the fast step with its written-out passes, regularize in weight space without the keep-the-prior options,
    and sample plain replay buffers of flat Box observations.

    :param members: the models (at least one)
    :raises ValueError: naming the first member and setting that does not fit
    """
    if not members:
        raise ValueError("a population needs at least one member")
    first = members[0]
    for net in ("actor", "critic"):
        AdamSettings(getattr(first, net).optimizer)  # shared (shared_settings below): checked for member 0
    settings = shared_settings(first)
    if settings["step"] == "exact":
        raise ValueError("a population runs the fast step: its members cannot have step='exact'")
    if settings["shapes"] is None:
        if first._fast_step is not None and not first._fast_step.private_ops:
            raise ValueError(
                "a population needs torch's private ops (torch._foreach_*, torch.ops.aten.*_backward), which "
                "this torch lacks (model._fast_step.private_ops is False); train these runs on their own"
            )
        raise ValueError("a population needs SB3's default MLP actor and critic (MlpPolicy, Box observations)")
    for index, member in enumerate(members):
        options = [key for key in KEEP_PRIOR_KEYS if getattr(member, key, None) not in (None, 0, False)]
        if options:
            raise ValueError(
                f"member {index} sets {', '.join(options)}: a population trains without the keep-the-prior "
                "options; train these runs on their own (sb3-kreg train, or sweep's local backend)"
            )
        if member.kreg_space != "weights":
            raise ValueError(
                f"member {index} has kreg_space={member.kreg_space!r}: a population regularizes in weight space "
                "only; train action-space runs on their own (sb3-kreg train, or sweep's local backend)"
            )
    for index, member in enumerate(members[1:], start=1):
        other = shared_settings(member)
        differing = sorted(key for key in settings if settings[key] != other[key])
        if differing:
            raise ValueError(f"member {index} differs from member 0 in {', '.join(differing)}")
        if member._n_updates != first._n_updates:
            raise ValueError(f"member {index} has {member._n_updates} updates, member 0 {first._n_updates}")
    for index, member in enumerate(members):
        check_member(index, member)


def stacked_adam(members: Sequence[KRegBase], net: str, mlps: Sequence[StackedMLP]) -> th.optim.Adam:
    """
    Fused Adam over stacked networks, with the members' Adam moments stacked in (if they have any).

    :param members: the models
    :param net: ``"actor"`` or ``"critic"``: whose optimizer (its settings are member 0's)
    :param mlps: the stacked networks that optimizer trains, in its parameters' order (TD3: both critics)
    :raises ValueError: if the members' optimizers have taken different numbers of steps
    """
    group = getattr(members[0], net).optimizer.param_groups[0]
    optimizer = th.optim.Adam(
        [mlp.flat for mlp in mlps],
        lr=group["lr"],
        betas=group["betas"],
        eps=group["eps"],
        weight_decay=group["weight_decay"],
        fused=True,
    )
    states = [
        [getattr(member, net).optimizer.state.get(param) for param in getattr(member, net).parameters()]
        for member in members
    ]
    if not (states[0] and states[0][0]):
        return optimizer
    steps = {float(state["step"]) for member_states in states for state in member_states}
    if len(steps) != 1:
        raise ValueError(f"the members' {net} optimizers have taken different numbers of steps")
    step = steps.pop()
    start = 0
    for mlp in mlps:  # TD3's critic optimizer holds both critics' parameters, one after the other
        count = 2 * len(mlp.parameters)
        moments = {
            key: mlp.layout.pack(
                [[state[key] for state in member[start : start + count]] for member in states], constants=False
            )
            for key in ("exp_avg", "exp_avg_sq")
        }
        optimizer.state[mlp.flat] = {"step": th.tensor(step, dtype=th.float32, device=mlp.flat.device), **moments}
        start += count
    return optimizer


def write_adam_back(optimizer: th.optim.Adam, mlps: Sequence[StackedMLP], index: int, network: BaseModel) -> None:
    """
    Copy member ``index``'s slice of a stacked optimizer's state into its own network's optimizer.

    :param optimizer: the stacked optimizer (:func:`stacked_adam`)
    :param mlps: the stacked networks it trains, in its order
    :param index: the member's position
    :param network: the member's actor or critic (its ``optimizer`` receives the state)
    """
    member_params = list(network.parameters())
    start = 0
    for mlp in mlps:
        state = optimizer.state.get(mlp.flat)
        count = 2 * len(mlp.parameters)
        if state:
            moments = [mlp.layout.member(state[key], index) for key in ("exp_avg", "exp_avg_sq")]
            for param, exp_avg, exp_avg_sq in zip(member_params[start : start + count], *moments, strict=True):
                network.optimizer.state[param] = {
                    "step": state["step"].detach().clone(),
                    "exp_avg": exp_avg,
                    "exp_avg_sq": exp_avg_sq,
                }
        start += count


def draw_batches_(members: Sequence[KRegBase], batch_size: int, staged: dict[str, np.ndarray]) -> None:
    """
    One batch per member from its own replay buffer, gathered straight into stacked arrays: the same indices from
    the same NumPy random stream as :func:`~sb3_kreg.fast.ops.sample_plain_replay`.

    :param members: the models
    :param batch_size: transitions per member
    :param staged: by buffer field (``observations``, ``actions``, ``next_observations``, ``dones``,
        ``timeouts``, ``rewards``), an array ``[K, batch_size, n]`` to fill
    """
    for index, member in enumerate(members):
        buffer = member.replay_buffer
        assert buffer is not None
        upper_bound = buffer.buffer_size if buffer.full else buffer.pos
        batch_inds = np.random.randint(0, upper_bound, size=batch_size)
        env_inds = np.random.randint(0, high=buffer.n_envs, size=(batch_size,))
        rows = batch_inds * buffer.n_envs + env_inds if buffer.n_envs > 1 else batch_inds
        n_rows = buffer.buffer_size * buffer.n_envs
        for name in staged:
            array = getattr(buffer, name)
            target = staged[name][index]
            source = array.reshape(n_rows, -1)
            if source.dtype == target.dtype:
                np.take(source, rows, axis=0, out=target, mode="clip")
            else:
                target[...] = source.take(rows, axis=0)


def kreg_coefs(members: Sequence[KRegBase], device: th.device) -> th.Tensor:
    """Each member's λ now (its own schedule at its own progress), ``[K]`` float32 on ``device``."""
    coefs = [evaluate_kreg_coef(member.kreg_coef_schedule, member._current_progress_remaining) for member in members]
    return th.tensor(coefs, dtype=th.float32, device=device)


def adam_state(optimizer: th.optim.Optimizer, param: th.Tensor) -> dict[str, Any]:
    """An Adam optimizer's state of ``param`` (created as ``th.optim.Adam`` creates it, if it has none)."""
    state = optimizer.state[param]
    if not state:
        state["step"] = th.tensor(0.0, dtype=th.float32, device=param.device)
        state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
        state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
    return state
