"""The keep-the-prior options: prior_steps, prior_noise, critic_warmup_steps, actor_learning_rate, residual, and
init_from_prior with the action-space pull."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th

from sb3_kreg import KRegDDPG, KRegSAC, KRegTD3

ENV = "Pendulum-v1"
NET = {"net_arch": [16]}
ALGOS = [KRegDDPG, KRegTD3, KRegSAC]


def _prior(algo: type, seed: int = 7) -> dict[str, th.Tensor]:
    """θᴷ: a fresh actor of ``algo`` with the tiny net (its own seed, so not the learner's start)."""
    return algo("MlpPolicy", ENV, policy_kwargs=NET, seed=seed).actor.state_dict()


def _model(algo: type, **kwargs):
    kwargs.setdefault("policy_kwargs", NET)
    kwargs.setdefault("batch_size", 16)
    kwargs.setdefault("learning_starts", 20)
    kwargs.setdefault("seed", 0)
    return algo("MlpPolicy", ENV, **kwargs)


def _prior_actions(model, observations: np.ndarray) -> np.ndarray:
    obs = th.as_tensor(observations, device=model.device)
    with th.no_grad():
        return model._prior_scaled_action(obs).cpu().numpy()


# --- prior_steps -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("step", ["fast", "exact"])
def test_prior_steps_fill_the_buffer_with_the_prior_s_actions(algo, step):
    model = _model(algo, prior=_prior(algo), kreg_coef=0.0, prior_steps=60, prior_noise=0.0, step=step)
    model.learn(100)
    buffer = model.replay_buffer
    prior_part = buffer.actions[:60, 0]
    expected = _prior_actions(model, buffer.observations[:60, 0])
    np.testing.assert_allclose(prior_part, expected, atol=1e-6)
    # After prior_steps the learner acts (here still SB3's random warm-up, then the actor): not the prior's.
    later = buffer.actions[60:100, 0]
    assert np.abs(later - _prior_actions(model, buffer.observations[60:100, 0])).max() > 0.05


@pytest.mark.parametrize("algo", [KRegDDPG, KRegSAC])
def test_prior_steps_with_an_action_prior_of_another_architecture(algo):
    def controller(obs):  # env units: Pendulum's torque in [-2, 2]
        return np.clip(-3.0 * obs[:, 2:3], -2.0, 2.0)

    model = _model(algo, prior=controller, kreg_space="actions", kreg_coef=0.0, prior_steps=50, prior_noise=0.0)
    model.learn(50)
    observations = model.replay_buffer.observations[:50, 0]
    np.testing.assert_allclose(
        model.replay_buffer.actions[:50, 0], np.clip(-3.0 * observations[:, 2:3], -2, 2) / 2.0, atol=1e-6
    )


def test_prior_noise_spreads_the_prior_s_actions():
    model = _model(KRegDDPG, prior=_prior(KRegDDPG), kreg_coef=0.0, prior_steps=200, prior_noise=0.3)
    model.learn(200)
    buffer = model.replay_buffer
    gap = buffer.actions[:200, 0] - _prior_actions(model, buffer.observations[:200, 0])
    # Gaussian noise of std 0.3, clipped to the action bounds: a spread near 0.3 (less where clipped).
    assert 0.15 < float(np.std(gap)) < 0.35
    assert abs(float(np.mean(gap))) < 0.08


def test_prior_steps_use_the_exploration_noise_without_prior_noise():
    from stable_baselines3.common.noise import NormalActionNoise

    noise = NormalActionNoise(np.zeros(1), np.full(1, 0.2))
    model = _model(KRegDDPG, prior=_prior(KRegDDPG), kreg_coef=0.0, prior_steps=200, action_noise=noise)
    model.learn(200)
    buffer = model.replay_buffer
    gap = buffer.actions[:200, 0] - _prior_actions(model, buffer.observations[:200, 0])
    assert 0.1 < float(np.std(gap)) < 0.25


# --- critic_warmup_steps -----------------------------------------------------------------------------------


def _actor_state(model) -> tuple[list[th.Tensor], list[th.Tensor], dict]:
    target = getattr(model, "actor_target", None)
    return (
        [p.detach().clone() for p in model.actor.parameters()],
        [p.detach().clone() for p in target.parameters()] if target is not None else [],
        copy.deepcopy(model.actor.optimizer.state_dict()),
    )


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("step", ["fast", "exact"])
def test_critic_warmup_leaves_the_actor_untouched(algo, step):
    model = _model(algo, prior=_prior(algo), kreg_coef=0.1, init_from_prior=True, critic_warmup_steps=60, step=step)
    model.learn(20)  # the warm-up of the replay buffer (learning_starts)
    actor, target, optimizer = _actor_state(model)
    critic = [p.detach().clone() for p in model.critic.parameters()]
    critic_target = [p.detach().clone() for p in model.critic_target.parameters()]
    log_alpha = None if getattr(model, "log_ent_coef", None) is None else model.log_ent_coef.detach().clone()
    model.learn(60, reset_num_timesteps=False)
    assert model._n_updates <= 60
    after_actor, after_target, after_optimizer = _actor_state(model)
    for before, now in zip(actor + target, after_actor + after_target, strict=True):
        assert th.equal(before, now)
    assert after_optimizer["state"] == optimizer["state"] == {}  # Adam never stepped: no moments
    assert any(not th.equal(b, a) for b, a in zip(critic, model.critic.parameters(), strict=True))
    assert any(not th.equal(b, a) for b, a in zip(critic_target, model.critic_target.parameters(), strict=True))
    if log_alpha is not None:
        assert th.equal(log_alpha, model.log_ent_coef.detach())
    # After the warm-up the actor learns.
    model.learn(40, reset_num_timesteps=False)
    assert any(not th.equal(b, a) for b, a in zip(actor, model.actor.parameters(), strict=True))


def test_critic_warmup_steps_count_gradient_steps_over_a_resumed_run(tmp_path):
    model = _model(KRegDDPG, critic_warmup_steps=50)
    model.learn(50)  # 30 gradient steps
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = KRegDDPG.load(path, env=model.get_env())
    assert loaded.critic_warmup_steps == 50
    actor = [p.detach().clone() for p in loaded.actor.parameters()]
    loaded.learn(20, reset_num_timesteps=False)  # updates 31..50: still the warm-up
    assert all(th.equal(b, a) for b, a in zip(actor, loaded.actor.parameters(), strict=True))
    loaded.learn(5, reset_num_timesteps=False)
    assert any(not th.equal(b, a) for b, a in zip(actor, loaded.actor.parameters(), strict=True))


# --- actor_learning_rate -----------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("step", ["fast", "exact"])
def test_actor_learning_rate_sets_the_actor_s_step_only(algo, step):
    model = _model(algo, learning_rate=1e-3, actor_learning_rate=1e-5, step=step)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-5)
    model.learn(60)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-5)
    assert model.critic.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)


