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
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from torch.nn import functional as F

from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.common.keep_prior import KEEP_PRIOR_KEYS
from sb3_kreg.common.kreg_base import KRegBase
from sb3_kreg.common.regularizer import evaluate_kreg_coef
from sb3_kreg.fast.adam import FusedAdamStepper
from sb3_kreg.fast.kernels import MLPKernel, MLPNetworks
from sb3_kreg.fast.ops import copy_all_, flush_denormals, sample_plain_replay, soft_update_
from sb3_kreg.population.stacked import StackedMLP, Workspace, ones_column_buffer
from sb3_kreg.population.tail import AdamSettings, TailKernels

__all__ = ["Population", "PopulationUpdate", "StackedMLP", "shared_settings", "stack_batches", "stacked", "unstacked"]

#: bf16 populations pad their layers' rows and columns to a multiple of this (64 bytes of bfloat16).
BF16_ALIGN = 32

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
    """Tensors stacked along a new leading axis, each weight ``[out, in]`` transposed to ``[in, out]``."""
    return th.stack([tensor.detach().t() if tensor.dim() == 2 else tensor.detach() for tensor in tensors])


def unstacked(tensor: th.Tensor, index: int) -> th.Tensor:
    """Entry ``index`` of a tensor :func:`stacked` made, in its own layout (a copy)."""
    part = tensor.detach()[index]
    return (part.t() if part.dim() == 2 else part).clone(memory_format=th.contiguous_format)


def stack_batches(batches: Sequence[ReplayBufferSamples]) -> ReplayBufferSamples:
    """One batch per member, stacked along a leading member axis (SB3's plain replay fields)."""
    if any(batch.discounts is not None for batch in batches):
        raise ValueError("a population trains on plain replay batches (no n-step discounts)")
    fields = zip(*(batch[:5] for batch in batches), strict=True)
    return ReplayBufferSamples(*(th.stack(field) for field in fields))


def _check_member(index: int, member: KRegBase) -> None:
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


def critic_loss_and_grad(
    current_q: th.Tensor, target_q: th.Tensor, kind: str, huber_delta: float
) -> tuple[th.Tensor, th.Tensor]:
    """
    Each member's critic loss and its gradient w.r.t. ``current_q``: the single run's kernel step, per member.

    :param current_q: ``[K, B, 1]`` float32
    :param target_q: ``[K, B, 1]`` float32
    :param kind: ``"huber"`` (bound ``huber_delta``) or ``"mse"``
    :param huber_delta: the Huber bound σ
    :return: the losses ``[K]`` (means over the batch) and dLoss/dQ ``[K, B, 1]``
    """
    batch_size = current_q.shape[1] * current_q.shape[2]
    td_error = current_q - target_q
    if kind == "mse":
        return td_error.square().mean(dim=(1, 2)), td_error.mul_(2.0 / batch_size)
    loss = F.huber_loss(current_q, target_q, reduction="none", delta=huber_delta).mean(dim=(1, 2))
    return loss, td_error.clamp_(-huber_delta, huber_delta).mul_(1.0 / batch_size)


