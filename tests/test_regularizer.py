import math

import numpy as np
import pytest
import torch as th

from sb3_kreg.common.regularizer import (
    KnowledgeRegularizer,
    evaluate_kreg_coef,
    huber_loss,
    kreg_coef_positive_somewhere,
    make_kreg_coef_schedule,
)


def test_penalty_value_and_gradient_match_hand_computation():
    theta = [th.tensor([1.0, -2.0], requires_grad=True), th.tensor([[0.5, 0.0], [3.0, 1.0]], requires_grad=True)]
    theta_k = {"a": th.tensor([0.0, 1.0]), "b": th.tensor([[0.5, 2.0], [1.0, 1.0]])}
    reg = KnowledgeRegularizer(theta_k, ["a", "b"])
    lam = 0.3
    penalty, distance = reg(theta, lam)
    # by hand: a: (1-0)^2 + (-2-1)^2 = 10 ; b: 0 + 4 + 4 + 0 = 8
    assert penalty.item() == pytest.approx(lam * 18.0)
    assert distance.item() == pytest.approx(math.sqrt(18.0))
    penalty.backward()
    assert th.allclose(theta[0].grad, 2 * lam * th.tensor([1.0, -3.0]))
    assert th.allclose(theta[1].grad, 2 * lam * th.tensor([[0.0, -2.0], [2.0, 0.0]]))


def test_prior_is_frozen_and_saved_in_state_dict():
    reg = KnowledgeRegularizer({"w": th.ones(3)}, ["w"])
    assert not any(p.requires_grad for p in reg.parameters())
    assert list(reg.state_dict()) == ["theta_k_0"]
    reg2 = KnowledgeRegularizer({"w": th.zeros(3)}, ["w"])
    reg2.load_state_dict(reg.state_dict())
    assert th.equal(reg2.prior_state_dict()["w"], th.ones(3)) and reg2.hash() == reg.hash()


def test_missing_prior_parameter_is_named():
    with pytest.raises(ValueError, match="'b'"):
        KnowledgeRegularizer({"a": th.ones(1)}, ["a", "b"])


@pytest.mark.parametrize("bound", [0.5, 1.0, 2.0])
def test_huber_is_continuous_with_bounded_gradient(bound):
    delta = th.linspace(-5, 5, 2001, requires_grad=True)
    values = th.stack([huber_loss(d.reshape(1), bound) for d in delta])
    quadratic = delta.abs() <= bound
    assert th.allclose(values[quadratic], 0.5 * delta[quadratic] ** 2)
    assert th.allclose(values[~quadratic], bound * (delta[~quadratic].abs() - 0.5 * bound))
    # continuous at ±σ, unlike the paper's printed f(δ)
    at_bound = th.tensor([bound, -bound])
    eps = 1e-4
    for x in at_bound:
        left = huber_loss((x - eps).reshape(1), bound)
        right = huber_loss((x + eps).reshape(1), bound)
        assert abs(left.item() - right.item()) < 1e-3
    values.sum().backward()
    assert delta.grad.abs().max().item() <= bound + 1e-6
    assert delta.grad.abs().max().item() == pytest.approx(bound)


def test_huber_matches_torch_reference():
    delta = th.randn(100) * 3
    assert th.allclose(huber_loss(delta, 1.5), th.nn.functional.huber_loss(delta, th.zeros(100), delta=1.5))


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf")])
def test_bad_coef_values_are_named(bad):
    with pytest.raises(ValueError, match=repr(bad).replace("(", r"\(")):
        make_kreg_coef_schedule(bad)


@pytest.mark.parametrize("bad", ["0.1", None, True, [0.1]])
def test_bad_coef_types_are_named(bad):
    with pytest.raises(TypeError, match="kreg_coef"):
        make_kreg_coef_schedule(bad)


def test_schedule_is_evaluated_and_checked():
    schedule = make_kreg_coef_schedule(lambda progress: 0.5 * progress)
    assert evaluate_kreg_coef(schedule, 0.5) == pytest.approx(0.25)
    falling = make_kreg_coef_schedule(lambda progress: progress - 0.5)
    with pytest.raises(ValueError, match="progress_remaining=0.2"):
        evaluate_kreg_coef(falling, 0.2)
    with pytest.raises(ValueError, match="-1"):
        make_kreg_coef_schedule(lambda _: -1.0)
    assert make_kreg_coef_schedule(np.float32(0.1))(0.3) == pytest.approx(0.1)


def test_positive_somewhere_is_exact_for_the_supported_schedules():
    """Constant and linear schedules (ours, SB3's, in SB3's FloatSchedule) against a dense grid of progress."""
    from stable_baselines3.common.utils import ConstantSchedule, FloatSchedule, LinearSchedule

    from sb3_kreg.config import LinearSchedule as Lin

    grid = np.linspace(0.0, 1.0, 1001)
    schedules = [make_kreg_coef_schedule(value) for value in (0.0, 0.1)] + [Lin(0.0), Lin(0.3)]
    schedules += [ConstantSchedule(value) for value in (0.0, 0.2)]
    schedules += [
        LinearSchedule(start, end, fraction)
        for start in (0.0, 0.5)
        for end in (0.0, 0.4)
        for fraction in (0.05, 0.3, 1.0, 1.5)
    ]
    schedules += [FloatSchedule(schedule) for schedule in list(schedules)]
    for schedule in schedules:
        assert kreg_coef_positive_somewhere(schedule) == any(schedule(p) > 0 for p in grid), schedule


def test_positive_somewhere_sees_other_callables_at_its_points_only():
    def bump(progress: float) -> float:  # positive only around progress_remaining 0.6
        return max(0.0, 0.05 - abs(progress - 0.6))

    assert bump(0.6) > 0 and not kreg_coef_positive_somewhere(bump)
    assert kreg_coef_positive_somewhere(lambda progress: 0.1 * (progress == 0.5))
