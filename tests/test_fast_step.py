"""The fast training step of KRegDDPG: same update as the stock step, the exact step, bf16, NaN checks, fallbacks.

No timings here: benchmarks/bench_train_step.py measures speed; these tests check correctness only.
"""

import copy
import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import DDPG
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from torch import nn
from torch.nn import functional as F

from sb3_kreg import KRegDDPG
from sb3_kreg.common.errors import NonFiniteError
from sb3_kreg.fast import adam, ops
from sb3_kreg.fast.adam import FusedAdamStepper
from sb3_kreg.fast.kernels import MLPKernel
from sb3_kreg.fast.ops import _denormals_flushed, flush_denormals, sample_plain_replay, soft_update_

NET = {"net_arch": [16, 16]}
TINY = {"learning_starts": 100, "batch_size": 32, "seed": 3}


@pytest.fixture(scope="module")
def prior_model():
    return DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, seed=11)


def _noise():
    return NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))


def _copy_state(source, target):
    """Give ``target`` the networks, optimizer states, buffer and counters of ``source`` (deep copies)."""
    target.policy.load_state_dict(source.policy.state_dict())
    for name in ("actor", "critic"):
        getattr(target, name).optimizer.load_state_dict(copy.deepcopy(getattr(source, name).optimizer.state_dict()))
    target._choose_adam_kernels()  # load_state_dict restores the source's kernel choice
    target.replay_buffer = copy.deepcopy(source.replay_buffer)
    target._n_updates, target.num_timesteps = source._n_updates, source.num_timesteps
    target._current_progress_remaining = source._current_progress_remaining
    target.set_logger(configure(None, [""]))


def _assert_same_state(reference, model, rtol=1e-5, atol=1e-6):
    for (name, a), (_, b) in zip(reference.policy.state_dict().items(), model.policy.state_dict().items(), strict=True):
        th.testing.assert_close(b, a, rtol=rtol, atol=atol, msg=lambda m, name=name: f"{name}: {m}")
    for net in ("actor", "critic"):
        ref_opt, opt = getattr(reference, net).optimizer, getattr(model, net).optimizer
        for p_ref, p in zip(ref_opt.param_groups[0]["params"], opt.param_groups[0]["params"], strict=True):
            for key in ("exp_avg", "exp_avg_sq"):
                th.testing.assert_close(opt.state[p][key], ref_opt.state[p_ref][key], rtol=rtol, atol=atol)
            assert opt.state[p]["step"].item() == ref_opt.state[p_ref]["step"].item()


def _learn_then_step_both(reference, fast, updates: int = 3):
    """Train ``reference`` a little (so the Adam moments are not zero), give ``fast`` its state, then update both on
    the same batches and check after each update that they agree."""
    reference.learn(150)
    _copy_state(reference, fast)
    for _ in range(updates):
        state, torch_state = np.random.get_state(), th.get_rng_state()
        reference.train(1, TINY["batch_size"])
        np.random.set_state(state)  # the same batch
        th.set_rng_state(torch_state)  # the same noise
        fast.train(1, TINY["batch_size"])
        _assert_same_state(reference, fast)


@pytest.mark.parametrize(
    ("policy_kwargs", "kernels"),
    [(NET, True), ({**NET, "activation_fn": nn.Tanh}, True), ({**NET, "activation_fn": nn.ELU}, False)],
    ids=["relu-kernels", "tanh-kernels", "elu-autograd"],
)
@pytest.mark.parametrize(("critic_loss", "kreg_coef"), [("mse", 0.0), ("huber", 0.0), ("huber", 0.5)])
def test_fast_update_matches_stock_update(prior_model, policy_kwargs, kernels, critic_loss, kreg_coef):
    """From identical state and batch, one fast update equals the stock-style (exact) one up to rounding."""
    prior = prior_model if policy_kwargs is NET else None
    if prior is None and kreg_coef > 0:
        prior = DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, seed=11)
    kwargs = {"policy_kwargs": policy_kwargs, "critic_loss": critic_loss, "kreg_coef": kreg_coef, "prior": prior}
    reference = KRegDDPG("MlpPolicy", "Pendulum-v1", step="exact", action_noise=_noise(), **kwargs, **TINY)
    fast = KRegDDPG("MlpPolicy", "Pendulum-v1", **kwargs, **TINY)
    assert reference._fast_step is None and (fast._fast_step.networks is not None) == kernels
    assert fast.actor.optimizer.param_groups[0]["fused"] and not reference.actor.optimizer.param_groups[0]["fused"]
    _learn_then_step_both(reference, fast)
    for key in ("train/critic_loss", "train/actor_loss", *(("train/kreg_loss",) if kreg_coef else ())):
        assert fast.logger.name_to_value[key] == pytest.approx(reference.logger.name_to_value[key], rel=1e-4)


