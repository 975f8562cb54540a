"""Plain values of a config: literals, YAML, schedules, type hints, and the small checks every section uses.

Nothing here knows an algorithm, an env or a run: :mod:`sb3_kreg.config.hyperparams` and
:mod:`sb3_kreg.config.experiment` build on it.

- :func:`parse_literal`: read ``"dict(net_arch=[400, 300])"`` and other Python literals without ``eval``.
- :func:`parse_assignment`: a command-line ``key=value``.
- :func:`load_yaml`: a YAML file, read safely.
- :func:`check_value`: a value against a constructor argument's type hint (ints for floats, lists for tuples).
- :class:`LinearSchedule`: the schedule of a ``"lin_<value>"`` string.

Example:

>>> parse_literal("dict(net_arch=[400, 300], activation_fn=nn.ReLU)")
{'net_arch': [400, 300], 'activation_fn': 'nn.ReLU'}
"""

from __future__ import annotations

import ast
import difflib
import importlib
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_kreg.config.safe_yaml import YamlError, load_yaml_file, load_yaml_text

__all__ = [
    "ALLOWED_CLASSES",
    "REPLAY_BUFFER_CLASSES",
    "SCHEDULE_KEYS",
    "ConfigError",
    "LinearSchedule",
    "as_dict",
    "as_mapping",
    "check_keys",
    "check_value",
    "constructor_hints",
    "import_object",
    "integer",
    "load_yaml",
    "non_empty_str",
    "non_negative_int",
    "optional_dict",
    "parse_assignment",
    "parse_literal",
    "positive_int",
    "resolve_classes",
    "resolve_schedule",
    "schedule_start",
    "suggest",
]


class ConfigError(ValueError):
    """A bad configuration. The message names the bad value, where it came from and what was expected."""


# --- literals ------------------------------------------------------------------------------------------

