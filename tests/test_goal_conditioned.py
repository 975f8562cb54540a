"""Goal-conditioned tasks: Dict observations (MultiInputPolicy) and SB3's HerReplayBuffer, for every algorithm
(the pull toward θᴷ, the fast step, save and load), the config's replay_buffer_class, the success score, and a
run of ``sb3-kreg train`` that is interrupted, resumed and then serves as the prior of the next.

The env is SB3's own goal env, ``BitFlippingEnv`` with continuous actions (4 bits, 4 steps per episode).
"""

import json
import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import yaml
from _tiny import PENDULUM, TINY, ctrl_c_at, score_rows, write_tiny_hyperparams
from stable_baselines3 import DDPG, SAC, TD3, HerReplayBuffer
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.save_util import load_from_pkl

from sb3_kreg import KRegDDPG, KRegSAC, KRegTD3
from sb3_kreg.cli import main
from sb3_kreg.config import ConfigError, make_spec, model_kwargs
from sb3_kreg.evaluation import EpisodeSummary, SuccessScore, evaluate_score
from sb3_kreg.runs.checkpoints import latest_checkpoint
from sb3_kreg.runs.models import load_model
from sb3_kreg.studies.sweep_local import population_groups

ENV_ID = "sb3_kreg_test/BitFlipping-v0"
ENV_KWARGS = {"n_bits": 4, "continuous": True, "max_steps": 4}
if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point="stable_baselines3.common.envs:BitFlippingEnv", kwargs=ENV_KWARGS)

NET = {"net_arch": [16, 16]}
ALGOS = [(KRegDDPG, DDPG), (KRegTD3, TD3), (KRegSAC, SAC)]


def _tiny():
    """Fresh keyword arguments (SB3 writes into the policy_kwargs dict it is given)."""
    return {
        "policy_kwargs": dict(NET),
        "learning_starts": 40,
        "batch_size": 32,
        "buffer_size": 1000,  # HER's sampling scans the whole buffer
        "replay_buffer_class": HerReplayBuffer,
        "replay_buffer_kwargs": {"n_sampled_goal": 2},
    }


def _env():
    return BitFlippingEnv(**ENV_KWARGS)


def _actor_vector(model):
    return th.cat([p.detach().flatten() for p in model.actor.parameters()])


def _prior_vector(model):
    return th.cat([t.flatten() for t in model.kreg.prior_tensors])


@pytest.mark.parametrize("step", ["exact", "fast"])
@pytest.mark.parametrize(("ours", "stock"), ALGOS, ids=["kreg_ddpg", "kreg_td3", "kreg_sac"])
def test_her_with_a_large_coef_pulls_the_actor_to_a_dict_observation_prior(ours, stock, step):
    prior = stock("MultiInputPolicy", _env(), policy_kwargs=dict(NET), seed=11)
    distances = {}
    for coef in (0.0, 100.0):
        model = ours(
            "MultiInputPolicy", _env(), prior=prior, kreg_coef=coef, learning_rate=1e-2, step=step, seed=0, **_tiny()
        )
        assert isinstance(model.replay_buffer, HerReplayBuffer)
        start = (_actor_vector(model) - _prior_vector(model)).norm().item()
        model.learn(300)
        end = (_actor_vector(model) - _prior_vector(model)).norm().item()
        distances[coef] = (start, end)
        assert model.logger.name_to_value["train/prior_distance"] == pytest.approx(end, rel=0.2, abs=0.01 * start)
    start, end = distances[100.0]
    assert end < 0.1 * start
    start, end = distances[0.0]
    assert end > 0.5 * start


@pytest.mark.parametrize(("ours", "stock"), ALGOS, ids=["kreg_ddpg", "kreg_td3", "kreg_sac"])
def test_fast_step_tracks_the_exact_step_on_dict_observations(ours, stock):
    """Same seed, env and HER batches: the fast step's update is the exact step's up to rounding."""
    prior = stock("MultiInputPolicy", _env(), policy_kwargs=dict(NET), seed=11)
    models = [
        ours("MultiInputPolicy", _env(), prior=prior, kreg_coef=0.1, step=step, seed=5, **_tiny()).learn(120)
        for step in ("exact", "fast")
    ]
    exact, fast = (model.policy.state_dict() for model in models)
    assert models[0]._n_updates == models[1]._n_updates > 0
    for name in exact:
        th.testing.assert_close(fast[name], exact[name], rtol=1e-4, atol=1e-5, msg=lambda m, name=name: f"{name}: {m}")


