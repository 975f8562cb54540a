"""The shared losses (sb3_kreg.common.losses): values, hand-written gradients against autograd, the member axis."""

from __future__ import annotations

import pytest
import torch as th
from torch import nn

from sb3_kreg.common import losses
from sb3_kreg.common.regularizer import KnowledgeRegularizer, add_stacked_penalty_grad_

K, B = 3, 64


def _q(*shape: int, seed: int = 0, scale: float = 3.0) -> th.Tensor:
    return th.randn(*shape, generator=th.Generator().manual_seed(seed)) * scale


def test_smoothed_target_action_clamps_the_noise_then_the_action():
    actions = th.tensor([[0.0, 0.9, -0.95, 0.5]])
    noise = th.tensor([[0.8, 0.3, -0.2, -0.1]])
    smoothed = losses.smoothed_target_action(actions, noise, 0.5)
    # The noise is clamped to ±0.5 first (0.8 -> 0.5), then the action to [-1, 1] (1.2 -> 1, -1.15 -> -1).
    assert th.equal(smoothed, th.tensor([[0.5, 1.0, -1.0, 0.4]]))
    assert th.equal(actions, th.tensor([[0.0, 0.9, -0.95, 0.5]]))  # a new tensor: the actions are kept


def test_a_zero_clip_makes_any_noise_zero():
    actions = th.rand(B, 2) * 2 - 1
    assert th.equal(losses.smoothed_target_action(actions, th.randn(B, 2), 0.0), actions)


def test_min_q_is_the_smallest_critic_and_the_td_target_discounts_it():
    q1, q2 = _q(B, 1, seed=1), _q(B, 1, seed=2)
    assert losses.min_q([q1]) is q1
    assert th.equal(losses.min_q([q1, q2]), th.where(q1 < q2, q1, q2))
    rewards, dones = _q(B, 1, seed=3), (th.rand(B, 1) < 0.3).float()
    target = losses.td_target(rewards, dones, 0.9, losses.min_q([q1, q2]))
    assert th.allclose(target, rewards + (1 - dones) * 0.9 * th.minimum(q1, q2))
    assert th.equal(target[dones == 1], rewards[dones == 1])


@pytest.mark.parametrize("kind", ["huber", "mse"])
def test_the_critic_loss_and_its_gradient_against_autograd(kind):
    current = _q(B, 1, seed=4).requires_grad_()
    target = _q(B, 1, seed=5)
    loss = losses.critic_loss(current, target, kind, 1.0)
    (want,) = th.autograd.grad(loss, current)
    value, grad = losses.critic_loss_and_grad(current.detach(), target, kind, 1.0)
    assert th.allclose(grad, want, atol=1e-7)
    assert value.item() == pytest.approx(loss.item(), rel=1e-6)
    delta = current.detach() - target
    if kind == "mse":
        assert loss.item() == pytest.approx(delta.square().mean().item(), rel=1e-6)
    else:
        # The paper's Huber loss: ½δ² inside ±σ, σ(|δ| − ½σ) outside; its gradient bounded by σ/B.
        expected = th.where(delta.abs() <= 1.0, 0.5 * delta.square(), delta.abs() - 0.5).mean()
        assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
        assert grad.abs().max().item() <= 1.0 / B + 1e-9
        assert (delta.abs() > 1.0).any() and (delta.abs() < 1.0).any()  # both branches are checked


def test_huber_and_mse_agree_on_small_errors():
    current, target = _q(B, 1, seed=6, scale=0.1), _q(B, 1, seed=7, scale=0.1)
    huber = losses.critic_loss(current, target, "huber", 1.0)
    mse = losses.critic_loss(current, target, "mse", 1.0)
    assert huber.item() == pytest.approx(0.5 * mse.item(), rel=1e-5)