def test_actor_learning_rate_moves_the_actor_less():
    """The same run with the actor's step 100× smaller moves the actor's weights far less."""

    def moved(**kwargs) -> float:
        model = _model(KRegDDPG, learning_rate=1e-3, **kwargs)
        start = th.cat([p.detach().flatten().clone() for p in model.actor.parameters()])
        model.learn(120)
        return float((th.cat([p.detach().flatten() for p in model.actor.parameters()]) - start).norm())

    assert moved(actor_learning_rate=1e-5) < 0.05 * moved()


def test_actor_learning_rate_schedule_and_round_trip(tmp_path):
    model = _model(KRegTD3, actor_learning_rate=lambda progress: 1e-4 * progress)
    model.learn(60)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4 * model._current_progress_remaining)
    path = tmp_path / "model.zip"
    constant = _model(KRegTD3, actor_learning_rate=3e-5)
    constant.save(path)
    loaded = KRegTD3.load(path)
    assert loaded.actor_learning_rate == pytest.approx(3e-5)
    assert loaded.actor.optimizer.param_groups[0]["lr"] == pytest.approx(3e-5)


# --- residual ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
@pytest.mark.parametrize("step", ["fast", "exact"])
def test_residual_starts_at_exactly_the_prior_s_action(algo, step):
    prior = _prior(algo)
    model = _model(algo, prior=prior, kreg_space="actions", kreg_coef=0.1, residual=True, step=step)
    observations = np.stack([model.observation_space.sample() for _ in range(64)])
    obs = th.as_tensor(observations)
    with th.no_grad():
        reference = algo("MlpPolicy", ENV, policy_kwargs=NET, seed=1)
        reference.actor.load_state_dict(prior)
        expected = reference.actor(obs)
        assert th.equal(model.actor(obs), expected)
        assert th.equal(model.actor_target(obs), expected)
    actions, _ = model.predict(observations, deterministic=True)
    np.testing.assert_array_equal(actions, reference.predict(observations, deterministic=True)[0])
    model.learn(120)
    with th.no_grad():
        assert not th.equal(model.actor(obs), expected)  # the residual learned something
        # ... and the output is still the prior's action plus a bounded residual
        residual = model.actor(obs) - expected
    assert float(residual.abs().max()) <= 2.0


