"""The ``sb3-kreg`` command (also ``python -m sb3_kreg``).

Commands:

- ``train``: one run into a run folder (see :mod:`sb3_kreg.runner`); resumes a started one. With no
  arguments: the main job, the paper's Fig. 2 transfer (half-mass walker, shipped prior
  ``walker-original-mass``, λ = 0.1) with the CPU preset's budget.
- ``evaluate``: the score of a saved model.
- ``robustness``: Fig. 4's curve (score by mass scale) for one or more saved models.
- ``sweep``: an experiment file's runs (arms × seeds), in parallel here or on a Ray cluster; resumable.
- ``plot``: a sweep's figures; ``report``: its Markdown table of transfer metrics.
- ``zoo``: an rl-zoo3 script (``train``, ``enjoy``, ``record_video``, ...) with our algorithms registered
  (see :mod:`sb3_kreg.zoo`).

Exit status (:mod:`sb3_kreg.exit_codes`): 0 success, 1 a sweep with failed runs, 2 a bad command line or
config (nothing written), 3 training stopped on a non-finite value, 74 a file cannot be written or read, 75 the
run is busy in another process, 130 interrupted.

Option names are the config keys (``--kreg_coef``, ``--prior``, ``--mass_scale``, ``--n_timesteps``); the
dashed spellings (``--kreg-coef``) work too.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import hashlib
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_kreg.config import (
    ALGOS,
    EXPERIMENTS_DIR,
    ConfigError,
    GymPackageError,
    RunSpec,
    check_env_id,
    check_gym_packages,
    load_experiment,
    load_hyperparams,
    make_spec,
    parse_assignment,
    resolve_hyperparams_path,
)
from sb3_kreg.evaluation import (
    DEFAULT_EVAL_SEED,
    PRIOR_MASS_SCALES,
    ROBUSTNESS_MASS_SCALES,
    default_score,
    mass_scaled_env,
)
from sb3_kreg.evaluation_defaults import mass_scale_advice, takes_mass_scale
from sb3_kreg.exit_codes import (
    EXIT_BROKEN_PIPE,
    EXIT_BUSY,
    EXIT_CONFIG,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_IO,
    EXIT_NON_FINITE,
    EXIT_OK,
    result_exit_code,
)
from sb3_kreg.registry import import_gym_packages, trust_modules
from sb3_kreg.run_folder import (
    BEST,
    BEST_MODEL,
    CONFIG,
    FIGURES,
    FINAL_MODEL,
    REPORT,
    ROBUSTNESS_CSV,
    SCORES,
    SWEEP_FILE,
    TENSORBOARD,
)
from sb3_kreg.run_lock import RunBusyError

if TYPE_CHECKING:
    from sb3_kreg.plotting import SweepResults

__all__ = [
    "EXIT_BUSY",
    "EXIT_CONFIG",
    "EXIT_FAILED",
    "EXIT_INTERRUPTED",
    "EXIT_IO",
    "EXIT_NON_FINITE",
    "EXIT_OK",
    "MAIN_JOB",
    "main",
]

#: ``sb3-kreg train`` with no arguments: experiment, arm, preset and seed of the paper's main transfer.
MAIN_JOB = {"experiment": "fig2", "arm": "kreg-0.1", "preset": "cpu", "seed": 0}
DEFAULT_ROOT = Path("runs")


def _os_error(error: OSError) -> str:
    """One line for an :class:`OSError`: the file, the system's reason, and what to do."""
    import errno

    where = f" {error.filename!r}" if error.filename else ""
    reason = error.strerror or str(error)
    advice = {
        errno.ENOSPC: "free disk space there, then run the same command again (a run resumes from its last checkpoint)",
        errno.EDQUOT: "free space within your disk quota, then run the same command again",
        errno.EROFS: "the file system is read-only: choose a writable folder (--run_dir, --root or --output)",
        errno.EACCES: "you may not write there: choose a folder you can write (--run_dir, --root or --output)",
        errno.EPERM: "you may not write there: choose a folder you can write (--run_dir, --root or --output)",
    }.get(error.errno or 0, "check the path and the disk, then run the same command again")
    return f"cannot access{where}: {reason}; {advice}"


def _flag(name: str) -> list[str]:
    dashed = name.replace("_", "-")
    return [f"--{name}"] if dashed == name else [f"--{name}", f"--{dashed}"]


