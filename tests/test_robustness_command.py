"""Fig. 4's robustness: scoring saved models across mass scales (in one or several processes), its CSV and
its table, report and figure of a robustness.csv."""

from __future__ import annotations

from pathlib import Path

import torch as th
import yaml
from _tiny import fake_sweep

from sb3_kreg.cli import main
from sb3_kreg.studies.report import robustness_markdown


def _sweep_of_copies(root: Path, trained: Path, arm: str, label: str, seeds: int) -> list[str]:
    """A sweep folder whose ``arm`` holds copies of the trained run as ``seed-0 … seed-<seeds-1>``."""
    (root / "sweep.yml").parent.mkdir(parents=True, exist_ok=True)
    (root / "sweep.yml").write_text(yaml.safe_dump({"arms": {arm: {"label": label}}}))
    models = []
    for seed in range(seeds):
        run = root / arm / f"seed-{seed}"
        run.mkdir(parents=True)
        for name in ("config.yml", "final_model.zip"):
            (run / name).write_bytes((trained / name).read_bytes())
        models.append(str(run / "final_model.zip"))
    return models


def test_robustness_jobs_give_the_same_rows_and_a_table(trained, tmp_path, capsys, monkeypatch):
    """``--jobs 2`` scores the models in two processes: the same rows in the same order as in one process,
    which evaluates with one torch thread and restores the caller's count. Runs are labelled as the sweep
    labels them, so the runs of an arm are averaged."""
    import sb3_kreg.evaluation as evaluation

    models = _sweep_of_copies(tmp_path / "sweep", trained, "kreg-0.1", "λ = 0.1", 2)
    args = ["robustness", *models, "--mass_scales", "0.5", "1.0", "--n_eval_episodes", "1"]
    seen_threads = []
    curve = evaluation.robustness_curve

    def counting_curve(*curve_args, **kwargs):
        seen_threads.append(th.get_num_threads())
        return curve(*curve_args, **kwargs)

    monkeypatch.setattr(evaluation, "robustness_curve", counting_curve)
    threads = th.get_num_threads()
    th.set_num_threads(2)
    try:
        assert main([*args, "--output", str(tmp_path / "one")]) == 0
        assert th.get_num_threads() == 2 and seen_threads == [1, 1]
    finally:
        th.set_num_threads(threads)
    assert main([*args, "--output", str(tmp_path / "two"), "--jobs", "2"]) == 0
    one = (tmp_path / "one" / "robustness.csv").read_text()
    assert (tmp_path / "two" / "robustness.csv").read_text() == one
    assert [line.split(",")[0] for line in one.splitlines()[1:]] == ["λ = 0.1 (seed-0)"] * 2 + ["λ = 0.1 (seed-1)"] * 2
    table = (tmp_path / "two" / "robustness.md").read_text()
    assert table.startswith("## Robustness") and "| mass scale | λ = 0.1 (2) |" in table and "| 1 |" in table

    capsys.readouterr()
    assert main([*args, "--output", str(tmp_path / "none"), "--jobs", "0"]) == 2
    assert "--jobs: expected an integer >= 1, got 0" in capsys.readouterr().err
    assert main(["robustness", models[0], models[0], "--output", str(tmp_path / "none")]) == 2
    assert "every model needs its own label; repeated: 'λ = 0.1 (seed-0)'" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()


