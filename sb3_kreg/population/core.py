"""K independent KRegDDPG/KRegTD3 learners trained by one batched update.

A :class:`Population` takes K models of the same shapes and hyperparameters (each with its own seed,
replay buffer, prior θᴷ, λ, initialisation, action noise) and keeps a copy of their networks and Adam
states stacked along a leading member axis (:class:`~sb3_kreg.population.stacked.StackedMLP`: one
``[K, in + 1, out]`` tensor per layer, weights and bias together, all layers of a network in one flat
tensor). One update then runs each layer of all K members as one batched matrix product, so the per-op
overhead of a small network is paid once for K members and the products are large enough for the CPU's
matrix units.

The update is the fast step of :class:`~sb3_kreg.common.kreg_base.KRegBase` with its passes written out (as
the single run's ``_kernel_update`` does), batched over members: the TD target from the target networks,
the critic's Huber (or squared) TD loss and its gradient ``clamp(δ, ±σ)/B`` (or ``2δ/B``), the actor's
``−Q₁(s, π(s))`` through the critic as just updated, the regularizer's gradient ``2λ(θ − θᴷ)`` with one λ
per member, PyTorch's fused Adam (elementwise: a stacked step is K separate steps) and the Polyak update.
Members share no data, gradients or statistics: every batched product multiplies each member's slice by
its own weights, and every elementwise pass is elementwise. A population of one computes the single run's
update up to floating-point reassociation (``tests/test_population.py``).

The models themselves keep their own tensors: :meth:`Population.write_back` copies each member's slice
(networks, targets, Adam moments, update count) into its model before anything reads or saves it, so a
member's zip is exactly a single run's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from sb3_kreg.common import losses
from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.common.regularizer import add_stacked_penalty_grad_
from sb3_kreg.fast.adam import FusedAdamStepper
from sb3_kreg.fast.kernels import MLPKernel, MLPNetworks
from sb3_kreg.fast.ops import copy_all_, flush_denormals, sample_plain_replay, soft_update_
from sb3_kreg.population.members import (
    adam_state,
    check_members,
    draw_batches_,
    kreg_coefs,
    prior_or_placeholder,
    stack_batches,
    stacked_adam,
    write_adam_back,
)
from sb3_kreg.population.stacked import StackedMLP, Workspace, ones_column_buffer
from sb3_kreg.population.tail import TailKernels

__all__ = ["Population", "PopulationUpdate", "StackedMLP"]

#: bf16 populations pad their layers' rows and columns to a multiple of this (64 bytes of bfloat16).
BF16_ALIGN = 32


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


class Population:
    """
    K KRegDDPG (or KRegTD3) models trained by one batched update.

    The models must share :func:`~sb3_kreg.population.members.shared_settings` (algorithm, network shapes,
    hyperparameters, device) and their update count; each keeps its own seed, replay buffer, prior, λ schedule,
    initialisation and action noise. Only SB3's default MLP networks on Box observations with plain replay
    buffers qualify (the layout :class:`~sb3_kreg.fast.kernels.MLPKernel` covers), run with the fast step
    (``step="fast"``).

    :param members: the models; their current networks and Adam states are copied in
    :param compiled: run the elementwise end of each network's update (the bf16 gradient's cast, the
        regularizer, Adam, the Polyak update, the bf16 copies) as one compiled function
        (:mod:`~sb3_kreg.population.tail`); the same math up to rounding, faster, a few seconds of compiling
        per population size
    """

    def __init__(self, members: Sequence[KRegBase], compiled: bool = False) -> None:
        check_members(members)
        self.members = list(members)
        first = self.members[0]
        self.device = first.device
        #: The dtype of the matrix work: bfloat16 for ``precision="bf16"``, else None (the weights' float32).
        self.dtype = th.bfloat16 if first.precision == "bf16" else None
        self.batch_size = first.batch_size
        self.n_updates = first._n_updates
        self.non_finite: list[tuple[int, NonFiniteError]] = []
        #: Whether every model's own actor equals its slice here (False after an update, until written back).
        self.actors_written_back = True
        kernels = [member._kernels for member in self.members]
        assert all(kernel is not None for kernel in kernels)  # checked by shared_settings (shapes)
        #: Whether the elementwise end of the update runs compiled (see ``compiled`` above).
        self.compiled = compiled
        self._tails: dict[str, TailKernels] | None = None
        self._build([kernel for kernel in kernels if kernel is not None])
        if compiled:
            self._tails = {net: TailKernels(optimizer, first.tau) for net, optimizer in self.optimizers.items()}

    # --- stacking -----------------------------------------------------------------------------------------

    def _build(self, kernels: list[MLPNetworks]) -> None:
        # bf16: rows and columns padded to whole 64-byte rows for the matrix units (see stacked.py).
        align = 1 if self.dtype is None else BF16_ALIGN

        def stack(nets: list[MLPKernel]) -> StackedMLP:
            return StackedMLP.of([net.parameters for net in nets], nets[0].activation, nets[0].squash, align)

        self.actor = stack([kernel.actor for kernel in kernels])
        self.actor_target = stack([kernel.actor_target for kernel in kernels])
        n_critics = len(kernels[0].critics)
        self.critics = [stack([kernel.critics[i] for kernel in kernels]) for i in range(n_critics)]
        self.critic_targets = [stack([kernel.critic_targets[i] for kernel in kernels]) for i in range(n_critics)]
        self._with_prior = [member.kreg is not None for member in self.members]
        #: θᴷ of every member in the actor's layout (a placeholder for members without a prior, whose λ is 0).
        self.prior: th.Tensor | None = None
        if any(self._with_prior):
            self.prior = self.actor.layout.pack([prior_or_placeholder(member) for member in self.members])
        self._make_optimizers()
        self._allocate()

    def _nets(self) -> list[StackedMLP]:
        return [self.actor, self.actor_target, *self.critics, *self.critic_targets]

    def _trained(self) -> dict[str, list[StackedMLP]]:
        return {"actor": [self.actor], "critic": self.critics}

    def _make_optimizers(self) -> None:
        """Fused Adam over the stacked tensors, with the members' Adam moments stacked in (if any)."""
        self.optimizers: dict[str, th.optim.Adam] = {}
        self._steppers: dict[str, FusedAdamStepper] = {}
        for net, mlps in self._trained().items():
            optimizer = stacked_adam(self.members, net, mlps)
            for mlp in mlps:
                mlp.flat.grad = th.zeros_like(mlp.flat)
            self.optimizers[net] = optimizer
            self._steppers[net] = FusedAdamStepper(optimizer)

    def _allocate(self) -> None:
        """The buffers of an update: inputs with their ones column, activations, bf16 copies and gradients."""
        k, batch, device = len(self.members), self.batch_size, self.device
        matrix = self.dtype or th.float32
        self._obs_dim = self.actor.layout.shapes[0][0]
        self._action_dim = self.actor.layout.shapes[-1][1]
        width = self._obs_dim + self._action_dim
        obs_columns, critic_columns = self.actor.layout.blocks[0][0], self.critics[0].layout.blocks[0][0]
        self._obs_in = ones_column_buffer(k, batch, self._obs_dim, matrix, device, obs_columns)
        self._next_obs_in = ones_column_buffer(k, batch, self._obs_dim, matrix, device, obs_columns)
        self._critic_in = ones_column_buffer(k, batch, width, matrix, device, critic_columns)
        self._next_critic_in = ones_column_buffer(k, batch, width, matrix, device, critic_columns)
        # The batch as sampled (float32), before its copy into the input buffers.
        self._staged = {
            "observations": np.zeros((k, batch, self._obs_dim), dtype=np.float32),
            "actions": np.zeros((k, batch, self._action_dim), dtype=np.float32),
            "next_observations": np.zeros((k, batch, self._obs_dim), dtype=np.float32),
            "dones": np.zeros((k, batch, 1), dtype=np.float32),
            "timeouts": np.zeros((k, batch, 1), dtype=np.float32),
            "rewards": np.zeros((k, batch, 1), dtype=np.float32),
        }
        self._actor_ws = Workspace(self.actor.layout, batch, matrix, device)
        self._critic_ws = Workspace(self.critics[0].layout, batch, matrix, device)
        self._act_buffers: dict[int, tuple[th.Tensor, Workspace]] = {}
        # bf16: one cast copy per layout (a network's copy is dead once its passes are done: targets, online
        # networks and TD3's two critics take turns) and one bf16 gradient per layout, cast into the float32 .grad.
        self._actor_cast = self._critic_cast = self._actor_grad = self._critic_grad = None
        # The critics' own bf16 copies: the one made for the actor's update is still current when the next update
        # starts (nothing changes a critic in between), so it is reused then (see _critic_weights).
        self._critic_casts: list[th.Tensor] = []
        self._critic_cast_keys: list[tuple[int, int] | None] = [None] * len(self.critics)
        self._critic_steps = 0
        if self.dtype is not None:
            self._actor_cast = self.actor.layout.zeros(self.dtype, device)
            self._critic_cast = self.critics[0].layout.zeros(self.dtype, device)
            self._critic_casts = [critic.layout.zeros(self.dtype, device) for critic in self.critics]
            self._actor_grad = self.actor.layout.zeros(self.dtype, device)
            self._critic_grad = self.critics[0].layout.zeros(self.dtype, device)
        self._diff = self.actor.layout.zeros(th.float32, device) if self.prior is not None else None
        # The compiled update writes every network's bf16 copy as it steps it: one copy per network, made
        # current here at the first update (and again after the population changes).
        self._own_casts: dict[str, th.Tensor] = {}
        self._casts_current = False
        if self.dtype is not None and self.compiled:
            self._own_casts["actor"] = self.actor.layout.zeros(self.dtype, device)
            self._own_casts["actor_target"] = self.actor.layout.zeros(self.dtype, device)
            for index, target in enumerate(self.critic_targets):
                self._own_casts[f"critic_target_{index}"] = target.layout.zeros(self.dtype, device)

    @th.no_grad()
    def member_tensors(self, index: int) -> list[th.Tensor]:
        """
        Member ``index``'s state in its model's layout (copies): the parameters of the actor, actor target,
        critics and critic targets (weight, bias of each layer), then each trained parameter's Adam moments
        (``exp_avg``, ``exp_avg_sq``), actor first.
        """
        tensors = [t for mlp in self._nets() for t in mlp.layout.member(mlp.flat, index)]
        for net, mlps in self._trained().items():
            optimizer = self.optimizers[net]
            for mlp in mlps:
                state = optimizer.state.get(mlp.flat)
                if not state:
                    continue
                moments = [mlp.layout.member(state[key], index) for key in ("exp_avg", "exp_avg_sq")]
                tensors += [t for pair in zip(*moments, strict=True) for t in pair]
        return tensors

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
            pairs = [(self.actor, kernels.actor), (self.actor_target, kernels.actor_target)]
            pairs += list(zip(self.critics, kernels.critics, strict=True))
            pairs += list(zip(self.critic_targets, kernels.critic_targets, strict=True))
            for mlp, kernel in pairs:
                copy_all_(kernel.parameters, mlp.layout.member(mlp.flat, index))
            for net, mlps in self._trained().items():
                write_adam_back(self.optimizers[net], mlps, index, getattr(member, net))
            # The member's own steppers collect the (now replaced) state again if it ever trains alone.
            member._actor_stepper = FusedAdamStepper(member.actor.optimizer)
            member._critic_stepper = FusedAdamStepper(member.critic.optimizer)
            member._n_updates = self.n_updates
        if indices is None or len(set(indices)) == len(self.members):
            self.actors_written_back = True

    @th.no_grad()
    def write_back_actors(self) -> None:
        """Copy every member's actor (only) into its model, so that it acts with its current policy."""
        targets, sources = [], []
        for index, member in enumerate(self.members):
            kernels = member._kernels
            assert kernels is not None
            targets += kernels.actor.parameters
            sources += self.actor.layout.member(self.actor.flat, index)
            member._n_updates = self.n_updates
        copy_all_(targets, sources)
        self.actors_written_back = True

    def remove(self, index: int) -> KRegBase:
        """
        Take member ``index`` out of the population (e.g. after a non-finite loss); the others go on unchanged.

        :param index: the member's position
        :return: its model (as last written back: its slice here is dropped, not copied)
        """
        keep = th.tensor([i for i in range(len(self.members)) if i != index], device=self.device)
        member = self.members.pop(index)
        self._with_prior.pop(index)
        if not self.members:
            return member
        old_states = {
            net: [self.optimizers[net].state.get(mlp.flat) for mlp in mlps] for net, mlps in self._trained().items()
        }
        old_layout = self.actor.layout  # every network's layout has K members; the actor's also fits θᴷ
        old_layouts = {id(mlp): mlp.layout for mlp in self._nets()}
        for mlp in self._nets():
            mlp.select(keep)
        if self.prior is not None:
            self.prior = old_layout.select(self.prior, keep)[1]
        for net, mlps in self._trained().items():
            optimizer = self.optimizers[net]
            new = th.optim.Adam(
                [mlp.flat for mlp in mlps], **{k: v for k, v in optimizer.param_groups[0].items() if k != "params"}
            )
            for mlp, state in zip(mlps, old_states[net], strict=True):
                mlp.flat.grad = th.zeros_like(mlp.flat)
                if state:
                    new.state[mlp.flat] = {"step": state["step"]}
                    for key in ("exp_avg", "exp_avg_sq"):
                        new.state[mlp.flat][key] = old_layouts[id(mlp)].select(state[key], keep)[1]
            self.optimizers[net] = new
            self._steppers[net] = FusedAdamStepper(new)
        self._allocate()
        return member

    def __len__(self) -> int:
        return len(self.members)

    # --- acting -------------------------------------------------------------------------------------------

    @th.no_grad()
    def act(self, observations: th.Tensor) -> th.Tensor:
        """
        Each member's deterministic action, in the actor's scaled range [-1, 1], from its float32 weights (as a
        single run acts; the products are batched over members, so they equal the run's up to reassociation).

        :param observations: ``[K, n, obs_dim]`` float32 features (one row per env of each member)
        :return: ``[K, n, action_dim]``
        """
        n = observations.shape[1]
        if n not in self._act_buffers:
            layout = self.actor.layout
            columns = layout.blocks[0][0]
            inputs = ones_column_buffer(len(self.members), n, self._obs_dim, th.float32, self.device, columns)
            self._act_buffers[n] = (inputs, Workspace(layout, n, th.float32, self.device))
        inputs, workspace = self._act_buffers[n]
        inputs[..., : self._obs_dim].copy_(observations)
        return self.actor.forward(inputs, self.actor.parameters, workspace).clone()

    # --- training -----------------------------------------------------------------------------------------

    def sample(self) -> ReplayBufferSamples:
        """One batch per member from its own replay buffer, stacked: each field ``[K, B, ...]``."""
        batches = [sample_plain_replay(member.replay_buffer, self.batch_size) for member in self.members]  # type: ignore[arg-type]
        return stack_batches(batches)

    def _draw(self) -> None:
        """
        :meth:`sample` without the copies: each member's batch (the same indices from the same NumPy random
        stream as :func:`~sb3_kreg.fast.ops.sample_plain_replay`) gathered straight into the staged arrays.
        """
        draw_batches_(self.members, self.batch_size, self._staged)
        self._load_staged()

    def _load_staged(self) -> None:
        """Copy the staged batch into the input buffers (cast to the matrix work's dtype)."""
        staged = {name: th.from_numpy(array) for name, array in self._staged.items()}
        if self.device.type != "cpu":
            staged = {name: tensor.to(self.device, non_blocking=True) for name, tensor in staged.items()}
        obs, width = self._obs_dim, self._obs_dim + self._action_dim
        self._obs_in[..., :obs].copy_(staged["observations"])
        self._critic_in[..., :obs].copy_(staged["observations"])
        self._critic_in[..., obs:width].copy_(staged["actions"])
        self._next_obs_in[..., :obs].copy_(staged["next_observations"])
        self._next_critic_in[..., :obs].copy_(staged["next_observations"])
        # Only dones that are not due to timeouts, as in SB3.
        self._rewards = staged["rewards"]
        self._dones = staged["dones"] * (1 - staged["timeouts"])

    def _load(self, batch: ReplayBufferSamples) -> None:
        """Copy a stacked batch (:func:`stack_batches`) into the input buffers."""
        k, batch_size = len(self.members), self.batch_size
        fields = {
            "observations": batch.observations,
            "actions": batch.actions,
            "next_observations": batch.next_observations,
            "rewards": batch.rewards,
        }
        for name, tensor in fields.items():
            self._staged[name][...] = tensor.detach().cpu().reshape(k, batch_size, -1).numpy()
        self._staged["dones"][...] = batch.dones.detach().cpu().reshape(k, batch_size, 1).numpy()
        self._staged["timeouts"][...] = 0.0  # already applied to the batch's dones
        self._load_staged()

    def kreg_coefs(self) -> th.Tensor:
        """Each member's λ now (its own schedule at its own progress), ``[K]``."""
        return kreg_coefs(self.members, self.device)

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
                self._draw()
                result = self._update(coefs)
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

        :param batch: each field ``[K, B, ...]`` (:func:`stack_batches`)
        :param kreg_coefs: λ per member, ``[K]``
        :return: each member's losses
        """
        self._load(batch)
        return self._update(kreg_coefs)

    def _critic_weights(self, index: int) -> list[th.Tensor]:
        """Critic ``index``'s layers for a pass: float32 itself, or its bf16 copy (cast again only if it changed)."""
        critic = self.critics[index]
        if self.dtype is None:
            return critic.parameters
        # Adam's fused kernel does not bump the tensor's version counter: count its steps too.
        key = (critic.flat._version, self._critic_steps)
        if self._critic_cast_keys[index] == key:
            return critic.layout.views(self._critic_casts[index])
        self._critic_cast_keys[index] = key
        return critic.weights(self._critic_casts[index])

    def _cast(self, name: str, net: StackedMLP) -> list[th.Tensor]:
        """A network's layers for a pass: its compiled update's bf16 copy (bf16), or the float32 layers."""
        return net.parameters if self.dtype is None else net.layout.views(self._own_casts[name])

    def _make_casts_current(self) -> None:
        """The compiled update's bf16 copies of the actor, the actor target and the critic targets, made anew."""
        if self.dtype is None or self._casts_current:
            return
        self.actor.weights(self._own_casts["actor"])
        self.actor_target.weights(self._own_casts["actor_target"])
        for index, target in enumerate(self.critic_targets):
            target.weights(self._own_casts[f"critic_target_{index}"])
        self._casts_current = True

    @th.no_grad()
    def _update(self, kreg_coefs: th.Tensor) -> PopulationUpdate:
        """One update from the batch in the input buffers (:meth:`_draw` or :meth:`_load`)."""
        first = self.members[0]
        self.n_updates += 1
        self.non_finite = []
        self.actors_written_back = False
        obs, width = self._obs_dim, self._obs_dim + self._action_dim
        tails = self._tails
        if tails is not None:
            self._make_casts_current()
        # TD3 moves the targets with the actor, every policy_delay updates; DDPG at every update.
        actor_turn = self.n_updates % first.policy_delay == 0

        # The TD target, from the target networks. The target actor writes its actions into the target
        # critic's input.
        next_actions = self._next_critic_in[..., obs:width]
        if tails is not None:
            weights = self._cast("actor_target", self.actor_target)
        else:
            weights = self.actor_target.weights(self._actor_cast)
        self.actor_target.forward(self._next_obs_in, weights, self._actor_ws, out=next_actions)
        if first.target_noise_clip > 0:
            # TD3's target policy smoothing (DDPG's clip is 0: its noise is exactly 0 and not drawn).
            noise = th.randn_like(next_actions).mul_(first.target_policy_noise)
            next_actions.copy_(losses.smoothed_target_action(next_actions, noise, first.target_noise_clip))
        next_qs = []
        for index, target in enumerate(self.critic_targets):
            if tails is not None:
                weights = self._cast(f"critic_target_{index}", target)
            else:
                weights = target.weights(self._critic_cast)
            next_qs.append(target.forward(self._next_critic_in, weights, self._critic_ws).float())
        target_q = losses.td_target(self._rewards, self._dones, first.gamma, losses.min_q(next_qs))

        # Each critic: forward, the loss's gradient, backward into its gradient (bf16: cast into the float32
        # .grad), then (compiled) its Adam step with its target's Polyak update and bf16 copies.
        critic_loss: th.Tensor | None = None
        for index, critic in enumerate(self.critics):
            weights = self._critic_weights(index)
            current_q = critic.forward(self._critic_in, weights, self._critic_ws)
            loss, grad_q = losses.critic_loss_and_grad(
                current_q.float(), target_q, first.critic_loss, first.huber_delta
            )
            grad = critic.flat.grad if self._critic_grad is None else self._critic_grad
            assert grad is not None
            grads = critic.layout.views(grad)
            critic.backward(grad_q.to(current_q.dtype), current_q, self._critic_in, weights, self._critic_ws, grads)
            if tails is not None:
                target = self.critic_targets[index]
                tails["critic"].step(
                    critic.layout,
                    critic.flat,
                    grad,
                    adam_state(self.optimizers["critic"], critic.flat),
                    self.optimizers["critic"].param_groups[0]["lr"],
                    cast=self._critic_casts[index] if self.dtype is not None else None,
                    target=target.flat if actor_turn else None,
                    target_cast=self._own_casts.get(f"critic_target_{index}") if actor_turn else None,
                )
            elif self._critic_grad is not None:
                critic.flat.grad.copy_(self._critic_grad)  # type: ignore[union-attr]
            critic_loss = loss if critic_loss is None else critic_loss + loss
        assert critic_loss is not None
        critic_loss_values = critic_loss.tolist()
        self._note_non_finite("critic loss", critic_loss_values)
        if tails is None:
            self._steppers["critic"].step()
        self._critic_steps += 1
        if tails is not None and self.dtype is not None:
            for index, critic in enumerate(self.critics):  # the bf16 copies just written are current
                self._critic_cast_keys[index] = (critic.flat._version, self._critic_steps)
        result = PopulationUpdate(critic_loss_values)
        if not actor_turn:
            return result

        # Eq. (4): J(θ) = E[−Q₁(s, π_θ(s))], through the critic as just updated. The actor writes π(s) into the
        # critic's input (the batch's actions there are not needed any more).
        actor, q1 = self.actor, self.critics[0]
        actor_weights = self._cast("actor", actor) if tails is not None else actor.weights(self._actor_cast)
        pi = self._critic_in[..., obs:width]
        actor.forward(self._obs_in, actor_weights, self._actor_ws, out=pi)
        q1_weights = self._critic_weights(0)
        actor_q = q1.forward(self._critic_in, q1_weights, self._critic_ws)
        actor_loss = losses.actor_loss(actor_q)
        # dJ/dQ; only the action's gradient through the critic, none for the critic's weights.
        grad_q = losses.actor_loss_grad(actor_q)
        grad_input = q1.backward(grad_q, actor_q, self._critic_in, q1_weights, self._critic_ws, input_grad=True)
        assert grad_input is not None
        grad = actor.flat.grad if self._actor_grad is None else self._actor_grad
        assert grad is not None and actor.flat.grad is not None
        actor.backward(
            grad_input[..., obs:width], pi, self._obs_in, actor_weights, self._actor_ws, actor.layout.views(grad)
        )
        result.actor_loss = actor_loss.tolist()
        self._note_non_finite("actor loss", result.actor_loss)
        distance: th.Tensor | None = None
        if tails is not None:
            # Eq. (5) inside the compiled step: the penalty's gradient 2λₖ(θₖ − θₖᴷ) joins the actor's.
            distance = tails["actor"].step(
                actor.layout,
                actor.flat,
                grad,
                adam_state(self.optimizers["actor"], actor.flat),
                self.optimizers["actor"].param_groups[0]["lr"],
                cast=self._own_casts.get("actor"),
                target=self.actor_target.flat,
                target_cast=self._own_casts.get("actor_target"),
                prior=self.prior,
                kreg_coefs=kreg_coefs if self.prior is not None else None,
            )
        elif self.prior is not None:
            # Eq. (5): J^K(θ) = J(θ) + λ Σ(θ − θᴷ)², each member with its own λ and θᴷ: the penalty's gradient
            # 2λₖ(θₖ − θₖᴷ) joins the actor's.
            distance = self._add_penalty_grad(kreg_coefs)
        elif self._actor_grad is not None:
            actor.flat.grad.copy_(self._actor_grad)
        if distance is not None:
            distances = distance.tolist()
            coefs = kreg_coefs.tolist()
            result.prior_distance = [d if has else None for d, has in zip(distances, self._with_prior, strict=True)]
            result.kreg_loss = [
                losses.penalty_value(c, d) if has else None
                for c, d, has in zip(coefs, distances, self._with_prior, strict=True)
            ]
            self._note_non_finite("kreg loss", [v if v is not None else 0.0 for v in result.kreg_loss])
        if tails is None:
            self._steppers["actor"].step()
            targets = [net.flat for net in [*self.critic_targets, self.actor_target]]
            sources = [net.flat for net in [*self.critics, self.actor]]
            soft_update_(targets, sources, first.tau)
        elif TailKernels.failed():
            self._tails = None  # compiling failed (warned): the eager update from the next update on
        return result

    def _add_penalty_grad(self, kreg_coefs: th.Tensor) -> th.Tensor:
        """
        Add ``2λₖ(θₖ − θₖᴷ)`` to each member's actor gradient
        (:func:`~sb3_kreg.common.regularizer.add_stacked_penalty_grad_`), after the bf16 gradient's cast to float32.

        :param kreg_coefs: λ per member, ``[K]``
        :return: ``‖θₖ − θₖᴷ‖₂`` per member, ``[K]``
        """
        assert self.prior is not None and self._diff is not None
        actor = self.actor
        diff = th.sub(actor.flat, self.prior, out=self._diff)
        assert actor.flat.grad is not None
        if self._actor_grad is not None:
            actor.flat.grad.copy_(self._actor_grad)  # (an addcmul reading the bf16 gradient is twice as slow)
        return add_stacked_penalty_grad_(actor.layout.views(actor.flat.grad), actor.layout.views(diff), kreg_coefs)

    def _note_non_finite(self, quantity: str, values: list[float]) -> None:
        noted = {index for index, _ in self.non_finite}
        for index, value in enumerate(values):
            if index not in noted and not math.isfinite(value):
                member = self.members[index]
                self.non_finite.append((index, NonFiniteError(quantity, value, self.n_updates, member.num_timesteps)))