def _add_config_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("what to train (default: the main job, see the description)")
    group.add_argument(*_flag("algo"), choices=sorted(ALGOS), help="algorithm (default kreg_ddpg)")
    group.add_argument("--env", help="Gymnasium env id, e.g. sb3_kreg/BipedalWalkerHalfMass-v0")
    group.add_argument(*_flag("env_kwargs"), nargs="+", metavar="KEY=VALUE", help="env kwargs, e.g. mass_scale=0.5")
    group.add_argument(*_flag("mass_scale"), type=float, help="shorthand for --env_kwargs mass_scale=X")
    group.add_argument(
        "--prior", help="a .zip/.pth file, a shipped prior name, or (kreg_space actions) a controller; 'null': none"
    )
    group.add_argument(*_flag("kreg_coef"), type=float, help="λ, the knowledge regularizer's strength")
    group.add_argument("--seed", type=int, help="seed (default 0)")
    group.add_argument("-n", *_flag("n_timesteps"), type=int, help="training budget in env steps")
    group.add_argument(
        "--hyperparams",
        "-conf",
        "--conf-file",
        metavar="FILE",
        help="hyperparameter file (default: shipped <algo>.yml)",
    )
    group.add_argument("--set", nargs="+", metavar="KEY=VALUE", default=[], help="override hyperparameters")
    group.add_argument(
        "-params",
        dest="params",
        nargs="+",
        metavar="KEY:VALUE",
        default=[],
        help="rl-zoo3's spelling of --set (KEY:VALUE or KEY=VALUE)",
    )
    group.add_argument(
        *_flag("eval_freq"),
        type=int,
        metavar="N",
        help="score every N steps: rl-zoo3's spelling of --set epoch_steps=N",
    )
    group.add_argument("--device", help="torch device of the model (cpu, cuda, auto): --set device=DEVICE")
    group.add_argument(
        "-tb",
        "--tensorboard-log",
        dest="tensorboard_log",
        metavar="DIR",
        help="refused: the TensorBoard log is <run folder>/tb (choose --run_dir or --root)",
    )
    group.add_argument("--experiment", help="take the config from an experiment's arm (name or file)")
    group.add_argument("--arm", help="the experiment's arm")
    group.add_argument("--preset", help="the experiment's preset (default: its default_preset)")
    group.add_argument("--config", metavar="FILE", help="a resolved config.yml of another run")


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sb3-kreg",
        description="Knowledge-regularized DDPG, TD3 and SAC (Gottwald et al., 'Learning to Walk with Prior "
        "Knowledge').",
    )
    from sb3_kreg import __version__

    parser.add_argument("--version", action="version", version=f"sb3-kreg {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Listed for the help only: main() hands `zoo ...` to sb3_kreg.zoo before parsing (rl-zoo3 parses the rest).
    commands.add_parser(
        "zoo",
        help="run an rl-zoo3 script with kreg_ddpg, kreg_td3 and kreg_sac registered: "
        "zoo train|enjoy|record_video|... ARGS",
        add_help=False,
    )

    train = commands.add_parser(
        "train",
        help="train one run (resumes a started one)",
        description=(
            "Train one run into a run folder, or resume it from its last checkpoint. With no arguments it runs "
            "the main job: the paper's Fig. 2 transfer (target: half-mass walker; prior: the shipped "
            "'walker-original-mass'; kreg_coef 0.1) with fig2's CPU-preset budget, into runs/fig2-cpu/kreg-0.1/"
            "seed-0. Config sources, lowest priority first: the hyperparameter file's entry for the env id, "
            "the experiment (if given), then the options."
        ),
    )
    _add_config_args(train)
    where = train.add_argument_group("where and how")
    where.add_argument(*_flag("run_dir"), help="the run folder (default: derived from the config under --root)")
    where.add_argument(
        "--root", "-f", "--log-folder", default=str(DEFAULT_ROOT), help="base folder of derived run folders (runs)"
    )
    where.add_argument("--resume", action="store_true", help="require a checkpoint to resume from")
    where.add_argument(*_flag("dry_run"), action="store_true", help="validate and print the config; write nothing")
    where.add_argument("--threads", type=int, default=1, help="torch threads (default 1: reproducible)")
    where.add_argument("--name", help="prefix of the progress lines (default: the run folder)")
    where.add_argument("--quiet", action="store_true", help="no progress lines")

    evaluate = commands.add_parser("evaluate", help="score a saved model")
    evaluate.add_argument("model", help="a model zip (e.g. <run>/final_model.zip)")
    _add_eval_args(evaluate)
    evaluate.add_argument(*_flag("mass_scale"), type=float, help="shorthand for --env_kwargs mass_scale=X")
    evaluate.add_argument("--json", action="store_true", help="print the result as JSON")

    robustness = commands.add_parser("robustness", help="Fig. 4: score saved models across mass scales")
    robustness.add_argument("models", nargs="+", help="model zips")
    robustness.add_argument("--labels", nargs="+", help="one label per model (default: run folder names)")
    _add_eval_args(robustness)
    robustness.add_argument(
        *_flag("mass_scales"),
        nargs="+",
        type=float,
        default=list(ROBUSTNESS_MASS_SCALES),
        help="mass scales (default 0.5, 0.6, ..., 1.5)",
    )
    robustness.add_argument("--output", default="robustness", help="folder of robustness.csv/.png/.md")
    robustness.add_argument(
        "--jobs", type=int, default=1, help="models scored at once, one process and torch thread each (default 1)"
    )

    export = commands.add_parser(
        "export-prior", help="write a model's actor weights and provenance as a prior file (<name>.pth/.json)"
    )
    export.add_argument("model", help="a model zip (e.g. <run>/best_model.zip)")
    export.add_argument("--name", required=True, help="the prior's name (file stem)")
    export.add_argument("--output", default=".", help="folder to write into (ship: sb3_kreg/priors)")
    _add_eval_args(export)
    export.add_argument(
        *_flag("mass_scales"),
        nargs="+",
        type=float,
        help="masses to score it on (default 1.0 0.5 for envs with a mass_scale kwarg; others are scored as they are)",
    )
    export.add_argument(*_flag("train_command"), help="the command that trained it, for the record")
    export.add_argument(
        "--selection",
        help="how this model was picked, for the record (default for a run's best_model.zip: its best epoch)",
    )

    from sb3_kreg.sweep_local import DEFAULT_POPULATION_SIZE

    sweep = commands.add_parser("sweep", help="run an experiment file's runs (arms × seeds), resumable")
    shipped = ", ".join(sorted(path.stem for path in EXPERIMENTS_DIR.glob("*.yml")))
    sweep.add_argument("experiment", help=f"a shipped experiment ({shipped}) or an experiment file")
    sweep.add_argument("--preset", help="the preset (default: the experiment's default_preset, cpu)")
    sweep.add_argument("--root", help="the sweep folder (default runs/<experiment>-<preset>)")
    sweep.add_argument("--jobs", type=int, default=None, help="runs at a time (default: CPUs, at most the runs)")
    sweep.add_argument(
        "--backend",
        choices=("local", "ray", "population"),
        default="local",
        help="local processes, Ray, or local processes that each train a population of runs",
    )
    sweep.add_argument(
        "--population-size",
        type=int,
        default=None,
        help=f"runs per population (--backend population; default {DEFAULT_POPULATION_SIZE})",
    )
    sweep.add_argument(
        "--compile",
        action="store_true",
        help="compile each population's update (--backend population; faster, a few seconds of compiling)",
    )
    sweep.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    sweep.add_argument("--arms", nargs="+", help="run only these arms (any arm of the experiment)")
    sweep.add_argument("--seeds", nargs="+", type=int, help="run these seeds instead of the preset's")
    sweep.add_argument("--list", action="store_true", help="list the runs and their state; run nothing")

    population = commands.add_parser(
        "train-population", help="train planned run folders (same env and shapes) as one population"
    )
    population.add_argument("run_dirs", nargs="+", help="run folders, each with its config.yml")
    population.add_argument("--names", nargs="+", help="one name per run for the progress lines")
    population.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    population.add_argument("--quiet", action="store_true", help="no progress lines")
    population.add_argument("--compile", action="store_true", help="compile the population's update")

    plot = commands.add_parser("plot", help="figures of a sweep folder (or a run folder)")
    plot.add_argument("root", help="the sweep folder")
    plot.add_argument("--output", help="folder of the figures (default <root>/figures)")
    plot.add_argument("--format", default="png", choices=("png", "pdf", "svg"), help="image format")

    report = commands.add_parser("report", help="Markdown table of a sweep's transfer metrics")
    report.add_argument("root", help="the sweep folder")
    report.add_argument("--output", help="the Markdown file (default <root>/report.md)")
    for command in (plot, report):
        command.add_argument("--threshold", type=float, help="time-to-threshold threshold (default: the sweep's)")
        command.add_argument("--finished", action="store_true", help="only finished runs (default: all, cut)")
    clone = commands.add_parser(
        "clone-prior",
        help="behaviour-clone a controller into an actor, written as a prior file (<name>.pth/.json)",
        description=(
            "Run a controller with exploration noise, label the states it visits with its actions (plus optional "
            "DAgger rounds), fit a DDPG/TD3 actor of --net_arch to them, and write the prior file pair with the "
            "fit's held-out error and the clone's scores."
        ),
    )
    clone.add_argument("controller", help="a registered controller (bipedal-heuristic) or MODULE:attribute (trusted)")
    clone.add_argument("--env", default="sb3_kreg/BipedalWalkerMass-v0", help="env id (default: the mass walker)")
    clone.add_argument("--name", required=True, help="the prior's name (file stem)")
    clone.add_argument("--output", default=".", help="folder to write into")
    clone.add_argument(*_flag("net_arch"), nargs="+", type=int, default=[400, 300], help="hidden layers (400 300)")
    clone.add_argument(*_flag("n_states"), type=int, default=50_000, help="states collected (default 50000)")
    clone.add_argument(*_flag("noise_std"), type=float, default=0.1, help="exploration noise (fraction, 0.1)")
    clone.add_argument(*_flag("dagger_rounds"), type=int, default=0, help="DAgger rounds (default 0)")
    clone.add_argument("--epochs", type=int, default=30, help="fit epochs (default 30)")
    clone.add_argument(*_flag("batch_size"), type=int, default=256, help="fit minibatch size (default 256)")
    clone.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    clone.add_argument(
        *_flag("mass_scales"),
        nargs="+",
        type=float,
        help="masses to score on (default 1.0 and 0.5; an env without a mass_scale kwarg is scored once)",
    )
    clone.add_argument(*_flag("n_eval_episodes"), type=int, default=10, help="episodes per mass (default 10)")
    clone.add_argument("--score", help="score name (default: the env's, bipedal for walkers; e.g. success)")
    clone.add_argument(*_flag("score_kwargs"), nargs="+", metavar="KEY=VALUE", help="score kwargs")
    for command in (train, evaluate, robustness, export, sweep, clone, population):
        command.add_argument(
            *_flag("gym_packages"),
            nargs="+",
            default=[],
            metavar="PACKAGE",
            help="import these packages first, to register their envs (e.g. gymnasium_robotics); a run records "
            "them, and its resume needs them named again",
        )
    for command in (train, evaluate, robustness, export, sweep, clone, population):
        command.add_argument(
            *_flag("trust_module"),
            dest="trust_modules",
            action="append",
            default=[],
            metavar="MODULE",
            help="let config files name score functions and demonstrators of your own module as "
            "'MODULE:attribute' (imported and called: trust only your own code); repeatable",
        )
    return parser


def _add_eval_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(*_flag("algo"), choices=sorted(ALGOS), help="the models' algorithm (default: detected)")
    parser.add_argument(
        *_flag("trust_pickle"),
        action="store_true",
        help="open the model with SB3's full load(), which unpickles the zip's data: a zip can then run any code "
        "on your machine; only for files you trust (default: opened without unpickling anything, for prediction)",
    )
    parser.add_argument("--env", help="env id (default: the run's, from its config.yml)")
    parser.add_argument(*_flag("env_kwargs"), nargs="+", metavar="KEY=VALUE", help="env kwargs")
    parser.add_argument(*_flag("n_eval_episodes"), type=int, default=10, help="episodes (default 10)")
    parser.add_argument(*_flag("eval_seed"), type=int, help="seed of the first episode (default: the run's)")
    parser.add_argument("--score", help="score name (default: the run's; bipedal for walkers)")
    parser.add_argument(*_flag("score_kwargs"), nargs="+", metavar="KEY=VALUE", help="score kwargs")


# --- train --------------------------------------------------------------------------------------------


def _assignments(values: Sequence[str] | None, option: str) -> dict[str, Any]:
    return dict(parse_assignment(text, option) for text in values or [])


def _zoo_assignment(text: str) -> str:
    """rl-zoo3's ``-params KEY:VALUE`` as ``KEY=VALUE`` (``KEY=VALUE`` is kept)."""
    key, colon, value = text.partition(":")
    if not colon or "=" in key:
        return text
    return f"{key}={value}"


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    if args.tensorboard_log is not None:
        raise ConfigError(
            f"-tb/--tensorboard-log {args.tensorboard_log}: sb3-kreg train writes the TensorBoard log into the run "
            "folder (<run folder>/tb); choose the run folder with --run_dir, or its base folder with --root/-f"
        )
    overrides = _assignments(args.set, "--set")
    overrides.update(_assignments([_zoo_assignment(text) for text in args.params], "-params"))
    if args.eval_freq is not None:
        if args.eval_freq < 1:
            raise ConfigError(
                f"--eval-freq: expected an int >= 1 (the steps between two scores, epoch_steps), got "
                f"{args.eval_freq}: sb3-kreg train scores every epoch and cannot turn scoring off"
            )
        overrides["epoch_steps"] = args.eval_freq
    if args.device is not None:
        overrides["device"] = args.device
    env_kwargs = _assignments(args.env_kwargs, "--env_kwargs")
    if args.mass_scale is not None:
        env_kwargs["mass_scale"] = args.mass_scale
    if env_kwargs:
        overrides["env_kwargs"] = {**overrides.get("env_kwargs", {}), **env_kwargs}
    if args.prior is not None:
        overrides["prior"] = None if args.prior.lower() in ("null", "none") else args.prior
    if args.kreg_coef is not None:
        overrides["kreg_coef"] = args.kreg_coef
    if args.n_timesteps is not None:
        overrides["n_timesteps"] = args.n_timesteps
    return overrides


def _short_hash(spec: RunSpec) -> str:
    identity = {key: value for key, value in spec.identity().items() if key != "seed"}
    return hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:8]


