import math
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d import bipedal_walker
from gymnasium.utils.env_checker import check_env

import sb3_kreg  # noqa: F401  (registers the ids)
from sb3_kreg.envs import (
    ENV_IDS,
    BipedalWalkerMass,
    PendulumMassEnv,
    RescaleMass,
    check_mass_scale,
    register_envs,
    walker_body_masses,
)


def _default_masses() -> dict[str, float]:
    env = gym.make("BipedalWalker-v3")
    env.reset(seed=0)
    masses = walker_body_masses(env)
    env.close()
    return masses


def _fixture_defs() -> list[tuple[float, float]]:
    return [
        (fd.density, fd.friction) for fd in (bipedal_walker.HULL_FD, bipedal_walker.LEG_FD, bipedal_walker.LOWER_FD)
    ]


@pytest.mark.parametrize("mass_scale", [0.5, 2.0])
def test_masses_after_first_and_second_reset(mass_scale):
    default = _default_masses()
    env = gym.make("sb3_kreg/BipedalWalkerMass-v0", mass_scale=mass_scale)
    for seed in (0, 1):
        env.reset(seed=seed)
        masses = env.unwrapped.body_masses()
        assert masses.keys() == default.keys()
        for name, mass in masses.items():
            assert mass == pytest.approx(mass_scale * default[name], rel=1e-5), name
        env.step(env.action_space.sample())


def test_named_ids_have_the_papers_masses():
    default = _default_masses()
    for env_id, scale in [("sb3_kreg/BipedalWalkerOriginalMass-v0", 1.0), ("sb3_kreg/BipedalWalkerHalfMass-v0", 0.5)]:
        env = gym.make(env_id)
        env.reset(seed=0)
        assert walker_body_masses(env)["hull"] == pytest.approx(scale * default["hull"], rel=1e-5)
        assert env.spec.max_episode_steps == 1600


def test_body_masses_before_the_first_reset_and_of_another_env_are_clear_errors():
    with pytest.raises(RuntimeError, match=r"call env\.reset\(\) first"):
        walker_body_masses(gym.make("sb3_kreg/BipedalWalkerMass-v0"))
    with pytest.raises(TypeError, match="expected a BipedalWalker env, got PendulumEnv"):
        walker_body_masses(gym.make("Pendulum-v1"))


def test_scaled_mass_is_in_effect_at_the_first_physics_step(monkeypatch):
    # BipedalWalker.reset() runs one physics step through step(); record the hull mass each time it runs.
    default_hull = _default_masses()["hull"]
    seen = []
    original_step = bipedal_walker.BipedalWalker.step

    def recording_step(self, action):
        seen.append(self.hull.mass)
        return original_step(self, action)

    monkeypatch.setattr(bipedal_walker.BipedalWalker, "step", recording_step)
    env = BipedalWalkerMass(mass_scale=0.5)
    env.reset(seed=0)
    env.reset(seed=1)
    assert len(seen) == 2, "reset() no longer steps physics through step()"
    assert seen == pytest.approx([0.5 * default_hull] * 2, rel=1e-5)


def test_first_observation_depends_on_mass():
    # Scale 1.0 is BipedalWalker-v3 exactly; another scale changes the first physics step's outcome.
    plain = gym.make("BipedalWalker-v3").reset(seed=3)[0]
    same = gym.make("sb3_kreg/BipedalWalkerOriginalMass-v0").reset(seed=3)[0]
    light = gym.make("sb3_kreg/BipedalWalkerHalfMass-v0").reset(seed=3)[0]
    np.testing.assert_array_equal(plain, same)
    assert not np.allclose(plain[:4], light[:4])


def _rollout(env, seed, steps=120):
    from sb3_kreg.priors.demonstrations import BipedalHeuristic

    controller = BipedalHeuristic()
    obs, _ = env.reset(seed=seed)
    trajectory = [obs]
    for _ in range(steps):
        obs, *_ = env.step(controller(obs))
        trajectory.append(obs)
    return np.array(trajectory)


def test_rerunning_a_seed_reproduces_the_episode():
    env = gym.make("sb3_kreg/BipedalWalkerHalfMass-v0")
    first = _rollout(env, seed=0)
    _rollout(env, seed=1)
    np.testing.assert_array_equal(_rollout(env, seed=0), first)


