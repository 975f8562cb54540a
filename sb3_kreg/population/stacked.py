"""K MLPs of one shape stacked along a member axis, with their forward and backward passes written out.

Layer ``j`` of all K members is one tensor of shape ``[K, in_j + 1, out_j (+ 1)]``: member ``k``'s weight,
transposed (rows ``0 … in_j − 1``), then its bias (row ``in_j``). With inputs that end in a column of ones, a
layer is one batched product ``x @ T`` with the bias inside the product, and the gradient of weight and bias
together is one product ``xᵀ @ g`` (its last row, ``1ᵀ g``, is the bias gradient). Measured on one core
(bf16, K = 16): the bias as a separate ``baddbmm`` term, or a separate add, costs about half as much again as
the product itself.

A hidden layer has one more output column, a constant unit (weights 0, bias 1) whose activation is the next
layer's column of ones: every activation and gradient buffer is then contiguous, as the bf16 elementwise
kernels need (on strided operands they run several times slower), and the products write their outputs
whole. The unit's gradient is set to zero in the backward pass, so Adam, the Polyak update and the
regularizer (whose θᴷ holds the same constants) never move it; :meth:`StackedLayout.member` leaves it out.

With ``align`` > 1 each layer's rows and a hidden layer's columns are padded to a multiple of ``align``
with dead units (weights and bias 0, so their activation is 0 and, with zero rows in the next layer, so is
every gradient that reaches them: they stay exactly 0 through Adam, the Polyak update and the regularizer).
Measured on one core (bf16, K = 16, BipedalWalker's [400, 300] networks at batch 256), the update's
products take about 0.8 times as long with rows and columns a multiple of 32 (whole 64-byte rows of
bfloat16 for the matrix units) as with the networks' own 401 × 301.

All layers of a network live in one flat tensor, layer after layer (member-major inside each layer), so each
layer is a contiguous view (a strided one would make the products copy it) and the elementwise passes of an
update (Adam, the Polyak update, the bf16 casts, the regularizer's ``θ − θᴷ``) are one kernel per network.
The passes run without autograd; the gradients are the ones autograd computes for ``nn.Linear`` layers, up to
floating-point reassociation (the constant unit adds exact zeros and ones).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th

__all__ = ["StackedLayout", "StackedMLP", "Workspace", "ones_column_buffer"]

#: A flat tensor's length is a multiple of this (64 values: whole AVX-512 vectors of float32 and bfloat16).
PAD = 64


class StackedLayout:
    """
    Where each layer of K stacked MLPs of one shape lives in a flat tensor.

    :param shapes: ``(in, out)`` of each layer (the networks' own sizes)
    :param k: the number of members
    :param align: pad each layer's rows and each hidden layer's columns to a multiple of this (1: no padding)
    """

    def __init__(self, shapes: Sequence[tuple[int, int]], k: int, align: int = 1) -> None:
        if k < 1:
            raise ValueError(f"a stacked layout needs at least one member, got k={k}")
        if isinstance(align, bool) or not isinstance(align, int) or align < 1:
            raise ValueError(f"align must be an int >= 1, got {align!r}")
        self.shapes = [(int(n_in), int(n_out)) for n_in, n_out in shapes]
        self.k = k
        self.align = align
        last = len(self.shapes) - 1

        def padded(n: int) -> int:
            return -(-n // align) * align

        #: ``(rows, columns)`` of each layer's tensor: the bias row, a hidden layer's constant unit, padding.
        self.blocks = [
            (padded(n_in + 1), padded(n_out + 1) if index < last else n_out)
            for index, (n_in, n_out) in enumerate(self.shapes)
        ]
        self.offsets: list[int] = []
        offset = 0
        for rows, columns in self.blocks:
            self.offsets.append(offset)
            offset += k * rows * columns
        # Zero padding to a whole number of vectors: elementwise kernels run the last partial vector through a
        # scalar loop that rounds differently, which would make a member's update depend on K.
        self.numel = -(-offset // PAD) * PAD

    def views(self, flat: th.Tensor) -> list[th.Tensor]:
        """Each layer of ``flat`` as a ``[K, rows, columns]`` view."""
        return [
            flat[offset : offset + self.k * rows * columns].view(self.k, rows, columns)
            for offset, (rows, columns) in zip(self.offsets, self.blocks, strict=True)
        ]

    def zeros(self, dtype: th.dtype = th.float32, device: th.device | str = "cpu") -> th.Tensor:
        """A flat tensor of this layout, all zeros."""
        return th.zeros(self.numel, dtype=dtype, device=device)

    @th.no_grad()
    def pack(self, members: Sequence[Sequence[th.Tensor]], constants: bool = True) -> th.Tensor:
        """
        The members' tensors in this layout.

        :param members: per member its tensors in ``nn.Linear`` layout: ``weight [out, in]``, ``bias [out]`` of
            each layer in turn (a network's parameters, or its Adam moments, or a prior θᴷ)
        :param constants: give the hidden layers' constant units their bias 1 (parameters and priors); False:
            zeros there too (Adam moments)
        :return: a new flat float32 tensor on the first tensor's device
        """
        if len(members) != self.k:
            raise ValueError(f"expected {self.k} members, got {len(members)}")
        first = members[0][0]
        flat = th.zeros(self.numel, dtype=th.float32, device=first.device)
        for index, layer in enumerate(self.views(flat)):
            n_in, n_out = self.shapes[index]
            if constants and layer.shape[2] > n_out:
                layer[:, n_in, n_out] = 1.0
            for member, tensors in enumerate(members):
                weight, bias = tensors[2 * index], tensors[2 * index + 1]
                if tuple(weight.shape) != (n_out, n_in) or tuple(bias.shape) != (n_out,):
                    raise ValueError(
                        f"member {member}, layer {index}: expected weight {(n_out, n_in)} and bias {(n_out,)}, "
                        f"got {tuple(weight.shape)} and {tuple(bias.shape)}"
                    )
                layer[member, :n_in, :n_out].copy_(weight.detach().t())
                layer[member, n_in, :n_out].copy_(bias.detach())
        return flat

    def member(self, flat: th.Tensor, index: int) -> list[th.Tensor]:
        """Member ``index``'s tensors of ``flat`` in ``nn.Linear`` layout (copies): weight, bias of each layer."""
        tensors: list[th.Tensor] = []
        for layer, (n_in, n_out) in zip(self.views(flat), self.shapes, strict=True):
            part = layer[index].detach()
            tensors.append(part[:n_in, :n_out].t().clone(memory_format=th.contiguous_format))
            tensors.append(part[n_in, :n_out].clone())
        return tensors

    def select(self, flat: th.Tensor, keep: th.Tensor) -> tuple[StackedLayout, th.Tensor]:
        """The members at ``keep`` (a 1-D index tensor), in that order: their layout and flat tensor."""
        layout = StackedLayout(self.shapes, len(keep), self.align)
        selected = th.zeros(layout.numel, dtype=flat.dtype, device=flat.device)
        for source, target in zip(self.views(flat.detach()), layout.views(selected), strict=True):
            th.index_select(source, 0, keep, out=target)
        return layout, selected


class Workspace:
    """
    The buffers of one forward and backward pass of K stacked MLPs, reused from pass to pass: each layer's
    product, each hidden layer's activation (kept for the backward pass; its last column is the constant
    unit's ones) and each hidden layer's gradient.

    :param layout: the networks' layout
    :param batch: rows per member
    :param dtype: the dtype of the matrix work
    :param device: where the buffers live
    """

    def __init__(self, layout: StackedLayout, batch: int, dtype: th.dtype, device: th.device | str = "cpu") -> None:
        k = layout.k

        def buffer(columns: int) -> th.Tensor:
            return th.empty(k, batch, columns, dtype=dtype, device=device)

        self.products = [buffer(columns) for _, columns in layout.blocks]
        self.hidden = [buffer(columns) for _, columns in layout.blocks[:-1]]
        # dLoss/d(hidden output) over the full width (as the product w.r.t. the input gives it), then masked.
        self.input_grads = [buffer(columns) for _, columns in layout.blocks[:-1]]
        self.grads = [buffer(columns) for _, columns in layout.blocks[:-1]]


def ones_column_buffer(
    k: int, batch: int, width: int, dtype: th.dtype, device: th.device | str = "cpu", columns: int | None = None
) -> th.Tensor:
    """
    An input buffer for a stacked network: ``width`` columns to fill, then ones, then zeros.

    :param columns: all its columns (its first layer's rows; default ``width + 1``)
    """
    columns = width + 1 if columns is None else columns
    if columns <= width:
        raise ValueError(f"an input buffer of {width} columns and ones needs more than {width} columns, got {columns}")
    buffer = th.zeros(k, batch, columns, dtype=dtype, device=device)
    buffer[..., width] = 1.0
    return buffer


class StackedMLP:
    """
    K plain MLPs of one shape (SB3's ``create_mlp`` layout: linear layers with one hidden activation, ReLU or
    tanh, and optionally a final tanh), stacked: see the module's description.

    :param layout: the layers' shapes and the number of members
    :param flat: the parameters (float32, :class:`StackedLayout` order)
    :param activation: ``"relu"`` or ``"tanh"``
    :param squash: whether a tanh follows the last layer
    """

    def __init__(self, layout: StackedLayout, flat: th.Tensor, activation: str, squash: bool) -> None:
        if activation not in ("relu", "tanh"):
            raise ValueError(f"activation must be 'relu' or 'tanh', got {activation!r}")
        if flat.shape != (layout.numel,):
            raise ValueError(f"expected a flat tensor of {layout.numel} values, got shape {tuple(flat.shape)}")
        self.layout = layout
        self.flat = flat
        self.activation = activation
        self.squash = squash
        #: The layers, ``[K, in + 1, out]`` views of :attr:`flat`.
        self.parameters: list[th.Tensor] = layout.views(flat)

    @classmethod
    def of(cls, members: Sequence[Sequence[th.Tensor]], activation: str, squash: bool, align: int = 1) -> StackedMLP:
        """
        Stack members' networks.

        :param members: per member its parameters in ``nn.Linear`` layout (weight, bias of each layer)
        :param activation: ``"relu"`` or ``"tanh"``
        :param squash: whether a tanh follows the last layer
        :param align: see :class:`StackedLayout`
        """
        first = members[0]
        shapes = [(first[index].shape[1], first[index].shape[0]) for index in range(0, len(first), 2)]
        layout = StackedLayout(shapes, len(members), align)
        return cls(layout, layout.pack(members), activation, squash)

    def weights(self, into: th.Tensor | None = None) -> list[th.Tensor]:
        """
        The layers for a pass: the parameters themselves, or copies cast into ``into`` (a flat tensor of this
        layout in the matrix work's dtype, e.g. bfloat16).
        """
        if into is None:
            return self.parameters
        into.copy_(self.flat)
        return self.layout.views(into)

    def forward(
        self, x: th.Tensor, weights: list[th.Tensor], workspace: Workspace, out: th.Tensor | None = None
    ) -> th.Tensor:
        """
        The K networks' outputs.

        :param x: the inputs, ``[K, B, rows]`` (:func:`ones_column_buffer`), in the weights' dtype
        :param weights: from :meth:`weights`
        :param workspace: where the activations go (kept for :meth:`backward`)
        :param out: where the output goes (e.g. a view of another network's input buffer); None: the
            workspace's buffer (valid until the workspace's next pass)
        :return: ``[K, B, out]``
        """
        last = len(weights) - 1
        for index, weight in enumerate(weights):
            product = th.bmm(x, weight, out=workspace.products[index])
            if index < last:
                hidden = workspace.hidden[index]
                if self.activation == "relu":
                    th.clamp_min(product, 0, out=hidden)  # the constant unit: relu(1) = 1
                else:
                    th.tanh(product, out=hidden)
                    hidden[..., self.layout.shapes[index][1]] = 1.0  # the constant unit
                x = hidden
            elif self.squash:
                return th.tanh(product, out=product) if out is None else out.copy_(th.tanh(product))
            elif out is not None:
                return out.copy_(product)
            else:
                return product
        raise AssertionError("unreachable")  # pragma: no cover

    def backward(
        self,
        grad: th.Tensor,
        output: th.Tensor,
        x: th.Tensor,
        weights: list[th.Tensor],
        workspace: Workspace,
        grads: list[th.Tensor] | None = None,
        input_grad: bool = False,
    ) -> th.Tensor | None:
        """
        Back through the forward pass that produced ``output`` from ``x``.

        :param grad: dLoss/dOutput, ``[K, B, out]``
        :param output: what :meth:`forward` returned
        :param x: the forward pass's input
        :param weights: the weights the forward pass used
        :param workspace: the forward pass's workspace
        :param grads: where each layer's gradient goes (its layout's views, e.g. of a flat gradient); None: no
            parameter gradients (as for the critic in the actor's update)
        :param input_grad: return the gradient w.r.t. ``x`` (``[K, B, rows]``; the columns of the ones and the
            padding are to be ignored)
        """
        if self.squash:
            grad = th.ops.aten.tanh_backward(grad, output)
        for index in range(len(weights) - 1, -1, -1):
            layer_input = x if index == 0 else workspace.hidden[index - 1]
            if grads is not None:
                th.bmm(layer_input.transpose(1, 2), grad, out=grads[index])
            if index == 0:
                return th.bmm(grad, weights[0].transpose(1, 2)) if input_grad else None
            full = th.bmm(grad, weights[index].transpose(1, 2), out=workspace.input_grads[index - 1])
            masked = workspace.grads[index - 1]
            if self.activation == "relu":
                th.ops.aten.threshold_backward.grad_input(full, layer_input, 0, grad_input=masked)
            else:
                th.ops.aten.tanh_backward.grad_input(full, layer_input, grad_input=masked)
            masked[..., self.layout.shapes[index - 1][1]] = 0.0  # the constant unit does not train
            grad = masked
        raise AssertionError("unreachable")  # pragma: no cover

    def select(self, keep: th.Tensor) -> None:
        """Keep only the members at ``keep`` (a 1-D index tensor), in that order."""
        self.layout, self.flat = self.layout.select(self.flat, keep)
        self.parameters = self.layout.views(self.flat)