def _from_experiment(
    args: argparse.Namespace,
    name: str,
    arm: str | None,
    preset: str | None,
    cli: tuple[str, dict[str, Any]],
    root: Path,
    run_dir: Path | None,
) -> tuple[RunSpec, Path]:
    experiment = load_experiment(name, args.gym_packages)
    if arm is None:
        raise ConfigError(f"--experiment {experiment.name} needs --arm (arms: {list(experiment.arms)})")
    if args.algo or args.env or args.hyperparams:
        raise ConfigError("--algo, --env and --hyperparams come from the experiment; set them there")
    spec = experiment.spec(arm, 0 if args.seed is None else args.seed, preset, [cli])
    if run_dir is None:
        run_dir = root / f"{experiment.name}-{spec.origin['preset']}" / arm / f"seed-{spec.seed}"
    return spec, run_dir


def _resolve_train(args: argparse.Namespace) -> tuple[RunSpec, Path, str | None]:
    """The spec and run folder of ``train``; the third value names the main job when it is the default."""
    from sb3_kreg.run_folder import check_run_folder
    from sb3_kreg.run_state import run_started

    overrides = _overrides(args)
    cli = ("command line", overrides)
    root = Path(args.root)
    run_dir = Path(args.run_dir) if args.run_dir else None
    main_job = None
    if args.config:
        stored = RunSpec.from_file(Path(args.config))
        spec = make_spec(
            args.algo or stored.algo,
            args.env or stored.env,
            stored.seed if args.seed is None else args.seed,
            [(args.config, stored.hyperparams), cli],
            {**stored.origin, "config": args.config},
            [*stored.gym_packages, *args.gym_packages],
        )
    elif args.experiment or args.arm or args.preset:
        if not args.experiment:
            raise ConfigError("--arm and --preset need --experiment")
        spec, run_dir = _from_experiment(args, args.experiment, args.arm, args.preset, cli, root, run_dir)
    elif args.env or args.algo:
        algo = args.algo or "kreg_ddpg"
        if not args.env:
            raise ConfigError("--algo needs --env (the env id to train on)")
        check_env_id(args.env, "--env")
        file = resolve_hyperparams_path(algo, args.hyperparams)
        entry = load_hyperparams(file, args.env)
        seed = 0 if args.seed is None else args.seed
        spec = make_spec(
            algo,
            args.env,
            seed,
            [(f"{file} ({args.env})", entry), cli],
            {"hyperparams_file": str(file)},
            args.gym_packages,
        )
        if run_dir is None:
            run_dir = root / args.env.replace("/", "_") / f"{algo}-{_short_hash(spec)}" / f"seed-{seed}"
    elif run_dir is not None and (run_dir / CONFIG).is_file():
        check_run_folder(run_dir)  # a config.yml of the user's own is not a run to train
        config = run_dir / CONFIG
        try:
            stored = RunSpec.from_file(config)
        except ConfigError as error:
            if run_started(run_dir) or isinstance(error, GymPackageError):
                raise
            raise ConfigError(
                f"{error}. This run has not started: its config.yml is a sweep's plan; rerun the sweep to replace it"
            ) from None
        spec = stored
        if overrides or args.seed is not None:
            spec = make_spec(
                stored.algo,
                stored.env,
                stored.seed if args.seed is None else args.seed,
                [(str(config), stored.hyperparams), cli],
                stored.origin,
                stored.gym_packages,
            )
    else:
        main_job = (
            f"the main job (sb3-kreg train with no arguments: experiment {MAIN_JOB['experiment']}, arm "
            f"{MAIN_JOB['arm']}, preset {MAIN_JOB['preset']})"
        )
        try:
            spec, run_dir = _from_experiment(
                args, str(MAIN_JOB["experiment"]), str(MAIN_JOB["arm"]), str(MAIN_JOB["preset"]), cli, root, run_dir
            )
        except ConfigError as error:
            raise ConfigError(f"{main_job} cannot start: {error}") from None
    assert run_dir is not None
    return spec, run_dir, main_job


