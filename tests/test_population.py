"""Population training: the batched update equals the per-run fast step, members do not leak, saves, faults.

No timings here: benchmarks/bench_population.py measures speed.
"""

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest
import torch as th
from _tiny import PENDULUM, score_rows, sigkill_when, write_pendulum_prior, write_tiny_experiment
from _tiny import TINY as TINY_RUN
from stable_baselines3 import DDPG

from sb3_kreg import KRegDDPG, KRegTD3
from sb3_kreg.cli import main
from sb3_kreg.fast.ops import sample_plain_replay
from sb3_kreg.population import Population
from sb3_kreg.population.members import stack_batches
from sb3_kreg.runs.checkpoints import latest_checkpoint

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
    """Member ``index``'s slice of every stacked network and Adam moment, in its model's layout."""
    return population.member_tensors(index)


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
        Population([KRegDDPG("MlpPolicy", "Pendulum-v1", step="exact", kreg_coef=0.0, **TINY)])


# --- the trainer: run folders, resume, faults ---------------------------------------------------------


def _plan(tmp_path, n_runs, n_timesteps=600, **overrides):
    """Planned run folders (config.yml only) of tiny Pendulum runs: seeds 0.., every second one with a prior."""
    from sb3_kreg.config import make_spec
    from sb3_kreg.runs.run_state import check_same_spec

    prior = write_pendulum_prior(tmp_path)
    run_dirs = []
    for seed in range(n_runs):
        arm = {"prior": str(prior), "kreg_coef": 0.1 * seed} if seed % 2 else {}
        spec = make_spec("kreg_ddpg", PENDULUM, seed, [("tiny", {**TINY_RUN, "n_timesteps": n_timesteps, **arm})])
        run_dir = tmp_path / f"seed-{seed}"
        run_dir.mkdir()
        check_same_spec(spec, run_dir)
        (run_dir / "config.yml").write_text(spec.to_yaml())
        run_dirs.append(run_dir)
    return run_dirs


def _population_argv(run_dirs):
    return [sys.executable, "-m", "sb3_kreg", "train-population", *map(str, run_dirs), "--quiet"]


def test_sweep_population_backend_writes_normal_run_folders(tmp_path, capsys):
    """Four runs (two arms × two seeds) in one population: each a complete run folder, skipped once done."""
    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=2)
    root = tmp_path / "sweep"
    argv = ["sweep", str(experiment), "--root", str(root), "--jobs", "1", "--backend", "population"]
    assert main([*argv, "--population-size", "4"]) == 0
    out = capsys.readouterr().out
    assert "started a population of 4" in out
    for run_dir in sorted(root.glob("*/seed-*")):
        assert (run_dir / "done").is_file() and (run_dir / "config.yml").is_file()
        assert [row["timesteps"] for row in score_rows(run_dir)] == ["200", "400", "600"]
        assert list((run_dir / "tb").rglob("events.out.tfevents.*"))
        final = KRegDDPG.load(run_dir / "final_model.zip")
        assert final.num_timesteps == 600 and final._n_updates == 500
        assert (run_dir / "best_model.zip").is_file() and list((run_dir / "checkpoints").glob("epoch-000003"))
    # Members differ (own seeds, priors, λ): no two final actors are the same.
    actors = [KRegDDPG.load(path).actor.state_dict() for path in sorted(root.glob("*/seed-*/final_model.zip"))]
    assert all(not th.equal(a["mu.0.weight"], b["mu.0.weight"]) for a, b in itertools.pairwise(actors))
    assert main([*argv, "--population-size", "4"]) == 0
    assert "4 already done, 0 to run" in capsys.readouterr().out
    assert main(["report", str(root)]) == 0
    # The same TensorBoard tags as the same run trained alone.
    single = tmp_path / "single"
    assert main(["sweep", str(experiment), "--root", str(single), "--jobs", "1", "--arms", "kreg", "--seeds", "0"]) == 0
    tags = _tensorboard_tags(root / "kreg" / "seed-0" / "tb")
    assert {"train/critic_loss", "train/actor_loss", "train/kreg_loss", "eval/score_mean"} <= tags
    assert tags == _tensorboard_tags(single / "kreg" / "seed-0" / "tb")


def _tensorboard_tags(folder):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    tags = set()
    for path in folder.rglob("events.out.tfevents.*"):
        accumulator = EventAccumulator(str(path))
        accumulator.Reload()
        tags |= set(accumulator.Tags()["scalars"])
    return tags