@pytest.mark.parametrize("kernels", [True, False], ids=["kernels", "autograd"])
def test_fast_update_with_normalize_q_matches_the_exact_one(prior_model, kernels):
    """TD3+BC's normalised critic term with the action-space pull: the fast update equals the exact one."""
    policy_kwargs = NET if kernels else {**NET, "activation_fn": nn.ELU}
    prior = DDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, seed=11)
    kwargs = {"policy_kwargs": policy_kwargs, "kreg_coef": 0.5, "prior": prior, "kreg_space": "actions"}
    reference = KRegDDPG(
        "MlpPolicy", "Pendulum-v1", step="exact", normalize_q=True, action_noise=_noise(), **kwargs, **TINY
    )
    fast = KRegDDPG("MlpPolicy", "Pendulum-v1", normalize_q=True, **kwargs, **TINY)
    assert (fast._fast_step.networks is not None) == kernels
    _learn_then_step_both(reference, fast)


def test_fast_update_with_the_conservative_penalty_matches_the_exact_one(prior_model):
    """DDPG's target noise is 0, but the exact step still draws it: the fast step draws it too when the conservative
    penalty draws its uniform actions next, so that both take the same ones."""
    kwargs = {"policy_kwargs": NET, "prior": prior_model, "kreg_coef": 0.5, "conservative_coef": 1.0}
    reference = KRegDDPG("MlpPolicy", "Pendulum-v1", step="exact", action_noise=_noise(), **kwargs, **TINY)
    fast = KRegDDPG("MlpPolicy", "Pendulum-v1", **kwargs, **TINY)
    _learn_then_step_both(reference, fast)
    key = "train/conservative_loss"
    assert fast.logger.name_to_value[key] == pytest.approx(reference.logger.name_to_value[key], rel=1e-4)


@pytest.mark.parametrize("kreg_coef", [0.0, 0.1])
def test_fast_training_tracks_stock_training_for_a_while(prior_model, kreg_coef):
    """Whole learn() calls: same batches and noise, so the runs agree until rounding differences grow (with
    and without the regularizer's pull toward a prior)."""
    models = []
    prior = prior_model if kreg_coef else None
    for step in ("exact", "fast"):
        model = KRegDDPG(
            "MlpPolicy",
            "Pendulum-v1",
            policy_kwargs=NET,
            kreg_coef=kreg_coef,
            prior=prior,
            step=step,
            action_noise=_noise(),
            **TINY,
        )
        models.append(model.learn(130))
    _assert_same_state(*models, rtol=1e-4, atol=1e-5)