def _train(args: argparse.Namespace) -> int:
    import torch as th

    from sb3_kreg.runner import train_folder

    if args.threads < 1:
        raise ConfigError(f"--threads: expected an int >= 1, got {args.threads}")
    spec, run_dir, main_job = _resolve_train(args)
    th.set_num_threads(args.threads)
    echo = None if args.quiet else (lambda line: print(line, flush=True))
    try:
        result = train_folder(
            run_dir,
            spec,
            name=args.name or str(run_dir),
            echo=echo,
            resume=args.resume,
            dry_run=args.dry_run,
            title=main_job,
        )
    except RunBusyError as error:
        print(f"sb3-kreg train: error: {error}", file=sys.stderr)
        return EXIT_BUSY
    if args.dry_run:
        print(spec.to_yaml(), end="")
    if result.status == "already_finished":
        print(f"{run_dir} is already finished (it has a 'done' marker); nothing to do")
        return EXIT_OK
    if result.status == "valid":
        print(f"# {result.message}")
        return EXIT_OK
    if result.status in ("interrupted", "non_finite"):
        print(result.message, file=sys.stderr)
        return result_exit_code(result.status)
    if not args.quiet:
        print(result.message)
        print(f"  scores:      {run_dir / SCORES}")
        print(f"  model:       {run_dir / FINAL_MODEL}")
        print(f"  TensorBoard: tensorboard --logdir {run_dir / TENSORBOARD}")
        print(f"  figure:      sb3-kreg plot {run_dir}")
    return EXIT_OK