def test_residual_round_trip(tmp_path):
    model = _model(KRegDDPG, prior=_prior(KRegDDPG), kreg_space="actions", residual=True)
    model.learn(100)
    observations = np.stack([model.observation_space.sample() for _ in range(16)])
    path = tmp_path / "residual.zip"
    model.save(path)
    loaded = KRegDDPG.load(path)
    assert loaded.residual is True
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0]
    )
    loaded.set_env(model.get_env())
    loaded.learn(30, reset_num_timesteps=False)


def test_residual_lambda_pulls_the_residual_toward_zero():
    """λ = 100 keeps the residual near zero; λ = 0 lets it grow."""

    def residual_size(kreg_coef: float) -> float:
        prior = _prior(KRegDDPG)
        model = _model(KRegDDPG, prior=prior, kreg_space="actions", residual=True, kreg_coef=kreg_coef)
        model.learn(300)
        obs = th.as_tensor(model.replay_buffer.observations[:300, 0])
        with th.no_grad():
            return float((model.actor(obs) - model.action_prior(obs)).abs().mean())

    assert residual_size(100.0) < 0.3 * residual_size(0.0)


# --- init_from_prior with the action-space pull ------------------------------------------------------------


def test_init_from_prior_with_the_action_space_pull():
    prior = _prior(KRegTD3)
    model = _model(KRegTD3, prior=prior, kreg_space="actions", init_from_prior=True)
    for name, param in model.actor.named_parameters():
        assert th.equal(param, prior[name])
    for name, param in model.actor_target.named_parameters():
        assert th.equal(param, prior[name])
    assert model.action_prior is not None


def test_init_from_prior_with_actions_needs_the_actor_s_architecture():
    other = KRegTD3("MlpPolicy", ENV, policy_kwargs={"net_arch": [8, 8]}, seed=1).actor.state_dict()
    with pytest.raises(ValueError, match="init_from_prior=True with kreg_space='actions'.*same architecture"):
        _model(KRegTD3, prior=other, kreg_space="actions", init_from_prior=True)
    # a controller or a function has no weights to start from: said so, not "prior not found"
    for prior, named in [("bipedal-heuristic", "the controller 'bipedal-heuristic'"), (np.tanh, "a callable")]:
        with pytest.raises(ValueError, match=f"same architecture: got {named}.*which has no weights"):
            _model(KRegTD3, prior=prior, kreg_space="actions", init_from_prior=True)
    with pytest.raises(FileNotFoundError, match=r"nowhere\.zip"):  # a missing file is said to be missing
        _model(KRegTD3, prior="nowhere.zip", kreg_space="actions", init_from_prior=True)


