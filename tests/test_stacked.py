"""Stacked layers: padded layouts compute what unpadded ones do, and their padding never trains."""

import itertools

import pytest
import torch as th
from test_population import _batch_for, _member

from sb3_kreg.population import Population
from sb3_kreg.population.members import stack_batches
from sb3_kreg.population.stacked import StackedLayout, StackedMLP, Workspace, ones_column_buffer


def _networks(k=3, sizes=(7, 20, 15, 2), seed=0):
    generator = th.Generator().manual_seed(seed)
    members = []
    for _ in range(k):
        tensors = []
        for n_in, n_out in itertools.pairwise(sizes):
            tensors += [th.randn(n_out, n_in, generator=generator), th.randn(n_out, generator=generator)]
        members.append(tensors)
    return members


@pytest.mark.parametrize(("activation", "squash"), [("relu", True), ("tanh", False)])
def test_padded_layout_computes_the_unpadded_passes(activation, squash):
    members, batch, width = _networks(), 5, 7
    generator = th.Generator().manual_seed(1)
    inputs = th.randn(3, batch, width, generator=generator)
    results = []
    for align in (1, 32):
        mlp = StackedMLP.of(members, activation, squash, align)
        assert all(rows % align == 0 for rows, _ in mlp.layout.blocks)
        x = ones_column_buffer(3, batch, width, th.float32, columns=mlp.layout.blocks[0][0])
        x[..., :width] = inputs
        workspace = Workspace(mlp.layout, batch, th.float32)
        output = mlp.forward(x, mlp.parameters, workspace).clone()
        grad_out = th.randn(output.shape, generator=th.Generator().manual_seed(2))
        grads = mlp.layout.zeros()
        grad_in = mlp.backward(grad_out, output, x, mlp.parameters, workspace, mlp.layout.views(grads), True)
        member_grads = [mlp.layout.member(grads, index) for index in range(3)]
        results.append((output, grad_in[..., :width].clone(), member_grads, grads, mlp.layout))
    (out1, in1, g1, _, _), (out32, in32, g32, flat32, layout32) = results
    th.testing.assert_close(out32, out1, rtol=1e-5, atol=1e-5)
    th.testing.assert_close(in32, in1, rtol=1e-5, atol=1e-5)
    for member1, member32 in zip(g1, g32, strict=True):
        for a, b in zip(member1, member32, strict=True):
            th.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)
    # Every gradient outside the networks' own weights and biases (constant units, padding) is exactly 0.
    real = layout32.pack([[th.ones_like(t) for t in member] for member in members], constants=False)
    assert th.count_nonzero(flat32[real == 0]) == 0


def test_layout_refuses_a_bad_alignment():
    with pytest.raises(ValueError, match="align must be an int >= 1, got 0"):
        StackedLayout([(3, 4)], 2, align=0)
    with pytest.raises(ValueError, match="needs more than 8 columns, got 8"):
        ones_column_buffer(1, 2, 8, th.float32, columns=8)


@pytest.mark.parametrize("compiled", [False, True])
def test_bf16_padding_and_constant_units_never_train(compiled):
    """After bf16 updates (padded layout), padding and constant units hold their values in every stacked tensor."""
    models = [_member(seed=1, precision="bf16"), _member(seed=2, precision="bf16", prior_seed=None, kreg_coef=0.0)]
    population = Population(models, compiled=compiled)
    assert population.actor.layout.align > 1
    nets = population._nets()
    masks = {}
    for mlp in nets:
        real = mlp.layout.pack([[th.ones(t.shape) for t in mlp.layout.member(mlp.flat, 0)]] * 2, constants=False)
        masks[id(mlp)] = (real == 0, mlp.flat[real == 0].clone())
    for step in range(3):
        batches = [_batch_for(model, 10 * step + index) for index, model in enumerate(models)]
        population.update(stack_batches(batches), population.kreg_coefs())
    for mlp in nets:
        fixed, values = masks[id(mlp)]
        assert th.equal(mlp.flat[fixed], values)
    for optimizer in population.optimizers.values():
        for param, state in optimizer.state.items():
            for mlp in nets:
                if mlp.flat is param:
                    fixed, _ = masks[id(mlp)]
                    assert th.count_nonzero(state["exp_avg"][fixed]) == 0
                    assert th.count_nonzero(state["exp_avg_sq"][fixed]) == 0
