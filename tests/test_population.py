"""Population training: the batched update equals the per-run fast step, members do not leak, saves, faults.

No timings here: benchmarks/bench_population.py measures speed.
"""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG

from sb3_kreg import KRegDDPG, KRegTD3
from sb3_kreg.common.fast import sample_plain_replay
from sb3_kreg.population import Population
from sb3_kreg.population.core import stack_batches

NET = {"net_arch": [16, 16]}
TINY = {"learning_starts": 100, "batch_size": 32, "policy_kwargs": NET}


def _prior(seed):
    return DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=seed)


def _member(algo=KRegDDPG, seed=3, kreg_coef=0.5, prior_seed=11, steps=150, **kwargs):
    prior = _prior(prior_seed) if prior_seed is not None else None
    model = algo("MlpPolicy", "Pendulum-v1", prior=prior, kreg_coef=kreg_coef, seed=seed, **TINY, **kwargs)
    model.learn(steps)  # some updates, so the Adam moments are not zero
    return model


def _member_state(population, index):
    """Member ``index``'s slice of every stacked network and Adam moment."""
    nets = [population.actor, population.actor_target, *population.critics, *population.critic_targets]
    tensors = [param[index] for net in nets for param in net.parameters]
    for optimizer in population.optimizers.values():
        for param in optimizer.param_groups[0]["params"]:
            state = optimizer.state[param]
            tensors += [state["exp_avg"][index], state["exp_avg_sq"][index]]
    return [tensor.detach().clone() for tensor in tensors]


def _model_state(model):
    kernels = model._kernels
    nets = [kernels.actor, kernels.actor_target, *kernels.critics, *kernels.critic_targets]
    tensors = [param for net in nets for param in net.parameters]
    for net in ("actor", "critic"):
        optimizer = getattr(model, net).optimizer
        for param in optimizer.param_groups[0]["params"]:
            tensors += [optimizer.state[param]["exp_avg"], optimizer.state[param]["exp_avg_sq"]]
    return [tensor.detach().clone() for tensor in tensors]


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
@pytest.mark.parametrize(("critic_loss", "kreg_coef"), [("huber", 0.5), ("huber", 0.0), ("mse", 0.5)])
def test_population_of_one_is_the_fast_step(algo, critic_loss, kreg_coef):
    """From the same state and batches, K=1 makes the same updates as the per-run fast float32 step."""
    model = _member(algo, kreg_coef=kreg_coef, critic_loss=critic_loss)
    assert model._kernels is not None and model.precision == "float32"
    population = Population([model])
    for _ in range(4):  # TD3: two with and two without an actor update
        state, torch_state = np.random.get_state(), th.random.get_rng_state()
        model.train(1, model.batch_size)
        np.random.set_state(state)  # the same batch
        th.random.set_rng_state(torch_state)  # and TD3's same target noise
        population.train(1)
        assert population.n_updates == model._n_updates
        for got, want in zip(_member_state(population, 0), _model_state(model), strict=True):
            th.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)


def _batch_for(model, seed):
    np.random.seed(seed)
    return sample_plain_replay(model.replay_buffer, model.batch_size)


