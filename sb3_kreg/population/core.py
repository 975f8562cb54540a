"""K independent KRegDDPG/KRegTD3 learners trained by one batched update.

A :class:`Population` takes K models of the same shapes and hyperparameters (each with its own seed,
replay buffer, prior θᴷ, λ, initialisation, action noise) and keeps a copy of their networks and Adam
states stacked along a leading member axis: every weight of shape ``[out, in]`` becomes one tensor of
shape ``[K, in, out]`` (transposed: see :func:`stacked`). One update then runs each layer of all K
members as one batched matrix product (``torch.baddbmm``), so the per-op overhead of a small
network is paid once for K members and the products are large enough for the CPU's matrix units.

Members share no data, gradients or statistics: the losses are summed over members only to make one
backward pass, and every member's gradient is that of its own loss (members' losses are independent
functions of disjoint slices). The losses are the members' own: the critic loss is
:meth:`~sb3_kreg.common.kreg_base.KRegBase._critic_loss` (the Huber loss of
:func:`~sb3_kreg.common.regularizer.huber_loss`) mapped over the member axis with ``torch.vmap``; the
regularizer is :meth:`~sb3_kreg.common.regularizer.KnowledgeRegularizer.add_penalty_grad_` with one λ per
member; Adam is PyTorch's fused kernel, elementwise, so a stacked step is K separate steps.

The models themselves keep their own tensors: :meth:`Population.write_back` copies each member's slice
(networks, targets, Adam moments, update count) into its model before anything reads or saves it, so a
member's zip is exactly a single run's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.common.regularizer import KnowledgeRegularizer, evaluate_kreg_coef
from sb3_kreg.fast.adam import FusedAdamStepper
from sb3_kreg.fast.kernels import MLPKernel, MLPNetworks
from sb3_kreg.fast.ops import flush_denormals, sample_plain_replay, soft_update_

__all__ = ["Population", "PopulationUpdate", "StackedMLP", "shared_settings", "stack_batches", "stacked", "unstacked"]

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
    settings["exact"] = model.exact
    settings["shapes"] = shapes
    settings["observation_space"] = repr(model.observation_space)
    settings["action_space"] = repr(model.action_space)
    for net in ("actor", "critic"):
        group = getattr(model, net).optimizer.param_groups[0]
        settings[f"{net}_adam"] = (type(getattr(model, net).optimizer).__name__, group["betas"], group["eps"])
        settings[f"{net}_adam"] += (group["weight_decay"], group["amsgrad"], group.get("maximize", False))
    settings["lr_schedule"] = [float(model.lr_schedule(p)) for p in (1.0, 0.5, 0.0)]
    return settings


def _prior_or_placeholder(member: KRegBase) -> list[th.Tensor]:
    """θᴷ of a member, or its own actor weights for a member without a prior (trained with λ = 0)."""
    if member.kreg is not None:
        return member.kreg.prior_tensors
    return [param.detach() for param in member.actor.parameters()]


def stacked(tensors: Sequence[th.Tensor]) -> th.Tensor:
    """
    Member tensors in a population's layout: stacked along a new leading axis, each weight ``[out, in]``
    transposed to ``[in, out]``.

    A layer is then ``x @ W + b`` with ``x`` of shape ``[K, B, in]``. In ``nn.Linear``'s ``[out, in]`` layout the
    products read ``W`` transposed and autograd returns transposed weight gradients, which it copies to the
    weights' layout (measured: one [400, 300] layer's bf16 forward and backward at K = 16 takes twice as long).
    """
    return th.stack([tensor.detach().t() if tensor.dim() == 2 else tensor.detach() for tensor in tensors])


def unstacked(tensor: th.Tensor, index: int) -> th.Tensor:
    """Member ``index``'s copy of a tensor in a population's layout (:func:`stacked`), in the member's layout."""
    part = tensor.detach()[index]
    return (part.t() if part.dim() == 2 else part).clone(memory_format=th.contiguous_format)


