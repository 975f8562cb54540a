"""Fig. 4, robustness: policies scored across mass scales, every one on the same episodes at every scale.

- :func:`robustness_rows`: score models across mass scales (:func:`sb3_kreg.evaluation.robustness_curve`),
  in this process or one process per model.
- :func:`sweep_robustness`: for a sweep folder, pick the policies of its ``robustness`` arms and write
  ``<root>/robustness.csv`` (:func:`write_robustness_csv`).

:func:`sb3_kreg.studies.figures.plot_robustness` draws the CSV and :func:`sb3_kreg.studies.report.robustness_markdown`
tabulates it.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sb3_kreg.common.atomic import atomic_write_text
from sb3_kreg.config import ConfigError, check_gym_packages
from sb3_kreg.evaluation import DEFAULT_EVAL_SEED, ROBUSTNESS_MASS_SCALES
from sb3_kreg.runs.models import read_run_config
from sb3_kreg.runs.run_folder import (
    FINAL_MODEL,
    ROBUSTNESS_CSV,
    SCORES,
    is_finished,
    read_sweep_record,
    seed_folders,
)

if TYPE_CHECKING:
    from sb3_kreg.config.resolve import EvalSettings

__all__ = ["model_label", "robustness_command", "robustness_rows", "sweep_robustness", "write_robustness_csv"]

Echo = Callable[[str], None]


def _asymptotic_of(run_dir: Path, rule: str) -> float:
    from sb3_kreg.studies.metrics import asymptotic_performance, read_score_csv

    curves = read_score_csv(run_dir / SCORES)
    return asymptotic_performance(curves.min if rule == "min_asymptotic" else curves.mean)


def write_robustness_csv(path: Path, rows: Sequence[dict[str, Any]]) -> None:
    """Write robustness rows (``label, model, mass_scale, score_mean, score_min, score_max``) atomically.

    :param path: the CSV file.
    :param rows: one mapping per (model, mass scale).
    """
    buffer = io.StringIO()
    writer = csv.DictWriter(
        buffer, ["label", "model", "mass_scale", "score_mean", "score_min", "score_max"], lineterminator="\n"
    )
    writer.writeheader()
    for row in rows:
        writer.writerow(row)
    atomic_write_text(path, buffer.getvalue())


def _robustness_points(
    path: Path,
    algo: str | None,
    mass_scales: Sequence[float],
    n_eval_episodes: int,
    eval_seed: int,
    env_id: str,
    env_kwargs: dict[str, Any],
    score: str,
    score_kwargs: dict[str, Any],
    gym_packages: Sequence[str] = (),
    safe: bool = True,
) -> list[dict[str, Any]]:
    """One model's robustness curve as CSV fields (a worker of :func:`robustness_rows`), with one torch thread
    (:func:`~sb3_kreg.evaluation.one_torch_thread`, as sweeps train and evaluate)."""
    import gymnasium as gym

    from sb3_kreg import evaluation
    from sb3_kreg.runs.models import load_model

    check_gym_packages(list(gym_packages))  # a worker process registers the env again (trust is inherited)
    if safe:  # opened without unpickling, on the env's spaces
        probe_kwargs: dict[str, Any] = {**env_kwargs, **({"mass_scale": mass_scales[0]} if mass_scales else {})}
        probe = gym.make(env_id, **probe_kwargs)
        try:
            model = load_model(path, algo, observation_space=probe.observation_space, action_space=probe.action_space)
        finally:
            probe.close()
    else:
        model = load_model(path, algo, safe=False)
    with evaluation.one_torch_thread():
        points = evaluation.robustness_curve(
            model,
            mass_scales,
            n_episodes=n_eval_episodes,
            seed=eval_seed,
            env_id=env_id,
            env_kwargs=env_kwargs,
            score_fn=score,
            score_kwargs=score_kwargs,
        )
    return [point._asdict() for point in points]


def robustness_rows(
    models: Sequence[tuple[str, Path]],
    mass_scales: Sequence[float],
    n_eval_episodes: int,
    eval_seed: int,
    env_id: str,
    env_kwargs: dict[str, Any],
    score: str,
    score_kwargs: dict[str, Any],
    algo: str | None = None,
    echo: Echo | None = None,
    jobs: int = 1,
    gym_packages: Sequence[str] = (),
    safe: bool = True,
) -> list[dict[str, Any]]:
    """Score models across mass scales (:func:`sb3_kreg.evaluation.robustness_curve`), every model on the
    same episodes (seeds) at every scale.

    :param models: ``(label, model zip)`` pairs.
    :param mass_scales: the scales.
    :param n_eval_episodes: episodes per scale.
    :param eval_seed: seed of the first episode.
    :param env_id: an env id with a ``mass_scale`` kwarg.
    :param env_kwargs: its other kwargs.
    :param score: the score's name.
    :param score_kwargs: the score's kwargs.
    :param algo: the models' algorithm (default: detected per model).
    :param echo: where progress lines go.
    :param jobs: models scored at once, each in its own process (1: in this process). Every model is scored
        with one torch thread, so the rows are the same, in the same order, whatever the number.
    :param gym_packages: the packages that register ``env_id`` (imported again by each worker process).
    :param safe: open the models without unpickling anything (the default); ``False``: with SB3's full
        ``load()``, which runs whatever the zips' pickles hold (only for files you trust).
    :return: the CSV rows, model by model in the order given.
    """
    if jobs < 1:
        raise ConfigError(f"jobs: expected an integer >= 1, got {jobs}")
    labels = [label for label, _ in models]
    repeated = sorted({label for label in labels if labels.count(label) > 1})
    if repeated:  # the CSV groups rows by label: two models under one label would be merged into one policy
        clashes = "; ".join(
            f"{label!r}: " + ", ".join(str(p) for name, p in models if name == label) for label in repeated
        )
        raise ConfigError(f"robustness: every model needs its own label; repeated: {clashes}")
    settings = (
        mass_scales,
        n_eval_episodes,
        eval_seed,
        env_id,
        env_kwargs,
        score,
        score_kwargs,
        tuple(gym_packages),
        safe,
    )
    results: dict[int, list[dict[str, Any]]] = {}

    def done(index: int, points: list[dict[str, Any]]) -> None:
        results[index] = points
        if echo is not None:
            summary = ", ".join(f"{p['mass_scale']:g}: {p['score_mean']:.2f}" for p in points)
            echo(f"[robustness] {models[index][0]}: {summary}")

    if jobs == 1 or len(models) == 1:
        for index, (_, path) in enumerate(models):
            done(index, _robustness_points(path, algo, *settings))
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        context = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked torch thread pools
        with ProcessPoolExecutor(max_workers=min(jobs, len(models)), mp_context=context) as pool:
            futures = {
                pool.submit(_robustness_points, path, algo, *settings): index for index, (_, path) in enumerate(models)
            }
            for future in as_completed(futures):
                index = futures[future]
                try:
                    points = future.result()
                except Exception as error:  # stop at once: the queued models are cancelled, nothing is written
                    pool.shutdown(wait=False, cancel_futures=True)
                    label, path = models[index]
                    kind = ConfigError if isinstance(error, ConfigError) else RuntimeError
                    raise kind(f"robustness of {label!r} ({path}) failed: {error}") from error
                done(index, points)
    return [
        {"label": label, "model": str(path), **point}
        for index, (label, path) in enumerate(models)
        for point in results[index]
    ]


def sweep_robustness(root: Path, echo: Echo | None = print, jobs: int = 1) -> Path | None:
    """Fig. 4 for a sweep: pick the best finished run of each robustness arm (``select: asymptotic`` or
    ``min_asymptotic``, as the paper hand-picks one good policy), or every finished run (``select: all``),
    and score its final model across mass scales; writes ``<root>/robustness.csv``.

    :param root: the sweep folder (with a ``robustness`` section in its ``sweep.yml``).
    :param echo: where progress lines go.
    :param jobs: models scored at once (see :func:`robustness_rows`).
    :return: the CSV, or ``None`` when the sweep has no robustness section or no finished run.
    """
    record = read_sweep_record(root) or {}
    settings = record.get("robustness")
    if not settings:
        return None
    rule = settings.get("select", "asymptotic")
    chosen = []
    for arm in settings["arms"]:
        finished = [path for path in seed_folders(root / arm) if is_finished(path)]
        if not finished:
            if echo is not None:
                echo(f"[robustness] arm {arm!r} has no finished run yet: skipped")
            continue
        label = (record.get("arms") or {}).get(arm, {}).get("label", arm)
        if rule == "all":  # every finished run: the curve of the arm, not of one hand-picked policy
            chosen += [(f"{label} ({path.name})", path / FINAL_MODEL) for path in finished]
            continue
        best = max(finished, key=lambda path: _asymptotic_of(path, rule))
        chosen.append((f"{label} ({best.name})", best / FINAL_MODEL))
    if not chosen:
        return None
    first = read_run_config(chosen[0][1])
    if first is None:
        raise ConfigError(f"{chosen[0][1].parent} has no readable config.yml")
    hp = first["hyperparams"]
    env_kwargs = dict(settings.get("env_kwargs", hp.get("env_kwargs", {})))
    env_kwargs.pop("mass_scale", None)
    rows = robustness_rows(
        chosen,
        settings.get("mass_scales", list(ROBUSTNESS_MASS_SCALES)),
        settings.get("n_eval_episodes", 10),
        settings.get("eval_seed", hp.get("eval_seed", DEFAULT_EVAL_SEED)),
        settings.get("env", first["env"]),
        env_kwargs,
        hp.get("score", "bipedal"),
        hp.get("score_kwargs", {}),
        echo=echo,
        jobs=jobs,
        gym_packages=check_gym_packages(first.get("gym_packages"), f"{chosen[0][1].parent}: gym_packages"),
    )
    path = root / ROBUSTNESS_CSV
    write_robustness_csv(path, rows)
    if echo is not None:
        echo(f"[robustness] wrote {path}")
    return path


def model_label(path: Path) -> str:
    """The label of a model in a robustness curve: ``<arm label> (seed-<k>)`` for the final model of a sweep's
    run (the label the sweep's own curve uses, so the runs of an arm are averaged; the arm's folder name
    outside a sweep), ``<run>/epoch-<k>`` for a checkpoint, else the file's stem.

    :param path: the model zip.
    """
    run_dir = path.resolve().parent
    if path.name == FINAL_MODEL and run_dir.name.startswith("seed-"):
        arm = run_dir.parent.name
        record = read_sweep_record(run_dir.parent.parent)
        if record is not None:
            arm = str(record["arms"].get(arm, {}).get("label", arm))
        return f"{arm} ({run_dir.name})"
    if path.name == "model.zip" and path.parent.parent.name == "checkpoints":
        return f"{path.parent.parent.parent.name}/{path.parent.name}"
    return path.stem


def robustness_command(
    models: Sequence[Path],
    settings: Sequence[EvalSettings],
    output: Path,
    *,
    labels: Sequence[str] | None = None,
    mass_scales: Sequence[float] = ROBUSTNESS_MASS_SCALES,
    n_eval_episodes: int = 10,
    jobs: int = 1,
    algo: str | None = None,
    trust_pickle: bool = False,
) -> int:
    """``sb3-kreg robustness``: score models across mass scales and write ``robustness.csv``, its figure and
    its Markdown table into ``output``.

    :param models: the model zips.
    :param settings: each model's env, score and seed (:func:`sb3_kreg.config.resolve.eval_settings`); the
        first model's are used for all, at every mass scale.
    :param output: the folder written into.
    :param labels: one label per model (default: :func:`model_label`).
    :param mass_scales: the mass scales, > 0.
    :param n_eval_episodes: episodes per model and scale.
    :param jobs: models scored at once, >= 1.
    :param algo: the models' algorithm (default: detected per model).
    :param trust_pickle: open the models with SB3's full ``load()`` (trusted files only).
    :return: the exit status, 0.
    :raises ConfigError: for a bad count of labels, jobs, scales, or an env without a ``mass_scale`` kwarg.
    """
    from sb3_kreg.evaluation_defaults import mass_scale_advice, mass_scaled_env, takes_mass_scale
    from sb3_kreg.studies.figures import plot_robustness
    from sb3_kreg.studies.report import robustness_markdown

    if labels is not None and len(labels) != len(models):
        raise ConfigError(f"--labels: {len(labels)} labels for {len(models)} models")
    if jobs < 1:
        raise ConfigError(f"--jobs: expected an integer >= 1, got {jobs}")
    if any(scale <= 0 for scale in mass_scales):
        raise ConfigError(f"--mass_scales: expected numbers > 0, got {list(mass_scales)}")
    for setting in settings:
        if not takes_mass_scale(mass_scaled_env(setting.env)):
            raise ConfigError(
                f"robustness scores models across masses, and env {setting.env!r} has no mass_scale kwarg "
                f"({mass_scale_advice(mass_scaled_env(setting.env))})"
            )
    first = settings[0]
    env_kwargs = dict(first.env_kwargs)
    env_kwargs.pop("mass_scale", None)
    rows = robustness_rows(
        list(zip(labels or [model_label(path) for path in models], models, strict=True)),
        mass_scales,
        n_eval_episodes,
        first.eval_seed,
        first.env,
        env_kwargs,
        first.score,
        first.score_kwargs,
        algo=algo,
        echo=print,
        jobs=jobs,
        gym_packages=first.gym_packages,
        safe=not trust_pickle,
    )
    output.mkdir(parents=True, exist_ok=True)
    csv_path = output / ROBUSTNESS_CSV
    write_robustness_csv(csv_path, rows)
    figure = plot_robustness(csv_path, csv_path.with_suffix(".png"), "score by mass scale")
    table = csv_path.with_suffix(".md")
    atomic_write_text(table, "\n".join(robustness_markdown(csv_path)) + "\n")
    print(f"wrote {csv_path}, {figure} and {table}")
    return 0