@pytest.mark.parametrize("kind", ["huber", "mse"])
def test_a_member_axis_gives_each_member_its_single_run_loss(kind):
    current, target = _q(K, B, 1, seed=8), _q(K, B, 1, seed=9)
    values, grads = losses.critic_loss_and_grad(current, target, kind, 1.5)
    assert values.shape == (K,) and grads.shape == (K, B, 1)
    for k in range(K):
        value, grad = losses.critic_loss_and_grad(current[k], target[k], kind, 1.5)
        assert values[k].item() == pytest.approx(value.item(), rel=1e-6)
        assert th.allclose(grads[k], grad)
    actor_values = losses.actor_loss(current)
    for k in range(K):
        assert actor_values[k].item() == pytest.approx(losses.actor_loss(current[k]).item(), rel=1e-6)
    assert th.equal(losses.actor_loss_grad(current)[1], losses.actor_loss_grad(current[1]))
    q2 = _q(K, B, 1, seed=10)
    stacked_min = losses.min_q([current, q2])
    for k in range(K):
        assert th.equal(stacked_min[k], losses.min_q([current[k], q2[k]]))


def test_a_bad_critic_loss_is_named():
    with pytest.raises(ValueError, match=r"critic_loss must be one of \('huber', 'mse'\), got 'l1'"):
        losses.critic_loss(th.zeros(2, 1), th.zeros(2, 1), "l1", 1.0)
    with pytest.raises(ValueError, match="got 'l1'"):
        losses.critic_loss_grad_(th.zeros(2, 1), "l1", 1.0)


def _actor_and_critic() -> tuple[nn.Module, nn.Module]:
    th.manual_seed(0)
    actor = nn.Sequential(nn.Linear(4, 8), nn.ReLU(), nn.Linear(8, 2), nn.Tanh())
    critic = nn.Sequential(nn.Linear(6, 8), nn.ReLU(), nn.Linear(8, 1))
    return actor, critic


def test_the_regularized_actor_loss_and_the_fast_steps_gradient_agree_with_autograd():
    actor, critic = _actor_and_critic()
    prior = {name: param.detach() + 0.1 * th.randn_like(param) for name, param in actor.named_parameters()}
    kreg = KnowledgeRegularizer(prior, list(prior))
    params = list(actor.parameters())
    obs = th.randn(B, 4)
    coef = 0.3

    # The exact step: J(θ) + λ Σ(θ − θᴷ)² through autograd.
    q = critic(th.cat([obs, actor(obs)], dim=1))
    penalty = losses.kreg_penalty(kreg, None, params, obs, th.zeros(0), coef)
    assert penalty is not None and penalty.term is not None
    loss = losses.regularized(losses.actor_loss(q), penalty)
    want = th.autograd.grad(loss, params)
    distance = th.sqrt(sum(((p - prior[n]) ** 2).sum() for n, p in actor.named_parameters()))
    assert penalty.distance == pytest.approx(distance.item(), rel=1e-5)
    assert penalty.value == pytest.approx(coef * distance.item() ** 2, rel=1e-5)

    # The fast step: J(θ)'s gradient, then 2λ(θ − θᴷ) added in place.
    for param in params:
        param.grad = None
    losses.actor_loss(critic(th.cat([obs, actor(obs)], dim=1))).backward(inputs=params)
    fast = losses.add_weight_penalty_grad_(kreg, params, coef)
    assert fast.term is None
    assert fast.value == pytest.approx(penalty.value, rel=1e-5)
    for param, grad in zip(params, want, strict=True):
        assert th.allclose(param.grad, grad, atol=1e-6)


def test_lambda_zero_logs_the_penalty_without_a_term():
    actor, _ = _actor_and_critic()
    prior = {name: param.detach() + 1.0 for name, param in actor.named_parameters()}
    penalty = losses.kreg_penalty(
        KnowledgeRegularizer(prior, list(prior)), None, list(actor.parameters()), None, None, 0.0
    )  # type: ignore[arg-type]
    assert penalty is not None and penalty.term is None and penalty.value == 0.0 and penalty.distance > 0
    loss = th.tensor(1.5)
    assert losses.regularized(loss, penalty) is loss and losses.regularized(loss, None) is loss
    assert losses.kreg_penalty(None, None, [], th.zeros(1), th.zeros(1), 0.3) is None