# --- errors ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"prior_steps": -1}, "prior_steps must be an int >= 0, got -1"),
        ({"prior_steps": 1.5}, "prior_steps must be an int >= 0, got 1.5"),
        ({"prior_steps": True}, "prior_steps must be an int >= 0, got True"),
        ({"critic_warmup_steps": -3}, "critic_warmup_steps must be an int >= 0, got -3"),
        ({"prior_steps": 10, "prior": None}, "prior_steps=10 .* needs a prior"),
        ({"prior_noise": 0.2}, "prior_noise=0.2 is the noise of the prior's steps: set prior_steps > 0"),
        ({"prior_steps": 5, "prior_noise": -0.1}, "prior_noise must be a finite float >= 0, got -0.1"),
        ({"actor_learning_rate": 0.0}, "actor_learning_rate must be a finite float > 0, got 0.0"),
        ({"actor_learning_rate": "fast"}, "actor_learning_rate must be a float > 0, a schedule or None, got 'fast'"),
        ({"residual": True, "prior": None}, "residual=True .* needs a prior"),
        ({"residual": True}, "residual=True pulls the residual toward zero in action space, which needs kreg_space"),
        (
            {"residual": True, "kreg_space": "actions", "init_from_prior": True},
            "residual=True starts at the prior's action already",
        ),
    ],
)
def test_bad_options_are_one_clear_error(kwargs, message):
    kwargs = {"prior": _prior(KRegDDPG), "kreg_coef": 0.0, **kwargs}
    with pytest.raises(ValueError, match=message):
        _model(KRegDDPG, **kwargs)


def test_residual_is_refused_for_sac_and_for_another_action_space():
    with pytest.raises(ValueError, match="residual=True is not available for KRegSAC"):
        KRegSAC("MlpPolicy", ENV, prior=_prior(KRegSAC), kreg_space="actions", residual=True)
    walker_prior = KRegDDPG("MlpPolicy", "MountainCarContinuous-v0", policy_kwargs=NET, seed=0).actor.state_dict()
    with pytest.raises(ValueError, match="prior"):
        _model(KRegDDPG, prior=walker_prior, kreg_space="actions", residual=True)


def test_options_round_trip(tmp_path):
    model = _model(
        KRegDDPG,
        prior=_prior(KRegDDPG),
        prior_steps=40,
        prior_noise=0.2,
        critic_warmup_steps=30,
        actor_learning_rate=1e-4,
    )
    path = tmp_path / "model.zip"
    model.save(path)
    loaded = KRegDDPG.load(path)
    assert (loaded.prior_steps, loaded.prior_noise, loaded.critic_warmup_steps) == (40, 0.2, 30)
    assert loaded.actor_learning_rate == pytest.approx(1e-4)
    assert loaded.residual is False


def test_a_residual_model_is_no_prior_of_weights(tmp_path):
    """Its actor's weights are only the residual: as θᴷ or as an exported prior they would be a wrong policy."""
    from sb3_kreg.priors.export import export_prior

    model = _model(KRegDDPG, prior=_prior(KRegDDPG), kreg_space="actions", residual=True)
    path = tmp_path / "residual.zip"
    model.save(path)
    for source in (path, model):
        with pytest.raises(ValueError, match="trained with residual=True: its actor's weights are a residual"):
            _model(KRegDDPG, prior=source, kreg_coef=0.1)
    with pytest.raises(ValueError, match="residual=True: its actor's weights are a residual on its prior"):
        export_prior(model, "residual", tmp_path, ENV, mass_scales=())
    assert not list(tmp_path.glob("residual.pth"))
    # As an action-space prior the loaded model acts as its whole policy, prior included.
    follower = _model(KRegDDPG, prior=model, kreg_space="actions", kreg_coef=0.1)
    obs = th.as_tensor(np.stack([model.observation_space.sample() for _ in range(8)]))
    with th.no_grad():
        np.testing.assert_allclose(follower.action_prior(obs).numpy(), model.actor(obs).numpy(), atol=1e-6)


