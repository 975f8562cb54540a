"""Forward and backward passes of SB3's plain MLPs written out, without ``nn.Module`` calls or an autograd graph.

SB3 builds its DDPG/TD3 actors and critics with ``create_mlp``: ``Linear`` layers with one hidden activation
(ReLU by default) between them and, for the actor, a final ``Tanh``. For these networks the autograd graph and
the module calls cost a fixed amount per update whatever the layer sizes; :class:`MLPKernel` runs the same
matrix kernels without them, and :class:`MLPNetworks` holds the kernels of a model's actor, critics and targets.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.td3.policies import Actor
from torch import nn
from torch.nn import functional as F

__all__ = ["MLPKernel", "MLPNetworks"]

#: The hidden activations :class:`MLPKernel` can run (both have a backward computed from their output).
_ACTIVATIONS: dict[type[nn.Module], str] = {nn.ReLU: "relu", nn.Tanh: "tanh"}


class MLPKernel:
    """
    Forward and backward passes of a plain MLP, computed from its weights.

    The backward pass is written out: per layer one matrix product for the weight gradient, one for the input
    gradient, a batch sum for the bias. The forward uses the same kernels as the modules (``F.linear``); the
    gradients are the ones autograd computes, up to floating-point reassociation.

    Build it with :meth:`of`, which returns None for any other network (the step then uses autograd). Both
    passes run without autograd (they read the parameters directly, work in place, and record no graph); the
    outputs and gradients they return do not require grad.

    :param layers: the network's ``Linear`` layers, in order (each with a bias)
    :param activation: ``"relu"`` or ``"tanh"``, between the layers
    :param squash: whether a ``Tanh`` follows the last layer
    """

    def __init__(self, layers: list[nn.Linear], activation: str, squash: bool) -> None:
        self.layers = layers
        self.activation = activation
        self.squash = squash
        self._activation_ = th.relu_ if activation == "relu" else th.tanh_
        # The Parameter objects themselves: they stay the same through load_state_dict and .to(device).
        self._pairs: list[tuple[th.Tensor, th.Tensor]] = [(layer.weight, layer.bias) for layer in layers]
        self.parameters: list[th.Tensor] = [tensor for pair in self._pairs for tensor in pair]

    @classmethod
    def of(cls, network: nn.Module) -> MLPKernel | None:
        """The kernel for ``nn.Sequential(Linear, act, Linear, …, Linear[, Tanh])``, or None."""
        if type(network) is not nn.Sequential:
            return None
        modules = list(network)
        squash = bool(modules) and type(modules[-1]) is nn.Tanh
        if squash:
            modules = modules[:-1]
        layers = modules[::2]
        activations = {type(module) for module in modules[1::2]}
        if (
            not layers
            or len(modules) % 2 != 1
            or any(type(layer) is not nn.Linear or layer.bias is None for layer in layers)
            or len(activations) > 1
            or not activations <= set(_ACTIVATIONS)
        ):
            return None
        activation = _ACTIVATIONS[activations.pop()] if activations else "relu"
        return cls(layers, activation, squash)  # type: ignore[arg-type]

    def weights(self, dtype: th.dtype | None = None) -> list[tuple[th.Tensor, th.Tensor]]:
        """``(weight, bias)`` of each layer (the parameters themselves), or copies cast to ``dtype`` (bf16 mode)."""
        if dtype is None or dtype == self._pairs[0][0].dtype:
            return self._pairs
        return [(weight.to(dtype), bias.to(dtype)) for weight, bias in self._pairs]

    def forward(
        self, x: th.Tensor, weights: list[tuple[th.Tensor, th.Tensor]], inputs: list[th.Tensor] | None = None
    ) -> th.Tensor:
        """
        The network's output.

        :param x: the input batch
        :param weights: from :meth:`weights`
        :param inputs: if given, each layer's input is appended to it, for :meth:`backward`
        """
        if th.is_grad_enabled():  # a caller outside no_grad (the training step is inside: no decorator cost)
            with th.no_grad():
                return self.forward(x, weights, inputs)
        last = len(weights) - 1
        for index, (weight, bias) in enumerate(weights):
            if inputs is not None:
                inputs.append(x)
            x = F.linear(x, weight, bias)
            if index < last:
                x = self._activation_(x)  # in place: the backward needs the activation's output only
        return th.tanh_(x) if self.squash else x

    def backward(
        self,
        grad: th.Tensor,
        output: th.Tensor,
        inputs: list[th.Tensor],
        weights: list[tuple[th.Tensor, th.Tensor]],
        param_grads: bool = True,
        input_columns: slice | None = None,
    ) -> tuple[list[th.Tensor], th.Tensor | None]:
        """
        Gradients of a loss from the gradient ``grad`` of that loss w.r.t. the network's output.

        :param grad: dLoss/dOutput
        :param output: the output :meth:`forward` returned
        :param inputs: the layer inputs :meth:`forward` recorded
        :param weights: the weights the forward used
        :param param_grads: compute the parameters' gradients (False: only the input's, as for the critic in
            the actor update, whose weight gradients stock DDPG computes and discards)
        :param input_columns: compute the input's gradient for these columns (e.g. the action part of a
            critic's input); None: no input gradient
        :return: ``(parameter gradients in weight, bias order of each layer (empty if not param_grads),
            input gradient or None)``
        """
        if th.is_grad_enabled():
            with th.no_grad():
                return self.backward(grad, output, inputs, weights, param_grads, input_columns)
        if self.squash:
            grad = th.ops.aten.tanh_backward(grad, output)
        grads: list[th.Tensor] = []
        for index in range(len(weights) - 1, -1, -1):
            weight = weights[index][0]
            if param_grads:
                grads.append(grad.sum(0))
                grads.append(grad.t().mm(inputs[index]))
            if index == 0:
                if input_columns is None:
                    return grads[::-1], None
                return grads[::-1], grad.mm(weight[:, input_columns])
            grad = grad.mm(weight)
            # In place on the fresh product: one pass over memory, no new tensor.
            if self.activation == "relu":
                th.ops.aten.threshold_backward.grad_input(grad, inputs[index], 0, grad_input=grad)
            else:
                th.ops.aten.tanh_backward.grad_input(grad, inputs[index], grad_input=grad)
        raise AssertionError("unreachable")  # pragma: no cover


@dataclass(frozen=True)
class MLPNetworks:
    """:class:`MLPKernel` views of a DDPG/TD3 model's actor, critics and their targets, when all are plain MLPs.

    :param actor: the actor's MLP (with its final ``Tanh``)
    :param actor_target: the target actor's
    :param critics: each Q-network's MLP
    :param critic_targets: each target Q-network's
    """

    actor: MLPKernel
    actor_target: MLPKernel
    critics: list[MLPKernel]
    critic_targets: list[MLPKernel]

    @classmethod
    def of(
        cls,
        actor: Actor,
        actor_target: Actor,
        critic: ContinuousCritic,
        critic_target: ContinuousCritic,
        observation_space: spaces.Space,
    ) -> MLPNetworks | None:
        """
        The kernels for SB3's default actor and critic layout (Box observations, ``FlattenExtractor``, MLPs that
        :meth:`MLPKernel.of` covers), or None.

        :param actor: SB3's TD3 ``Actor``
        :param actor_target: its target
        :param critic: SB3's ``ContinuousCritic``
        :param critic_target: its target
        :param observation_space: the model's observation space
        """
        nets = (actor, actor_target, critic, critic_target)
        kinds = (Actor, Actor, ContinuousCritic, ContinuousCritic)
        if not isinstance(observation_space, spaces.Box):
            return None
        if any(type(net) is not kind for net, kind in zip(nets, kinds, strict=True)):
            return None  # a subclass may compute something else
        if any(type(net.features_extractor) is not FlattenExtractor for net in nets):
            return None
        actor_kernel, actor_target_kernel = MLPKernel.of(actor.mu), MLPKernel.of(actor_target.mu)
        critics = [MLPKernel.of(q_net) for q_net in critic.q_networks]
        critic_targets = [MLPKernel.of(q_net) for q_net in critic_target.q_networks]
        if actor_kernel is None or actor_target_kernel is None or not actor_kernel.squash:
            return None
        if any(kernel is None or kernel.squash for kernel in critics + critic_targets):
            return None
        return cls(actor_kernel, actor_target_kernel, critics, critic_targets)  # type: ignore[arg-type]