def test_exact_with_kreg_coef_zero_and_mse_is_stock_ddpg_bitwise():
    kwargs = {"policy_kwargs": NET, **TINY, "seed": 7}
    stock = DDPG("MlpPolicy", "Pendulum-v1", action_noise=_noise(), **kwargs).learn(400)
    ours = KRegDDPG(
        "MlpPolicy", "Pendulum-v1", kreg_coef=0.0, critic_loss="mse", step="exact", action_noise=_noise(), **kwargs
    ).learn(400)
    for (name, a), (_, b) in zip(stock.policy.state_dict().items(), ours.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    for net in ("actor", "critic"):
        ref, opt = getattr(stock, net).optimizer, getattr(ours, net).optimizer
        for p_ref, p in zip(ref.param_groups[0]["params"], opt.param_groups[0]["params"], strict=True):
            assert th.equal(ref.state[p_ref]["exp_avg_sq"], opt.state[p]["exp_avg_sq"])


def test_fast_actions_match_stock_action_selection():
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, kreg_coef=0.0, **TINY)
    model.learn(120)
    noise = NormalActionNoise(np.zeros(1), 0.1 * np.ones(1))
    state = np.random.get_state()
    action, buffer_action = model._sample_action(0, noise)
    np.random.set_state(state)
    stock_action, stock_buffer_action = DDPG._sample_action(model, 0, noise)
    np.testing.assert_allclose(action, stock_action, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(buffer_action, stock_buffer_action, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("n_envs", [1, 2])
def test_lean_replay_sample_is_sb3_sample(n_envs):
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = KRegDDPG("MlpPolicy", env, policy_kwargs=NET, kreg_coef=0.0, learning_starts=200, seed=0)
    model.learn(200)
    model.replay_buffer.timeouts[:5] = 1.0
    state = np.random.get_state()
    ours = sample_plain_replay(model.replay_buffer, 64)
    np.random.set_state(state)
    theirs = model.replay_buffer.sample(64)
    for name, a, b in zip(theirs._fields, ours, theirs, strict=True):
        if b is not None:
            assert th.equal(a, b), name


@pytest.mark.parametrize("activation", [nn.ReLU, nn.Tanh])
@pytest.mark.parametrize("squash", [False, True])
def test_mlp_kernel_matches_autograd(activation, squash):
    th.manual_seed(0)
    layers = [nn.Linear(5, 8), activation(), nn.Linear(8, 6), activation(), nn.Linear(6, 3)]
    net = nn.Sequential(*layers, *([nn.Tanh()] if squash else []))
    kernel = MLPKernel.of(net)
    assert kernel is not None and kernel.squash == squash
    x = th.randn(10, 5, requires_grad=True)
    out = net(x)
    upstream = th.randn_like(out)
    reference = th.autograd.grad(out, [x, *net.parameters()], upstream)
    inputs: list[th.Tensor] = []
    weights = kernel.weights()
    ours = kernel.forward(x.detach(), weights, inputs)  # on parameters that require grad: no graph is recorded
    grads, grad_input = kernel.backward(upstream, ours, inputs, weights, input_columns=slice(2, None))
    assert not ours.requires_grad and not any(g.requires_grad for g in grads)
    th.testing.assert_close(ours, out.detach())
    th.testing.assert_close(grad_input, reference[0][:, 2:])
    for a, b in zip(grads, reference[1:], strict=True):
        th.testing.assert_close(a, b)
    assert MLPKernel.of(nn.Sequential(nn.Linear(2, 2), nn.ELU(), nn.Linear(2, 1))) is None
    assert MLPKernel.of(nn.Sequential(nn.Linear(2, 2), nn.Dropout(), nn.Linear(2, 1))) is None


def test_fused_adam_stepper_matches_optimizer_step():
    th.manual_seed(0)
    params = [nn.Parameter(th.randn(4, 3)), nn.Parameter(th.randn(3))]
    twins = [nn.Parameter(p.detach().clone()) for p in params]
    reference = th.optim.Adam(twins, lr=1e-2, fused=True)
    optimizer = th.optim.Adam(params, lr=1e-2, fused=True)
    stepper = FusedAdamStepper(optimizer)
    for step in range(5):
        grads = [th.randn_like(p) for p in params]
        for p, t, g in zip(params, twins, grads, strict=True):
            p.grad, t.grad = g.clone(), g.clone()
        if step == 3:  # a reload replaces the state: the stepper must notice
            optimizer.load_state_dict(copy.deepcopy(optimizer.state_dict()))
        stepper.step()
        reference.step()
        for p, t in zip(params, twins, strict=True):
            th.testing.assert_close(p, t, rtol=0, atol=0)


def test_soft_update_matches_polyak():
    from stable_baselines3.common.utils import polyak_update

    sources = [th.randn(5, 4), th.randn(4)]
    targets, stock = [th.randn(5, 4), th.randn(4)], None
    stock = [t.clone() for t in targets]
    soft_update_(targets, sources, 0.05)
    polyak_update(sources, stock, 0.05)
    for a, b in zip(targets, stock, strict=True):
        th.testing.assert_close(a, b)


def test_save_load_keeps_step_and_precision(prior_model, tmp_path):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, prior=prior_model, precision="bf16", **TINY)
    model.learn(150)
    model.save(tmp_path / "fast.zip")
    with zipfile.ZipFile(tmp_path / "fast.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["step"] == "fast" and "exact" not in data and "_fast_step" not in data
    loaded = KRegDDPG.load(tmp_path / "fast.zip", env=gym.make("Pendulum-v1"))
    assert (loaded.step, loaded.precision) == ("fast", "bf16")
    assert loaded.actor.optimizer.param_groups[0]["fused"] and loaded._fast_step.networks is not None
    obs = np.random.default_rng(0).uniform(-1, 1, size=(8, 3)).astype(np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    before = [p.detach().clone() for p in loaded.actor.parameters()]
    loaded.learn(50, reset_num_timesteps=False)
    assert any(not th.equal(a, b) for a, b in zip(before, loaded.actor.parameters(), strict=True))

    # A fast model loaded as exact runs the stock optimizer again, and the other way round.
    as_exact = KRegDDPG.load(tmp_path / "fast.zip", step="exact", precision="float32")
    assert as_exact.step == "exact" and as_exact._fast_step is None
    assert not as_exact.actor.optimizer.param_groups[0]["fused"]
    as_exact.save(tmp_path / "exact.zip")
    as_fast = KRegDDPG.load(tmp_path / "exact.zip", custom_objects={"step": "fast"})
    assert as_fast._fast_step is not None and as_fast.actor.optimizer.param_groups[0]["fused"]
    with pytest.raises(ValueError, match="'quick'"):
        KRegDDPG.load(tmp_path / "exact.zip", step="quick")


def test_bf16_runs_and_follows_the_float32_update(prior_model):
    kwargs = {"policy_kwargs": NET, "prior": prior_model, "action_noise": _noise(), **TINY}
    reference = KRegDDPG("MlpPolicy", "Pendulum-v1", **kwargs)
    bf16 = KRegDDPG("MlpPolicy", "Pendulum-v1", precision="bf16", **kwargs)
    reference.learn(200)
    _copy_state(reference, bf16)
    start = [p.detach().clone() for p in reference.policy.parameters()]
    state = np.random.get_state()
    reference.train(5, TINY["batch_size"])
    np.random.set_state(state)
    bf16.train(5, TINY["batch_size"])
    for s, a, b in zip(start, reference.policy.parameters(), bf16.policy.parameters(), strict=True):
        assert th.isfinite(b).all()
        step_ref, step_bf16 = (a - s).flatten(), (b - s).flatten()
        if step_ref.norm() > 1e-6:
            assert F.cosine_similarity(step_ref, step_bf16, dim=0) > 0.9
    bf16.learn(100, reset_num_timesteps=False)
    assert np.isfinite(bf16.logger.name_to_value["train/critic_loss"])


def _poison_reward(model):
    model.replay_buffer.rewards[:] = np.nan


def _poison_actor(model):
    with th.no_grad():
        next(model.actor.parameters()).fill_(float("inf"))


def _poison_prior(model):
    model.kreg.prior_tensors[0].fill_(float("inf"))


@pytest.mark.parametrize("step", ["fast", "exact"])
@pytest.mark.parametrize(
    ("poison", "quantity", "unchanged"),
    [
        (_poison_reward, "critic loss", ("critic", "actor", "actor_target", "critic_target")),
        (_poison_actor, "actor loss", ("actor", "actor_target", "critic_target")),
        (_poison_prior, "kreg loss", ("actor", "actor_target", "critic_target")),
    ],
)
def test_non_finite_loss_raises_before_the_step(prior_model, step, poison, quantity, unchanged):
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, prior=prior_model, step=step, **TINY)
    model.learn(150)
    poison(model)
    before = {name: copy.deepcopy(getattr(model, name).state_dict()) for name in unchanged}
    with pytest.raises(NonFiniteError, match=quantity) as info:
        model.train(1, TINY["batch_size"])
    error = info.value
    assert isinstance(error, FloatingPointError)
    assert f"gradient update {error.n_updates}" in str(error) and f"num_timesteps={model.num_timesteps}" in str(error)
    assert error.n_updates == model._n_updates and error.num_timesteps == model.num_timesteps
    for name, state in before.items():
        for key, value in getattr(model, name).state_dict().items():
            assert th.equal(value, state[key]), f"{name}.{key} changed"


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"step": "quick"}, ValueError, "step must be one of .*'quick'"),
        ({"step": True}, ValueError, "step must be one of"),
        ({"precision": "fp16"}, ValueError, "'fp16'"),
        ({"step": "exact", "precision": "bf16"}, ValueError, "bf16"),
        ({"exact": True}, TypeError, "exact"),
    ],
)
def test_bad_fast_step_arguments_are_named(kwargs, error, match):
    with pytest.raises(error, match=match):
        KRegDDPG("MlpPolicy", "Pendulum-v1", kreg_coef=0.0, **kwargs)