def test_kreg_ddpg_with_her_learns_to_reach_the_goal():
    """From about 1 episode in 8 (the start states that are their own goal) to nearly all, in 700 steps. Four
    bits are easy enough to learn without HER too: this checks learning through the HER path, and
    :func:`test_every_update_samples_through_her` that the updates see HER's relabelled goals."""
    model = KRegDDPG(
        "MultiInputPolicy",
        _env(),
        policy_kwargs={"net_arch": [32, 32]},
        learning_starts=100,
        batch_size=64,
        buffer_size=3000,
        learning_rate=3e-3,
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4},
        seed=0,
    )
    before = evaluate_score(model, _env(), n_episodes=50, score_fn="success").summary()["score_mean"]
    model.learn(700)
    after = evaluate_score(model, _env(), n_episodes=50, score_fn="success").summary()["score_mean"]
    assert before < 0.3 and after > 0.8, (before, after)


@pytest.mark.parametrize("step", ["exact", "fast"])
@pytest.mark.parametrize("ours", [KRegDDPG, KRegTD3, KRegSAC])
def test_every_update_samples_through_her(ours, step, monkeypatch):
    """The fast step samples a plain ReplayBuffer itself; a HER buffer must be sampled by HER, which relabels."""
    calls = []
    original = HerReplayBuffer.sample

    def counted(self, batch_size, env=None):
        calls.append(batch_size)
        return original(self, batch_size, env)

    monkeypatch.setattr(HerReplayBuffer, "sample", counted)
    model = ours("MultiInputPolicy", _env(), kreg_coef=0.0, step=step, seed=0, **_tiny()).learn(80)
    assert model._n_updates > 0 and len(calls) >= model._n_updates and set(calls) == {32}


@pytest.mark.filterwarnings("ignore:The last trajectory in the replay buffer will be truncated")
@pytest.mark.parametrize("ours", [KRegDDPG, KRegTD3, KRegSAC])
def test_save_and_load_with_her_keeps_theta_k_and_goes_on_learning(ours, tmp_path):
    prior = ours("MultiInputPolicy", _env(), kreg_coef=0.0, seed=11, **_tiny()).learn(60)
    model = ours("MultiInputPolicy", _env(), prior=prior, kreg_coef=0.5, seed=0, **_tiny()).learn(80)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    loaded = ours.load(tmp_path / "model.zip", env=_env())
    loaded.load_replay_buffer(tmp_path / "buffer.pkl")  # HER needs the env again: load sets it
    assert loaded.kreg_coef == 0.5
    assert th.equal(_prior_vector(loaded), _prior_vector(model))
    assert loaded.replay_buffer.size() == model.replay_buffer.size() > 0
    updates = loaded._n_updates
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded._n_updates > updates


def test_success_score_is_the_last_steps_is_success_flag_and_names_a_missing_one():
    score = SuccessScore()
    assert score(EpisodeSummary(-1.0, 3, final_info={"is_success": True})) == {"score": 1.0}
    assert score(EpisodeSummary(-4.0, 4, final_info={"is_success": np.array(False)})) == {"score": 0.0}
    with pytest.raises(ValueError, match=r"info\['is_success'\].*only \['TimeLimit.truncated'\]"):
        score(EpisodeSummary(-4.0, 4, final_info={"TimeLimit.truncated": True}))
    with pytest.raises(ValueError, match="key must be a non-empty string"):
        SuccessScore(key="")


def test_success_score_of_an_evaluation_is_the_success_rate():
    class DoNothing:
        def __call__(self, obs):
            return -np.ones(4, dtype=np.float32)

    solved = evaluate_score(_FlipTheBits(), _env(), n_episodes=6, score_fn="success")
    assert solved.scores.tolist() == [1.0] * 6
    unsolved = evaluate_score(DoNothing(), _env(), n_episodes=6, score_fn="success")
    # An episode whose start state is already its goal counts as a success; the rest fail.
    assert 0.0 <= unsolved.summary()["score_mean"] < 1.0 and 0.0 in unsolved.scores


