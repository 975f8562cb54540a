"""Experiment files: arms (variants of one setup) × seeds under a preset budget, and their analysis sections.

- :func:`load_experiment`: read and check an experiment file (a path, or a shipped ``fig2``, ``fig3``, ...).
- :class:`Experiment`: its arms, presets, robustness (Fig. 4) and pre-registered analysis; each run's
  :class:`~sb3_kreg.config.spec.RunSpec` from :meth:`Experiment.spec`.
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_kreg.config.hyperparams import algo_class, check_env_id, check_gym_packages
from sb3_kreg.config.spec import RunSpec, load_hyperparams, make_spec, resolve_hyperparams_path
from sb3_kreg.config.values import (
    ConfigError,
    as_dict,
    as_mapping,
    check_keys,
    integer,
    load_yaml,
    non_empty_str,
    positive_int,
    suggest,
)

__all__ = [
    "ANALYSIS_KEYS",
    "ANALYSIS_METRICS",
    "ANALYSIS_ORDERS",
    "COMPARISON_KEYS",
    "EXPERIMENTS_DIR",
    "Experiment",
    "Preset",
    "check_analysis",
    "check_paper",
    "comparison_plan",
    "load_experiment",
    "resolve_experiment_path",
]

#: Shipped experiment files, ``<name>.yml`` (``fig2``, ``fig3``, ``fig4``).
EXPERIMENTS_DIR = Path(__file__).resolve().parent.parent / "experiments"


@dataclass(frozen=True)
class Preset:
    """A budget of an experiment: how many seeds, which hyperparameters change, which arms run.

    :param name: the preset's name (``paper``, ``cpu``).
    :param seeds: the seeds of each arm.
    :param hyperparams: hyperparameters applied to every arm (below the arm's own).
    :param arms: the arms run under this preset (all when the file names none).
    :param robustness: overrides of the experiment's ``robustness`` section.
    :param description: what the preset is for.
    """

    name: str
    seeds: tuple[int, ...]
    hyperparams: dict[str, Any]
    arms: tuple[str, ...]
    robustness: dict[str, Any]
    description: str = ""


EXPERIMENT_KEYS = (
    "name",
    "description",
    "algo",
    "env",
    "gym_packages",
    "hyperparams_file",
    "hyperparams",
    "threshold",
    "reference",
    "default_preset",
    "presets",
    "arms",
    "robustness",
    "analysis",
)

#: Endpoints an experiment's pre-registered ``analysis`` may name: the transfer metrics (see
#: :mod:`sb3_kreg.studies.metrics`) and the retention of the prior (:mod:`sb3_kreg.studies.retention`).
ANALYSIS_METRICS = ("mean_score", "asymptotic", "min_asymptotic", "initial", "time_to_threshold", "retention")
#: Keys of a comparison written as a mapping in an analysis's ``comparisons`` (a plain arm name is compared with
#: the reference on the analysis's own endpoints).
COMPARISON_KEYS = ("arm", "against", "primary", "secondary")
#: Keys of an experiment's ``analysis`` section.
ANALYSIS_KEYS = ("registered", "primary", "secondary", "comparisons", "test", "order", "alpha", "stages", "notes")
ANALYSIS_TESTS = ("permutation", "permutation+welch")
#: How an analysis orders its endpoints: ``fixed``, each endpoint tested only when the ones before it hold.
ANALYSIS_ORDERS = ("fixed",)
PRESET_KEYS = ("description", "seeds", "hyperparams", "arms", "robustness")
ARM_RESERVED_KEYS = ("algo", "env", "label", "paper")
PAPER_KEYS = (
    "figure",
    "threshold",
    "time_to_threshold",
    "asymptotic",
    "asymptotic_delta",
    "min_asymptotic_delta",
    "claim",
)
ROBUSTNESS_KEYS = ("arms", "mass_scales", "n_eval_episodes", "env", "env_kwargs", "select", "eval_seed")
SELECT_RULES = ("asymptotic", "min_asymptotic", "all")


@dataclass(frozen=True)
class Experiment:
    """An experiment file: arms (variants of one setup) × seeds, under a preset budget.

    Top-level keys: ``name``, ``description``, ``algo`` (default ``kreg_ddpg``), ``env``, ``gym_packages``
    (packages that register the env, imported once trusted: ``--gym_packages``), ``hyperparams_file``
    (default: the shipped ``<algo>.yml``), ``hyperparams`` (applied to every arm), ``threshold`` (for
    time-to-threshold), ``reference`` (the arm other arms are compared with), ``default_preset``,
    ``presets`` (``{name: {seeds, hyperparams, arms, robustness, description}}``), ``arms``
    (``{name: {hyperparameter: value, ..., algo?, env?, label?, paper?}}``) and ``robustness`` (Fig. 4:
    ``arms``, ``mass_scales``, ``n_eval_episodes``, ``env``, ``env_kwargs``, ``select``, ``eval_seed``), and
    ``analysis``: the analysis fixed before the first run (:data:`ANALYSIS_KEYS`: the date ``registered``, the
    ``primary`` metric, the ``secondary`` ones in testing order, the ``comparisons``: arms compared with the
    reference on those, or mappings of an ``arm``, what it is compared ``against`` and its own ``primary`` and
    ``secondary`` (:func:`comparison_plan`), the ``test``, ``order``, ``alpha``, the ``stages`` in runs per arm,
    ``notes``).
    An arm's ``paper`` holds what the paper reports for it (:data:`PAPER_KEYS`: ``figure``,
    ``time_to_threshold`` in the paper's epochs or ``never`` with the ``threshold`` it refers to,
    ``asymptotic``, ``asymptotic_delta`` and ``min_asymptotic_delta`` to the paper's reference, ``claim``),
    which ``report`` prints beside ours.

    Hyperparameters of a run, lowest priority first: the hyperparameter file's entry for the env id, the
    experiment's ``hyperparams``, the preset's ``hyperparams``, the arm's keys.
    """

    name: str
    path: Path
    description: str
    algo: str
    env: str
    hyperparams_file: Path | None
    hyperparams: dict[str, Any]
    threshold: float
    reference: str | None
    default_preset: str
    presets: dict[str, Preset]
    arms: dict[str, dict[str, Any]]
    robustness: dict[str, Any] | None
    analysis: dict[str, Any] | None = None
    gym_packages: tuple[str, ...] = ()

    def preset(self, name: str | None) -> Preset:
        """A preset by name (``None``: :attr:`default_preset`).

        :param name: the preset's name.
        """
        name = self.default_preset if name is None else name
        if name not in self.presets:
            raise ConfigError(
                f"{self.path}: unknown preset {name!r}{suggest(name, list(self.presets))} "
                f"(presets: {sorted(self.presets)})"
            )
        return self.presets[name]

    def arm_label(self, arm: str) -> str:
        """The arm's display name (its ``label``, or its name).

        :param arm: the arm.
        """
        return str(self.arms[arm].get("label", arm))

    def arm_paper(self, arm: str) -> dict[str, Any]:
        """What the paper reports for the arm (its ``paper`` mapping; empty when it has none).

        :param arm: the arm.
        """
        return dict(self.arms[arm].get("paper") or {})

    def spec(
        self,
        arm: str,
        seed: int,
        preset: str | None = None,
        overrides: Sequence[tuple[str, Mapping[str, Any]]] = (),
    ) -> RunSpec:
        """The resolved spec of one run.

        :param arm: the arm's name.
        :param seed: the seed.
        :param preset: the preset's name (``None``: the default).
        :param overrides: further ``(source, hyperparameters)`` layers above the arm's (e.g. the command line).
        """
        chosen = self.preset(preset)
        if arm not in self.arms:
            raise ConfigError(
                f"{self.path}: unknown arm {arm!r}{suggest(arm, list(self.arms))} (arms: {list(self.arms)})"
            )
        arm_keys = dict(self.arms[arm])
        algo = arm_keys.pop("algo", self.algo)
        env = check_env_id(arm_keys.pop("env", self.env), f"{self.path}: arms: {arm}: env")
        arm_keys.pop("label", None)
        arm_keys.pop("paper", None)
        hyperparams_file = self.hyperparams_file if algo == self.algo else None
        file = resolve_hyperparams_path(algo, hyperparams_file)
        layers = [
            (f"{file} ({env})", load_hyperparams(file, env)),
            (f"{self.path}: hyperparams", self.hyperparams),
            (f"{self.path}: presets: {chosen.name}: hyperparams", chosen.hyperparams),
            (f"{self.path}: arms: {arm}", arm_keys),
            *overrides,
        ]
        origin = {
            "hyperparams_file": str(file),
            "experiment": self.name,
            "experiment_file": str(self.path),
            "preset": chosen.name,
            "arm": arm,
        }
        return make_spec(algo, env, seed, layers, origin, self.gym_packages)

    def runs(self, preset: str | None = None) -> list[tuple[str, int, RunSpec]]:
        """Every run of a preset, arm by arm: ``(arm, seed, spec)``. Validates all of them.

        :param preset: the preset's name (``None``: the default).
        """
        chosen = self.preset(preset)
        return [(arm, seed, self.spec(arm, seed, chosen.name)) for arm in chosen.arms for seed in chosen.seeds]

    def robustness_settings(self, preset: str | None = None) -> dict[str, Any] | None:
        """The ``robustness`` section with the preset's overrides, ``None`` if the experiment has none.

        :param preset: the preset's name.
        """
        if self.robustness is None:
            return None
        return {**self.robustness, **self.preset(preset).robustness}


def resolve_experiment_path(name: str | os.PathLike) -> Path:
    """An experiment file: a path, or the name of a shipped one (``fig2``, ``fig3``, ``fig4``).

    :param name: a path or a name.
    """
    text = os.fspath(name)
    path = Path(text).expanduser()
    if path.is_file():
        return path.resolve()
    shipped = EXPERIMENTS_DIR / f"{text}.yml"
    if "/" not in text and shipped.is_file():
        return shipped
    names = sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.yml"))
    raise ConfigError(f"experiment {text!r} not found: expected a file or a shipped experiment {names}")


def _seeds(value: Any, where: str) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        if value < 1:
            raise ConfigError(f"{where}: expected a number of seeds >= 1 or a list of seeds, got {value!r}")
        return tuple(range(value))
    if (
        isinstance(value, list)
        and value
        and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in value)
        and len(set(value)) == len(value)
    ):
        return tuple(value)
    raise ConfigError(f"{where}: expected a number of seeds >= 1 or a list of distinct ints >= 0, got {value!r}")


def check_paper(section: Any, where: str) -> dict[str, Any]:
    """An arm's ``paper`` mapping, checked (see :data:`PAPER_KEYS`); ``where`` names it in the error."""
    section = as_mapping(section, where)
    check_keys(section, PAPER_KEYS, where)
    for key in ("figure", "claim"):
        if key in section:
            non_empty_str(section[key], f"{where}: {key}")
    if "time_to_threshold" in section:
        value = section["time_to_threshold"]
        if value != "never" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ConfigError(f"{where}: time_to_threshold: expected an epoch >= 1 or 'never', got {value!r}")
        if "threshold" not in section:
            raise ConfigError(f"{where}: time_to_threshold needs the threshold it refers to (threshold: 0.9, …)")
    bounds = {
        "threshold": (0.0, 1.0),
        "asymptotic": (0.0, 1.0),
        "asymptotic_delta": (-1.0, 1.0),
        "min_asymptotic_delta": (-1.0, 1.0),
    }
    for key, (low, high) in bounds.items():
        value = section.get(key)
        if key in section and (
            isinstance(value, bool) or not isinstance(value, (int, float)) or not low <= value <= high
        ):
            raise ConfigError(f"{where}: {key}: expected a number in [{low:g}, {high:g}], got {value!r}")
    return section


def _check_robustness(section: Any, where: str, arms: Sequence[str]) -> dict[str, Any]:
    section = as_mapping(section, where)
    check_keys(section, ROBUSTNESS_KEYS, where)
    if "arms" in section:
        if not isinstance(section["arms"], list) or not section["arms"]:
            raise ConfigError(f"{where}: arms: expected a list of arm names, got {section['arms']!r}")
        for arm in section["arms"]:
            if arm not in arms:
                raise ConfigError(f"{where}: arms: unknown arm {arm!r}{suggest(str(arm), list(arms))}")
    if "mass_scales" in section:
        scales = section["mass_scales"]
        if (
            not isinstance(scales, list)
            or not scales
            or not all(isinstance(s, (int, float)) and not isinstance(s, bool) and s > 0 for s in scales)
        ):
            raise ConfigError(f"{where}: mass_scales: expected a list of numbers > 0, got {scales!r}")
    if "n_eval_episodes" in section:
        positive_int(section["n_eval_episodes"], f"{where}: n_eval_episodes")
    if "eval_seed" in section:
        integer(section["eval_seed"], f"{where}: eval_seed")
    if "env" in section:
        check_env_id(section["env"], f"{where}: env")
    if "env_kwargs" in section:
        section["env_kwargs"] = as_dict(section["env_kwargs"], f"{where}: env_kwargs")
    if "select" in section and section["select"] not in SELECT_RULES:
        raise ConfigError(f"{where}: select: expected one of {list(SELECT_RULES)}, got {section['select']!r}")
    return section


def load_experiment(name: str | os.PathLike, gym_packages: Sequence[str] = ()) -> Experiment:
    """Read and check an experiment file (a path or a shipped name). Every run's spec is validated by
    :meth:`Experiment.runs`.

    :param name: a path, or ``fig2``, ``fig3``, ``fig4``.
    :param gym_packages: packages to import beside the file's ``gym_packages`` (the command line's), recorded
        with them in every run's spec.
    :raises ConfigError: on the first bad key or value.
    """
    path = resolve_experiment_path(name)
    where = str(path)
    data = as_mapping(load_yaml(path), where)
    check_keys(data, EXPERIMENT_KEYS, where)
    for key in ("env", "arms", "presets"):
        if key not in data:
            raise ConfigError(f"{where}: {key} is missing")
    algo = data.get("algo", "kreg_ddpg")
    algo_class(algo)
    gym_packages = check_gym_packages(
        [*check_gym_packages(data.get("gym_packages"), f"{where}: gym_packages"), *gym_packages], "--gym_packages"
    )
    env = check_env_id(data["env"], f"{where}: env")
    hyperparams_file = None
    if data.get("hyperparams_file") is not None:
        file = Path(non_empty_str(data["hyperparams_file"], f"{where}: hyperparams_file"))
        hyperparams_file = file if file.is_absolute() else (path.parent / file)
        resolve_hyperparams_path(algo, hyperparams_file)
    arms_data = as_mapping(data["arms"], f"{where}: arms")
    if not arms_data:
        raise ConfigError(f"{where}: arms is empty")
    arms = {arm: as_mapping(value, f"{where}: arms: {arm}") for arm, value in arms_data.items()}
    for arm in arms:
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", arm):
            raise ConfigError(f"{where}: arms: arm name {arm!r} must be a folder name (letters, digits, . _ -)")
        if "paper" in arms[arm]:
            arms[arm]["paper"] = check_paper(arms[arm]["paper"], f"{where}: arms: {arm}: paper")
    presets_data = as_mapping(data["presets"], f"{where}: presets")
    if not presets_data:
        raise ConfigError(f"{where}: presets is empty")
    presets = {}
    for preset_name, value in presets_data.items():
        pwhere = f"{where}: presets: {preset_name}"
        value = as_mapping(value, pwhere)
        check_keys(value, PRESET_KEYS, pwhere)
        preset_arms = value.get("arms", list(arms))
        if not isinstance(preset_arms, list) or not preset_arms:
            raise ConfigError(f"{pwhere}: arms: expected a list of arm names, got {preset_arms!r}")
        for arm in preset_arms:
            if arm not in arms:
                raise ConfigError(f"{pwhere}: arms: unknown arm {arm!r}{suggest(str(arm), list(arms))}")
        presets[preset_name] = Preset(
            name=preset_name,
            seeds=_seeds(value.get("seeds", 1), f"{pwhere}: seeds"),
            hyperparams=as_mapping(value.get("hyperparams"), f"{pwhere}: hyperparams"),
            arms=tuple(preset_arms),
            robustness=_check_robustness(value.get("robustness"), f"{pwhere}: robustness", list(arms)),
            description=str(value.get("description", "")),
        )
    default_preset = data.get("default_preset", "cpu" if "cpu" in presets else next(iter(presets)))
    if default_preset not in presets:
        raise ConfigError(f"{where}: default_preset: unknown preset {default_preset!r} (presets: {sorted(presets)})")
    threshold = data.get("threshold", 0.9)
    if isinstance(threshold, bool) or not isinstance(threshold, (int, float)) or not 0 <= threshold <= 1:
        raise ConfigError(f"{where}: threshold: expected a score in [0, 1], got {threshold!r}")
    reference = data.get("reference")
    if reference is not None and reference not in arms:
        raise ConfigError(f"{where}: reference: unknown arm {reference!r}{suggest(str(reference), list(arms))}")
    robustness = None
    if data.get("robustness") is not None:
        robustness = _check_robustness(data["robustness"], f"{where}: robustness", list(arms))
        if "arms" not in robustness:
            raise ConfigError(f"{where}: robustness: arms is missing (the arms whose policies are tested)")
    return Experiment(
        name=str(data.get("name", path.stem)),
        path=path,
        description=str(data.get("description", "")).strip(),
        algo=algo,
        env=env,
        hyperparams_file=hyperparams_file,
        hyperparams=as_mapping(data.get("hyperparams"), f"{where}: hyperparams"),
        threshold=float(threshold),
        reference=reference,
        default_preset=default_preset,
        presets=presets,
        arms=arms,
        robustness=robustness,
        analysis=check_analysis(data.get("analysis"), f"{where}: analysis", list(arms), reference),
        gym_packages=gym_packages,
    )


def _endpoints(primary: Any, secondary: Any, where: str) -> tuple[str, ...]:
    """A primary endpoint and its secondary ones, checked: known metrics, none twice, in testing order."""
    if secondary is None:
        secondary = []
    if not isinstance(secondary, list):
        raise ConfigError(f"{where}: secondary: expected a list of metrics in testing order, got {secondary!r}")
    metrics = [primary, *secondary]
    for metric in metrics:
        if not isinstance(metric, str) or metric not in ANALYSIS_METRICS:
            raise ConfigError(f"{where}: unknown metric {metric!r}{suggest(str(metric), ANALYSIS_METRICS)}")
    if len(set(metrics)) < len(metrics):
        raise ConfigError(f"{where}: a metric is tested twice in primary + secondary {metrics!r}")
    return tuple(metrics)


def comparison_plan(
    data: Mapping[str, Any], where: str, arms: Sequence[str], reference: str
) -> list[tuple[str, str, tuple[str, ...]]]:
    """The comparisons of an analysis section: ``(arm, against, endpoints in testing order)`` each.

    A comparison is an arm's name (compared with ``reference`` on the section's ``primary`` and ``secondary``) or
    a mapping of :data:`COMPARISON_KEYS`: ``arm``, ``against`` (default: the reference), and its own ``primary``
    and ``secondary`` (default: the section's). Every comparison tests the same number of endpoints.

    :param data: the ``analysis`` mapping.
    :param where: what to name in an error.
    :param arms: the experiment's arms.
    :param reference: its reference arm.
    :raises ConfigError: on an unknown arm or metric, a comparison of an arm with itself or made twice, or
        comparisons of different lengths.
    """
    comparisons = data.get("comparisons")
    if not isinstance(comparisons, list) or not comparisons:
        raise ConfigError(f"{where}: comparisons: expected a list of arms, got {comparisons!r}")
    shared: tuple[str, ...] | None = None
    plan: list[tuple[str, str, tuple[str, ...]]] = []
    for item in comparisons:
        if isinstance(item, str):
            if item == reference:
                raise ConfigError(
                    f"{where}: comparisons: {item!r} is not an arm other than the reference {reference!r}"
                )
            arm, against, own = item, reference, None
        elif isinstance(item, Mapping):
            cwhere = f"{where}: comparisons: {dict(item)!r}"
            check_keys(item, COMPARISON_KEYS, cwhere)
            if "arm" not in item:
                raise ConfigError(f"{cwhere}: arm is missing")
            arm, against = item["arm"], item.get("against", reference)
            if "secondary" in item and "primary" not in item:
                raise ConfigError(
                    f"{cwhere}: secondary without primary (its endpoints are the section's, or name both)"
                )
            own = _endpoints(item["primary"], item.get("secondary"), cwhere) if "primary" in item else None
        else:
            raise ConfigError(
                f"{where}: comparisons: expected an arm or a mapping of {list(COMPARISON_KEYS)}, got {item!r}"
            )
        if own is None:
            if shared is None:
                if data.get("primary") is None:
                    raise ConfigError(f"{where}: primary is missing (a comparison of {arm!r} uses the section's)")
                shared = _endpoints(data["primary"], data.get("secondary"), where)
            own = shared
        if not isinstance(arm, str) or arm not in arms:
            raise ConfigError(f"{where}: comparisons: {arm!r} is not an arm of the experiment {list(arms)}")
        if not isinstance(against, str) or against not in arms or against == arm:
            raise ConfigError(
                f"{where}: comparisons: {arm!r} against {against!r}: expected another arm of {list(arms)}"
            )
        if any({arm, against} == {a, b} for a, b, _ in plan):
            raise ConfigError(f"{where}: comparisons: {arm!r} against {against!r} is made twice")
        plan.append((arm, against, own))
    if len({len(endpoints) for _, _, endpoints in plan}) > 1:
        raise ConfigError(
            f"{where}: comparisons: every comparison tests the same number of endpoints, got "
            + ", ".join(f"{arm} against {against}: {list(endpoints)}" for arm, against, endpoints in plan)
        )
    return plan


def check_analysis(section: Any, where: str, arms: Sequence[str], reference: str | None) -> dict[str, Any] | None:
    """Validate a pre-registered analysis (see :class:`Experiment`; :mod:`sb3_kreg.studies.analysis` carries it out).

    :param section: the ``analysis`` mapping (``None``: none).
    :param where: what to name in an error (the file and section).
    :param arms: the experiment's arms.
    :param reference: its reference arm.
    :return: the analysis with its defaults filled in, or ``None``.
    :raises ConfigError: on a missing key, an unknown metric, arm, test or order, or a bad level or stage.
    """
    if section is None:
        return None
    data = as_mapping(section, where)
    check_keys(data, ANALYSIS_KEYS, where)
    for key in ("registered", "comparisons"):
        if key not in data:
            raise ConfigError(f"{where}: {key} is missing")
    if reference is None:
        raise ConfigError(f"{where}: needs the experiment's reference arm (the comparisons are made with it)")
    if not re.fullmatch(r"\d{4}-\d{2}-\d{2}", str(data["registered"])):
        raise ConfigError(f"{where}: registered: expected a date YYYY-MM-DD, got {data['registered']!r}")
    data["registered"] = str(data["registered"])
    if "primary" in data:
        data["secondary"] = list(_endpoints(data["primary"], data.get("secondary"), where)[1:])
    elif "secondary" in data:
        raise ConfigError(f"{where}: secondary without primary")
    order = data.get("order", "fixed")
    if order not in ANALYSIS_ORDERS:
        raise ConfigError(f"{where}: order: expected one of {list(ANALYSIS_ORDERS)}, got {order!r}")
    data["order"] = order
    comparison_plan(data, where, arms, reference)
    test = data.get("test", "permutation+welch")
    if test not in ANALYSIS_TESTS:
        raise ConfigError(f"{where}: test: expected one of {list(ANALYSIS_TESTS)}, got {test!r}")
    data["test"] = test
    alpha = data.get("alpha", 0.05)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha <= 0.5:
        raise ConfigError(f"{where}: alpha: expected a number in (0, 0.5], got {alpha!r}")
    data["alpha"] = float(alpha)
    stages = data.get("stages", [])
    if (
        not isinstance(stages, list)
        or any(isinstance(n, bool) or not isinstance(n, int) or n < 2 for n in stages)
        or stages != sorted(set(stages))
    ):
        raise ConfigError(f"{where}: stages: expected increasing runs per arm (ints >= 2), got {stages!r}")
    return data