class StackedMLP:
    """
    K plain MLPs of one shape (:class:`~sb3_kreg.fast.kernels.MLPKernel` layouts), their weights stacked.

    Weights have shape ``[K, in, out]`` and biases ``[K, out]`` (see :func:`stacked`); the input ``[K, B, in]``.
    Autograd computes the backward pass, over the batched products.

    :param kernels: one kernel per member (the networks to copy)
    """

    def __init__(self, kernels: Sequence[MLPKernel]) -> None:
        first = kernels[0]
        self.activation = first.activation
        self.squash = first.squash
        # In place on each product's fresh output (baddbmm's backward does not need it; the activation's does).
        self._activation = th.relu_ if self.activation == "relu" else th.tanh_
        with th.no_grad():
            self.parameters: list[th.Tensor] = [
                stacked([kernel.parameters[index] for kernel in kernels]).requires_grad_()
                for index in range(len(first.parameters))
            ]

    @property
    def pairs(self) -> list[tuple[th.Tensor, th.Tensor]]:
        """``(weight, bias)`` of each layer."""
        params = self.parameters
        return [(params[index], params[index + 1]) for index in range(0, len(params), 2)]

    def forward(self, x: th.Tensor, dtype: th.dtype | None = None) -> th.Tensor:
        """
        The K networks' outputs, ``[K, B, out]``.

        :param x: the inputs, ``[K, B, in]`` (already in ``dtype``)
        :param dtype: the dtype of the matrix work (``th.bfloat16``), or None for the weights' own
        """
        pairs = self.pairs
        last = len(pairs) - 1
        for index, (weight, bias) in enumerate(pairs):
            if dtype is not None:
                weight, bias = weight.to(dtype), bias.to(dtype)
            x = th.baddbmm(bias.unsqueeze(1), x, weight)
            if index < last:
                x = self._activation(x)
        return th.tanh(x) if self.squash else x

    def select(self, index: th.Tensor) -> None:
        """Keep only the members at ``index`` (a 1-D index tensor), in that order."""
        with th.no_grad():
            self.parameters = [param.detach().index_select(0, index).requires_grad_() for param in self.parameters]


@dataclass
class PopulationUpdate:
    """Each member's losses from one update (lists of K floats; None where not computed).

    :param critic_loss: the critic loss (summed over TD3's two critics)
    :param actor_loss: ``−Q₁(s, π(s))``, on updates that update the actor
    :param kreg_loss: ``λ · ‖θ − θᴷ‖²`` (None for members without a prior)
    :param prior_distance: ``‖θ − θᴷ‖₂`` (None for members without a prior)
    """

    critic_loss: list[float]
    actor_loss: list[float] | None = None
    kreg_loss: list[float | None] | None = None
    prior_distance: list[float | None] | None = None


def stack_batches(batches: Sequence[ReplayBufferSamples]) -> ReplayBufferSamples:
    """One batch per member, stacked along a leading member axis (SB3's plain replay fields)."""
    if any(batch.discounts is not None for batch in batches):
        raise ValueError("a population trains on plain replay batches (no n-step discounts)")
    fields = zip(*(batch[:5] for batch in batches), strict=True)
    return ReplayBufferSamples(*(th.stack(field) for field in fields))