GOAL_ENTRY = {
    "policy": "MultiInputPolicy",
    "n_timesteps": 300,
    "learning_starts": 50,
    "batch_size": 32,
    "buffer_size": 1000,
    "policy_kwargs": {"net_arch": [16, 16]},
    "replay_buffer_class": "HerReplayBuffer",
    "replay_buffer_kwargs": {"n_sampled_goal": 2, "goal_selection_strategy": "future"},
    "epoch_steps": 100,
    "n_eval_episodes": 4,
    "score": "success",
    "kreg_coef": 0.0,
}


def _write_hyperparams(folder):
    """GOAL_ENTRY as a hyperparameter file, in rl-zoo3's spelling (literals as strings)."""
    entry = {
        **GOAL_ENTRY,
        "policy_kwargs": "dict(net_arch=[16, 16])",
        "replay_buffer_kwargs": "dict(n_sampled_goal=2, goal_selection_strategy='future')",
    }
    path = folder / "goal.yml"
    path.write_text(yaml.safe_dump({ENV_ID: entry}))
    return path


def _spec(**overrides):
    return make_spec("kreg_ddpg", ENV_ID, 0, [("test", {**GOAL_ENTRY, **overrides})])


def test_config_names_the_replay_buffer_class_as_rl_zoo3_does():
    spec = _spec()
    assert spec.hyperparams["replay_buffer_class"] == "HerReplayBuffer"  # plain data in config.yml
    assert model_kwargs(spec, n_actions=4)["replay_buffer_class"] is HerReplayBuffer
    assert "replay_buffer_class" not in model_kwargs(_spec(replay_buffer_class=None), n_actions=4) or (
        model_kwargs(_spec(replay_buffer_class=None), n_actions=4)["replay_buffer_class"] is None
    )
    for bad, expected in [
        ("HerReplayBufer", "got str 'HerReplayBufer'; did you mean 'HerReplayBuffer'"),
        (3, "got int 3"),
        ("os:system", "got str 'os:system'"),  # a config imports nothing
    ]:
        with pytest.raises(ConfigError, match=rf"replay_buffer_class: expected one of \[.*\] or null, {expected}"):
            _spec(replay_buffer_class=bad)


def test_train_interrupt_resume_then_use_the_run_as_a_prior(tmp_path, capsys, monkeypatch):
    hyperparams = str(_write_hyperparams(tmp_path))
    source, target = tmp_path / "source", tmp_path / "target"
    original = KRegDDPG.train
    monkeypatch.setattr(KRegDDPG, "train", ctrl_c_at(150))
    argv = ["train", "--env", ENV_ID, "--hyperparams", hyperparams, "--prior", "null", "--run_dir", str(source)]
    argv += ["--set", "epoch_steps=102", "n_timesteps=306"]  # the checkpoint after step 102 cuts an episode
    assert main([*argv, "--quiet"]) == 130
    monkeypatch.setattr(KRegDDPG, "train", original)
    checkpoint = latest_checkpoint(source)
    saved = load_from_pkl(checkpoint.replay_buffer)
    assert (saved._current_ep_start != saved.pos).any()  # HER would warn that it truncates the episode
    capsys.readouterr()
    with warnings.catch_warnings():
        warnings.filterwarnings("error", "The last trajectory")  # HER's warning on the cut episode: not shown
        assert main(argv) == 0
    assert "resuming after epoch 1 (step 102, replay buffer 102 transitions)" in capsys.readouterr().out
    rows = score_rows(source)
    assert [row["timesteps"] for row in rows] == ["102", "204", "306"]
    assert all(float(row["score_mean"]) in (0.0, 0.25, 0.5, 0.75, 1.0) for row in rows)  # 4 episodes: 0/1 each

    prior = source / "final_model.zip"
    argv = ["train", "--env", ENV_ID, "--hyperparams", hyperparams, "--prior", str(prior), "--kreg_coef", "0.1"]
    assert main([*argv, "--run_dir", str(target), "--quiet"]) == 0
    model = KRegDDPG.load(target / "final_model.zip", env=_env())
    spaces = {"observation_space": _env().observation_space, "action_space": _env().action_space}
    source_actor = load_model(prior, **spaces).actor.state_dict()  # for prediction: no env, no HER buffer
    for name, tensor in model.kreg.prior_state_dict().items():
        assert th.equal(tensor, source_actor[name]), name
    assert json.loads((target / "done").read_text())["num_timesteps"] == 300
    assert model.kreg_coef == 0.1 and isinstance(model.replay_buffer, HerReplayBuffer)

    capsys.readouterr()
    assert main(["evaluate", str(target / "final_model.zip"), "--n_eval_episodes", "4"]) == 0
    assert "score" in capsys.readouterr().out
    exported = ["export-prior", str(target / "final_model.zip"), "--name", "goal-prior", "--output", str(tmp_path)]
    assert main([*exported, "--n_eval_episodes", "4"]) == 0
    record = json.loads((tmp_path / "goal-prior.json").read_text())  # no masses: scored on the env as it is
    assert "scores_by_mass_scale" not in record and 0.0 <= record["scores"]["score_mean"] <= 1.0
    assert record["observation_shape"] is None and record["observation_space"]["kind"] == "Dict"
    capsys.readouterr()
    assert main([*exported, "--mass_scales", "1.0"]) == 2
    assert "--mass_scales: env 'sb3_kreg_test/BitFlipping-v0' has no mass_scale kwarg" in capsys.readouterr().err
    again = KRegDDPG("MultiInputPolicy", _env(), prior=tmp_path / "goal-prior.pth", **_tiny())  # a .pth prior
    for name, tensor in again.kreg.prior_state_dict().items():
        assert th.equal(tensor, model.actor.state_dict()[name]), name