def test_a_residual_model_opens_safely_and_predicts_as_saved(tmp_path):
    from sb3_kreg.runs.safe_load import load_model_safely

    model = _model(KRegTD3, prior=_prior(KRegTD3), kreg_space="actions", residual=True)
    model.learn(80)
    path = tmp_path / "residual.zip"
    model.save(path)
    observations = np.stack([model.observation_space.sample() for _ in range(16)])
    opened = load_model_safely(path, KRegTD3)
    assert opened.residual is True
    np.testing.assert_allclose(
        opened.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0]
    )


# --- conservative_coef -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("algo", "step"), [(KRegDDPG, "fast"), (KRegDDPG, "exact"), (KRegTD3, "fast"), (KRegSAC, "fast")]
)
def test_the_conservative_penalty_lowers_q_off_the_data(algo, step):
    """On the prior's data (its actions with a little noise), α = 10 makes the critic value uniform actions
    below the data's, where α = 0 does not."""

    def gap(coef: float) -> float:
        model = _model(
            algo,
            prior=_prior(algo),
            kreg_coef=0.0,
            prior_steps=300,
            prior_noise=0.05,
            conservative_coef=coef,
            learning_starts=50,
            step=step,
        )
        model.learn(300)
        buffer = model.replay_buffer
        obs = th.as_tensor(buffer.observations[:300, 0])
        data = th.as_tensor(buffer.actions[:300, 0])
        uniform = th.empty_like(data).uniform_(-1, 1)
        with th.no_grad():
            return float((model.critic(obs, data)[0] - model.critic(obs, uniform)[0]).mean())

    assert gap(10.0) > gap(0.0) + 0.1


def test_the_conservative_penalty_is_logged_and_round_trips(tmp_path):
    from stable_baselines3.common.logger import configure

    model = _model(KRegDDPG, conservative_coef=2.0)
    model.set_logger(configure(str(tmp_path / "log"), ["csv"]))
    model.learn(60)
    # train/conservative_loss: the mean penalty over one train() call's gradient steps, as SB3 logs its losses
    seen: list[float] = []
    penalty_of = model._conservative_penalty

    def spy(*args):
        penalty = penalty_of(*args)
        seen.append(penalty.item())
        return penalty

    model._conservative_penalty = spy
    model.train(gradient_steps=5, batch_size=16)
    assert len(seen) == 5 and len(set(seen)) > 1
    assert model.logger.name_to_value["train/conservative_loss"] == pytest.approx(np.mean(seen), rel=1e-6)
    # what a train() call that an error ended left behind is not in the next call's mean, nor in a saved zip
    model.__dict__["_conservative_losses"] = [1e9]
    seen.clear()
    model.train(gradient_steps=2, batch_size=16)
    assert model.logger.name_to_value["train/conservative_loss"] == pytest.approx(np.mean(seen), rel=1e-6)
    del model._conservative_penalty
    model.__dict__["_conservative_losses"] = [1e9]
    assert "_conservative_losses" in model._excluded_save_params()
    path = tmp_path / "model.zip"
    model.save(path)
    assert KRegDDPG.load(path).conservative_coef == 2.0
    with pytest.raises(ValueError, match="conservative_coef must be a finite float >= 0, got -1"):
        _model(KRegDDPG, conservative_coef=-1)


# --- normalize_q -------------------------------------------------------------------------------------------