def test_the_action_penalty_gradient_against_autograd():
    actor, _ = _actor_and_critic()
    prior_net = nn.Sequential(nn.Linear(4, 2), nn.Tanh())

    def action_prior(observations: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return prior_net(observations)

    obs = th.randn(B, 4)
    pi = actor(obs).detach().requires_grad_()
    penalty = losses.kreg_penalty(None, action_prior, [], obs, pi, 0.7)  # type: ignore[arg-type]
    assert penalty is not None and penalty.term is not None
    (want,) = th.autograd.grad(penalty.term, pi)
    grad, fast = losses.action_penalty_term_grad(action_prior, obs, pi.detach(), 0.7)  # type: ignore[arg-type]
    assert th.allclose(grad, want, atol=1e-7)
    assert fast.value == pytest.approx(penalty.value, rel=1e-5)
    assert fast.distance == pytest.approx(penalty.distance, rel=1e-5)


def test_the_stacked_penalty_gradient_is_each_members_own():
    shapes = [(K, 5, 3), (K, 3)]
    params = [th.randn(*shape) for shape in shapes]
    priors = [th.randn(*shape) for shape in shapes]
    grads = [th.randn(*shape) for shape in shapes]
    coefs = th.tensor([0.0, 0.5, 2.0])
    stacked = [grad.clone() for grad in grads]
    distance = add_stacked_penalty_grad_(stacked, [p - q for p, q in zip(params, priors, strict=True)], coefs)
    for k in range(K):
        kreg = KnowledgeRegularizer({str(i): prior[k] for i, prior in enumerate(priors)}, ["0", "1"])
        member = [param[k].clone() for param in params]
        for param, grad in zip(member, grads, strict=True):
            param.grad = grad[k].clone()
        single = kreg.add_penalty_grad_(member, float(coefs[k]))
        assert distance[k].item() == pytest.approx(single.item(), rel=1e-6)
        for param, got in zip(member, stacked, strict=True):
            assert th.allclose(got[k], param.grad, atol=1e-6)


def test_sac_target_and_losses():
    q1, q2 = _q(B, 1, seed=11), _q(B, 1, seed=12)
    rewards, dones = _q(B, 1, seed=13), (th.rand(B, 1) < 0.3).float()
    log_prob, alpha = _q(B, seed=14, scale=1.0), th.tensor(0.2)
    target = losses.soft_td_target(rewards, dones, 0.99, [q1, q2], alpha, log_prob)
    expected = rewards + (1 - dones) * 0.99 * (th.minimum(q1, q2) - alpha * log_prob.reshape(-1, 1))
    assert th.allclose(target, expected)
    mse = losses.sac_critic_loss([q1, q2], target, "mse", 1.0)
    assert mse.item() == pytest.approx(0.5 * ((q1 - target).square().mean() + (q2 - target).square().mean()).item())
    huber = losses.sac_critic_loss([q1, q2], target, "huber", 1.0)
    parts = [losses.critic_loss(q, target, "huber", 1.0) for q in (q1, q2)]
    assert huber.item() == pytest.approx((parts[0] + parts[1]).item())
    actor = losses.sac_actor_loss(alpha, log_prob.reshape(-1, 1), [q1, q2])
    assert actor.item() == pytest.approx((alpha * log_prob.reshape(-1, 1) - th.minimum(q1, q2)).mean().item())


def test_the_normalized_actor_objective_and_its_gradient_against_autograd():
    """J(θ)/E|Q₁| with E|Q₁| not differentiated: its gradient w.r.t. Q₁ is −1/(B · E|Q₁|), per member."""
    for shape in [(B, 1), (K, B, 1)]:
        q = _q(*shape, seed=4).requires_grad_(True)
        objective = losses.actor_objective(losses.actor_loss(q), q, normalize_q=True)
        (want,) = th.autograd.grad(objective.sum(), q)
        scale = q.detach().abs().mean(dim=tuple(range(1, q.dim()))) if len(shape) == 3 else q.detach().abs().mean()
        expected = th.full_like(q, -1.0 / B) / (scale.reshape(-1, 1, 1) if len(shape) == 3 else scale)
        th.testing.assert_close(want, expected)
        th.testing.assert_close(losses.actor_objective_grad(q.detach(), normalize_q=True), want)
        # Without normalize_q: J(θ) itself and −1/B.
        th.testing.assert_close(
            losses.actor_objective(losses.actor_loss(q), q, normalize_q=False), losses.actor_loss(q)
        )
        th.testing.assert_close(losses.actor_objective_grad(q.detach(), normalize_q=False), th.full_like(q, -1.0 / B))
    # A critic of zeros (a fresh one) does not divide by zero.
    assert th.isfinite(losses.actor_objective_grad(th.zeros(B, 1), normalize_q=True)).all()