def test_her_runs_train_alone_in_a_population_sweep():
    from types import SimpleNamespace

    plain = make_spec("kreg_ddpg", PENDULUM, 0, [("test", TINY)])
    goal = _spec()
    runs = [SimpleNamespace(name=f"{i}", spec=spec) for i, spec in enumerate([plain, plain, goal, goal])]
    groups = population_groups(runs, size=4)
    assert [[run.name for run in group] for group in groups] == [["0", "1"], ["2"], ["3"]]


class _FlipTheBits:
    """A demonstrator that solves BitFlipping: flip (action > 0) every bit that differs from the goal."""

    def reset(self):
        pass

    def __call__(self, obs):
        return np.where(obs["observation"] != obs["desired_goal"], 1.0, -1.0).astype(np.float32)


def test_demonstrations_fill_a_her_buffer_by_episodes():
    from sb3_kreg.priors.demonstrations import fill_model_replay_buffer

    model = KRegDDPG("MultiInputPolicy", _env(), **_tiny())
    fill_model_replay_buffer(model, _env(), _FlipTheBits(), 40, seed=0)
    buffer = model.replay_buffer
    assert buffer.size() == 40
    lengths = buffer.ep_length[: buffer.size(), 0]
    assert (lengths > 0).all() and (lengths <= ENV_KWARGS["max_steps"]).all()  # HER knows each episode's length
    updates = model._n_updates
    model.learn(60)
    assert model._n_updates > updates


def _sampled_observations(n=64, seed=3):
    """Goal observations as the env makes them: random bits and goals, the achieved goal being the bits."""
    space = _env().observation_space
    space.seed(seed)
    samples = [space.sample() for _ in range(n)]
    for sample in samples:
        sample["achieved_goal"] = sample["observation"]
    return {key: th.as_tensor(np.stack([sample[key] for sample in samples]), dtype=th.float32) for key in space.spaces}


def _action_gap(model, prior_actions):
    """Mean squared distance of the actor's actions to πᴷ's on fixed sampled goal observations."""
    with th.no_grad():
        actions = model.actor(_sampled_observations())
    return float(((actions - prior_actions) ** 2).mean())


@pytest.mark.parametrize("step", ["exact", "fast"])
def test_the_action_space_regularizer_pulls_a_her_actor_toward_a_goal_controller(step):
    """πᴷ is a controller of one goal observation (a dict), called state by state on HER's relabelled batches;
    the gap is measured where the regularizer acts, on states of the replay buffer."""
    from sb3_kreg.common.action_prior import PerState

    gaps = {}
    for coef in (0.0, 100.0):
        kwargs = {"prior": PerState(_FlipTheBits()), "kreg_space": "actions", "kreg_coef": coef, "learning_rate": 0.01}
        fresh = KRegDDPG("MultiInputPolicy", _env(), step=step, seed=0, **kwargs, **_tiny())
        model = KRegDDPG("MultiInputPolicy", _env(), step=step, seed=0, **kwargs, **_tiny()).learn(300)
        batch = model.replay_buffer.sample(256).observations
        target = model.action_prior(batch)
        with th.no_grad():
            gaps[coef] = tuple(float(((m.actor(batch) - target) ** 2).mean()) for m in (fresh, model))
    start, end = gaps[100.0]
    assert end < 0.1 * start, gaps
    assert gaps[0.0][1] > 3 * end, gaps