def _scale_critics_(model, factor: float) -> None:
    """Multiply every critic's (and target critic's) output by ``factor``: its last layer's weights and bias."""
    for critic in (model.critic, model.critic_target):
        for q_net in critic.q_networks:
            last = [layer for layer in q_net if isinstance(layer, th.nn.Linear)][-1]
            with th.no_grad():
                last.weight.mul_(factor)
                last.bias.mul_(factor)


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
@pytest.mark.parametrize("step", ["fast", "exact"])
def test_normalize_q_keeps_the_pull_s_weight_however_large_the_values(algo, step):
    """With the action-space pull from θᴷ, the same updates against a critic whose values are 1000× larger: with
    normalize_q the actor ends where it ends against the unscaled critic; without, the critic term outweighs the
    pull and the actor ends elsewhere (Adam alone is invariant to the loss's scale, not to the terms' ratio)."""

    def actor_after(normalize_q: bool, factor: float) -> th.Tensor:
        model = _model(
            algo,
            prior=_prior(algo),
            init_from_prior=True,
            kreg_space="actions",
            kreg_coef=1.0,
            normalize_q=normalize_q,
            learning_rate=1e-12,  # the critic stays as scaled
            actor_learning_rate=1e-2,
            step=step,
        )
        model.learn(40)  # learning_starts 20: the buffer, and 20 updates at the usual scale
        _scale_critics_(model, factor)
        model.train(gradient_steps=30, batch_size=16)
        return th.cat([p.detach().flatten() for p in model.actor.parameters()])

    reference = actor_after(True, 1.0)
    th.testing.assert_close(actor_after(True, 1000.0), reference, rtol=1e-3, atol=1e-4)
    unnormalized = actor_after(False, 1.0)
    assert float((actor_after(False, 1000.0) - unnormalized).norm()) > 0.05 * float(unnormalized.norm())


def test_normalize_q_logs_the_unnormalized_actor_loss_and_round_trips(tmp_path):
    model = _model(KRegDDPG, prior=_prior(KRegDDPG), kreg_space="actions", kreg_coef=0.1, normalize_q=True)
    model.learn(60)
    _scale_critics_(model, 1000.0)  # values of hundreds: the normalised objective would be about ±1
    observations = th.as_tensor(model.replay_buffer.observations[:60, 0])
    with th.no_grad():
        q = model.critic.q1_forward(observations, model.actor(observations))
    model.train(gradient_steps=1, batch_size=16)
    # −E[Q₁] of the batch, on the scale of the values.
    assert abs(float(q.mean())) > 20
    assert model.logger.name_to_value["train/actor_loss"] == pytest.approx(-float(q.mean()), rel=0.5)
    path = tmp_path / "model.zip"
    model.save(path)
    assert KRegDDPG.load(path).normalize_q is True
    with pytest.raises(TypeError, match="normalize_q must be a bool, got 1"):
        _model(KRegDDPG, normalize_q=1)
    with pytest.raises(ValueError, match="normalize_q=True is not available for KRegSAC"):
        _model(KRegSAC, normalize_q=True)


def test_options_given_to_load_are_checked_as_the_constructor_checks_them(tmp_path):
    """SB3's load sets its keyword arguments on the model unchecked: ours are checked, and a residual actor cannot
    be switched on or off on load (its weights are the residual's or the whole policy's)."""
    path = tmp_path / "model.zip"
    _model(KRegDDPG, prior=_prior(KRegDDPG), kreg_coef=0.0, init_from_prior=True, prior_steps=10).save(path)
    loaded = KRegDDPG.load(path, prior_steps=50, critic_warmup_steps=5, actor_learning_rate=1e-4)
    assert (loaded.prior_steps, loaded.critic_warmup_steps) == (50, 5)
    assert loaded.actor_lr_schedule(1.0) == pytest.approx(1e-4)
    assert KRegDDPG.load(path, residual=False).residual is False  # as saved: nothing changes
    for kwargs, error, message in [
        ({"critic_warmup_steps": -3}, ValueError, r"critic_warmup_steps must be an int >= 0, got -3"),
        ({"normalize_q": 1}, TypeError, r"normalize_q must be a bool, got 1"),
        ({"prior_noise": -1.0}, ValueError, r"prior_noise must be a finite float >= 0, got -1.0"),
        ({"residual": True}, ValueError, r"residual=True on load, but .* was saved with residual=False"),
    ]:
        with pytest.raises(error, match=message):
            KRegDDPG.load(path, **kwargs)
    bare = tmp_path / "bare.zip"
    _model(KRegDDPG).save(bare)
    with pytest.raises(ValueError, match=r"prior_steps=50 lets the prior act, which needs a prior"):
        KRegDDPG.load(bare, prior_steps=50)
