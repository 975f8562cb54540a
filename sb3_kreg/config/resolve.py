"""From a command's options to what it runs: the :class:`~sb3_kreg.config.spec.RunSpec` and run folder of
``train``, and the evaluation settings of a saved model.

- :func:`command_line_overrides`: the hyperparameters a command line sets (``--set``, ``-params``,
  ``--kreg_coef``, ...), as the top layer of a spec.
- :func:`resolve_train`: which run ``train`` trains, from the first config source given (``--config``, an
  experiment's arm, ``--env``, an existing run folder, or the main job, :data:`MAIN_JOB`) and its folder.
- :func:`eval_settings`: env, score and seed to score a model with, from the options and the run config
  next to the model.

Every function takes plain values (strings, numbers, mappings, paths), so a script resolves a run as the
command line does without building an ``argparse`` namespace; errors are :class:`ConfigError`\\ s naming the
option.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_kreg.config.experiment import load_experiment
from sb3_kreg.config.hyperparams import GymPackageError, check_env_id, check_gym_packages
from sb3_kreg.config.spec import RunSpec, load_hyperparams, make_spec, resolve_hyperparams_path
from sb3_kreg.config.values import ConfigError, parse_assignment
from sb3_kreg.evaluation_defaults import DEFAULT_EVAL_SEED, default_score

__all__ = [
    "DEFAULT_ROOT",
    "MAIN_JOB",
    "EvalSettings",
    "TrainTarget",
    "assignments",
    "command_line_overrides",
    "eval_settings",
    "resolve_train",
    "short_hash",
    "zoo_assignment",
]

#: ``sb3-kreg train`` with no arguments: experiment, arm, preset and seed of the paper's main transfer.
MAIN_JOB = {"experiment": "fig2", "arm": "kreg-0.1", "preset": "cpu", "seed": 0}
#: The base folder of derived run folders and sweep folders.
DEFAULT_ROOT = Path("runs")


def assignments(values: Sequence[str] | None, option: str) -> dict[str, Any]:
    """``KEY=VALUE`` strings as a mapping (values parsed as literals, :func:`parse_assignment`).

    :param values: the strings (``None``: none).
    :param option: the option they came from, for errors.
    """
    return dict(parse_assignment(text, option) for text in values or [])


def zoo_assignment(text: str) -> str:
    """rl-zoo3's ``-params KEY:VALUE`` as ``KEY=VALUE`` (``KEY=VALUE`` is kept).

    :param text: one ``-params`` value.
    """
    key, colon, value = text.partition(":")
    if not colon or "=" in key:
        return text
    return f"{key}={value}"


def command_line_overrides(
    *,
    set_values: Sequence[str] = (),
    params: Sequence[str] = (),
    eval_freq: int | None = None,
    device: str | None = None,
    env_kwargs: Sequence[str] | None = None,
    mass_scale: float | None = None,
    prior: str | None = None,
    kreg_coef: float | None = None,
    n_timesteps: int | None = None,
    tensorboard_log: str | None = None,
) -> dict[str, Any]:
    """The hyperparameters a ``train`` command line sets, the top layer of its spec.

    :param set_values: ``--set KEY=VALUE`` strings.
    :param params: rl-zoo3's ``-params KEY:VALUE`` (or ``KEY=VALUE``) strings, applied after ``set_values``.
    :param eval_freq: rl-zoo3's ``--eval-freq``: ``epoch_steps``.
    :param device: the model's torch device.
    :param env_kwargs: ``--env_kwargs KEY=VALUE`` strings, merged into those of ``set_values``.
    :param mass_scale: the env kwarg ``mass_scale``.
    :param prior: the prior (``"null"`` or ``"none"``: no prior).
    :param kreg_coef: λ.
    :param n_timesteps: the training budget.
    :param tensorboard_log: rl-zoo3's ``-tb``: refused (the log is in the run folder).
    """
    if tensorboard_log is not None:
        raise ConfigError(
            f"-tb/--tensorboard-log {tensorboard_log}: sb3-kreg train writes the TensorBoard log into the run "
            "folder (<run folder>/tb); choose the run folder with --run_dir, or its base folder with --root/-f"
        )
    overrides = assignments(set_values, "--set")
    overrides.update(assignments([zoo_assignment(text) for text in params], "-params"))
    if eval_freq is not None:
        if eval_freq < 1:
            raise ConfigError(
                f"--eval-freq: expected an int >= 1 (the steps between two scores, epoch_steps), got "
                f"{eval_freq}: sb3-kreg train scores every epoch and cannot turn scoring off"
            )
        overrides["epoch_steps"] = eval_freq
    if device is not None:
        overrides["device"] = device
    kwargs = assignments(env_kwargs, "--env_kwargs")
    if mass_scale is not None:
        kwargs["mass_scale"] = mass_scale
    if kwargs:
        overrides["env_kwargs"] = {**overrides.get("env_kwargs", {}), **kwargs}
    if prior is not None:
        overrides["prior"] = None if prior.lower() in ("null", "none") else prior
    if kreg_coef is not None:
        overrides["kreg_coef"] = kreg_coef
    if n_timesteps is not None:
        overrides["n_timesteps"] = n_timesteps
    return overrides


def short_hash(spec: RunSpec) -> str:
    """Eight hex digits of a spec's identity without its seed: the seeds of one config share a folder.

    :param spec: the spec.
    """
    identity = {key: value for key, value in spec.identity().items() if key != "seed"}
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _derived_run_dir(root: Path, spec: RunSpec) -> Path:
    """``<root>/<env>/<algo>-<hash>/seed-<k>``: the folder of a run outside an experiment."""
    return root / spec.env.replace("/", "_") / f"{spec.algo}-{short_hash(spec)}" / f"seed-{spec.seed}"


@dataclass(frozen=True)
class TrainTarget:
    """The run ``train`` trains.

    :param spec: its config.
    :param run_dir: its folder.
    :param main_job: what the first progress line calls it when it is the main job (``None`` otherwise).
    """

    spec: RunSpec
    run_dir: Path
    main_job: str | None = None


def _from_experiment(
    name: str,
    arm: str | None,
    seed: int | None,
    preset: str | None,
    layer: tuple[str, dict[str, Any]],
    gym_packages: Sequence[str],
    root: Path,
    run_dir: Path | None,
    fixed: bool,
) -> TrainTarget:
    experiment = load_experiment(name, gym_packages)
    if arm is None:
        raise ConfigError(f"--experiment {experiment.name} needs --arm (arms: {list(experiment.arms)})")
    if fixed:
        raise ConfigError("--algo, --env and --hyperparams come from the experiment; set them there")
    spec = experiment.spec(arm, 0 if seed is None else seed, preset, [layer])
    if run_dir is None:
        run_dir = root / f"{experiment.name}-{spec.origin['preset']}" / arm / f"seed-{spec.seed}"
    return TrainTarget(spec, run_dir)


def _from_run_folder(run_dir: Path, seed: int | None, layer: tuple[str, dict[str, Any]]) -> RunSpec | None:
    """The spec of a run folder's ``config.yml`` (``None`` without one), with ``seed`` and ``layer`` on top."""
    # The run folder's layout and states are the runner's; imported here, for this source only.
    from sb3_kreg.runs.run_folder import CONFIG
    from sb3_kreg.runs.run_state import inspect_run

    config = run_dir / CONFIG
    if not config.is_file():
        return None
    state = inspect_run(run_dir)  # a config.yml of the user's own is not a run to train
    try:
        stored = RunSpec.from_file(config)
    except ConfigError as error:
        if state.started or isinstance(error, GymPackageError):
            raise
        raise ConfigError(
            f"{error}. This run has not started: its config.yml is a sweep's plan; rerun the sweep to replace it"
        ) from None
    if not layer[1] and seed is None:
        return stored
    return make_spec(
        stored.algo,
        stored.env,
        stored.seed if seed is None else seed,
        [(str(config), stored.hyperparams), layer],
        stored.origin,
        stored.gym_packages,
    )


