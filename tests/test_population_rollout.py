"""Population acting and sampling: the batched rollouts collect what SB3's collect_rollouts collects.

No timings here: benchmarks/bench_population.py measures speed.
"""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import NormalActionNoise

from sb3_kreg import KRegDDPG, KRegTD3
from sb3_kreg.population import Population
from sb3_kreg.population.rollout import can_act_batched
from sb3_kreg.population.trainer import population_step

NET = {"net_arch": [16, 16]}


class Recorder(BaseCallback):
    """Records what a callback sees at each step; stops training at ``stop_at`` timesteps."""

    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.stop_at = stop_at
        self.steps: list[tuple[int, list[bool], bool]] = []
        self.rollouts = [0, 0]

    def _on_rollout_start(self) -> None:
        self.rollouts[0] += 1

    def _on_rollout_end(self) -> None:
        self.rollouts[1] += 1

    def _on_step(self) -> bool:
        self.steps.append(
            (self.num_timesteps, list(self.locals["dones"]), "terminal_observation" in self.locals["infos"][0])
        )
        return self.stop_at is None or self.num_timesteps < self.stop_at


def _model(seed=3, **kwargs):
    # gradient_steps=0: no updates, so that both paths act with the same fixed policy.
    noise = NormalActionNoise(np.zeros(1), 0.3 * np.ones(1))
    model = KRegDDPG(
        "MlpPolicy",
        "Pendulum-v1",
        kreg_coef=0.0,
        seed=seed,
        policy_kwargs=NET,
        learning_starts=30,
        gradient_steps=0,
        action_noise=noise,
        **kwargs,
    )
    return model


def _start(model, total, callback):
    _, callback = model._setup_learn(total, callback)
    callback.on_training_start(locals(), globals())
    return callback


def _buffer(model):
    buffer = model.replay_buffer
    fields = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
    return {name: getattr(buffer, name)[: buffer.pos].copy() for name in fields}


@pytest.mark.parametrize("stop_at", [None, 333])
def test_population_of_one_collects_what_collect_rollouts_collects(stop_at):
    """
    The same model and seeds: SB3's collect_rollouts and the population's rollouts (random actions first, then
    batched acting) store the same transitions (observations, noisy actions, rewards, dones, timeouts, terminal
    observations), count the same timesteps and episodes and show the callback the same steps. Actions differ
    only by the batched products' reassociation, so the comparison is to a tolerance.
    """
    total = 450  # Pendulum's episodes end at 200 steps: two terminal observations, and the noise resets
    stock, member = _model(), _model()
    stock_callback = _start(stock, total, Recorder(stop_at))
    member_callback = _start(member, total, Recorder(stop_at))
    population = Population([member])
    np.random.seed(0)
    stock_going = True
    while stock.num_timesteps < total and stock_going:
        stock_going = stock.collect_rollouts(
            stock.env,
            stock_callback,
            stock.train_freq,
            stock.replay_buffer,
            stock.action_noise,
            stock.learning_starts,
            log_interval=4,
        ).continue_training
    np.random.seed(0)
    member_going, batched_steps = True, 0
    while member.num_timesteps < total and member_going:
        batched_steps += can_act_batched(population)
        (member_going,), update = population_step(population, [member_callback])
        assert update is None
    assert batched_steps == (stop_at or total) - member.learning_starts
    assert member.num_timesteps == stock.num_timesteps == (stop_at or total)
    assert member._episode_num == stock._episode_num == (stop_at or total) // 200
    assert member.replay_buffer.pos == stock.replay_buffer.pos
    got, want = _buffer(member), _buffer(stock)
    for name in want:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-4, atol=1e-5, err_msg=name)
    assert want["timeouts"].sum() == (stop_at or total) // 200  # truncations, their terminal observations stored
    np.testing.assert_allclose(member._last_obs, stock._last_obs, rtol=1e-4, atol=1e-5)
    assert member._current_progress_remaining == stock._current_progress_remaining
    recorded, expected = member_callback, stock_callback
    assert recorded.steps == expected.steps
    assert recorded.rollouts == expected.rollouts
    assert len(member.ep_info_buffer) == len(stock.ep_info_buffer)


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
def test_batched_actions_are_each_members_own(algo):
    """Population.act gives each member the action its own actor computes (to reassociation)."""
    models = [algo("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, seed=seed, policy_kwargs=NET) for seed in range(3)]
    population = Population(models)
    observations = th.randn(3, 5, 3)
    got = population.act(observations)
    for index, model in enumerate(models):
        with th.no_grad():
            want = model.actor(observations[index])
        th.testing.assert_close(got[index], want, rtol=1e-5, atol=1e-6)


def test_draw_is_sample():
    """The update's gather draws the same batches as Population.sample (SB3's indices, same random stream)."""
    prior = DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=11)
    models = [
        KRegDDPG("MlpPolicy", "Pendulum-v1", prior=prior, kreg_coef=0.1, seed=s, policy_kwargs=NET, learning_starts=50)
        for s in range(2)
    ]
    for model in models:
        model.learn(120)
    population = Population(models)
    state = np.random.get_state()
    batch = population.sample()
    np.random.set_state(state)
    population._draw()
    width = population._obs_dim + population._action_dim
    observations = th.from_numpy(population._staged["observations"])
    th.testing.assert_close(observations, batch.observations)
    th.testing.assert_close(population._critic_in[..., population._obs_dim : width], batch.actions)
    th.testing.assert_close(population._next_obs_in[..., : population._obs_dim], batch.next_observations)
    th.testing.assert_close(population._rewards, batch.rewards)
    th.testing.assert_close(population._dones, batch.dones)


def test_bf16_critic_copy_is_reused_only_while_current():
    """bf16: reusing the critic's bf16 copy from the actor's update gives the updates a fresh cast gives."""
    models = [_model(seed=s, precision="bf16", batch_size=32) for s in range(2)]
    for model in models:
        model.gradient_steps = 1
        model.learn(200)
    cached, fresh = Population(models), Population(models)
    for _ in range(4):
        state = np.random.get_state()
        cached.train(1)
        np.random.set_state(state)
        fresh._critic_cast_keys = [None] * len(fresh.critics)  # never reuse
        fresh.train(1)
        for got, want in zip(cached.member_tensors(1), fresh.member_tensors(1), strict=True):
            assert th.equal(got, want)
    # A change to the critic outside the update (here a poisoned weight) is seen by the next update.
    with th.no_grad():
        cached.critics[0].parameters[0][0] = float("nan")
    cached.train(1)
    assert [index for index, _ in cached.non_finite] == [0]