class Population:
    """
    K KRegDDPG (or KRegTD3) models trained by one batched update.

    The models must share :func:`shared_settings` (algorithm, network shapes, hyperparameters, device) and
    their update count; each keeps its own seed, replay buffer, prior, λ schedule, initialisation and action
    noise. Only SB3's default MLP networks qualify (the layout :class:`~sb3_kreg.fast.kernels.MLPKernel`
    covers), run with the fast step (``exact=False``).

    :param members: the models; their current networks and Adam states are copied in
    """

    def __init__(self, members: Sequence[KRegBase]) -> None:
        if not members:
            raise ValueError("a population needs at least one member")
        self.members = list(members)
        first = self.members[0]
        settings = shared_settings(first)
        if settings["exact"]:
            raise ValueError("a population runs the fast step: its members cannot have exact=True")
        if settings["shapes"] is None:
            raise ValueError("a population needs SB3's default MLP actor and critic (MlpPolicy, Box observations)")
        for index, member in enumerate(self.members[1:], start=1):
            other = shared_settings(member)
            differing = sorted(key for key in settings if settings[key] != other[key])
            if differing:
                raise ValueError(f"member {index} differs from member 0 in {', '.join(differing)}")
            if member._n_updates != first._n_updates:
                raise ValueError(f"member {index} has {member._n_updates} updates, member 0 {first._n_updates}")
        self.device = first.device
        self.dtype = th.bfloat16 if first.precision == "bf16" else None
        self.n_updates = first._n_updates
        self.non_finite: list[tuple[int, NonFiniteError]] = []
        kernels = [member._kernels for member in self.members]
        assert all(kernel is not None for kernel in kernels)  # checked by shared_settings (shapes)
        self._build([kernel for kernel in kernels if kernel is not None])

    # --- stacking -----------------------------------------------------------------------------------------

    def _build(self, kernels: list[MLPNetworks]) -> None:
        self.actor = StackedMLP([kernel.actor for kernel in kernels])
        self.actor_target = StackedMLP([kernel.actor_target for kernel in kernels])
        n_critics = len(kernels[0].critics)
        self.critics = [StackedMLP([kernel.critics[i] for kernel in kernels]) for i in range(n_critics)]
        self.critic_targets = [StackedMLP([kernel.critic_targets[i] for kernel in kernels]) for i in range(n_critics)]
        self._with_prior = [member.kreg is not None for member in self.members]
        self.kreg: KnowledgeRegularizer | None = None
        if any(self._with_prior):
            # Members without a prior train with λ = 0 (KRegBase enforces it): their θᴷ is a placeholder.
            priors = [_prior_or_placeholder(member) for member in self.members]
            names = [str(i) for i in range(len(priors[0]))]
            thetas = {name: stacked([prior[i] for prior in priors]) for i, name in enumerate(names)}
            self.kreg = KnowledgeRegularizer(thetas, names)
        self._make_optimizers()

    def _critic_params(self) -> list[th.Tensor]:
        return [param for critic in self.critics for param in critic.parameters]

    def _make_optimizers(self) -> None:
        """Fused Adam over the stacked tensors, with the members' Adam moments stacked in (if any)."""
        first = self.members[0]
        self.optimizers: dict[str, th.optim.Adam] = {}
        self._steppers: dict[str, FusedAdamStepper] = {}
        for net, params in (("actor", self.actor.parameters), ("critic", self._critic_params())):
            group = getattr(first, net).optimizer.param_groups[0]
            optimizer = th.optim.Adam(
                params,
                lr=group["lr"],
                betas=group["betas"],
                eps=group["eps"],
                weight_decay=group["weight_decay"],
                fused=True,
            )
            states = [
                [getattr(member, net).optimizer.state.get(param) for param in getattr(member, net).parameters()]
                for member in self.members
            ]
            if states[0] and states[0][0]:
                for index, param in enumerate(params):
                    per_member = [state[index] for state in states]
                    steps = {float(state["step"]) for state in per_member}
                    if len(steps) != 1:
                        raise ValueError(f"the members' {net} optimizers have taken different numbers of steps")
                    optimizer.state[param] = {
                        "step": th.tensor(steps.pop(), dtype=th.float32, device=param.device),
                        "exp_avg": stacked([state["exp_avg"] for state in per_member]),
                        "exp_avg_sq": stacked([state["exp_avg_sq"] for state in per_member]),
                    }
            self.optimizers[net] = optimizer
            self._steppers[net] = FusedAdamStepper(optimizer)

    def _all_nets(self, kernels: MLPNetworks) -> list[tuple[StackedMLP, MLPKernel]]:
        pairs = [(self.actor, kernels.actor), (self.actor_target, kernels.actor_target)]
        pairs += list(zip(self.critics, kernels.critics, strict=True))
        pairs += list(zip(self.critic_targets, kernels.critic_targets, strict=True))
        return pairs

    @th.no_grad()
    def write_back(self, indices: Sequence[int] | None = None) -> None:
        """
        Copy members' slices (networks, targets, Adam state, update count) into their models, e.g. before a
        model is scored or saved.

        :param indices: the members' positions (None: all)
        """
        for index in range(len(self.members)) if indices is None else indices:
            member = self.members[index]
            kernels = member._kernels
            assert kernels is not None
            for mlp, kernel in self._all_nets(kernels):
                for source, target in zip(mlp.parameters, kernel.parameters, strict=True):
                    target.copy_(unstacked(source, index))
            for name, params in (("actor", self.actor.parameters), ("critic", self._critic_params())):
                optimizer = self.optimizers[name]
                network = getattr(member, name)
                for param, member_param in zip(params, network.parameters(), strict=True):
                    state = optimizer.state.get(param)
                    if not state:
                        continue
                    network.optimizer.state[member_param] = {
                        "step": state["step"].detach().clone(),
                        "exp_avg": unstacked(state["exp_avg"], index),
                        "exp_avg_sq": unstacked(state["exp_avg_sq"], index),
                    }
            # The member's own steppers collect the (now replaced) state again if it ever trains alone.
            member._actor_stepper = FusedAdamStepper(member.actor.optimizer)
            member._critic_stepper = FusedAdamStepper(member.critic.optimizer)
            member._n_updates = self.n_updates

    @th.no_grad()
    def write_back_actors(self) -> None:
        """Copy every member's actor (only) into its model, so that it acts with its current policy."""
        targets, sources = [], []
        for index, member in enumerate(self.members):
            kernels = member._kernels
            assert kernels is not None
            targets += kernels.actor.parameters
            sources += [param[index].t() if param.dim() == 3 else param[index] for param in self.actor.parameters]
            member._n_updates = self.n_updates
        th._foreach_copy_(targets, sources)

    def remove(self, index: int) -> KRegBase:
        """
        Take member ``index`` out of the population (e.g. after a non-finite loss); the others go on unchanged.

        :param index: the member's position
        :return: its model (as last written back: its slice here is dropped, not copied)
        """
        keep = th.tensor([i for i in range(len(self.members)) if i != index], device=self.device)
        member = self.members.pop(index)
        if not self.members:
            return member
        old = {
            name: (optimizer, list(optimizer.param_groups[0]["params"])) for name, optimizer in self.optimizers.items()
        }
        for mlp in [self.actor, self.actor_target, *self.critics, *self.critic_targets]:
            mlp.select(keep)
        if self.kreg is not None:
            self.kreg = KnowledgeRegularizer(
                {name: theta.index_select(0, keep) for name, theta in self.kreg.prior_state_dict().items()},
                self.kreg.param_names,
            )
        self._with_prior.pop(index)
        for net, params in (("actor", self.actor.parameters), ("critic", self._critic_params())):
            optimizer, old_params = old[net]
            new = th.optim.Adam(params, **{k: v for k, v in optimizer.param_groups[0].items() if k != "params"})
            for old_param, param in zip(old_params, params, strict=True):
                state = optimizer.state.get(old_param)
                if state:
                    new.state[param] = {
                        "step": state["step"],
                        "exp_avg": state["exp_avg"].index_select(0, keep),
                        "exp_avg_sq": state["exp_avg_sq"].index_select(0, keep),
                    }
            self.optimizers[net] = new
            self._steppers[net] = FusedAdamStepper(new)
        return member

    def __len__(self) -> int:
        return len(self.members)

    # --- acting -------------------------------------------------------------------------------------------

    @th.no_grad()
    def act(self, observations: th.Tensor) -> th.Tensor:
        """
        Each member's deterministic action, in the actor's scaled range [-1, 1].

        :param observations: ``[K, n, obs_dim]`` float32 features (one row per env of each member)
        :return: ``[K, n, action_dim]``
        """
        return self.actor.forward(observations.to(self.dtype) if self.dtype else observations, self.dtype).float()

    # --- training -----------------------------------------------------------------------------------------

    def sample(self) -> ReplayBufferSamples:
        """One batch per member from its own replay buffer, stacked: each field ``[K, B, ...]``."""
        batch_size = self.members[0].batch_size
        batches = [sample_plain_replay(member.replay_buffer, batch_size) for member in self.members]  # type: ignore[arg-type]
        return stack_batches(batches)

    def kreg_coefs(self) -> th.Tensor:
        """Each member's λ now (its own schedule at its own progress), ``[K]``."""
        return th.tensor(
            [
                evaluate_kreg_coef(member.kreg_coef_schedule, member._current_progress_remaining)
                for member in self.members
            ],
            dtype=th.float32,
            device=self.device,
        )

    def train(self, gradient_steps: int = 1) -> PopulationUpdate | None:
        """
        ``gradient_steps`` batched updates, each with one fresh batch per member; the learning rate and λ
        follow member 0's progress (members move in lockstep) and each member's own λ schedule.

        Members whose loss turned NaN or infinite in any of these updates are listed in ``non_finite``
        (position and the error a single run would have raised); nothing is raised.

        :param gradient_steps: updates to run
        :return: the losses of the last update (None if ``gradient_steps`` is 0)
        """
        first = self.members[0]
        lr = first.lr_schedule(first._current_progress_remaining)
        for optimizer in self.optimizers.values():
            for group in optimizer.param_groups:
                group["lr"] = lr
        coefs = self.kreg_coefs()
        result = None
        non_finite: dict[int, NonFiniteError] = {}
        with flush_denormals(self.device.type == "cpu"):
            for _ in range(gradient_steps):
                result = self.update(self.sample(), coefs)
                for index, error in self.non_finite:
                    non_finite.setdefault(index, error)
        self.non_finite = sorted(non_finite.items())
        return result

    def update(self, batch: ReplayBufferSamples, kreg_coefs: th.Tensor) -> PopulationUpdate:
        """
        One update of every member from its slice of ``batch``: the fast step of
        :class:`~sb3_kreg.common.kreg_base.KRegBase`, batched over members.

        Non-finite losses do not raise: the members concerned are listed in :attr:`non_finite` (their slices
        are garbage from then on; the caller removes them) and the others' updates are unaffected.

        :param batch: each field ``[K, B, ...]``
        :param kreg_coefs: λ per member, ``[K]``
        :return: each member's losses
        """
        first = self.members[0]
        dtype = self.dtype
        self.n_updates += 1
        self.non_finite = []
        observations, actions, next_observations = batch.observations, batch.actions, batch.next_observations
        if dtype is not None:
            observations, actions, next_observations = (
                observations.to(dtype),
                actions.to(dtype),
                next_observations.to(dtype),
            )

        with th.no_grad():
            next_actions = self.actor_target.forward(next_observations, dtype)
            if first.target_noise_clip > 0:
                # TD3's target policy smoothing (DDPG's clip is 0: its noise is exactly 0 and not drawn).
                noise = th.randn_like(next_actions).mul_(first.target_policy_noise)
                noise = noise.clamp_(-first.target_noise_clip, first.target_noise_clip)
                next_actions = (next_actions + noise).clamp(-1, 1)
            target_input = th.cat([next_observations, next_actions], dim=2)
            next_qs = [critic.forward(target_input, dtype) for critic in self.critic_targets]
            next_q = next_qs[0] if len(next_qs) == 1 else th.min(th.cat(next_qs, dim=2), dim=2, keepdim=True)[0]
            target_q = batch.rewards + (1 - batch.dones) * first.gamma * next_q.float()

        # Each member's critic loss, the per-run step's own definition mapped over the member axis.
        member_loss = th.vmap(first._critic_loss)
        critic_input = th.cat([observations, actions], dim=2)
        critic_losses = [member_loss(critic.forward(critic_input, dtype).float(), target_q) for critic in self.critics]
        critic_loss = critic_losses[0] if len(critic_losses) == 1 else th.stack(critic_losses).sum(0)
        critic_loss_values = critic_loss.tolist()
        self._note_non_finite("critic loss", critic_loss_values)
        critic_params = self._critic_params()
        for param in critic_params:
            param.grad = None
        # One backward for all members: d(Σₖ Lₖ)/dθₖ = dLₖ/dθₖ, as each Lₖ depends on member k's slice only.
        critic_loss.sum().backward(inputs=critic_params)
        self._steppers["critic"].step()
        result = PopulationUpdate(critic_loss_values)
        if self.n_updates % first.policy_delay != 0:
            return result

        # Eq. (4): J(θ) = E[−Q(s, π_θ(s))], through the critic as just updated.
        actor_q = self.critics[0].forward(th.cat([observations, self.actor.forward(observations, dtype)], dim=2), dtype)
        actor_loss = -actor_q.float().mean(dim=(1, 2))
        actor_params = self.actor.parameters
        for param in actor_params:
            param.grad = None
        actor_loss.sum().backward(inputs=actor_params)
        result.actor_loss = actor_loss.tolist()
        self._note_non_finite("actor loss", result.actor_loss)
        if self.kreg is not None:
            # Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², each member with its own λ and θᴷ.
            distances = self.kreg.add_penalty_grad_(actor_params, kreg_coefs).tolist()
            coefs = kreg_coefs.tolist()
            result.prior_distance = [d if has else None for d, has in zip(distances, self._with_prior, strict=True)]
            result.kreg_loss = [
                c * d**2 if has else None for c, d, has in zip(coefs, distances, self._with_prior, strict=True)
            ]
            self._note_non_finite("kreg loss", [v if v is not None else 0.0 for v in result.kreg_loss])
        self._steppers["actor"].step()
        targets = [p for net in [*self.critic_targets, self.actor_target] for p in net.parameters]
        sources = [p for net in [*self.critics, self.actor] for p in net.parameters]
        soft_update_(targets, sources, first.tau)
        return result

    def _note_non_finite(self, quantity: str, values: list[float]) -> None:
        noted = {index for index, _ in self.non_finite}
        for index, value in enumerate(values):
            if index not in noted and not math.isfinite(value):
                member = self.members[index]
                self.non_finite.append((index, NonFiniteError(quantity, value, self.n_updates, member.num_timesteps)))