def test_a_dict_observation_network_is_an_action_prior_saved_with_the_model(tmp_path):
    """An SB3 MultiInputPolicy actor (CombinedExtractor of flattened keys) becomes a network πᴷ: pulled toward,
    saved as weights with the model, and loaded back."""
    prior = DDPG("MultiInputPolicy", _env(), policy_kwargs=dict(NET), seed=11)
    with th.no_grad():
        target = prior.actor(_sampled_observations())
    model = KRegDDPG(
        "MultiInputPolicy", _env(), prior=prior, kreg_space="actions", kreg_coef=100.0, learning_rate=1e-2, **_tiny()
    )
    assert model.action_prior.saveable
    th.testing.assert_close(model.action_prior(_sampled_observations()), target)
    start = _action_gap(model, target)
    model.learn(300)
    assert _action_gap(model, target) < 0.1 * start
    model.save(tmp_path / "model.zip")
    loaded = KRegDDPG.load(tmp_path / "model.zip", env=_env())
    assert loaded.action_prior.observation_keys == tuple(_env().observation_space.spaces)
    th.testing.assert_close(loaded.action_prior(_sampled_observations()), target)
    loaded.learn(50)


def test_a_pth_action_prior_must_take_the_observations_flattened_size(tmp_path):
    prior = DDPG("MultiInputPolicy", _env(), policy_kwargs=dict(NET), seed=11)
    path = tmp_path / "goal-prior.pth"
    th.save(prior.actor.state_dict(), path)
    model = KRegDDPG("MultiInputPolicy", _env(), prior=str(path), kreg_space="actions", kreg_coef=1.0, **_tiny())
    with th.no_grad():
        th.testing.assert_close(model.action_prior(_sampled_observations()), prior.actor(_sampled_observations()))
    wider = BitFlippingEnv(**{**ENV_KWARGS, "n_bits": 5})
    with pytest.raises(
        ValueError, match=r"takes observations of 12 values, but the model's observation space .* to 15"
    ):
        KRegDDPG("MultiInputPolicy", wider, prior=str(path), kreg_space="actions", kreg_coef=1.0, **_tiny())


def test_a_network_action_prior_refuses_observations_it_cannot_flatten():
    from gymnasium import spaces

    from sb3_kreg.common.action_prior import PriorActor, load_action_prior

    observations = spaces.Dict({"goal": spaces.Discrete(3), "position": spaces.Box(-1, 1, (2,))})
    with pytest.raises(ValueError, match="needs Box or MultiBinary observations"):
        load_action_prior(PriorActor("deterministic", [5, 2]), observations, spaces.Box(-1, 1, (2,)))


def _goal_env_without_achieved_goal():
    return gym.wrappers.FilterObservation(BitFlippingEnv(**ENV_KWARGS), ["observation", "desired_goal"])


NO_GOAL_ID = "sb3_kreg_test/BitFlippingNoAchievedGoal-v0"
if NO_GOAL_ID not in gym.registry:
    gym.register(NO_GOAL_ID, entry_point=_goal_env_without_achieved_goal)