def test_other_envs_and_fixture_defs_keep_default_mass():
    defs_before = _fixture_defs()
    default = _default_masses()
    scaled = gym.make("sb3_kreg/BipedalWalkerMass-v0", mass_scale=3.0)
    plain = gym.make("BipedalWalker-v3")
    scaled.reset(seed=0)
    plain.reset(seed=0)
    scaled.reset(seed=1)
    plain.reset(seed=1)
    assert walker_body_masses(plain) == pytest.approx(default)
    assert walker_body_masses(scaled)["hull"] == pytest.approx(3.0 * default["hull"], rel=1e-5)
    assert _fixture_defs() == defs_before


def test_make_with_kwargs_and_rebuild_from_spec():
    env = gym.make("sb3_kreg/BipedalWalkerMass-v0", mass_scale=0.75, hardcore=True)
    assert env.unwrapped.mass_scale == 0.75
    assert env.unwrapped.hardcore is True
    rebuilt = gym.make(env.spec)
    assert rebuilt.unwrapped.mass_scale == 0.75
    assert rebuilt.unwrapped.hardcore is True
    assert gym.make("sb3_kreg/BipedalWalkerHardcoreMass-v0").spec.max_episode_steps == 2000
    copy = pickle.loads(pickle.dumps(env.unwrapped))
    assert copy.mass_scale == 0.75


def test_hull_x_in_info():
    env = gym.make("sb3_kreg/BipedalWalkerHalfMass-v0")
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert info["hull_x"] == pytest.approx(env.unwrapped.hull.position.x)


@pytest.mark.parametrize("env_id", ["sb3_kreg/BipedalWalkerHalfMass-v0", "sb3_kreg/PendulumMass-v0"])
def test_env_checker_passes(env_id):
    kwargs = {"mass_scale": 0.5} if "Pendulum" in env_id else {}
    check_env(gym.make(env_id, **kwargs).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("bad", [0, -1.0, math.nan, math.inf, -math.inf, "0.5", None, True])
def test_invalid_mass_scale_raises_naming_it(bad):
    for build in (
        lambda: BipedalWalkerMass(mass_scale=bad),
        lambda: PendulumMassEnv(mass_scale=bad),
        lambda: RescaleMass(gym.make("Pendulum-v1"), bad),
    ):
        with pytest.raises(ValueError, match=repr(bad).replace("(", r"\(").replace(")", r"\)")):
            build()


def test_check_mass_scale_accepts_numbers():
    assert check_mass_scale(2) == 2.0
    assert check_mass_scale(np.float32(0.5)) == 0.5


def test_pendulum_mass():
    env = gym.make("sb3_kreg/PendulumMass-v0", mass_scale=0.5)
    other = gym.make("Pendulum-v1")
    assert env.unwrapped.m == 0.5
    assert other.unwrapped.m == 1.0
    assert env.spec.max_episode_steps == 200
    wrapped = RescaleMass(gym.make("Pendulum-v1"), 2.0)
    np.testing.assert_array_equal(wrapped.masses(), [2.0])
    wrapped.reset(seed=0)
    assert wrapped.unwrapped.m == 2.0
    rebuilt = gym.make(wrapped.spec)
    np.testing.assert_array_equal(rebuilt.masses(), [2.0])
    # Same start state, different mass: the dynamics differ.
    a = gym.make("sb3_kreg/PendulumMass-v0", mass_scale=0.5)
    b = gym.make("sb3_kreg/PendulumMass-v0", mass_scale=2.0)
    a.reset(seed=0)
    b.reset(seed=0)
    action = np.array([1.0], dtype=np.float32)
    assert not np.allclose(a.step(action)[0], b.step(action)[0])


def test_rescale_mass_rejects_unknown_envs():
    with pytest.raises(TypeError, match="BipedalWalkerMass"):
        RescaleMass(gym.make("BipedalWalker-v3"), 0.5)
    with pytest.raises(TypeError, match="CartPoleEnv"):
        RescaleMass(gym.make("CartPole-v1"), 0.5)


def test_rescale_mass_mujoco():
    pytest.importorskip("mujoco")
    default = gym.make("Hopper-v5")
    env = RescaleMass(gym.make("Hopper-v5"), 0.5)
    np.testing.assert_allclose(env.masses(), 0.5 * default.unwrapped.model.body_mass)
    np.testing.assert_allclose(env.unwrapped.model.body_inertia, 0.5 * default.unwrapped.model.body_inertia)
    np.testing.assert_allclose(env.default_masses, default.unwrapped.model.body_mass)
    np.testing.assert_allclose(env.unwrapped.model.body_subtreemass, 0.5 * default.unwrapped.model.body_subtreemass)


def test_register_envs_is_idempotent():
    before = {env_id: gym.spec(env_id) for env_id in ENV_IDS}
    register_envs()
    register_envs()
    assert {env_id: gym.spec(env_id) for env_id in ENV_IDS} == before
