"""Tiny configs for the CLI and sweep tests: Pendulum with a 16-unit network, epochs of 200 steps."""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th
import yaml

from sb3_kreg import KRegDDPG

PENDULUM = "sb3_kreg/PendulumMass-v0"
_KREG_DDPG_TRAIN = KRegDDPG.train  # taken at import, before any test patches it

TINY: dict[str, Any] = {
    "n_timesteps": 600,
    "policy": "MlpPolicy",
    "policy_kwargs": "dict(net_arch=[16])",
    "learning_starts": 100,
    "buffer_size": 5000,
    "batch_size": 32,
    "noise_type": "normal",
    "noise_std": 0.1,
    "epoch_steps": 200,
    "n_eval_episodes": 2,
    "score": "normalized_return",
    "score_kwargs": {"low": -1600, "high": -150},
    "critic_loss": "huber",
    "kreg_coef": 0.0,
}


def write_tiny_hyperparams(folder: Path, **overrides: Any) -> Path:
    """A kreg_ddpg hyperparameter file with the tiny Pendulum entry."""
    path = folder / "tiny.yml"
    path.write_text(yaml.safe_dump({PENDULUM: {**TINY, **overrides}}))
    return path


def train_tiny(tmp_path: Path, run_dir: Path, *extra: str) -> int:
    """``sb3-kreg train`` of the tiny Pendulum entry into ``run_dir``, with ``extra`` options."""
    from sb3_kreg.cli import main

    hyperparams = str(write_tiny_hyperparams(tmp_path))
    return main(["train", "--env", PENDULUM, "--hyperparams", hyperparams, "--run_dir", str(run_dir), *extra])


def write_pendulum_prior(folder: Path) -> Path:
    """θᴷ for the tiny Pendulum actor: a fresh actor's state dict as a ``.pth`` file."""
    from sb3_kreg import KRegDDPG

    model = KRegDDPG("MlpPolicy", PENDULUM, policy_kwargs={"net_arch": [16]}, kreg_coef=0.0, seed=123)
    path = folder / "pendulum-prior.pth"
    th.save(model.actor.state_dict(), path)
    return path


def write_walker_priors(folder: Path) -> Path:
    """Stand-ins for the shipped walker priors (same architecture as kreg_ddpg.yml's walker entries)."""
    from sb3_kreg import KRegDDPG

    model = KRegDDPG(
        "MlpPolicy", "sb3_kreg/BipedalWalkerMass-v0", policy_kwargs={"net_arch": [400, 300]}, kreg_coef=0.0, seed=0
    )
    folder.mkdir(parents=True, exist_ok=True)
    for name in ("walker-original-mass", "walker-half-mass"):
        th.save(model.actor.state_dict(), folder / f"{name}.pth")
    return folder


def write_tiny_experiment(folder: Path, prior: Path | str, seeds: int = 1, **extra: Any) -> Path:
    """An experiment with a reference arm and a knowledge-regularized arm on the tiny Pendulum."""
    hyperparams = write_tiny_hyperparams(folder)
    data: dict[str, Any] = {
        "name": "tiny",
        "env": PENDULUM,
        "hyperparams_file": str(hyperparams),
        "threshold": 0.3,
        "reference": "reference",
        "hyperparams": {"env_kwargs": {"mass_scale": 0.5}},
        "presets": {"cpu": {"seeds": seeds}, "paper": {"seeds": 2, "hyperparams": {"n_timesteps": 800}}},
        "arms": {
            "reference": {"label": "reference", "kreg_coef": 0.0},
            "kreg": {
                "label": "λ = 0.1",
                "prior": str(prior),
                "kreg_coef": 0.1,
                "paper": {"figure": "Fig. 2c", "threshold": 0.9, "time_to_threshold": 148},
            },
        },
        **extra,
    }
    path = folder / "tiny-experiment.yml"
    path.write_text(yaml.safe_dump(data, allow_unicode=True, sort_keys=False))
    return path