def test_the_exact_step_sets_up_nothing_of_the_fast_step(monkeypatch):
    import sb3_kreg.common.kreg_base as kreg_base

    def refuse(*args, **kwargs):
        raise AssertionError("the fast step was set up")

    monkeypatch.setattr(kreg_base, "FastStep", refuse)
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, kreg_coef=0.0, step="exact", **TINY)
    assert model._fast_step is None and model._kernels is None
    model.learn(120)
    with pytest.raises(AssertionError, match="fast step"):
        KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, kreg_coef=0.0, **TINY)


@pytest.fixture(params=["all", "adam"])
def without_private_ops(request, monkeypatch):
    """A torch whose private ops of the fast step are missing (each raises): all of them, or only fused Adam
    (as on CPU before torch 2.4). The probes run again, before and after."""

    def missing(*args, **kwargs):
        raise RuntimeError("not in this torch")

    monkeypatch.setattr(th, "_fused_adam_", missing)
    if request.param == "all":
        for name in ("_foreach_lerp_", "_foreach_copy_", "_foreach_add_", "_foreach_sub", "_foreach_norm"):
            monkeypatch.setattr(th, name, missing)
        monkeypatch.setattr(th.ops.aten, "tanh_backward", missing)
        monkeypatch.setattr(th.ops.aten, "threshold_backward", missing)
    probes = (ops._probe, adam._fused_adam_works, adam._direct_call_works)
    for probe in probes:
        probe.cache_clear()
    yield request.param
    for probe in probes:
        probe.cache_clear()