def resolve_train(
    overrides: Mapping[str, Any] | None = None,
    *,
    root: Path = DEFAULT_ROOT,
    run_dir: Path | None = None,
    config: str | None = None,
    experiment: str | None = None,
    arm: str | None = None,
    preset: str | None = None,
    algo: str | None = None,
    env: str | None = None,
    hyperparams: str | None = None,
    seed: int | None = None,
    gym_packages: Sequence[str] = (),
) -> TrainTarget:
    """The spec and folder of the run ``train`` trains, from the first of these config sources given:

    ``config`` (another run's ``config.yml``), ``experiment`` (its ``arm`` under ``preset``), ``env`` (with
    ``algo`` and the entry of ``hyperparams`` for it), ``run_dir`` holding a ``config.yml`` (resumed, or
    trained as a sweep planned it), else the main job (:data:`MAIN_JOB`). ``overrides`` (the command line's
    hyperparameters, :func:`command_line_overrides`) apply on top of each.

    :param overrides: hyperparameters above those of the config source.
    :param root: the base folder of derived run folders.
    :param run_dir: the run folder (default: derived under ``root``: ``<experiment>-<preset>/<arm>/seed-<k>``
        for an experiment's arm, ``<env>/<algo>-<hash>/seed-<k>`` otherwise).
    :param config: a resolved ``config.yml`` of another run.
    :param experiment: an experiment's name or file.
    :param arm: the experiment's arm.
    :param preset: the experiment's preset (default: its ``default_preset``).
    :param algo: the algorithm (default: the config source's, ``kreg_ddpg`` with ``env``).
    :param env: the Gymnasium env id.
    :param hyperparams: a hyperparameter file (default: the shipped ``<algo>.yml``).
    :param seed: the seed (default: the config source's, 0).
    :param gym_packages: packages that register the env, recorded in the spec.
    :raises ConfigError: naming the option or file that is wrong.
    """
    layer = ("command line", dict(overrides or {}))
    if config:
        stored = RunSpec.from_file(Path(config))
        spec = make_spec(
            algo or stored.algo,
            env or stored.env,
            stored.seed if seed is None else seed,
            [(config, stored.hyperparams), layer],
            {**stored.origin, "config": config},
            [*stored.gym_packages, *gym_packages],
        )
        if run_dir is None:
            run_dir = _derived_run_dir(root, spec)
    elif experiment or arm or preset:
        if not experiment:
            raise ConfigError("--arm and --preset need --experiment")
        fixed = bool(algo or env or hyperparams)
        return _from_experiment(experiment, arm, seed, preset, layer, gym_packages, root, run_dir, fixed)
    elif env or algo:
        algo = algo or "kreg_ddpg"
        if not env:
            raise ConfigError("--algo needs --env (the env id to train on)")
        check_env_id(env, "--env")
        file = resolve_hyperparams_path(algo, hyperparams)
        entry = load_hyperparams(file, env)
        spec = make_spec(
            algo,
            env,
            0 if seed is None else seed,
            [(f"{file} ({env})", entry), layer],
            {"hyperparams_file": str(file)},
            gym_packages,
        )
        if run_dir is None:
            run_dir = _derived_run_dir(root, spec)
    elif run_dir is not None and (stored_spec := _from_run_folder(run_dir, seed, layer)) is not None:
        spec = stored_spec
    else:
        main_job = (
            f"the main job (sb3-kreg train with no arguments: experiment {MAIN_JOB['experiment']}, arm "
            f"{MAIN_JOB['arm']}, preset {MAIN_JOB['preset']})"
        )
        try:
            target = _from_experiment(
                str(MAIN_JOB["experiment"]),
                str(MAIN_JOB["arm"]),
                seed,
                str(MAIN_JOB["preset"]),
                layer,
                gym_packages,
                root,
                run_dir,
                bool(hyperparams),
            )
        except ConfigError as error:
            raise ConfigError(f"{main_job} cannot start: {error}") from None
        return TrainTarget(target.spec, target.run_dir, main_job)
    assert run_dir is not None
    return TrainTarget(spec, run_dir)