def all_score_rows(run_dir: Path) -> list[dict[str, str]]:
    """Every row of a run's ``scores.csv``, epoch 0 (the initial policy's score) included."""
    with open(run_dir / "scores.csv", newline="") as file:
        return list(csv.DictReader(file))


def score_rows(run_dir: Path) -> list[dict[str, str]]:
    """The epochs of a run's ``scores.csv``: its rows from epoch 1 on (epoch 0 scores the initial policy)."""
    return [row for row in all_score_rows(run_dir) if row["epoch"] != "0"]


def files_under(folder: Path) -> list[Path]:
    """Every file below a folder (empty if it does not exist)."""
    return sorted(p for p in folder.rglob("*") if p.is_file()) if folder.exists() else []


def sigkill_when(argv: list[str], log_path: Path, ready: Any, timeout: float = 600.0) -> None:
    """Start ``argv``, wait until ``ready()`` holds (it must still be running then), and SIGKILL it."""
    import os
    import signal
    import subprocess
    import time

    with open(log_path, "wb") as log:
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + timeout
            while not ready():
                assert time.monotonic() < deadline and proc.poll() is None, log_path.read_text()
                time.sleep(0.05)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()


def fake_sweep(
    root: Path,
    arms: dict[str, list[list[float]]],
    paper: Any = None,
    learning_starts: Any = None,
    analysis: Any = None,
    seeds: Any = None,
    prior_score: dict[str, float] | None = None,
) -> None:
    """A sweep folder with hand-written score curves: ``arms`` maps arm -> list of per-run mean curves;
    ``paper`` maps arm -> the paper's numbers recorded for it; ``learning_starts``: steps before learning
    starts, recorded in each run's ``config.yml`` (epochs of 10 steps; none: no ``config.yml``);
    ``analysis`` and ``seeds``: a pre-registered analysis and the seeds, recorded in ``sweep.yml``;
    ``prior_score`` maps arm -> the epoch-0 score of runs that start from their prior (``init_from_prior``;
    with ``learning_starts``, default 0, in their ``config.yml``)."""
    root.mkdir()
    record = {
        "experiment": "fake",
        "threshold": 0.9,
        "reference": "reference",
        "epoch_steps": 10,
        "arms": {a: {"label": a, **({"paper": paper[a]} if paper and a in paper else {})} for a in arms},
        **({"analysis": analysis} if analysis is not None else {}),
        **({"seeds": seeds} if seeds is not None else {}),
    }
    (root / "sweep.yml").write_text(yaml.safe_dump(record))
    for arm, runs in arms.items():
        for seed, curve in enumerate(runs):
            run = root / arm / f"seed-{seed}"
            run.mkdir(parents=True)
            rows = [f"{i + 1},{(i + 1) * 10},{v},{max(v - 0.1, 0)},{min(v + 0.1, 1)}" for i, v in enumerate(curve)]
            initial = (prior_score or {}).get(arm)
            if initial is not None:
                rows.insert(0, f"0,0,{initial},{max(initial - 0.1, 0)},{min(initial + 0.1, 1)}")
            (run / "scores.csv").write_text("epoch,timesteps,score_mean,score_min,score_max\n" + "\n".join(rows) + "\n")
            (run / "done").write_text("")
            if learning_starts is not None or initial is not None:
                hyperparams: dict[str, Any] = {"learning_starts": learning_starts or 0, "epoch_steps": 10}
                if initial is not None:
                    hyperparams.update(prior="walker-original-mass", init_from_prior=True)
                (run / "config.yml").write_text(yaml.safe_dump({"hyperparams": hyperparams}))


def ctrl_c_at(step: int) -> Callable[..., Any]:
    """A ``KRegDDPG.train`` that raises ``KeyboardInterrupt``, as Ctrl-C does, when the model is at ``step`` steps
    (before that step's gradient update), and otherwise trains as SB3's: monkeypatch it onto ``KRegDDPG``."""

    def train(self: Any, gradient_steps: int, batch_size: int = 100) -> None:
        if self.num_timesteps == step:
            raise KeyboardInterrupt
        _KREG_DDPG_TRAIN(self, gradient_steps, batch_size)

    return train