@pytest.mark.parametrize(
    ("env", "settings", "message"),
    [
        (
            PENDULUM,
            ["score=success"],
            r"score: 'success' cannot score an episode of 'sb3_kreg/PendulumMass-v0' \(ValueError: the success score "
            r"reads info\['is_success'\]",
        ),
        (ENV_ID, ["learning_starts=0"], r"learning_starts: HerReplayBuffer samples only finished episodes.*got "),
        (ENV_ID, ["replay_buffer_kwargs=dict(n_sampled_goal=0)"], r"n_sampled_goal: expected an int >= 1, got 0"),
        (
            ENV_ID,
            ["replay_buffer_kwargs=dict(goal_selection_strategy='bogus')"],
            r"goal_selection_strategy: expected one of \['future', 'final', 'episode'\], got 'bogus'",
        ),
        (ENV_ID, ["replay_buffer_kwargs=dict(n_goals=2)"], r"unknown HerReplayBuffer argument 'n_goals'"),
        (ENV_ID, ["optimize_memory_usage=true"], r"optimize_memory_usage: HerReplayBuffer does not support it"),
        (ENV_ID, ["replay_buffer_class=ReplayBuffer"], r"ReplayBuffer stores Box observations.*Dict observations"),
        (PENDULUM, ["replay_buffer_class=DictReplayBuffer"], r"DictReplayBuffer stores Dict observations.*has Box"),
        (PENDULUM, ["replay_buffer_class=HerReplayBuffer"], r"HerReplayBuffer needs a goal env.*has Box observations"),
        (ENV_ID, ["buffer_size=100000000"], r"buffer_size: 100000000 transitions of .* GiB of memory"),
        (
            NO_GOAL_ID,
            [],
            r"HerReplayBuffer needs a goal env.*has Dict observations with the keys \['desired_goal', 'observation'\]",
        ),
    ],
    ids=[
        "success-without-is_success",
        "learning_starts-0",
        "n_sampled_goal-0",
        "strategy",
        "unknown-her-kwarg",
        "optimize_memory_usage",
        "replaybuffer-on-dict",
        "dictreplaybuffer-on-box",
        "her-on-box",
        "dict-buffer-memory",
        "her-on-dict-without-goals",
    ],
)
def test_settings_sb3_would_fail_on_later_are_refused_before_anything_is_written(
    tmp_path, capsys, monkeypatch, env, settings, message
):
    if any(setting.startswith("buffer_size=") for setting in settings):
        import sb3_kreg.runs.preparation as preparation

        monkeypatch.setattr(preparation, "_available_memory", lambda: 2**30)  # 1 GiB, whatever this machine has
    if env == PENDULUM:
        scores = {"score": "success", "score_kwargs": {}} if "score=success" in settings else {}
        hyperparams = write_tiny_hyperparams(tmp_path, **scores)
        settings = [setting for setting in settings if setting != "score=success"]
    else:
        hyperparams = _write_hyperparams(tmp_path)
        yaml_text = yaml.safe_load(hyperparams.read_text())
        hyperparams.write_text(yaml.safe_dump({env: yaml_text[ENV_ID]}))
    run_dir = tmp_path / "run"
    argv = ["train", "--env", env, "--hyperparams", str(hyperparams), "--prior", "null", "--run_dir", str(run_dir)]
    if settings:
        argv += ["--set", *settings]
    for extra in (["--dry_run"], []):
        assert main([*argv, *extra]) == 2
        err = capsys.readouterr().err
        assert re.search(message, err), err
        assert "Traceback" not in err and not run_dir.exists()


def test_a_her_model_outside_a_run_folder_loads_for_prediction_in_one_try(tmp_path, monkeypatch):
    """Known from the zip's readable JSON (nothing unpickled), not from SB3's assertion after a failed load."""
    model = KRegDDPG("MultiInputPolicy", _env(), **_tiny())
    model.save(tmp_path / "her.zip")
    calls = []
    original = KRegDDPG.load.__func__

    def counting_load(cls, path, *args, **kwargs):
        calls.append(kwargs.get("custom_objects"))
        return original(cls, path, *args, **kwargs)

    monkeypatch.setattr(KRegDDPG, "load", classmethod(counting_load))
    loaded = load_model(tmp_path / "her.zip", safe=False)
    assert len(calls) == 1 and calls[0]["replay_buffer_class"] is None
    obs = _env().reset(seed=0)[0]
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