@dataclass(frozen=True)
class EvalSettings:
    """How a saved model is scored: the env, the score and the first episode's seed.

    :param algo: the model's algorithm (``None``: detected from the zip).
    :param env: the Gymnasium env id.
    :param env_kwargs: its kwargs.
    :param score: the score's name (or ``MODULE:attribute``).
    :param score_kwargs: the score's kwargs.
    :param eval_seed: the seed of the first episode.
    :param gym_packages: packages that register the env.
    """

    algo: str | None
    env: str
    env_kwargs: dict[str, Any]
    score: str
    score_kwargs: dict[str, Any]
    eval_seed: int
    gym_packages: tuple[str, ...] = ()


def eval_settings(
    run_config: Mapping[str, Any] | None,
    model: Path,
    *,
    algo: str | None = None,
    env: str | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    score: str | None = None,
    score_kwargs: Mapping[str, Any] | None = None,
    eval_seed: int | None = None,
    n_eval_episodes: int = 10,
    gym_packages: Sequence[str] = (),
) -> EvalSettings:
    """The settings to score a model with: the options given, else the run's (its ``config.yml``).

    A given ``env`` replaces the run's env with its kwargs, and a given ``score`` the run's score with its
    kwargs; ``env_kwargs`` and ``score_kwargs`` apply on top. A ``score`` named ``MODULE:attribute`` is
    trusted (typed by the user).

    :param run_config: the run's config next to the model (:func:`sb3_kreg.runs.models.read_run_config`), if any.
    :param model: the model's path, for errors.
    :param algo: the model's algorithm (default: the run's).
    :param env: the env id (default: the run's).
    :param env_kwargs: env kwargs on top of the run's.
    :param score: the score's name (default: the run's, else the env's default score).
    :param score_kwargs: score kwargs on top of the run's.
    :param eval_seed: the first episode's seed (default: the run's, else the default).
    :param n_eval_episodes: episodes to score, checked to be >= 1.
    :param gym_packages: packages that register the env, after those the run recorded.
    :raises ConfigError: naming the option that is missing or wrong.
    """
    from sb3_kreg.registry import trust_modules

    hp: Mapping[str, Any] = run_config["hyperparams"] if run_config is not None else {}
    env_id = env or (run_config["env"] if run_config is not None else None)
    if env_id is None:
        raise ConfigError(f"--env is needed: {str(model)!r} is not in a run folder with a config.yml")
    recorded = check_gym_packages(
        run_config.get("gym_packages") if run_config is not None and env is None else None,
        f"{str(model)!r}'s run config.yml: gym_packages",
    )
    check_env_id(env_id, "--env")
    kwargs = dict(hp.get("env_kwargs", {})) if env is None else {}
    kwargs.update(env_kwargs or {})
    score_name = score or hp.get("score")
    if score and ":" in score:  # typed on the command line: the user names their own module
        trust_modules([score.partition(":")[0]])
    if score_name is None:
        score_name = default_score(env_id)
        if score_name is None:
            raise ConfigError(f"--score is needed for {env_id!r} (e.g. normalized_return with --score_kwargs)")
    score_kw = dict(hp.get("score_kwargs", {})) if score is None else {}
    score_kw.update(score_kwargs or {})
    seed = eval_seed if eval_seed is not None else hp.get("eval_seed", DEFAULT_EVAL_SEED)
    if n_eval_episodes < 1:
        raise ConfigError(f"--n_eval_episodes: expected an int >= 1, got {n_eval_episodes}")
    from sb3_kreg.evaluation import make_score

    try:
        make_score(score_name, score_kw)
    except (ValueError, TypeError, ImportError, AttributeError) as error:
        raise ConfigError(f"--score: {error}") from None
    return EvalSettings(
        algo=algo or (run_config.get("algo") if run_config is not None else None),
        env=env_id,
        env_kwargs=kwargs,
        score=score_name,
        score_kwargs=score_kw,
        eval_seed=seed,
        gym_packages=(*recorded, *gym_packages),
    )
