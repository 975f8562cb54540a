"""Configuration: zoo-style hyperparameter files, experiment files and the resolved config of one run.

The package has seven modules, each importing only those before it:

- :mod:`sb3_kreg.config.values`: plain values: :func:`parse_literal` (``"dict(net_arch=[400, 300])"`` and
  other Python literals without ``eval``), :func:`parse_assignment`, :func:`load_yaml`, schedules
  (:class:`LinearSchedule`) and the type-hint checks.
- :mod:`sb3_kreg.config.ranges`: the sane range of every numeric key (:data:`NUMERIC_RANGES`, :class:`Range`).
- :mod:`sb3_kreg.config.callbacks`: :func:`flatten_callbacks`: rl-zoo3 ``callback:`` entries as flat keys,
  and the checks of other callbacks.
- :mod:`sb3_kreg.config.hyperparams`: :func:`check_hyperparams`: the keys and types of a hyperparameter
  mapping against the algorithm's constructor and the keys the runner consumes (:data:`RUN_KEYS`); unknown
  keys are an error naming the closest valid key.
- :mod:`sb3_kreg.config.spec`: :class:`RunSpec`, everything that defines one run (algorithm, env id, seed,
  hyperparameters), written to the run folder as ``config.yml``; :func:`load_hyperparams` (the entry of a
  hyperparameter file for one env id), :func:`make_spec` (layers of hyperparameters merged and validated)
  and :func:`model_kwargs` (a spec's hyperparameters as constructor arguments).
- :mod:`sb3_kreg.config.experiment`: :class:`Experiment` and :func:`load_experiment`: an experiment file
  (arms × seeds, presets, robustness and analysis sections).
- :mod:`sb3_kreg.config.resolve`: from a command's options (plain values) to what it runs:
  :func:`~sb3_kreg.config.resolve.resolve_train` (the spec and run folder of ``train``, the main job by
  default) and :func:`~sb3_kreg.config.resolve.eval_settings` (how a saved model is scored).

Every name is importable from ``sb3_kreg.config`` itself, but for those of :mod:`sb3_kreg.config.resolve`.

YAML reads ``1e-3`` (no dot) as a string: write ``1.0e-3`` or ``!!float 1e-3``. Strings ``"dict(...)"`` are
parsed as literals (:func:`parse_literal`), never evaluated; ``nn.ReLU``-style names are allowed for
activation functions and optimizers. ``"lin_<value>"`` is a linear schedule from ``value`` to 0 for
schedule arguments (``learning_rate``, ``kreg_coef``).
"""

from pathlib import Path

from sb3_kreg.config.callbacks import (
    CALLBACK_COUNTS,
    CALLBACK_KEYS,
    DEMONSTRATION_CALLBACK,
    SCORE_CALLBACK,
    flatten_callbacks,
    sb3_callbacks_trusted,
)
from sb3_kreg.config.experiment import (
    ANALYSIS_KEYS,
    ANALYSIS_METRICS,
    ANALYSIS_ORDERS,
    ANALYSIS_TESTS,
    ARM_RESERVED_KEYS,
    EXPERIMENT_KEYS,
    EXPERIMENTS_DIR,
    PAPER_KEYS,
    PRESET_KEYS,
    ROBUSTNESS_KEYS,
    SELECT_RULES,
    Experiment,
    Preset,
    load_experiment,
    resolve_experiment_path,
)
from sb3_kreg.config.hyperparams import (
    ALGOS,
    DEMONSTRATORS,
    NOISE_TYPES,
    RESERVED_KEYS,
    RUN_DEFAULTS,
    RUN_KEYS,
    UNSUPPORTED_KEYS,
    GymPackageError,
    algo_class,
    check_env_id,
    check_gym_packages,
    check_hyperparams,
)
from sb3_kreg.config.ranges import NUMERIC_RANGES, Range
from sb3_kreg.config.spec import (
    HYPERPARAMS_DIR,
    RunSpec,
    load_hyperparams,
    make_spec,
    model_kwargs,
    resolve_hyperparams_path,
)
from sb3_kreg.config.values import (
    ALLOWED_CLASSES,
    ConfigError,
    LinearSchedule,
    load_yaml,
    parse_assignment,
    parse_literal,
)

#: The installed ``sb3_kreg`` package's folder.
PACKAGE_DIR = Path(__file__).resolve().parent.parent

__all__ = [
    "ALGOS",
    "ALLOWED_CLASSES",
    "ANALYSIS_KEYS",
    "ANALYSIS_METRICS",
    "ANALYSIS_ORDERS",
    "ANALYSIS_TESTS",
    "ARM_RESERVED_KEYS",
    "CALLBACK_COUNTS",
    "CALLBACK_KEYS",
    "DEMONSTRATION_CALLBACK",
    "DEMONSTRATORS",
    "EXPERIMENTS_DIR",
    "EXPERIMENT_KEYS",
    "HYPERPARAMS_DIR",
    "NOISE_TYPES",
    "NUMERIC_RANGES",
    "PACKAGE_DIR",
    "PAPER_KEYS",
    "PRESET_KEYS",
    "RESERVED_KEYS",
    "ROBUSTNESS_KEYS",
    "RUN_DEFAULTS",
    "RUN_KEYS",
    "SCORE_CALLBACK",
    "SELECT_RULES",
    "UNSUPPORTED_KEYS",
    "ConfigError",
    "Experiment",
    "GymPackageError",
    "LinearSchedule",
    "Preset",
    "Range",
    "RunSpec",
    "algo_class",
    "check_env_id",
    "check_gym_packages",
    "check_hyperparams",
    "flatten_callbacks",
    "load_experiment",
    "load_hyperparams",
    "load_yaml",
    "make_spec",
    "model_kwargs",
    "parse_assignment",
    "parse_literal",
    "resolve_experiment_path",
    "resolve_hyperparams_path",
    "sb3_callbacks_trusted",
]
