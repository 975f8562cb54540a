"""What a config file may name: registered names, and modules the user trusts on the command line.

A hyperparameter or experiment file (or a run's ``config.yml``) can name a score function or a demonstrator.
Such a name is looked up in a registry of this package's own (``bipedal``, ``bipedal_heuristic``, ...). A
``"module:attribute"`` path is imported only when its top-level module was trusted explicitly: by
``--trust-module NAME`` on the command line, or :func:`trust_modules` in Python. Anything else is refused
before it is imported, so a config from someone else cannot run code (``subprocess:Popen``, ``os:system``).

A hyperparameter file's ``callback:`` entries (rl-zoo3's key) name callback classes by dotted path, as
rl-zoo3 does: this package's and SB3's are registered (:data:`CALLBACKS`); any other is refused unless its
top-level module is trusted the same way (:func:`check_callback`, :func:`import_callback`).

A controller (``obs -> action`` of one observation, such as ``BipedalHeuristic``) is named the same way:
registered in :data:`CONTROLLERS` (``bipedal-heuristic``) or a trusted ``"module:attribute"``; a config names
one as a ``demonstrator``, as an action-space ``prior`` (:func:`controller_name`, :func:`make_controller`) and
``sb3-kreg clone-prior`` takes one.

A config's ``gym_packages`` (packages imported to register their envs, as rl-zoo3's ``--gym-packages``) are
imported only when trusted the same way (:func:`import_gym_packages`); ``--gym_packages NAME`` on the command
line trusts and imports them.

Trusted modules are also handed to child processes (a sweep's local runs) through the environment
variable :data:`TRUST_ENV`.
"""

from __future__ import annotations

import importlib
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = [
    "CALLBACKS",
    "CONTROLLERS",
    "TRUST_ENV",
    "check_callback",
    "check_registered",
    "controller_name",
    "import_callback",
    "import_gym_packages",
    "import_registered",
    "make_controller",
    "trust_command_line",
    "trust_modules",
    "trusted_modules",
]

#: Environment variable holding the trusted top-level modules, comma-separated.
TRUST_ENV = "SB3_KREG_TRUST_MODULES"

_SB3_CALLBACKS = "stable_baselines3.common.callbacks"
#: Callbacks a config's ``callback:`` may name without ``--trust-module``: dotted path (rl-zoo3's spelling)
#: to ``module:attribute``. SB3's are those that can be built from plain keyword arguments.
CALLBACKS: dict[str, str] = {
    "sb3_kreg.callbacks.ScoreCallback": "sb3_kreg.callbacks:ScoreCallback",
    "sb3_kreg.callbacks.DemonstrationCallback": "sb3_kreg.callbacks:DemonstrationCallback",
    **{
        f"{_SB3_CALLBACKS}.{name}": f"{_SB3_CALLBACKS}:{name}"
        for name in ("CheckpointCallback", "LogEveryNTimesteps", "ProgressBarCallback", "StopTrainingOnMaxEpisodes")
    },
}


#: Controllers a config may name without ``--trust-module``, spelled with ``-`` or ``_``: name to
#: ``module:attribute`` (a class is instantiated without arguments).
CONTROLLERS: dict[str, str] = {"bipedal-heuristic": "sb3_kreg.priors.demonstrations:BipedalHeuristic"}

_MODULE_ATTRIBUTE = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*:[A-Za-z_]\w*")


def _valid_module(name: str) -> bool:
    return bool(name) and all(part.isidentifier() for part in name.split("."))


def trusted_modules() -> tuple[str, ...]:
    """The top-level modules whose ``module:attribute`` paths a config may name."""
    raw = os.environ.get(TRUST_ENV, "")
    return tuple(sorted({name.strip() for name in raw.split(",") if _valid_module(name.strip())}))


def trust_modules(names: Iterable[str], where: str = "--trust-module") -> None:
    """Trust more top-level modules for this process and the processes it starts.

    :param names: module names, e.g. ``["my_scores"]``; a dotted name trusts its top-level package.
    :param where: how to name them in errors.
    :raises ValueError: for a name that is not a Python module name.
    """
    names = list(names)
    for name in names:
        if not isinstance(name, str) or not _valid_module(name):
            raise ValueError(f"{where}: expected a Python module name, got {name!r}")
    tops = set(trusted_modules()) | {name.split(".")[0] for name in names}
    os.environ[TRUST_ENV] = ",".join(sorted(tops))


def import_registered(value: str, registry: Mapping[str, str], what: str) -> Any:
    """The object a config names: a registered name, or a ``module:attribute`` path of a trusted module.

    :param value: the config's value.
    :param registry: names to ``module:attribute`` paths of this package.
    :param what: what it is, for errors (``"score"``, ``"demonstrator"``).
    :raises ValueError: for an unknown name, or a path whose module is not trusted (nothing is imported).
    :raises ImportError: if a trusted path cannot be imported (or has no such attribute).
    """
    check_registered(value, registry, what)
    path = registry.get(value, value)
    module_name, _, attribute = path.partition(":")
    module = importlib.import_module(module_name)
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise ImportError(f"{what} {value!r}: module {module_name!r} has no attribute {attribute!r}") from None