class Population:
    """
    K KRegDDPG (or KRegTD3) models trained by one batched update.

    The models must share :func:`shared_settings` (algorithm, network shapes, hyperparameters, device) and
    their update count; each keeps its own seed, replay buffer, prior, λ schedule, initialisation and action
    noise. Only SB3's default MLP networks on Box observations with plain replay buffers qualify (the layout
    :class:`~sb3_kreg.fast.kernels.MLPKernel` covers), run with the fast step (``step="fast"``).

    :param members: the models; their current networks and Adam states are copied in
    :param compiled: run the elementwise end of each network's update (the bf16 gradient's cast, the
        regularizer, Adam, the Polyak update, the bf16 copies) as one compiled function
        (:mod:`~sb3_kreg.population.tail`); the same math up to rounding, faster, a few seconds of compiling
        per population size
    """

    def __init__(self, members: Sequence[KRegBase], compiled: bool = False) -> None:
        if not members:
            raise ValueError("a population needs at least one member")
        self.members = list(members)
        first = self.members[0]
        for net in ("actor", "critic"):
            AdamSettings(getattr(first, net).optimizer)  # shared (shared_settings below): checked for member 0
        settings = shared_settings(first)
        if settings["exact"]:
            raise ValueError("a population runs the fast step: its members cannot have step='exact'")
        if settings["shapes"] is None:
            if first._fast_step is not None and not first._fast_step.private_ops:
                raise ValueError(
                    "a population needs torch's private ops (torch._foreach_*, torch.ops.aten.*_backward), which "
                    "this torch lacks (model._fast_step.private_ops is False); train these runs on their own"
                )
            raise ValueError("a population needs SB3's default MLP actor and critic (MlpPolicy, Box observations)")
        for index, member in enumerate(self.members):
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
        for index, member in enumerate(self.members[1:], start=1):
            other = shared_settings(member)
            differing = sorted(key for key in settings if settings[key] != other[key])
            if differing:
                raise ValueError(f"member {index} differs from member 0 in {', '.join(differing)}")
            if member._n_updates != first._n_updates:
                raise ValueError(f"member {index} has {member._n_updates} updates, member 0 {first._n_updates}")
        for index, member in enumerate(self.members):
            _check_member(index, member)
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
            self.prior = self.actor.layout.pack([_prior_or_placeholder(member) for member in self.members])
        self._make_optimizers()
        self._allocate()

    def _nets(self) -> list[StackedMLP]:
        return [self.actor, self.actor_target, *self.critics, *self.critic_targets]

    def _trained(self) -> dict[str, list[StackedMLP]]:
        return {"actor": [self.actor], "critic": self.critics}

    def _make_optimizers(self) -> None:
        """Fused Adam over the stacked tensors, with the members' Adam moments stacked in (if any)."""
        first = self.members[0]
        self.optimizers: dict[str, th.optim.Adam] = {}
        self._steppers: dict[str, FusedAdamStepper] = {}
        for net, mlps in self._trained().items():
            group = getattr(first, net).optimizer.param_groups[0]
            params = [mlp.flat for mlp in mlps]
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
                steps = {float(state["step"]) for member_states in states for state in member_states}
                if len(steps) != 1:
                    raise ValueError(f"the members' {net} optimizers have taken different numbers of steps")
                step = steps.pop()
                start = 0
                for mlp in mlps:  # TD3's critic optimizer holds both critics' parameters, one after the other
                    count = 2 * len(mlp.parameters)
                    moments = {
                        key: mlp.layout.pack(
                            [[state[key] for state in member[start : start + count]] for member in states],
                            constants=False,
                        )
                        for key in ("exp_avg", "exp_avg_sq")
                    }
                    optimizer.state[mlp.flat] = {
                        "step": th.tensor(step, dtype=th.float32, device=mlp.flat.device),
                        **moments,
                    }
                    start += count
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
                optimizer = self.optimizers[net]
                network = getattr(member, net)
                member_params = list(network.parameters())
                start = 0
                for mlp in mlps:
                    state = optimizer.state.get(mlp.flat)
                    count = 2 * len(mlp.parameters)
                    if state:
                        moments = [mlp.layout.member(state[key], index) for key in ("exp_avg", "exp_avg_sq")]
                        for param, exp_avg, exp_avg_sq in zip(
                            member_params[start : start + count], *moments, strict=True
                        ):
                            network.optimizer.state[param] = {
                                "step": state["step"].detach().clone(),
                                "exp_avg": exp_avg,
                                "exp_avg_sq": exp_avg_sq,
                            }
                    start += count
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
        staged = self._staged
        batch_size = self.batch_size
        for index, member in enumerate(self.members):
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

    def _adam_state(self, net: str, param: th.Tensor) -> dict[str, Any]:
        """The optimizer's state of ``param`` (created as ``th.optim.Adam`` creates it, if it has none)."""
        optimizer = self.optimizers[net]
        state = optimizer.state[param]
        if not state:
            state["step"] = th.tensor(0.0, dtype=th.float32, device=param.device)
            state["exp_avg"] = th.zeros_like(param, memory_format=th.preserve_format)
            state["exp_avg_sq"] = th.zeros_like(param, memory_format=th.preserve_format)
        return state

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
            noise = noise.clamp_(-first.target_noise_clip, first.target_noise_clip)
            next_actions.copy_((next_actions + noise).clamp_(-1, 1))
        next_q: th.Tensor | None = None
        for index, target in enumerate(self.critic_targets):
            if tails is not None:
                weights = self._cast(f"critic_target_{index}", target)
            else:
                weights = target.weights(self._critic_cast)
            q = target.forward(self._next_critic_in, weights, self._critic_ws).float()
            next_q = q if next_q is None else th.minimum(next_q, q)  # TD3: the smaller of its two critics
        assert next_q is not None
        target_q = self._rewards + (1 - self._dones) * first.gamma * next_q

        # Each critic: forward, the loss's gradient, backward into its gradient (bf16: cast into the float32
        # .grad), then (compiled) its Adam step with its target's Polyak update and bf16 copies.
        critic_loss: th.Tensor | None = None
        for index, critic in enumerate(self.critics):
            weights = self._critic_weights(index)
            current_q = critic.forward(self._critic_in, weights, self._critic_ws)
            loss, grad_q = critic_loss_and_grad(current_q.float(), target_q, first.critic_loss, first.huber_delta)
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
                    self._adam_state("critic", critic.flat),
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
        actor_loss = -actor_q.float().mean(dim=(1, 2))
        # dJ/dQ = −1/B; only the action's gradient through the critic, none for the critic's weights.
        grad_q = th.full_like(actor_q, -1.0 / self.batch_size)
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
                self._adam_state("actor", actor.flat),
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
                c * d**2 if has else None for c, d, has in zip(coefs, distances, self._with_prior, strict=True)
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
        Add ``2λₖ(θₖ − θₖᴷ)`` to each member's actor gradient (the stacked form of
        :meth:`~sb3_kreg.common.regularizer.KnowledgeRegularizer.add_penalty_grad_`), after the bf16 gradient's
        cast to float32.

        :param kreg_coefs: λ per member, ``[K]``
        :return: ``‖θₖ − θₖᴷ‖₂`` per member, ``[K]``
        """
        assert self.prior is not None and self._diff is not None
        actor, k = self.actor, len(self.members)
        diff = th.sub(actor.flat, self.prior, out=self._diff)
        diffs = [layer.view(k, -1) for layer in actor.layout.views(diff)]
        distance = th.linalg.vector_norm(th.stack([th.linalg.vector_norm(d, dim=1) for d in diffs]), dim=0)
        scale = (2.0 * kreg_coefs).view(k, 1)
        assert actor.flat.grad is not None
        grads = [layer.view(k, -1) for layer in actor.layout.views(actor.flat.grad)]
        if self._actor_grad is not None:
            actor.flat.grad.copy_(self._actor_grad)  # (an addcmul reading the bf16 gradient is twice as slow)
        for grad, d in zip(grads, diffs, strict=True):
            grad.addcmul_(d, scale)
        return distance

    def _note_non_finite(self, quantity: str, values: list[float]) -> None:
        noted = {index for index, _ in self.non_finite}
        for index, value in enumerate(values):
            if index not in noted and not math.isfinite(value):
                member = self.members[index]
                self.non_finite.append((index, NonFiniteError(quantity, value, self.n_updates, member.num_timesteps)))
