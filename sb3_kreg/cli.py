"""The ``sb3-kreg`` command (also ``python -m sb3_kreg``).

Commands:

- ``train``: one run into a run folder (see :mod:`sb3_kreg.runs.runner`); resumes a started one. With no
  arguments: the main job, the paper's Fig. 2 transfer (half-mass walker, shipped prior
  ``walker-original-mass``, λ = 0.1) with the CPU preset's budget.
- ``evaluate``: the score of a saved model.
- ``robustness``: Fig. 4's curve (score by mass scale) for one or more saved models.
- ``sweep``: an experiment file's runs (arms × seeds), in parallel here or on a Ray cluster; resumable.
- ``plot``: a sweep's figures; ``report``: its Markdown table of transfer metrics; ``collect``: its small result
  files copied into a results folder to commit; ``restore``: a results folder's finished runs put back into a
  sweep folder, so that the sweep trains only the rest.
- ``zoo``: an rl-zoo3 script (``train``, ``enjoy``, ``record_video``, ...) with our algorithms registered
  (see :mod:`sb3_kreg.zoo`).

Exit status (:mod:`sb3_kreg.runs.exit_codes`): 0 success, 1 a sweep with failed runs, 2 a bad command line or
config (nothing written), 3 training stopped on a non-finite value, 74 a file cannot be written or read, 75 the
run is busy in another process, 130 interrupted.

Option names are the config keys (``--kreg_coef``, ``--prior``, ``--mass_scale``, ``--n_timesteps``); the
dashed spellings (``--kreg-coef``) work too.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_kreg.config import ALGOS, EXPERIMENTS_DIR, ConfigError
from sb3_kreg.config.resolve import (
    DEFAULT_ROOT,
    EvalSettings,
    assignments,
    command_line_overrides,
    eval_settings,
    resolve_train,
)
from sb3_kreg.evaluation_defaults import ROBUSTNESS_MASS_SCALES
from sb3_kreg.registry import trust_command_line
from sb3_kreg.runs.exit_codes import (
    EXIT_BROKEN_PIPE,
    EXIT_CONFIG,
    EXIT_INTERRUPTED,
    EXIT_IO,
    EXIT_OK,
    os_error_message,
)

__all__ = ["main"]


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
    text = "hyperparameter file (default: shipped <algo>.yml)"
    group.add_argument("--hyperparams", "-conf", "--conf-file", metavar="FILE", help=text)
    group.add_argument("--set", nargs="+", metavar="KEY=VALUE", default=[], help="override hyperparameters")
    text = "rl-zoo3's spelling of --set (KEY:VALUE or KEY=VALUE)"
    group.add_argument("-params", dest="params", nargs="+", metavar="KEY:VALUE", default=[], help=text)
    text = "score every N steps: rl-zoo3's spelling of --set epoch_steps=N"
    group.add_argument(*_flag("eval_freq"), type=int, metavar="N", help=text)
    group.add_argument("--device", help="torch device of the model (cpu, cuda, auto): --set device=DEVICE")
    text = "refused: the TensorBoard log is <run folder>/tb (choose --run_dir or --root)"
    group.add_argument("-tb", "--tensorboard-log", dest="tensorboard_log", metavar="DIR", help=text)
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
    text = (
        "run an rl-zoo3 script with kreg_ddpg, kreg_td3 and kreg_sac registered: zoo train|enjoy|record_video|... ARGS"
    )
    commands.add_parser("zoo", help=text, add_help=False)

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
    _mass_scales(robustness, "mass scales (default 0.5, 0.6, ..., 1.5)", list(ROBUSTNESS_MASS_SCALES))
    robustness.add_argument("--output", default="robustness", help="folder of robustness.csv/.png/.md")
    text = "models scored at once, one process and torch thread each (default 1)"
    robustness.add_argument("--jobs", type=int, default=1, help=text)

    text = "write a model's actor weights and provenance as a prior file (<name>.pth/.json)"
    export = commands.add_parser("export-prior", help=text)
    export.add_argument("model", help="a model zip (e.g. <run>/best_model.zip)")
    export.add_argument("--name", required=True, help="the prior's name (file stem)")
    export.add_argument("--output", default=".", help="folder to write into (ship: sb3_kreg/priors)")
    _add_eval_args(export)
    text = "masses to score it on (default 1.0 0.5 for envs with a mass_scale kwarg; others are scored as they are)"
    _mass_scales(export, text)
    export.add_argument(*_flag("train_command"), help="the command that trained it, for the record")
    text = "how this model was picked, for the record (default for a run's best_model.zip: its best epoch)"
    export.add_argument("--selection", help=text)

    from sb3_kreg.studies.sweep_local import DEFAULT_POPULATION_SIZE

    sweep = commands.add_parser("sweep", help="run an experiment file's runs (arms × seeds), resumable")
    shipped = ", ".join(sorted(path.stem for path in EXPERIMENTS_DIR.glob("*.yml")))
    sweep.add_argument("experiment", help=f"a shipped experiment ({shipped}) or an experiment file")
    sweep.add_argument("--preset", help="the preset (default: the experiment's default_preset, cpu)")
    sweep.add_argument("--root", help="the sweep folder (default runs/<experiment>-<preset>)")
    sweep.add_argument("--jobs", type=int, default=None, help="runs at a time (default: CPUs, at most the runs)")
    text = "local processes, Ray, or local processes that each train a population of runs"
    sweep.add_argument("--backend", choices=("local", "ray", "population"), default="local", help=text)
    text = f"runs per population (--backend population; default {DEFAULT_POPULATION_SIZE})"
    sweep.add_argument("--population-size", type=int, default=None, help=text)
    text = "compile each population's update (--backend population; faster, a few seconds of compiling)"
    sweep.add_argument("--compile", action="store_true", help=text)
    sweep.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    sweep.add_argument("--arms", nargs="+", help="run only these arms (any arm of the experiment)")
    sweep.add_argument("--seeds", nargs="+", type=int, help="run these seeds instead of the preset's")
    sweep.add_argument("--list", action="store_true", help="list the runs and their state; run nothing")
    text = (
        "be done within this time (2h50m, 170m, 90s, 3600): start no run expected to end after it (from the "
        "times of finished runs), stop those still going at it as Ctrl-C does; rerun to go on"
    )
    sweep.add_argument("--time-limit", metavar="DURATION", help=text)
    text = (
        "with --time-limit: start runs whenever time is left, also those expected to end after it (they stop at "
        "it with their last checkpoint and resume on the next sweep)"
    )
    sweep.add_argument("--use-all-time", action="store_true", help=text)

    text = "train planned run folders (same env and shapes) as one population"
    population = commands.add_parser("train-population", help=text)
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
        command.add_argument(
            "--seeds",
            type=int,
            nargs="+",
            metavar="SEED",
            help="only the runs of these seeds (default: all), e.g. one look of a staged study",
        )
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
    _mass_scales(clone, "masses to score on (default 1.0 and 0.5; an env without a mass_scale kwarg is scored once)")
    clone.add_argument(*_flag("n_eval_episodes"), type=int, default=10, help="episodes per mass (default 10)")
    clone.add_argument("--score", help="score name (default: the env's, bipedal for walkers; e.g. success)")
    clone.add_argument(*_flag("score_kwargs"), nargs="+", metavar="KEY=VALUE", help="score kwargs")
    text = "copy a sweep's small result files (scores, configs, training logs) into a results folder to commit"
    collect = commands.add_parser("collect", help=text)
    collect.add_argument("runs_dir", metavar="RUNS_DIR", help="the sweep folder (e.g. runs/fig2-cpu)")
    collect.add_argument("results_dir", metavar="RESULTS_DIR", help="the results folder (e.g. results/fig2-cpu)")
    collect.add_argument(
        "--finished",
        action="store_true",
        help="only the finished runs' files (of the others only config.yml), to commit a study's runs as they finish",
    )
    text = "put a results folder's finished runs back into a sweep folder, so that the sweep trains only the rest"
    restore = commands.add_parser("restore", help=text)
    restore.add_argument("results_dir", metavar="RESULTS_DIR", help="the results folder (e.g. results/fig2-cpu)")
    restore.add_argument("runs_dir", metavar="RUNS_DIR", help="the sweep folder (e.g. runs/fig2-cpu)")
    packages = (
        "import these packages first, to register their envs (e.g. gymnasium_robotics); a run records them, and "
        "its resume needs them named again"
    )
    trust = (
        "let config files name score functions and demonstrators of your own module as 'MODULE:attribute' "
        "(imported and called: trust only your own code); repeatable"
    )
    for command in (train, evaluate, robustness, export, sweep, clone, population):
        command.add_argument(*_flag("gym_packages"), nargs="+", default=[], metavar="PACKAGE", help=packages)
        command.add_argument(
            *_flag("trust_module"), dest="trust_modules", action="append", default=[], metavar="MODULE", help=trust
        )
    return parser


def _mass_scales(parser: argparse.ArgumentParser, text: str, default: list[float] | None = None) -> None:
    parser.add_argument(*_flag("mass_scales"), nargs="+", type=float, default=default, help=text)


def _add_eval_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(*_flag("algo"), choices=sorted(ALGOS), help="the models' algorithm (default: detected)")
    text = (
        "open the model with SB3's full load(), which unpickles the zip's data: a zip can then run any code on "
        "your machine; only for files you trust (default: opened without unpickling anything, for prediction)"
    )
    parser.add_argument(*_flag("trust_pickle"), action="store_true", help=text)
    parser.add_argument("--env", help="env id (default: the run's, from its config.yml)")
    parser.add_argument(*_flag("env_kwargs"), nargs="+", metavar="KEY=VALUE", help="env kwargs")
    parser.add_argument(*_flag("n_eval_episodes"), type=int, default=10, help="episodes (default 10)")
    parser.add_argument(*_flag("eval_seed"), type=int, help="seed of the first episode (default: the run's)")
    parser.add_argument("--score", help="score name (default: the run's; bipedal for walkers)")
    parser.add_argument(*_flag("score_kwargs"), nargs="+", metavar="KEY=VALUE", help="score kwargs")


# --- dispatch: each command's options, as plain values, to the function that runs it ---------------------


def _pick(args: argparse.Namespace, *names: str) -> dict[str, Any]:
    """The options ``names`` as keyword arguments (the command function's parameters of those names)."""
    return {name: getattr(args, name) for name in names}


def _train(args: argparse.Namespace) -> int:
    from sb3_kreg.runs.runner import train_command

    names = ("params", "eval_freq", "device", "env_kwargs", "mass_scale", "prior", "kreg_coef", "n_timesteps")
    overrides = command_line_overrides(set_values=args.set, **_pick(args, *names, "tensorboard_log"))
    target = resolve_train(
        overrides,
        root=Path(args.root),
        run_dir=Path(args.run_dir) if args.run_dir else None,
        **_pick(args, "config", "experiment", "arm", "preset", "algo", "env", "hyperparams", "seed", "gym_packages"),
    )
    options = _pick(args, "name", "threads", "quiet", "resume", "dry_run")
    return train_command(target.spec, target.run_dir, title=target.main_job, **options)


def _model(text: str) -> Path:
    if not Path(text).is_file():
        raise ConfigError(f"model {text!r} does not exist")
    return Path(text)


def _eval_settings(args: argparse.Namespace, model: Path, mass_scale: float | None = None) -> EvalSettings:
    from sb3_kreg.runs.models import read_run_config

    env_kwargs = assignments(args.env_kwargs, "--env_kwargs")
    if mass_scale is not None:
        env_kwargs["mass_scale"] = mass_scale
    score_kwargs = assignments(args.score_kwargs, "--score_kwargs")
    options = _pick(args, "algo", "env", "score", "eval_seed", "n_eval_episodes", "gym_packages")
    return eval_settings(read_run_config(model), model, env_kwargs=env_kwargs, score_kwargs=score_kwargs, **options)


def _evaluate(args: argparse.Namespace) -> int:
    from sb3_kreg.commands import evaluate_command

    model = _model(args.model)
    settings = _eval_settings(args, model, args.mass_scale)
    return evaluate_command(model, settings, args.n_eval_episodes, args.trust_pickle, args.json)


def _robustness(args: argparse.Namespace) -> int:
    from sb3_kreg.studies.robustness import robustness_command

    models = [_model(str(Path(text))) for text in args.models]
    settings = [_eval_settings(args, model) for model in models]
    options = _pick(args, "labels", "mass_scales", "n_eval_episodes", "jobs", "algo", "trust_pickle")
    return robustness_command(models, settings, Path(args.output), **options)


def _export_prior(args: argparse.Namespace) -> int:
    from sb3_kreg.priors.export import export_command

    model = _model(args.model)
    options = _pick(args, "mass_scales", "train_command", "selection", "trust_pickle")
    settings = _eval_settings(args, model)
    return export_command(model, settings, args.name, args.output, n_episodes=args.n_eval_episodes, **options)


def _clone_prior(args: argparse.Namespace) -> int:
    from sb3_kreg.priors.clone import clone_command

    return clone_command(
        args.controller,
        args.env,
        args.name,
        args.output,
        command="sb3-kreg clone-prior " + " ".join(sys.argv[2:]),
        score_kwargs=assignments(args.score_kwargs, "--score_kwargs"),
        **_pick(args, "net_arch", "n_states", "noise_std", "dagger_rounds", "epochs", "batch_size", "seed"),
        **_pick(args, "mass_scales", "n_eval_episodes", "score"),
    )


def _sweep(args: argparse.Namespace) -> int:
    from sb3_kreg.studies.sweep import sweep_command

    return sweep_command(
        args.experiment,
        root=Path(args.root) if args.root else None,
        compiled=args.compile,
        list_only=args.list,
        time_limit=args.time_limit,
        use_all_time=args.use_all_time,
        **_pick(args, "preset", "jobs", "backend", "population_size", "address", "arms", "seeds", "gym_packages"),
    )


def _train_population(args: argparse.Namespace) -> int:
    from sb3_kreg.population.trainer import population_command

    run_dirs = [Path(run_dir) for run_dir in args.run_dirs]
    return population_command(run_dirs, compiled=args.compile, **_pick(args, "names", "threads", "quiet"))


def _plot(args: argparse.Namespace) -> int:
    from sb3_kreg.studies.figures import plot_command

    return plot_command(args.root, args.output, args.format, args.threshold, args.finished, args.seeds)


def _report(args: argparse.Namespace) -> int:
    from sb3_kreg.studies.report import report_command

    return report_command(args.root, args.output, args.threshold, args.finished, args.seeds)


def _restore(args: argparse.Namespace) -> int:
    from sb3_kreg.studies.collect import restore_results

    summary = restore_results(Path(args.results_dir), Path(args.runs_dir))
    n = len(summary.restored)
    print(f"restored {n} finished run{'' if n == 1 else 's'} into {args.runs_dir} (no models or checkpoints)")
    if summary.kept:
        print(f"left {len(summary.kept)} finished run folder(s) already there as they were: {_names(summary.kept)}")
    if summary.resuming:
        print(
            f"left {len(summary.resuming)} unfinished run folder(s) with progress of their own as they were (they "
            f"resume, and a later collect replaces the committed runs with theirs): {_names(summary.resuming)}"
        )
    if summary.other_config:
        print(
            f"left {len(summary.other_config)} run folder(s) that the sweep planned with another config than the "
            f"results' runs as they were (the sweep trains them): {_names(summary.other_config)}"
        )
    if summary.unfinished:
        print(
            f"not restored: {len(summary.unfinished)} unfinished run(s), which the sweep trains from the start: "
            f"{_names(summary.unfinished)}"
        )
    return 0


def _names(paths: Sequence[Path], shown: int = 6) -> str:
    names = ", ".join(f"{path.parent.name}/{path.name}" for path in paths[:shown])
    return names + (f" and {len(paths) - shown} more" if len(paths) > shown else "")


def _collect(args: argparse.Namespace) -> int:
    from sb3_kreg.studies.collect import collect_results

    n_runs = collect_results(Path(args.runs_dir), Path(args.results_dir), finished_only=args.finished)
    finished = "finished " if args.finished else ""
    print(f"collected {n_runs} {finished}run folder{'' if n_runs == 1 else 's'} into {args.results_dir}")
    return EXIT_OK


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
    "collect": _collect,
    "restore": _restore,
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
        trust_command_line(getattr(args, "trust_modules", []), getattr(args, "gym_packages", []))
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
        print(f"sb3-kreg {args.command}: error: {os_error_message(error)}", file=sys.stderr)
        return EXIT_IO
    except KeyboardInterrupt:
        print(f"sb3-kreg {args.command}: interrupted; run the same command again to resume", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