# --- evaluate / robustness ------------------------------------------------------------------------------


def _eval_settings(args: argparse.Namespace, model: Path) -> dict[str, Any]:
    from sb3_kreg.models import read_run_config

    config = read_run_config(model)
    hp: dict[str, Any] = config["hyperparams"] if config is not None else {}
    env = args.env or (config["env"] if config is not None else None)
    if env is None:
        raise ConfigError(f"--env is needed: {str(model)!r} is not in a run folder with a config.yml")
    gym_packages = check_gym_packages(
        config.get("gym_packages") if config is not None and args.env is None else None,
        f"{str(model)!r}'s run config.yml: gym_packages",
    )
    check_env_id(env, "--env")
    env_kwargs = dict(hp.get("env_kwargs", {})) if args.env is None else {}
    env_kwargs.update(_assignments(args.env_kwargs, "--env_kwargs"))
    score = args.score or hp.get("score")
    if args.score and ":" in args.score:  # typed on the command line: the user names their own module
        trust_modules([args.score.partition(":")[0]])
    if score is None:
        score = default_score(env)
        if score is None:
            raise ConfigError(f"--score is needed for {env!r} (e.g. normalized_return with --score_kwargs)")
    score_kwargs = dict(hp.get("score_kwargs", {})) if args.score is None else {}
    score_kwargs.update(_assignments(args.score_kwargs, "--score_kwargs"))
    eval_seed = args.eval_seed if args.eval_seed is not None else hp.get("eval_seed", DEFAULT_EVAL_SEED)
    if args.n_eval_episodes < 1:
        raise ConfigError(f"--n_eval_episodes: expected an int >= 1, got {args.n_eval_episodes}")
    from sb3_kreg.evaluation import make_score

    try:
        make_score(score, score_kwargs)
    except (ValueError, TypeError, ImportError, AttributeError) as error:
        raise ConfigError(f"--score: {error}") from None
    return {
        "algo": args.algo or (config.get("algo") if config is not None else None),
        "env": env,
        "gym_packages": [*gym_packages, *args.gym_packages],
        "env_kwargs": env_kwargs,
        "score": score,
        "score_kwargs": score_kwargs,
        "eval_seed": eval_seed,
    }


def _evaluate(args: argparse.Namespace) -> int:
    import gymnasium as gym

    from sb3_kreg.evaluation import evaluate_score, one_torch_thread
    from sb3_kreg.preparation import make_env

    model_path = Path(args.model)
    if not model_path.is_file():
        raise ConfigError(f"model {args.model!r} does not exist")
    settings = _eval_settings(args, model_path)
    if args.mass_scale is not None:
        settings["env_kwargs"]["mass_scale"] = args.mass_scale
    env: gym.Env = make_env(settings["env"], settings["env_kwargs"], "--env")
    try:
        model = _open_model(model_path, settings, args.trust_pickle, env)
        with one_torch_thread():  # as `train` evaluates by default, so best.json's scores reproduce
            result = evaluate_score(
                model,
                env,
                n_episodes=args.n_eval_episodes,
                seed=settings["eval_seed"],
                score_fn=settings["score"],
                score_kwargs=settings["score_kwargs"],
            )
    finally:
        env.close()
    summary = result.summary()
    if args.json:
        out = {"model": str(model_path), "env": settings["env"], "env_kwargs": settings["env_kwargs"], **summary}
        print(json.dumps(out, indent=1))
    else:
        print(
            f"{model_path}: score {summary['score_mean']:.3f} (min {summary['score_min']:.3f}, max "
            f"{summary['score_max']:.3f}) over {args.n_eval_episodes} episodes on {settings['env']} "
            f"{settings['env_kwargs'] or ''}; return {summary['return_mean']:.1f}, length {summary['length_mean']:.0f}"
        )
    return 0


