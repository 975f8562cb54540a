"""The compiled end of a population's update (``Population(compiled=True)``) against the eager update.

No timings here: benchmarks/bench_population.py measures speed (its ``--compiled`` variants).
"""

import warnings

import pytest
import torch as th
from test_population import _batch_for, _member, _member_state

from sb3_kreg import KRegDDPG, KRegTD3
from sb3_kreg.population import Population
from sb3_kreg.population.members import stack_batches
from sb3_kreg.population.tail import TailKernels

SETTINGS = [
    {"seed": 1, "kreg_coef": 0.5, "prior_seed": 11},
    {"seed": 2, "kreg_coef": 0.0, "prior_seed": None},
    {"seed": 3, "kreg_coef": 0.05, "prior_seed": 12},
]


def _pair(algo, **kwargs):
    """Two populations of the same three members (own seeds, λ and priors, one without): eager and compiled."""
    eager = [_member(algo, **settings, **kwargs) for settings in SETTINGS]
    twins = [_member(algo, **settings, **kwargs) for settings in SETTINGS]
    for model, twin in zip(eager, twins, strict=True):
        for got, want in zip(_member_state(Population([twin]), 0), _member_state(Population([model]), 0), strict=True):
            assert th.equal(got, want)  # the same seeds made the same members
    return eager, Population(eager), Population(twins, compiled=True)


def _compare(eager, compiled, updates, rtol, atol):
    results = []
    for step in range(updates):
        batches = [_batch_for(model, 100 * step + index) for index, model in enumerate(eager.members)]
        th.manual_seed(step)  # TD3's target noise
        want = eager.update(stack_batches(batches), eager.kreg_coefs())
        th.manual_seed(step)
        got = compiled.update(stack_batches(batches), compiled.kreg_coefs())
        assert got.critic_loss == pytest.approx(want.critic_loss, rel=rtol, abs=atol)
        assert (got.actor_loss is None) == (want.actor_loss is None)
        if want.actor_loss is not None:
            assert got.actor_loss == pytest.approx(want.actor_loss, rel=rtol, abs=atol)
            for index, has_prior in enumerate(eager._with_prior):
                if not has_prior:
                    assert got.prior_distance[index] is None and want.prior_distance[index] is None
                    continue
                assert got.prior_distance[index] == pytest.approx(want.prior_distance[index], rel=rtol, abs=atol)
                assert got.kreg_loss[index] == pytest.approx(want.kreg_loss[index], rel=rtol, abs=atol)
            results.append(got)
        for index in range(len(eager)):
            pairs = zip(_member_state(compiled, index), _member_state(eager, index), strict=True)
            for got_tensor, want_tensor in pairs:
                th.testing.assert_close(got_tensor, want_tensor, rtol=rtol, atol=atol)
    for net in ("actor", "critic"):
        steps = [float(state["step"]) for state in compiled.optimizers[net].state.values()]
        assert steps and steps == [float(state["step"]) for state in eager.optimizers[net].state.values()]
    return results


@pytest.mark.parametrize("algo", [KRegDDPG, KRegTD3])
def test_uncompiled_tail_is_the_eager_update(algo, monkeypatch):
    """The tail's own math (run eagerly: as when compiling fails) makes the eager update's steps."""
    monkeypatch.setattr(TailKernels, "_failed", True)
    _, eager, compiled = _pair(algo)
    results = _compare(eager, compiled, updates=4, rtol=1e-5, atol=1e-6)
    assert results, "no actor update was compared"


@pytest.mark.parametrize(("algo", "precision"), [(KRegDDPG, "bf16"), (KRegTD3, "float32"), (KRegTD3, "bf16")])
def test_compiled_update_is_the_eager_update(algo, precision):
    """Compiled, the update makes the eager update's steps (to rounding), bf16 copies and TD3's delays included."""
    _, eager, compiled = _pair(algo, precision=precision)
    # bf16: a weight whose float32 value differs in the last bit may round to another bf16 value.
    rtol, atol = (1e-5, 1e-6) if precision == "float32" else (2e-3, 2e-4)
    _compare(eager, compiled, updates=4, rtol=rtol, atol=atol)


def test_compiled_member_writes_back_and_trains_on_alone():
    """A member written back from a compiled population holds its slice and Adam's step count, and trains on."""
    _, _, compiled = _pair(KRegDDPG)
    for step in range(2):
        batches = [_batch_for(model, step * 10 + index) for index, model in enumerate(compiled.members)]
        compiled.update(stack_batches(batches), compiled.kreg_coefs())
    compiled.write_back()
    model = compiled.members[0]
    state = model.actor.optimizer.state[next(iter(model.actor.parameters()))]
    assert float(state["step"]) == float(next(iter(compiled.optimizers["actor"].state.values()))["step"])
    before = [p.detach().clone() for p in model.actor.parameters()]
    model.train(1, model.batch_size)
    assert any(not th.equal(a, b) for a, b in zip(before, model.actor.parameters(), strict=True))