_stack = stack_batches


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
def test_members_do_not_leak(algo):
    """
    Three members with their own seeds, λ and priors (one without) update as three populations of one (to
    reassociation: a batched product of 3 may block its sums differently from one of 1), and member 0's
    update is bitwise the same whatever the other two members are.
    """
    settings = [{"seed": 1, "kreg_coef": 0.5, "prior_seed": 11}, {"seed": 2, "kreg_coef": 0.0, "prior_seed": None}]
    settings.append({"seed": 3, "kreg_coef": 0.05, "prior_seed": 12})
    models = [_member(algo, **kwargs) for kwargs in settings]
    strangers = [models[0], _member(algo, seed=7, kreg_coef=2.0, prior_seed=13), _member(algo, seed=8)]
    together, with_strangers = Population(models), Population(strangers)
    alone = [Population([model]) for model in models]
    coefs = together.kreg_coefs()
    assert coefs.tolist() == pytest.approx([0.5, 0.0, 0.05])
    for step in range(3):
        th.manual_seed(step)  # TD3's target noise: the same draw for every population
        batches = [_batch_for(model, 100 * step + index) for index, model in enumerate(models)]
        result = together.update(_stack(batches), coefs)
        if result.actor_loss is not None:
            actor_result = result
        th.manual_seed(step)
        others = [batches[0], *(_batch_for(model, 7 + step) for model in strangers[1:])]
        with_strangers.update(_stack(others), with_strangers.kreg_coefs())
        for got, want in zip(_member_state(with_strangers, 0), _member_state(together, 0), strict=True):
            assert th.equal(got, want), f"member 0 depends on the other members at update {step}"
        for index, (single, batch) in enumerate(zip(alone, batches, strict=True)):
            th.manual_seed(step)
            single_result = single.update(_stack([batch]), coefs[index : index + 1])
            if algo is KRegTD3 and index > 0:
                continue  # its target noise is another slice of the [3, B, 1] draw: compared for member 0 only
            assert result.critic_loss[index] == pytest.approx(single_result.critic_loss[0], rel=1e-6)
            for got, want in zip(_member_state(together, index), _member_state(single, 0), strict=True):
                th.testing.assert_close(got, want, rtol=1e-6, atol=1e-8)
    assert actor_result.prior_distance is not None and actor_result.prior_distance[1] is None  # no prior
    assert actor_result.prior_distance[0] is not None and actor_result.kreg_loss is not None


def test_bf16_population_follows_float32():
    """precision='bf16' runs the products in bfloat16 and stays close to the float32 update."""
    fp32 = _member()
    bf16 = _member(precision="bf16")
    bf16.policy.load_state_dict(fp32.policy.state_dict())
    populations = [Population([fp32]), Population([bf16])]
    batch = _stack([_batch_for(fp32, 0)])
    for population in populations:
        population.update(batch, population.kreg_coefs())
    for got, want in zip(_member_state(populations[1], 0)[:6], _member_state(populations[0], 0)[:6], strict=True):
        th.testing.assert_close(got, want, rtol=0.05, atol=0.02)


def test_written_back_member_saves_what_it_trained(tmp_path):
    """After write_back, a member's zip holds exactly its slice, and KRegDDPG.load opens it."""
    models = [_member(seed=1), _member(seed=2, prior_seed=12)]
    population = Population(models)
    population.train(3)
    expected = _member_state(population, 1)
    population.write_back()
    assert models[1]._n_updates == population.n_updates
    models[1].save(tmp_path / "member.zip")
    loaded = KRegDDPG.load(tmp_path / "member.zip")
    for got, want in zip(_model_state(loaded), expected, strict=True):
        assert th.equal(got, want)
    # Resuming from the loaded model stacks the same state back in.
    for got, want in zip(_member_state(Population([loaded]), 0), expected, strict=True):
        assert th.equal(got, want)


def test_removing_a_non_finite_member_leaves_the_others_unchanged():
    """A member whose loss turns NaN is reported alone; removing it leaves the others' updates exact."""
    models = [_member(seed=1), _member(seed=2), _member(seed=3)]
    population, reference = Population(models), Population([models[0], models[2]])
    with th.no_grad():
        population.critics[0].parameters[0][1] = float("nan")
    batches = [_batch_for(model, index) for index, model in enumerate(models)]
    population.update(_stack(batches), population.kreg_coefs())
    reference.update(_stack([batches[0], batches[2]]), reference.kreg_coefs())
    assert [index for index, _ in population.non_finite] == [1]
    assert "critic loss is nan" in str(population.non_finite[0][1])
    assert population.remove(1) is models[1]
    for index in range(2):
        for got, want in zip(_member_state(population, index), _member_state(reference, index), strict=True):
            assert th.equal(got, want)
    batches = [batches[0], batches[2]]
    population.update(_stack(batches), population.kreg_coefs())
    reference.update(_stack(batches), reference.kreg_coefs())
    assert not population.non_finite
    for got, want in zip(_member_state(population, 1), _member_state(reference, 1), strict=True):
        assert th.equal(got, want)


def test_members_must_share_shapes_and_hyperparameters():
    with pytest.raises(ValueError, match="gamma"):
        Population([_member(steps=0), _member(steps=0, gamma=0.9)])
    with pytest.raises(ValueError, match="exact"):
        Population([KRegDDPG("MlpPolicy", "Pendulum-v1", exact=True, kreg_coef=0.0, **TINY)])