def _open_model(model_path: Path, settings: dict[str, Any], trust_pickle: bool, env: Any = None) -> Any:
    """The model a command names: opened without unpickling anything, on the spaces of ``env`` (default: an env
    made from ``settings``), or with ``--trust-pickle`` by SB3's full ``load()``."""
    from sb3_kreg.models import load_model
    from sb3_kreg.preparation import make_env

    if trust_pickle:
        return load_model(model_path, settings["algo"], safe=False)
    probe = env if env is not None else make_env(settings["env"], settings["env_kwargs"], "--env")
    try:
        return load_model(
            model_path,
            settings["algo"],
            observation_space=probe.observation_space,
            action_space=probe.action_space,
        )
    finally:
        if env is None:
            probe.close()


def _model_label(path: Path) -> str:
    """``<arm label> (seed-<k>)`` for the final model of a sweep's run (the label the sweep's own robustness
    curve uses, so the runs of an arm are averaged; the arm's folder name outside a sweep), ``<run>/epoch-<k>``
    for a checkpoint, else the file's stem."""
    run_dir = path.resolve().parent
    if path.name == FINAL_MODEL and run_dir.name.startswith("seed-"):
        arm = run_dir.parent.name
        sweep_file = run_dir.parent.parent / SWEEP_FILE
        if sweep_file.is_file():
            from sb3_kreg.safe_yaml import YamlError, load_yaml_file

            try:
                record = load_yaml_file(sweep_file) or {}
            except YamlError as error:
                raise ConfigError(str(error)) from None
            arms = record.get("arms") if isinstance(record, dict) else None
            entry = arms.get(arm) if isinstance(arms, dict) else None
            arm = str(entry.get("label", arm)) if isinstance(entry, dict) else arm
        return f"{arm} ({run_dir.name})"
    if path.name == "model.zip" and path.parent.parent.name == "checkpoints":
        return f"{path.parent.parent.parent.name}/{path.parent.name}"
    return path.stem


def _robustness(args: argparse.Namespace) -> int:
    from sb3_kreg.common.atomic import atomic_write_text
    from sb3_kreg.plotting import plot_robustness, robustness_markdown
    from sb3_kreg.sweep import robustness_rows, write_robustness_csv

    paths = [Path(model) for model in args.models]
    for path in paths:
        if not path.is_file():
            raise ConfigError(f"model {str(path)!r} does not exist")
    if args.labels is not None and len(args.labels) != len(paths):
        raise ConfigError(f"--labels: {len(args.labels)} labels for {len(paths)} models")
    if args.jobs < 1:
        raise ConfigError(f"--jobs: expected an integer >= 1, got {args.jobs}")
    if any(scale <= 0 for scale in args.mass_scales):
        raise ConfigError(f"--mass_scales: expected numbers > 0, got {args.mass_scales}")
    settings = [_eval_settings(args, path) for path in paths]
    for setting in settings:
        if not takes_mass_scale(mass_scaled_env(setting["env"])):
            raise ConfigError(
                f"robustness scores models across masses, and env {setting['env']!r} has no mass_scale kwarg "
                f"({mass_scale_advice(mass_scaled_env(setting['env']))})"
            )
    labels = args.labels or [_model_label(path) for path in paths]
    first = settings[0]
    env_kwargs = dict(first["env_kwargs"])
    env_kwargs.pop("mass_scale", None)
    models = list(zip(labels, paths, strict=True))
    rows = robustness_rows(
        models,
        args.mass_scales,
        args.n_eval_episodes,
        first["eval_seed"],
        first["env"],
        env_kwargs,
        first["score"],
        first["score_kwargs"],
        algo=args.algo,
        echo=print,
        jobs=args.jobs,
        gym_packages=first["gym_packages"],
        safe=not args.trust_pickle,
    )
    output = Path(args.output)
    output.mkdir(parents=True, exist_ok=True)
    csv_path = output / ROBUSTNESS_CSV
    write_robustness_csv(csv_path, rows)
    figure = plot_robustness(csv_path, csv_path.with_suffix(".png"), "score by mass scale")
    table = csv_path.with_suffix(".md")
    atomic_write_text(table, "\n".join(robustness_markdown(csv_path)) + "\n")
    print(f"wrote {csv_path}, {figure} and {table}")
    return 0


# --- sweep / plot / report ------------------------------------------------------------------------------