def test_compiling_failure_falls_back_to_the_eager_math(monkeypatch):
    """Where compiling fails, the population warns once, finishes that update uncompiled, then updates eagerly."""

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(TailKernels, "_failed", False)
    monkeypatch.setattr(TailKernels, "_compiled", broken)
    _, eager, compiled = _pair(KRegDDPG)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _compare(eager, compiled, updates=2, rtol=1e-5, atol=1e-6)
    messages = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(messages) == 1 and "no C++ compiler" in messages[0]
    assert TailKernels.failed() and compiled._tails is None  # the eager update from then on
    _compare(eager, compiled, updates=2, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("option", "value"), [("amsgrad", True), ("weight_decay", 1e-4), ("maximize", True)])
@pytest.mark.parametrize("compiled", [False, True])
def test_population_refuses_adam_settings_it_does_not_implement(option, value, compiled):
    """Eager or compiled, a population refuses what its Adam does not do (it used to drop them silently)."""
    policy_kwargs = {"net_arch": [16, 16], "optimizer_kwargs": {option: value}}
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, batch_size=32, seed=3)
    with pytest.raises(ValueError, match=f"without {option}; got {option}={value!r}"):
        Population([model], compiled=compiled)


def test_population_refuses_another_optimizer():
    policy_kwargs = {"net_arch": [16, 16], "optimizer_class": th.optim.RMSprop}
    model = KRegDDPG("MlpPolicy", "Pendulum-v1", policy_kwargs=policy_kwargs, batch_size=32, seed=3)
    with pytest.raises(ValueError, match="trains with th.optim.Adam .* got RMSprop"):
        Population([model])


def test_compiled_population_survives_removing_a_member():
    """After a member leaves, the compiled update goes on for the others as the eager one does."""
    _, eager, compiled = _pair(KRegDDPG, precision="bf16")
    for population in (eager, compiled):
        population.remove(1)
    assert len(compiled) == 2
    _compare(eager, compiled, updates=2, rtol=2e-3, atol=2e-4)


def test_sweep_with_compile_trains_complete_run_folders(tmp_path, capsys):
    """`sweep --backend population --compile` trains each run to a complete folder; --compile needs the backend."""
    from _tiny import score_rows, write_pendulum_prior, write_tiny_experiment

    from sb3_kreg.cli import main

    experiment = write_tiny_experiment(tmp_path, write_pendulum_prior(tmp_path), seeds=1)
    root = tmp_path / "sweep"
    argv = ["sweep", str(experiment), "--root", str(root), "--jobs", "1"]
    assert main([*argv, "--compile"]) == 2
    assert "--compile needs --backend population, got --backend local" in capsys.readouterr().err
    assert main([*argv, "--backend", "population", "--compile"]) == 0
    assert "started a population of 2" in capsys.readouterr().out
    logs = [path.read_text() for path in root.glob("*/seed-*/train.log")]
    assert logs and not any("compiling the population's update failed" in log for log in logs)
    for run_dir in sorted(root.glob("*/seed-*")):
        assert (run_dir / "done").is_file()
        assert [row["timesteps"] for row in score_rows(run_dir)] == ["200", "400", "600"]
        assert KRegDDPG.load(run_dir / "final_model.zip")._n_updates == 500


def test_tail_follows_a_changing_lambda(monkeypatch):
    """λ that changes between updates (a schedule) changes the compiled update's pull as it changes the eager one's."""
    monkeypatch.setattr(TailKernels, "_failed", True)  # the tail's math, uncompiled: this checks its λ, fast
    _, eager, compiled = _pair(KRegDDPG)
    for step, coefs in enumerate(([0.5, 0.0, 0.05], [2.0, 0.0, 0.0], [0.5, 0.0, 0.05])):
        batches = [_batch_for(model, 10 * step + index) for index, model in enumerate(eager.members)]
        want = eager.update(stack_batches(batches), th.tensor(coefs))
        got = compiled.update(stack_batches(batches), th.tensor(coefs))
        assert got.kreg_loss[0] == pytest.approx(want.kreg_loss[0], rel=1e-5)
        for index in range(3):
            pairs = zip(_member_state(compiled, index), _member_state(eager, index), strict=True)
            for got_tensor, want_tensor in pairs:
                th.testing.assert_close(got_tensor, want_tensor, rtol=1e-5, atol=1e-6)


@pytest.mark.slow  # about a minute (two processes compile); the eager path's kill test runs by default
def test_sigkill_then_resume_compiled(tmp_path):
    """A compiled population killed mid-epoch resumes every member from its last checkpoint, compiled again."""
    import json
    import subprocess

    from _tiny import score_rows, sigkill_when
    from test_population import _plan, _population_argv

    from sb3_kreg.runs.checkpoints import latest_checkpoint

    run_dirs = _plan(tmp_path, 2, n_timesteps=2400)

    def ready() -> bool:
        checkpoints = [latest_checkpoint(run_dir) for run_dir in run_dirs]
        return all(checkpoint is not None and checkpoint.epoch >= 3 for checkpoint in checkpoints)

    sigkill_when([*_population_argv(run_dirs), "--compile"], tmp_path / "log.txt", ready)
    assert not any((run_dir / "done").exists() for run_dir in run_dirs)
    result = subprocess.run([*_population_argv(run_dirs), "--compile"], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "compiling the population's update failed" not in result.stderr
    for run_dir in run_dirs:
        assert [int(row["epoch"]) for row in score_rows(run_dir)] == list(range(1, 13))
        done = json.loads((run_dir / "done").read_text())
        assert done["num_timesteps"] == 2400 and done["replay_buffer_size"] == 2400