def test_sigkill_then_resume_with_a_new_member(tmp_path):
    """A population killed mid-epoch resumes every member from its last checkpoint; a fresh member added to it
    catches up first. No member loses or repeats an epoch."""
    run_dirs = _plan(tmp_path, 3, n_timesteps=2400)

    def ready() -> bool:
        checkpoints = [latest_checkpoint(run_dir) for run_dir in run_dirs[:2]]
        return all(checkpoint is not None and checkpoint.epoch >= 3 for checkpoint in checkpoints)

    sigkill_when(_population_argv(run_dirs[:2]), tmp_path / "log.txt", ready)
    assert not any((run_dir / "done").exists() for run_dir in run_dirs)
    killed_at = [checkpoint.epoch for checkpoint in map(latest_checkpoint, run_dirs[:2]) if checkpoint is not None]
    result = subprocess.run(_population_argv(run_dirs), capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    for run_dir, resumed_after in zip(run_dirs, [[killed_at[0]], [killed_at[1]], []], strict=True):
        rows = score_rows(run_dir)
        assert [int(row["epoch"]) for row in rows] == list(range(1, 13))
        assert [int(row["timesteps"]) for row in rows] == list(range(200, 2401, 200))
        done = json.loads((run_dir / "done").read_text())
        assert done["num_timesteps"] == 2400 and done["replay_buffer_size"] == 2400
        assert done["population"] == 3  # its training time is the population's
        assert done["resumed_after"] == resumed_after  # the new member was not resumed


def test_non_finite_member_stops_alone(tmp_path, monkeypatch):
    """A member whose critic loss turns NaN stops with the single run's message; the others finish."""
    from sb3_kreg.config import RunSpec
    from sb3_kreg.population import trainer
    from sb3_kreg.runs.preparation import prepare_run

    run_dirs = _plan(tmp_path, 3)
    prepared = [prepare_run(RunSpec.from_file(run_dir / "config.yml"), run_dir) for run_dir in run_dirs]
    poisoned = prepared[1].model
    update = Population._update

    def poisoning_update(self, kreg_coefs):
        if self.n_updates == 250 and poisoned in self.members:
            with th.no_grad():
                self.critics[0].parameters[0][self.members.index(poisoned)] = float("nan")
        return update(self, kreg_coefs)

    monkeypatch.setattr(Population, "_update", poisoning_update)
    results = trainer.train_population(prepared, echo=None)
    assert [result.status for result in results] == ["finished", "non_finite", "finished"]
    assert "critic loss is nan at gradient update 251" in results[1].message
    assert "epoch-000001" in results[1].message  # the last good checkpoint (step 200), kept
    assert not (run_dirs[1] / "done").exists() and latest_checkpoint(run_dirs[1]).epoch == 1
    for run_dir in (run_dirs[0], run_dirs[2]):
        assert len(score_rows(run_dir)) == 3 and (run_dir / "done").is_file()


def test_population_groups_split_by_shared_settings_and_size(tmp_path):
    """Runs differing only in member keys share a population (up to the size); others do not."""
    from sb3_kreg.config import make_spec
    from sb3_kreg.studies.sweep import SweepRun
    from sb3_kreg.studies.sweep_local import population_groups

    prior = write_pendulum_prior(tmp_path)

    def run(seed, **overrides):
        spec = make_spec("kreg_ddpg", PENDULUM, seed, [("tiny", {**TINY_RUN, **overrides})])
        return SweepRun(f"arm-{len(overrides)}", seed, spec, tmp_path / str(seed))

    members = [run(0), run(1, prior=str(prior), kreg_coef=0.5), run(2, prior=str(prior), init_from_prior=True)]
    other_gamma, exact = run(3, gamma=0.9), run(4, step="exact")
    actions = run(6, prior=str(prior), kreg_space="actions")
    amsgrad = run(7, policy_kwargs={"net_arch": [8], "optimizer_kwargs": {"amsgrad": True}})
    rmsprop = run(8, policy_kwargs={"net_arch": [8], "optimizer_class": "th.optim.RMSprop"})
    at_defaults = [run(9, step="fast"), run(10, precision="float32")]  # written out, as if left out
    groups = population_groups([*members, other_gamma, exact, run(5), actions, amsgrad, rmsprop, *at_defaults], 3)
    assert [[r.seed for r in group] for group in groups] == [[0, 1, 2], [5, 9, 10], [3], [4], [6], [7], [8]]


def test_population_refuses_an_action_space_member():
    """A population regularizes in weight space only: an action-space member is refused, not trained at λ = 0."""
    from sb3_kreg.population.core import Population

    weights = _member(seed=1)
    actions = _member(seed=2, kreg_space="actions")
    with pytest.raises(ValueError, match="member 1 has kreg_space='actions'"):
        Population([weights, actions])


@pytest.mark.parametrize(
    ("option", "value"), [("normalize_q", True), ("critic_warmup_steps", 10), ("actor_learning_rate", 1e-4)]
)
def test_population_refuses_a_keep_the_prior_option(option, value):
    """The population's batched update has none of the keep-the-prior options: a member with one is refused."""
    from sb3_kreg.population.core import Population

    plain = _member(seed=1)
    other = _member(seed=2, **{option: value})
    with pytest.raises(ValueError, match=f"member 1 sets {option}: a population trains without"):
        Population([plain, other])


def test_population_names_missing_private_ops(monkeypatch):
    """Without torch's private ops the fast step has no written-out passes: the population says that, not 'MLP'."""
    from sb3_kreg.fast import ops

    monkeypatch.setattr(ops, "_probe", lambda device_type: False)
    model = _member(seed=1, steps=0)
    assert model._fast_step is not None and not model._fast_step.private_ops
    with pytest.raises(ValueError, match="needs torch's private ops .* train these runs on their own"):
        Population([model])