def _sweep(args: argparse.Namespace) -> int:
    from sb3_kreg.sweep import SWEEP_STATES, plan_sweep, remaining_hours, run_sweep
    from sb3_kreg.sweep_local import DEFAULT_POPULATION_SIZE

    experiment = load_experiment(args.experiment, args.gym_packages)
    preset = experiment.preset(args.preset).name
    root = Path(args.root) if args.root else DEFAULT_ROOT / f"{experiment.name}-{preset}"
    if args.list:
        if args.jobs is not None and args.jobs < 1:  # what run_sweep checks when it runs them
            raise ConfigError(f"--jobs: expected an int >= 1, got {args.jobs!r}")
        runs = plan_sweep(experiment, preset, root, args.arms, args.seeds, build=False)
        states = [run.inspect() for run in runs]
        counts = collections.Counter(state.status for state in states)
        summary = ", ".join(f"{counts[status]} {status}" for status in SWEEP_STATES if counts[status])
        print(f"{experiment.name} (preset {preset}) in {root}: {len(runs)} runs ({summary})")
        for run, state in zip(runs, states, strict=True):
            print(f"  {run.name:<28} {run.describe(state)}")
        hours = remaining_hours(runs, states)
        if hours is not None and counts["done"] < len(runs):
            timed, per_run, left = hours
            jobs = args.jobs or os.cpu_count() or 1
            timed_runs = f"{len(timed)} finished run" + ("s" if len(timed) > 1 else "")
            print(
                f"Estimate: the {timed_runs} with a recorded time trained {min(timed):.1f}–{max(timed):.1f} h each "
                f"(median {per_run:.1f} h, wall time); at that median the other "
                f"{len(runs) - counts['done']} need about {left:.1f} run-hours, {left / jobs:.1f} h with {jobs} "
                "at a time."
            )
        return 0
    jobs = args.jobs
    if jobs is None:
        n_runs = len(args.arms or experiment.preset(preset).arms) * len(args.seeds or experiment.preset(preset).seeds)
        jobs = max(1, min(os.cpu_count() or 1, n_runs))
    population_size = args.population_size
    if population_size is not None and args.backend != "population":
        raise ConfigError("--population-size needs --backend population")
    return run_sweep(
        experiment,
        preset,
        root,
        jobs=jobs,
        backend=args.backend,
        address=args.address,
        arms=args.arms,
        seeds=args.seeds,
        echo=lambda line: print(line, flush=True),
        population_size=population_size or DEFAULT_POPULATION_SIZE,
        compiled=args.compile,
    )


def _train_population(args: argparse.Namespace) -> int:
    import torch as th

    from sb3_kreg.population.trainer import train_population
    from sb3_kreg.preparation import prepare_run
    from sb3_kreg.run_folder import check_run_folder
    from sb3_kreg.run_lock import RunLock

    if args.threads < 1:
        raise ConfigError(f"--threads: expected an int >= 1, got {args.threads}")
    run_dirs = [Path(run_dir) for run_dir in args.run_dirs]
    if args.names is not None and len(args.names) != len(run_dirs):
        raise ConfigError(f"--names: expected {len(run_dirs)} names, got {len(args.names)}")
    specs = []
    for run_dir in run_dirs:
        if not (run_dir / CONFIG).is_file():
            raise ConfigError(f"run folder {str(run_dir)!r} has no {CONFIG} (plan it with sweep, or use train)")
        check_run_folder(run_dir)
        specs.append(RunSpec.from_file(run_dir / CONFIG))
    th.set_num_threads(args.threads)
    # The locks come before the checkpoints are read, as for `train`.
    locks = [RunLock(run_dir) for run_dir in run_dirs]
    try:
        for lock in locks:
            lock.acquire()
        prepared = [prepare_run(spec, run_dir) for spec, run_dir in zip(specs, run_dirs, strict=True)]
        echo = None if args.quiet else (lambda line: print(line, flush=True))
        names = args.names or [str(run_dir) for run_dir in run_dirs]
        if echo is not None:
            echo(f"[population] {len(prepared)} runs of {specs[0].algo} on {specs[0].env}: {', '.join(names)}")
        results = train_population(prepared, names=names, echo=echo, locks=locks, compiled=args.compile)
    except RunBusyError as error:
        print(f"sb3-kreg train-population: error: {error}", file=sys.stderr)
        return EXIT_BUSY
    except ValueError as error:  # the runs cannot share a population (a ConfigError is one too)
        raise ConfigError(str(error)) from None
    finally:
        for lock in locks:
            lock.release()
    for result in results:
        if result.status in ("interrupted", "non_finite"):
            print(result.message, file=sys.stderr)
    return max(result_exit_code(result.status) for result in results)


def _load_results(args: argparse.Namespace) -> SweepResults:
    """The sweep folder's results for ``plot`` and ``report``, with ``--threshold`` applied."""
    from sb3_kreg.plotting import load_results

    try:
        results = load_results(args.root, finished_only=args.finished)
    except FileNotFoundError as error:
        raise ConfigError(str(error)) from None
    if args.threshold is not None:
        if not 0.0 <= args.threshold <= 1.0:
            raise ConfigError(f"--threshold: expected a score in [0, 1], got {args.threshold}")
        results = dataclasses.replace(results, threshold=args.threshold)
    return results