#: Class names a literal may contain, by canonical spelling; ``th.``/``torch.`` prefixes are accepted too.
ALLOWED_CLASSES: dict[str, str] = {
    **{f"nn.{name}": f"torch.nn:{name}" for name in ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid")},
    **{f"th.optim.{name}": f"torch.optim:{name}" for name in ("Adam", "AdamW", "SGD", "RMSprop")},
}
_CLASS_KEYS = ("activation_fn", "optimizer_class")

#: The replay buffers ``replay_buffer_class`` may name, by rl-zoo3's spelling (SB3's own classes only).
REPLAY_BUFFER_CLASSES: dict[str, str] = {
    "ReplayBuffer": "stable_baselines3.common.buffers:ReplayBuffer",
    "DictReplayBuffer": "stable_baselines3.common.buffers:DictReplayBuffer",
    "HerReplayBuffer": "stable_baselines3.her.her_replay_buffer:HerReplayBuffer",
}


def _canonical_class_name(dotted: str) -> str | None:
    for prefix in ("torch.", "th.", ""):
        if dotted.startswith(prefix):
            rest = dotted[len(prefix) :]
            for candidate in (rest, f"th.{rest}"):
                if candidate in ALLOWED_CLASSES:
                    return candidate
    return None


def _dotted(node: ast.AST) -> str | None:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return None if base is None else f"{base}.{node.attr}"
    return None


def _literal(node: ast.AST, text: str, where: str) -> Any:
    def fail(what: str) -> ConfigError:
        return ConfigError(
            f"{where}: {what} in {text!r}: only literals (numbers, strings, True/False/None, lists, dicts), "
            f"dict(key=value, ...) and the names {sorted(ALLOWED_CLASSES)} are allowed"
        )

    if isinstance(node, ast.Constant):
        if isinstance(node.value, (bytes, complex)) or node.value is Ellipsis:
            raise fail(f"{type(node.value).__name__} constant")
        return node.value
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        operand = _literal(node.operand, text, where)
        if isinstance(operand, bool) or not isinstance(operand, (int, float)):
            raise fail("a sign before a non-number")
        return -operand if isinstance(node.op, ast.USub) else operand
    if isinstance(node, (ast.List, ast.Tuple)):
        return [_literal(element, text, where) for element in node.elts]
    if isinstance(node, ast.Dict):
        result: dict[str, Any] = {}
        for key_node, value_node in zip(node.keys, node.values, strict=True):
            if key_node is None:
                raise fail("'**' unpacking")
            key = _literal(key_node, text, where)
            if not isinstance(key, str):
                raise fail(f"non-string key {key!r}")
            result[key] = _literal(value_node, text, where)
        return result
    if isinstance(node, ast.Call):
        if not (isinstance(node.func, ast.Name) and node.func.id == "dict") or node.args:
            raise fail(f"call of {_dotted(node.func) or 'an expression'}")
        result = {}
        for keyword in node.keywords:
            if keyword.arg is None:
                raise fail("'**' unpacking")
            result[keyword.arg] = _literal(keyword.value, text, where)
        return result
    dotted = _dotted(node)
    if dotted is not None:
        canonical = _canonical_class_name(dotted)
        if canonical is None:
            raise fail(f"name {dotted!r}")
        return canonical
    raise fail(f"a {type(node).__name__} expression")


def parse_literal(text: str, where: str = "value") -> Any:
    """Parse a Python literal such as ``"dict(net_arch=[400, 300])"`` with :mod:`ast`, never evaluating it.

    Tuples become lists (YAML has no tuples); class names such as ``nn.ReLU`` become their canonical
    spelling as a string (see :data:`ALLOWED_CLASSES`), resolved only when the model is built.

    :param text: the literal.
    :param where: how to name the value in errors.
    :return: plain data (dict, list, str, int, float, bool, None).
    :raises ConfigError: on a syntax error or anything that is not a literal.
    """
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as error:
        raise ConfigError(f"{where}: cannot parse {text!r}: {error.msg}") from None
    return _literal(tree.body, text, where)


_NUMBER = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def parse_assignment(text: str, where: str = "--set") -> tuple[str, Any]:
    """Parse a command-line ``key=value``; the value is read as YAML (``0.1``, ``true``, ``[16]``, ``null``),
    as a number (``1e-3``), or as a literal (``dict(net_arch=[16])``).

    :param text: ``key=value``.
    :param where: the option, for errors.
    :return: the key and the parsed value.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"{where}: expected key=value, got {text!r}")
    raw = raw.strip()
    if raw.startswith("dict("):
        return key, parse_literal(raw, f"{where} {key}")
    if _NUMBER.match(raw):
        try:
            number = float(raw)
            return key, int(raw) if re.fullmatch(r"[+-]?\d+", raw) else number
        except ValueError as error:  # an int of more digits than Python converts
            raise ConfigError(f"{where} {key}: cannot read {raw[:40]!r}... as a number ({error})") from None
    try:
        value = load_yaml_text(raw, f"{where} {key}") if raw else ""
    except YamlError as error:
        raise ConfigError(f"{where} {key}: cannot read {raw!r} as YAML ({error})") from None
    return key, value


# --- YAML --------------------------------------------------------------------------------------------


def load_yaml(path: Path) -> Any:
    """Read a YAML file safely (bounded size, depth and aliases, no duplicate keys: :mod:`sb3_kreg.config.safe_yaml`).

    :param path: the file.
    :raises ConfigError: if it is missing, not UTF-8 text or not valid YAML (naming the line and column).
    """
    try:
        return load_yaml_file(path)
    except YamlError as error:
        raise ConfigError(str(error)) from None


def suggest(key: str, valid: Sequence[str]) -> str:
    """``"; did you mean 'x'?"`` for the closest of ``valid`` to ``key`` (empty when none is close).

    :param key: the unknown key.
    :param valid: the keys it should have been.
    """
    matches = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.6)
    return f"; did you mean {matches[0]!r}?" if matches else ""


def check_keys(mapping: Mapping[str, Any], valid: Sequence[str], where: str) -> None:
    """Refuse a key not in ``valid``, suggesting the closest.

    :param mapping: the mapping.
    :param valid: the valid keys.
    :param where: how to name the mapping in errors.
    """
    for key in mapping:
        if key not in valid:
            raise ConfigError(f"{where}: unknown key {key!r}{suggest(str(key), valid)} (valid keys: {sorted(valid)})")


def as_mapping(value: Any, where: str) -> dict[str, Any]:
    """``value`` as a dict with string keys (``None``: empty).

    :param value: the value.
    :param where: how to name it in errors.
    """
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: expected a mapping of key: value, got {type(value).__name__} {value!r}")
    for key in value:
        if not isinstance(key, str):
            raise ConfigError(f"{where}: keys must be strings, got {key!r}")
    return dict(value)


def import_object(path: str) -> Any:
    """The attribute of a ``"module:attribute"`` path, importing its module.

    :param path: e.g. ``"torch.nn:ReLU"``.
    """
    module, _, attribute = path.partition(":")
    return getattr(importlib.import_module(module), attribute)


def resolve_classes(value: Any) -> Any:
    """``value`` with the class names of :data:`ALLOWED_CLASSES` under ``activation_fn`` and
    ``optimizer_class`` keys (at any depth) replaced by the classes.

    :param value: plain data, e.g. a ``policy_kwargs`` mapping.
    """
    if isinstance(value, dict):
        return {
            key: import_object(ALLOWED_CLASSES[_canonical_class_name(item) or ""])
            if key in _CLASS_KEYS and isinstance(item, str) and _canonical_class_name(item)
            else resolve_classes(item)
            for key, item in value.items()
        }
    if isinstance(value, list):
        return [resolve_classes(item) for item in value]
    return value


# --- schedules and type hints ----------------------------------------------------------------------------


@dataclass(frozen=True)
class LinearSchedule:
    """A linear schedule from ``start`` (``progress_remaining=1``) to 0, for ``"lin_<start>"`` values.

    :param start: the initial value.
    """

    start: float

    def __call__(self, progress_remaining: float) -> float:
        """:param progress_remaining: from 1 (start of training) to 0 (end).
        :return: the value now.
        """
        return progress_remaining * self.start


_LIN = re.compile(r"^lin_([+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?)$")


#: The keys that take a schedule (``lin_<start>``, a callable) as well as a number.
SCHEDULE_KEYS = ("learning_rate", "actor_learning_rate", "kreg_coef")


def resolve_schedule(value: Any) -> Any:
    """A ``"lin_<value>"`` string as its :class:`LinearSchedule`; any other value as it is.

    :param value: a schedule argument's value (``learning_rate``, ``kreg_coef``).
    """
    if isinstance(value, str):
        match = _LIN.match(value)
        if match:
            return LinearSchedule(float(match.group(1)))
    return value


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(dict.fromkeys(_describe(arg) for arg in typing.get_args(hint)))
    if hint is type(None):
        return "null"
    if hint in (int, float, str, bool):
        return hint.__name__
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        return "a mapping"
    if origin in (list, Sequence) or hint is list:
        return "a list"
    if origin is tuple:
        return "a list [" + ", ".join(_describe(arg) for arg in typing.get_args(hint)) + "]"
    if origin is type:
        return "a class (cannot be set from a config)"
    if origin is Callable or hint is Callable:
        return "a schedule 'lin_<value>'"
    return getattr(hint, "__name__", str(hint))


class _Mismatch(Exception):
    pass


def _coerce(value: Any, hint: Any) -> Any:
    """``value`` if it fits ``hint`` (ints for floats, integral floats for ints, lists for tuples), in plain
    form; raises :class:`_Mismatch` otherwise."""
    if hint is Any:
        return value
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            try:
                return _coerce(value, arg)
            except _Mismatch:
                continue
        raise _Mismatch
    if hint is type(None):
        if value is None:
            return None
        raise _Mismatch
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise _Mismatch
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise _Mismatch
    if hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Mismatch
    if origin in (dict, Mapping) or hint in (dict, Mapping):
        if isinstance(value, str) and value.strip().startswith("dict("):
            value = parse_literal(value)
        if isinstance(value, Mapping):
            return dict(value)
        raise _Mismatch
    if origin is tuple:
        args = typing.get_args(hint)
        if isinstance(value, str) and value.strip().startswith("("):
            value = parse_literal(value)
        if isinstance(value, (list, tuple)) and len(value) == len(args):
            return [_coerce(item, arg) for item, arg in zip(value, args, strict=True)]
        raise _Mismatch
    if origin in (list, Sequence) or hint is list:
        if isinstance(value, list):
            return value
        raise _Mismatch
    if origin is Callable or hint is Callable:
        # A schedule cannot be written in YAML; "lin_<value>" names a linear one.
        if isinstance(value, str) and _LIN.match(value):
            return value
        raise _Mismatch
    raise _Mismatch


def constructor_hints(cls: type) -> dict[str, Any]:
    """Each settable constructor argument of ``cls`` and its type hint (``Any`` where the hint cannot be resolved).

    :param cls: a class (an algorithm, a callback).
    """
    import inspect

    init = cls.__init__  # type: ignore[misc]
    signature = inspect.signature(init)
    hints: dict[str, Any] = {}
    for name, parameter in signature.parameters.items():
        if name == "self" or parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD):
            continue
        annotation = init.__annotations__.get(name, Any)

        def stub() -> None: ...

        stub.__annotations__ = {"value": annotation}
        try:
            hints[name] = typing.get_type_hints(stub, globalns=init.__globals__)["value"]
        except Exception:
            hints[name] = Any
    return hints


def check_value(value: Any, hint: Any, where: str) -> Any:
    """``value`` in plain form if it fits the type hint ``hint`` (ints for floats, integral floats for ints,
    lists for tuples, ``"dict(...)"`` literals for mappings, ``"lin_<value>"`` for schedules).

    :param value: the value.
    :param hint: a constructor argument's type hint.
    :param where: how to name the value in errors.
    :raises ConfigError: naming what was expected.
    """
    try:
        return _coerce(value, hint)
    except _Mismatch:
        expected = _describe(hint)
        hint_text = ""
        if isinstance(value, str) and _NUMBER.match(value):
            hint_text = f" (YAML reads {value} as a string: write it with a dot, e.g. 1.0e-3, or as !!float {value})"
        raise ConfigError(f"{where}: expected {expected}, got {type(value).__name__} {value!r}{hint_text}") from None
    except ConfigError as error:
        raise ConfigError(f"{where}: {error}") from None
    except OverflowError:  # an int too large for a float
        raise ConfigError(f"{where}: expected {_describe(hint)}, got an int too large for a float") from None


# --- small checks ------------------------------------------------------------------------------------------


def positive_int(value: Any, where: str) -> int:
    """``value`` as an int >= 1 (an integral float is accepted).

    :param value: the value.
    :param where: how to name it in errors.
    """
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{where}: expected an int >= 1, got {type(value).__name__} {value!r}")
    return value


def non_negative_int(value: Any, where: str) -> int:
    """``value`` as an int >= 0 (an integral float is accepted).

    :param value: the value.
    :param where: how to name it in errors.
    """
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"{where}: expected an int >= 0, got {type(value).__name__} {value!r}")
    return value


def integer(value: Any, where: str) -> int:
    """``value`` if it is an int (not a bool).

    :param value: the value.
    :param where: how to name it in errors.
    """
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{where}: expected an int, got {type(value).__name__} {value!r}")
    return value


def non_empty_str(value: Any, where: str) -> str:
    """``value`` if it is a non-empty string.

    :param value: the value.
    :param where: how to name it in errors.
    """
    if not isinstance(value, str) or not value:
        raise ConfigError(f"{where}: expected a non-empty string, got {type(value).__name__} {value!r}")
    return value


def as_dict(value: Any, where: str) -> dict[str, Any]:
    """``value`` as a dict: a mapping, ``None`` (empty) or a ``"dict(...)"`` literal.

    :param value: the value.
    :param where: how to name it in errors.
    """
    if isinstance(value, str) and value.strip().startswith("dict("):
        value = parse_literal(value, where)
    return as_mapping(value, where)


def optional_dict(value: Any, where: str) -> dict[str, Any] | None:
    """``None``, or ``value`` as :func:`as_dict` reads it.

    :param value: the value.
    :param where: how to name it in errors.
    """
    return None if value is None else as_dict(value, where)


# --- numeric ranges ------------------------------------------------------------------------------------
def schedule_start(value: Any) -> float | None:
    """The start value of a ``"lin_<value>"`` schedule string, ``None`` for any other value.

    :param value: a schedule argument's value.
    """
    if isinstance(value, str):
        match = _LIN.match(value)
        if match:
            return float(match.group(1))
    return None