class _TwoKeyEnv(gym.Env):
    """A Dict-observation env whose space lists its keys in the order given (an OrderedDict keeps it)."""

    def __init__(self, order=("a", "b"), sizes=None):
        from collections import OrderedDict

        sizes = sizes or {"a": 2, "b": 3}
        self.observation_space = gym.spaces.Dict(
            OrderedDict((key, gym.spaces.Box(-1, 1, (sizes[key],), dtype=np.float32)) for key in order)
        )
        self.action_space = gym.spaces.Box(-1, 1, (2,), dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def _two_key_batch(space, n=16):
    space.seed(0)
    samples = [space.sample() for _ in range(n)]
    return {key: th.as_tensor(np.stack([s[key] for s in samples])) for key in space.spaces}


def test_a_dict_network_prior_concatenates_its_keys_in_its_own_order_and_keeps_it_when_saved(tmp_path):
    from sb3_kreg.common.action_prior import load_action_prior

    prior = DDPG("MultiInputPolicy", _TwoKeyEnv(order=("b", "a")), policy_kwargs=dict(NET), seed=2)
    env = _TwoKeyEnv(order=("a", "b"))
    batch = _two_key_batch(env.observation_space)
    with th.no_grad():
        expected = prior.actor(batch)
    action_prior = load_action_prior(prior, env.observation_space, env.action_space)
    assert action_prior.saveable and action_prior.observation_keys == ("b", "a")
    th.testing.assert_close(action_prior(batch), expected)

    model = KRegDDPG("MultiInputPolicy", env, prior=prior, kreg_space="actions", kreg_coef=1.0, learning_starts=10)
    model.save(tmp_path / "model.zip")
    loaded = KRegDDPG.load(tmp_path / "model.zip", env=env)
    assert loaded.action_prior.observation_keys == ("b", "a")
    th.testing.assert_close(loaded.action_prior(batch), expected)


def test_a_dict_prior_of_other_keys_is_refused_naming_both_spaces():
    from sb3_kreg.common.action_prior import load_action_prior

    prior = DDPG("MultiInputPolicy", _TwoKeyEnv(order=("x", "y"), sizes={"x": 4, "y": 1}), policy_kwargs=dict(NET))
    env = _TwoKeyEnv()
    with pytest.raises(ValueError, match=r"the keys differ: \['x', 'y'\] in the prior, \['a', 'b'\] in the model"):
        load_action_prior(prior, env.observation_space, env.action_space)


def test_a_multi_input_prior_with_a_discrete_key_acts_through_its_own_predict():
    """SB3 one-hot encodes a Discrete key, which a flattened network would not: the policy's predict is used."""
    from sb3_kreg.common.action_prior import load_action_prior

    env = BitFlippingEnv(**ENV_KWARGS, discrete_obs_space=True)
    prior = DDPG("MultiInputPolicy", env, policy_kwargs=dict(NET), seed=4)
    action_prior = load_action_prior(prior, env.observation_space, env.action_space)
    assert not action_prior.saveable
    batch = {key: th.as_tensor([[3], [7], [12]]) for key in env.observation_space.spaces}
    with th.no_grad():
        expected = prior.actor(batch)
    th.testing.assert_close(action_prior(batch), expected)


def test_a_batch_without_a_key_of_the_prior_is_one_error_naming_it():
    from sb3_kreg.common.action_prior import load_action_prior

    env = _TwoKeyEnv()
    prior = load_action_prior(lambda obs: obs["a"], env.observation_space, env.action_space)
    with pytest.raises(
        ValueError, match=r"Action prior .* takes observations with the keys \['a', 'b'\], got a batch without \['b'\]"
    ):
        prior({"a": th.zeros(4, 2)})


def test_a_saved_dict_action_prior_with_foreign_keys_is_refused_on_load(tmp_path):
    import io
    import zipfile

    env = _TwoKeyEnv()
    prior = DDPG("MultiInputPolicy", _TwoKeyEnv(order=("b", "a")), policy_kwargs=dict(NET), seed=2)
    model = KRegDDPG("MultiInputPolicy", env, prior=prior, kreg_space="actions", kreg_coef=1.0, learning_starts=10)
    model.save(tmp_path / "model.zip")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    saved = th.load(io.BytesIO(members["kreg_action_prior.pt"]), weights_only=True)
    saved["observation_keys"] = ["b", "x"]
    buffer = io.BytesIO()
    th.save(saved, buffer)
    members["kreg_action_prior.pt"] = buffer.getvalue()
    with zipfile.ZipFile(tmp_path / "tampered.zip", "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    with pytest.raises(ValueError, match=r"takes the observation keys \['b', 'x'\], but the model's are \['a', 'b'\]"):
        KRegDDPG.load(tmp_path / "tampered.zip", env=env)


def test_a_goal_controller_cloned_into_a_network_is_a_weight_space_prior_that_succeeds(tmp_path):
    """clone-prior on Dict observations: the clone takes the keys flattened as MultiInputPolicy does, is scored
    once (a goal env has no masses), and as θᴷ copied into a KRegDDPG actor it reaches the goal."""
    from sb3_kreg.priors.clone import clone_prior

    weights, meta, record = clone_prior(
        _FlipTheBits(), ENV_ID, "goal-clone", tmp_path, net_arch=[32, 32], n_states=3000, epochs=40, score="success"
    )
    assert "scores_by_mass_scale" not in record and record["scores"]["score_mean"] > 0.9
    assert json.loads(meta.read_text())["scores"] == record["scores"]
    model = KRegDDPG(
        "MultiInputPolicy", _env(), prior=str(weights), init_from_prior=True, kreg_coef=0.1,
        **{**_tiny(), "policy_kwargs": {"net_arch": [32, 32]}},
    )  # fmt: skip
    assert evaluate_score(model, _env(), n_episodes=50, score_fn="success").summary()["score_mean"] > 0.9
    with pytest.raises(ValueError, match="has no mass_scale kwarg; leave mass_scales out"):
        clone_prior(
            _FlipTheBits(), ENV_ID, "again", tmp_path, n_states=10, epochs=1, score="success", mass_scales=[1.0]
        )
    with pytest.raises(ValueError, match="has no default score; name one"):
        clone_prior(_FlipTheBits(), ENV_ID, "again", tmp_path, n_states=10, epochs=1)


def test_a_goal_prior_file_records_its_keys_and_a_model_with_other_keys_is_refused(tmp_path):
    """The sidecar records a Dict's keys in order with each key's space; θᴷ fits only a model whose actor
    concatenates the same keys in the same order (a size that merely matches is not enough)."""
    from sb3_kreg.priors.clone import clone_prior

    weights, meta, record = clone_prior(
        _FlipTheBits(), ENV_ID, "goal", tmp_path, net_arch=[16], n_states=50, epochs=1, score="success"
    )
    keys = [entry["key"] for entry in record["observation_space"]["keys"]]
    assert keys == ["achieved_goal", "desired_goal", "observation"]
    assert json.loads(meta.read_text())["observation_space"]["keys"][0]["shape"] == [4]
    net = {"net_arch": [16]}
    KRegDDPG("MultiInputPolicy", _env(), prior=str(weights), **{**_tiny(), "policy_kwargs": net})  # fits
    same_size = _TwoKeyEnv(sizes={"a": 6, "b": 6})
    with pytest.raises(ValueError, match=r"the keys differ: \['achieved_goal', 'desired_goal', 'observation'\]"):
        KRegDDPG("MultiInputPolicy", same_size, prior=str(weights), policy_kwargs=net, learning_starts=10)
    reordered = _TwoKeyEnv(order=("b", "a"))
    other = DDPG("MultiInputPolicy", _TwoKeyEnv(order=("a", "b")), policy_kwargs=net, seed=0)
    path = tmp_path / "ab.pth"
    th.save(other.actor.state_dict(), path)
    from sb3_kreg.common.prior_space import space_records

    meta_ab = tmp_path / "ab.json"
    meta_ab.write_text(json.dumps(space_records(_TwoKeyEnv().observation_space, _TwoKeyEnv().action_space)))
    with pytest.raises(ValueError, match=r"the keys differ: \['a', 'b'\] in the prior, \['b', 'a'\] in the model"):
        KRegDDPG("MultiInputPolicy", reordered, prior=str(path), policy_kwargs=net, learning_starts=10)
    # the action-space pull feeds a prior by key: the same file, in its own order, on the reordered model
    model = KRegDDPG(
        "MultiInputPolicy", reordered, prior=str(path), kreg_space="actions", policy_kwargs=net, learning_starts=10
    )
    assert model.action_prior.observation_keys == ("a", "b")
    batch = _two_key_batch(reordered.observation_space)
    with th.no_grad():
        th.testing.assert_close(model.action_prior(batch), other.actor(batch))


def test_a_malformed_keys_record_in_a_sidecar_is_one_error_naming_the_field():
    from sb3_kreg.common.prior_space import SpaceSummary

    for keys, message in (
        ("abc", r"space.keys is 'abc', expected a list"),
        ([{"key": 3, "kind": "Box", "shape": [2]}], r"space.keys\[0\].key is 3, expected the key's name"),
        ([{"key": "a", "kind": "Box", "shape": "x"}], r"space.keys\[0\].shape"),
    ):
        with pytest.raises(ValueError, match=message):
            SpaceSummary.from_record({"kind": "Dict", "shape": None, "keys": keys}, "space")
    with pytest.raises(ValueError, match=r"space is a Dict space without its keys, expected 'keys'"):
        SpaceSummary.from_record({"kind": "Dict", "shape": None}, "space")
    nested: dict = {"kind": "Dict", "shape": None}
    for _ in range(6):
        nested = {"kind": "Dict", "shape": None, "keys": [{"key": "k", **nested}]}
    with pytest.raises(ValueError, match="expected a list of at most 64 spaces"):
        SpaceSummary.from_record(nested, "space")