def test_robustness_worker_failure_names_the_model_and_writes_nothing(trained, tmp_path, capsys):
    models = _sweep_of_copies(tmp_path / "sweep", trained, "reference", "reference", 2)
    Path(models[1]).write_bytes(b"not a zip")
    args = ["robustness", *models, "--mass_scales", "0.5", "--n_eval_episodes", "1", "--jobs", "2"]
    assert main([*args, "--output", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err
    assert "robustness of 'reference (seed-1)'" in error and "could not be loaded as a KRegDDPG model" in error
    assert not (tmp_path / "out").exists()


def test_robustness_table_compares_arms_over_mass_scales(tmp_path):
    """Each policy's mean over the mass scales, averaged per arm with a CI, and Δ to the reference."""
    rows = ["label,model,mass_scale,score_mean,score_min,score_max"]
    for label, (low_mass, high_mass) in {
        "λ = 0.1 (seed-0)": (0.8, 0.4),
        "λ = 0.1 (seed-1)": (0.6, 0.2),
        "reference (seed-0)": (0.7, 0.1),
        "reference (seed-1)": (0.3, 0.1),
    }.items():
        rows += [f"{label},m.zip,0.5,{low_mass},0,1", f"{label},m.zip,1.5,{high_mass},0,1"]
    path = tmp_path / "robustness.csv"
    path.write_text("\n".join(rows) + "\n")
    lines = robustness_markdown(path)
    assert lines[0] == "## Robustness (score by mass scale: mean [min, max])"
    # p: 4 of the 6 splits of the 4 policies' means (0.6, 0.4 | 0.4, 0.2) differ by 0.2 or more
    # t intervals of 2 policies: 0.5 ± t_(0.975, 1) × 0.1; Welch: 0.2 ± t_(0.975, 2) × 0.1414 = ± 4.303 × 0.1414
    assert "| λ = 0.1 | 2 | 0.500 [-0.771, 1.771] | +0.200 [-0.408, +0.808] p 0.67 |" in lines
    assert "| reference | 2 | 0.300 [-0.971, 1.571] |  |" in lines
    # A folder of that CSV alone (as results/fig4-cpu): report and plot regenerate its table and figure.
    assert main(["report", str(tmp_path)]) == 0
    assert "| λ = 0.1 | 2 | 0.500 [-0.771, 1.771] |" in (tmp_path / "report.md").read_text()
    assert main(["plot", str(tmp_path)]) == 0
    assert [figure.name for figure in (tmp_path / "figures").iterdir()] == ["robustness.png"]


def test_robustness_of_several_runs_is_grouped_by_arm(tmp_path, capsys):
    """``select: all`` writes one series per run; report and plot average them per arm (lowest-highest)."""
    root = tmp_path / "sweep"
    fake_sweep(root, {"reference": [[0.1, 0.1]], "kreg": [[0.5, 0.5]]})
    rows = ["label,model,mass_scale,score_mean,score_min,score_max"]
    for seed, (low_mass, high_mass) in enumerate([(0.8, 0.4), (0.6, 0.2)]):
        label = f"λ = 0.1 (seed-{seed})"
        rows += [f"{label},m.zip,0.5,{low_mass},0.1,0.9", f"{label},m.zip,1.5,{high_mass},0,1"]
    rows += ["reference (seed-3),m.zip,0.5,0.7,0.5,0.9", "reference (seed-3),m.zip,1.5,0.1,0.0,0.2"]
    (root / "robustness.csv").write_text("\n".join(rows) + "\n")
    assert main(["report", str(root)]) == 0
    table = capsys.readouterr().out.split("## Robustness")[1]
    assert "| mass scale | λ = 0.1 (2) | reference (seed-3) |" in table
    assert "| 0.5 | 0.70 [0.60, 0.80] | 0.70 [0.50, 0.90] |" in table  # mean of 2 policies; 1 policy's episodes
    assert "| 1.5 | 0.30 [0.20, 0.40] | 0.10 [0.00, 0.20] |" in table
    assert main(["plot", str(root)]) == 0 and (root / "figures" / "robustness.png").stat().st_size > 0


def _make_pendulum(**kwargs):
    import gymnasium as gym

    return gym.make("Pendulum-v1", **kwargs)


def _robustness_error(tmp_path, env_id, capsys):
    """``robustness`` of a placeholder model on ``env_id``: its exit status and error output."""
    model = tmp_path / "model.zip"
    model.write_bytes(b"not read: the env is refused first")
    score = ["--score", "normalized_return", "--score_kwargs", "low=-1600", "high=-150"]
    return main(["robustness", str(model), "--env", env_id, *score]), capsys.readouterr().err


def test_an_env_whose_entry_point_takes_any_kwargs_is_told_how_to_register_mass_scale(tmp_path, capsys):
    """A ``**kwargs`` entry point cannot say whether it uses mass_scale; registering the kwarg's default can."""
    import gymnasium as gym

    from sb3_kreg.evaluation_defaults import mass_scale_advice, takes_mass_scale

    for env_id, kwargs in (("sb3_kreg_test/AnyKwargs-v0", {}), ("sb3_kreg_test/AnyKwargsMass-v0", {"mass_scale": 1.0})):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=_make_pendulum, kwargs=kwargs)
    assert not takes_mass_scale("sb3_kreg_test/AnyKwargs-v0")
    assert "kwargs={'mass_scale': 1.0}" in mass_scale_advice("sb3_kreg_test/AnyKwargs-v0")
    assert takes_mass_scale("sb3_kreg_test/AnyKwargsMass-v0")
    assert "RescaleMass" in mass_scale_advice("Pendulum-v1")
    status, err = _robustness_error(tmp_path, "sb3_kreg_test/AnyKwargs-v0", capsys)
    assert status == 2 and "has no mass_scale kwarg (its entry point takes **kwargs" in err


def test_an_env_whose_entry_point_cannot_be_imported_is_one_error(tmp_path, capsys):
    import gymnasium as gym

    if "sb3_kreg_test/Unimportable-v0" not in gym.registry:
        gym.register("sb3_kreg_test/Unimportable-v0", entry_point="no_such_module_kreg:Env")
    status, err = _robustness_error(tmp_path, "sb3_kreg_test/Unimportable-v0", capsys)
    assert status == 2
    assert "its entry point 'no_such_module_kreg:Env' cannot be loaded (ModuleNotFoundError" in err
    assert "Traceback" not in err