@pytest.mark.parametrize("kreg_coef", [0.0, 0.5])
def test_without_private_torch_ops_the_fast_step_uses_public_ones(prior_model, without_private_ops, kreg_coef):
    kwargs = {"policy_kwargs": NET, "kreg_coef": kreg_coef, "prior": prior_model, "action_noise": _noise(), **TINY}
    reference = KRegDDPG("MlpPolicy", "Pendulum-v1", step="exact", **kwargs)
    fast = KRegDDPG("MlpPolicy", "Pendulum-v1", **kwargs)
    # Without fused Adam the optimizers keep PyTorch's default kernel; the other ops are probed on their own.
    assert not fast.actor.optimizer.param_groups[0]["fused"]
    assert not adam.fused_adam_works("cpu") and not adam._direct_call_works("cpu")
    private = without_private_ops == "adam"
    assert fast._fast_step.private_ops is private and (fast._fast_step.networks is not None) is private
    _learn_then_step_both(reference, fast)
    fast.learn(50, reset_num_timesteps=False)  # acting, rollouts and updates: no missing op is called


def test_denormals_are_flushed_only_inside_the_fast_step():
    seen = []
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, kreg_coef=0.0, **TINY)
    original = model._fast_step._kernel_update
    model._fast_step._kernel_update = lambda *args: (seen.append(_denormals_flushed()), original(*args))[1]
    model.learn(110)
    assert seen and all(seen) and not _denormals_flushed()
    with flush_denormals(), flush_denormals():  # nested: the outer state is kept
        assert _denormals_flushed()
    assert not _denormals_flushed()
    exact = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=NET, kreg_coef=0.0, step="exact", **TINY)
    optimizer = exact.critic.optimizer
    original_step = optimizer.step
    optimizer.step = lambda *args: (seen.append(_denormals_flushed()), original_step(*args))[1]
    seen.clear()
    exact.learn(110)
    assert seen and not any(seen)


def test_the_hyperparameter_key_step_is_checked_and_a_step_exact_run_trains_alone(tmp_path):
    from _tiny import PENDULUM
    from _tiny import TINY as TINY_CONFIG

    from sb3_kreg.config import ConfigError, check_hyperparams, make_spec
    from sb3_kreg.studies.sweep import SweepRun
    from sb3_kreg.studies.sweep_local import population_groups

    assert check_hyperparams("kreg_ddpg", {**TINY_CONFIG, "step": "exact"}, PENDULUM)["step"] == "exact"
    with pytest.raises(ConfigError, match=r"step: expected one of 'fast', 'exact', got 'quick'"):
        check_hyperparams("kreg_sac", {**TINY_CONFIG, "step": "quick"}, PENDULUM)
    with pytest.raises(ConfigError, match="exact"):  # the step is `step`: there is no `exact` key
        check_hyperparams("kreg_td3", {**TINY_CONFIG, "exact": True}, PENDULUM)

    def run(seed, **overrides):
        spec = make_spec("kreg_ddpg", PENDULUM, seed, [("tiny", {**TINY_CONFIG, **overrides})])
        return SweepRun(f"arm-{seed}", seed, spec, tmp_path / str(seed))

    groups = population_groups([run(0), run(1, step="exact"), run(2), run(3, step="fast")], size=4)
    assert [[r.seed for r in group] for group in groups] == [[0, 2, 3], [1]]  # `step: fast` is the default