def check_registered(value: str, registry: Mapping[str, str], what: str) -> None:
    """Check what :func:`import_registered` would do, without importing anything.

    :param value: the config's value.
    :param registry: names to ``module:attribute`` paths of this package.
    :param what: what it is, for errors.
    :raises ValueError: for an unknown name, or a path whose module is not trusted.
    """
    if value in registry or value in registry.values():
        return
    if ":" not in value:
        raise ValueError(f"unknown {what} {value!r}: expected one of {sorted(registry)} or 'module:attribute'")
    top = value.partition(":")[0].split(".")[0]
    if top not in trusted_modules():
        raise ValueError(
            f"{what} {value!r} names module {value.partition(':')[0]!r}, which is not trusted: a config may name "
            f"the registered {what}s {sorted(registry)}, or a 'module:attribute' of your own module if you trust "
            f"it on the command line (--trust-module {top})"
        )


def _callback_path(name: str) -> str:
    """``"pkg.module.Class"`` as ``"pkg.module:Class"`` (a ``module:attribute`` path is kept)."""
    if name in CALLBACKS:
        return CALLBACKS[name]
    if ":" in name or "." not in name:
        return name
    module, _, attribute = name.rpartition(".")
    return f"{module}:{attribute}"


def check_callback(name: str) -> None:
    """Check that a ``callback:`` entry may be imported: a registered callback (:data:`CALLBACKS`) or a
    class of a trusted module. Nothing is imported.

    :param name: the dotted path, e.g. ``"sb3_kreg.callbacks.ScoreCallback"``.
    :raises ValueError: for a malformed name, or one whose module is not trusted.
    """
    if not isinstance(name, str) or not all(part.isidentifier() for part in name.replace(":", ".").split(".")):
        raise ValueError(f"callback: expected a dotted class path such as {sorted(CALLBACKS)[0]!r}, got {name!r}")
    check_registered(_callback_path(name), CALLBACKS, "callback")


def import_callback(name: str) -> Any:
    """The callback class a ``callback:`` entry names (after :func:`check_callback`).

    :param name: the dotted path.
    :raises ValueError: as :func:`check_callback`.
    :raises ImportError: if a trusted path cannot be imported.
    """
    check_callback(name)
    return import_registered(_callback_path(name), CALLBACKS, "callback")


def controller_name(value: object) -> str | None:
    """The controller a config value names, or None when it names none (a prior file, a shipped prior).

    :param value: the config's value, e.g. ``"bipedal_heuristic"`` or ``"my_pkg.control:Pid"``.
    :return: a registered name in its :data:`CONTROLLERS` spelling (``"bipedal-heuristic"``), or the
        ``"module:attribute"`` path as given (whether its module is trusted is checked by :func:`make_controller`).
    """
    if not isinstance(value, str):
        return None
    if value.replace("_", "-") in CONTROLLERS:
        return value.replace("_", "-")
    return value if _MODULE_ATTRIBUTE.fullmatch(value) else None


def make_controller(value: str, what: str = "controller") -> Any:
    """A fresh controller that a config names (:func:`controller_name`); a class is instantiated without arguments.

    :param value: a registered controller name or a ``"module:attribute"`` path of a trusted module.
    :param what: what it is, for errors (``"prior"``).
    :raises ValueError: for an unknown name, or a path whose module is not trusted (nothing is imported).
    :raises ImportError: if a trusted path cannot be imported.
    :raises TypeError: if what it names is not callable.
    """
    name = controller_name(value) or value
    factory = import_registered(name, CONTROLLERS, what)
    controller = factory() if isinstance(factory, type) else factory
    if not callable(controller):
        raise TypeError(f"{what} {value!r} is not a controller (a callable obs -> action): {type(controller).__name__}")
    return controller


def import_gym_packages(names: Iterable[Any], where: str = "gym_packages") -> tuple[str, ...]:
    """Import the packages that register a config's envs (rl-zoo3's ``--gym-packages``), each only once its
    top-level module is trusted (:func:`trust_modules`; ``--gym_packages`` on the command line trusts them).

    :param names: module names, e.g. ``["gymnasium_robotics"]``.
    :param where: how to name them in errors.
    :return: the names, in order, without repeats.
    :raises ValueError: for a name that is not a module name, or an untrusted one (nothing is imported then).
    :raises ImportError: if a trusted package cannot be imported.
    """
    if isinstance(names, str):
        raise ValueError(f"{where}: expected a list of Python module names, got the string {names!r}")
    checked: list[str] = []
    for name in names:
        if not isinstance(name, str) or not _valid_module(name):
            raise ValueError(f"{where}: expected a Python module name such as 'gymnasium_robotics', got {name!r}")
        if name not in checked:
            checked.append(name)
    untrusted = [name for name in checked if name.split(".")[0] not in trusted_modules()]
    if untrusted:
        flags = " ".join(untrusted)
        raise ValueError(
            f"{where}: {untrusted} would be imported to register envs, and importing a package runs its code: a "
            f"config may name packages that the command line trusts; pass --gym_packages {flags} (or "
            f"--trust-module {flags})"
        )
    for name in checked:
        try:
            importlib.import_module(name)
        except Exception as error:  # an import can fail any way its code can
            raise ImportError(
                f"{where}: cannot import {name!r} ({type(error).__name__}: {error}); install the package that "
                "registers the env"
            ) from None
    return tuple(checked)


def trust_command_line(modules: Sequence[str], gym_packages: Sequence[str]) -> None:
    """Trust what a command line names, then import its gym packages: ``--trust-module`` modules, and the
    ``--gym_packages`` packages (typed by the user, so trusted too).

    :param modules: the ``--trust-module`` names.
    :param gym_packages: the ``--gym_packages`` names.
    :raises ValueError: for a name that is not a module name.
    :raises ImportError: if a package cannot be imported.
    """
    trust_modules(modules)
    trust_modules(gym_packages, "--gym_packages")
    import_gym_packages(gym_packages, "--gym_packages")