def _plot(args: argparse.Namespace) -> int:
    from sb3_kreg.figures import plot_retention
    from sb3_kreg.plotting import plot_robustness, plot_scores, plot_value_estimates

    results = _load_results(args)
    output = Path(args.output) if args.output else results.root / FIGURES
    written = [plot_scores(results, output / f"scores.{args.format}")] if results.arms else []
    if any(arm.value_estimates for arm in results.arms):
        written.append(plot_value_estimates(results, output / f"value_estimates.{args.format}"))
    if any(arm.retention for arm in results.arms):
        written.append(plot_retention(results, output / f"retention.{args.format}"))
    if results.robustness_csv is not None:
        written.append(
            plot_robustness(
                results.robustness_csv, output / f"robustness.{args.format}", f"{results.title}: score by mass scale"
            )
        )
    for path in written:
        print(f"wrote {path}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from sb3_kreg.plotting import report_markdown

    results = _load_results(args)
    figures = sorted((results.root / FIGURES).glob("*.png")) if (results.root / FIGURES).is_dir() else []
    text = report_markdown(results, figures)
    output = Path(args.output) if args.output else results.root / REPORT
    from sb3_kreg.common.atomic import atomic_write_text

    output.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(output, text)
    print(text, end="")
    print(f"\nwrote {output}")
    return 0


def _export_prior(args: argparse.Namespace) -> int:
    from sb3_kreg.export import export_prior
    from sb3_kreg.models import read_run_config

    model_path = Path(args.model)
    if not model_path.is_file():
        raise ConfigError(f"model {args.model!r} does not exist")
    settings = _eval_settings(args, model_path)
    env_id = mass_scaled_env(settings["env"])
    env_kwargs = {key: value for key, value in settings["env_kwargs"].items() if key != "mass_scale"}
    mass_scales = args.mass_scales
    if not takes_mass_scale(env_id):  # scored as the run's env is, with its kwargs
        if mass_scales is not None:
            raise ConfigError(
                f"--mass_scales: env {env_id!r} has no mass_scale kwarg; leave --mass_scales out, or "
                f"{mass_scale_advice(env_id)}"
            )
        env_id, env_kwargs, mass_scales = settings["env"], settings["env_kwargs"], []
    elif mass_scales is None:
        mass_scales = list(PRIOR_MASS_SCALES)
    elif any(scale <= 0 for scale in mass_scales):
        raise ConfigError(f"--mass_scales: expected numbers > 0, got {mass_scales}")
    provenance: dict[str, object] = {"source_model": str(model_path)}
    if args.train_command:
        provenance["train_command"] = args.train_command
    config = read_run_config(model_path)
    if config is not None:
        provenance["run_config"] = config
    best = model_path.parent / BEST
    if args.selection:
        provenance["selection"] = {"rule": args.selection}
    elif model_path.name == BEST_MODEL and best.is_file():
        provenance["selection"] = {
            "rule": "epoch with the highest score_mean (ties: score_min)",
            **json.loads(best.read_text()),
        }
    model = _open_model(model_path, settings, args.trust_pickle)
    try:
        weights, meta = export_prior(
            model,
            args.name,
            args.output,
            env_id,
            mass_scales=mass_scales,
            env_kwargs=env_kwargs,
            n_episodes=args.n_eval_episodes,
            eval_seed=settings["eval_seed"],
            score=settings["score"],
            score_kwargs=settings["score_kwargs"],
            provenance=provenance,
        )
    except (ValueError, TypeError) as error:
        raise ConfigError(str(error)) from None
    record = json.loads(meta.read_text())
    by_scale = record.get("scores_by_mass_scale") or {settings["env"]: record["scores"]}
    for where, summary in by_scale.items():
        print(
            f"{'mass_scale ' if 'scores_by_mass_scale' in record else ''}{where}: score {summary['score_mean']:.3f} "
            f"[{summary['score_min']:.3f}, {summary['score_max']:.3f}] over {args.n_eval_episodes} episodes"
        )
    print(f"wrote {weights} and {meta}")
    return 0


def _clone_prior(args: argparse.Namespace) -> int:
    from sb3_kreg.clone import clone_prior
    from sb3_kreg.config import DEMONSTRATORS
    from sb3_kreg.registry import import_registered

    check_env_id(args.env, "--env")
    name = args.controller if ":" in args.controller else args.controller.replace("-", "_")
    try:
        factory = import_registered(name, DEMONSTRATORS, "controller")
        controller = factory() if isinstance(factory, type) else factory
        weights, meta, record = clone_prior(
            controller,
            args.env,
            args.name,
            args.output,
            net_arch=args.net_arch,
            n_states=args.n_states,
            noise_std=args.noise_std,
            dagger_rounds=args.dagger_rounds,
            epochs=args.epochs,
            batch_size=args.batch_size,
            seed=args.seed,
            mass_scales=args.mass_scales,
            n_eval_episodes=args.n_eval_episodes,
            score=args.score,
            score_kwargs=_assignments(args.score_kwargs, "--score_kwargs"),
            provenance={"command": "sb3-kreg clone-prior " + " ".join(sys.argv[2:])},
        )
    except (ValueError, TypeError, ImportError) as error:
        raise ConfigError(str(error)) from None
    print(f"held-out RMS action error {record['held_out_rms_error']} on {record['n_held_out']} states")
    for mass_scale, summary in record.get("scores_by_mass_scale", {}).items():
        print(f"mass {mass_scale}: score {summary.get('score_mean')}")
    if "scores" in record:
        print(f"{args.env}: score {record['scores'].get('score_mean')}")
    print(f"wrote {weights} and {meta}")
    return 0


COMMANDS = {
    "train": _train,
    "evaluate": _evaluate,
    "export-prior": _export_prior,
    "clone-prior": _clone_prior,
    "robustness": _robustness,
    "sweep": _sweep,
    "train-population": _train_population,
    "plot": _plot,
    "report": _report,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``sb3-kreg`` command.

    :param argv: the arguments (default: ``sys.argv[1:]``).
    :return: the exit status.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["zoo"]:
        from sb3_kreg import zoo

        return zoo.main(argv[1:])
    parser = _build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_CONFIG
    try:
        trust_modules(getattr(args, "trust_modules", []))
        trust_modules(getattr(args, "gym_packages", []), "--gym_packages")  # typed by the user: trusted
        import_gym_packages(getattr(args, "gym_packages", []), "--gym_packages")
    except (ValueError, ImportError) as error:
        print(f"sb3-kreg {args.command}: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        status = COMMANDS[args.command](args)
        sys.stdout.flush()  # here, so that a reader gone away is seen (buffered output is written at exit)
        return status
    except ConfigError as error:
        print(f"sb3-kreg {args.command}: error: {error}", file=sys.stderr)
        return EXIT_CONFIG
    except BrokenPipeError:
        # The reader closed our stdout (``| head``): stop quietly; point stdout at devnull so that the
        # interpreter's final flush does not fail again.
        with contextlib.suppress(OSError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        return EXIT_BROKEN_PIPE
    except OSError as error:
        print(f"sb3-kreg {args.command}: error: {_os_error(error)}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:
        print(f"sb3-kreg {args.command}: interrupted; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
