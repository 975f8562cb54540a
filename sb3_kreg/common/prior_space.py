"""What a prior records about the spaces it was trained on, read without unpickling anything.

:class:`SpaceSummary` is read from an SB3 zip's JSON ``data`` or from a ``.pth`` prior's sidecar, and written
to the sidecar by :func:`space_records`.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_kreg.common.untrusted_file import json_type, short_repr

_MAX_DIMS = 32
_MAX_KEYS = 64  # keys of a Dict space a sidecar may record
_MAX_DEPTH = 4  # Dict spaces nested in a sidecar's record


@dataclass(frozen=True)
class SpaceSummary:
    """What can be read about a space without unpickling it: its kind, shape and bounds, and for a Dict its
    keys, in order, each summarised so (an actor concatenates them in that order)."""

    kind: str
    shape: tuple[int, ...] | None
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    keys: tuple[tuple[str, SpaceSummary], ...] | None = None

    @classmethod
    def of(cls, space: spaces.Space) -> SpaceSummary:
        """Summarise a live gymnasium space."""
        if isinstance(space, spaces.Box):
            return cls(
                "Box",
                tuple(space.shape),
                np.asarray(space.low, dtype=np.float64),
                np.asarray(space.high, dtype=np.float64),
            )
        if isinstance(space, spaces.Dict):
            return cls("Dict", None, keys=tuple((str(key), cls.of(part)) for key, part in space.spaces.items()))
        return cls(type(space).__name__, tuple(space.shape) if space.shape is not None else None)

    @classmethod
    def from_json(cls, entry: Mapping[str, Any], where: str = "space") -> SpaceSummary:
        """
        Summarise a space from the readable fields SB3 writes next to its pickle in ``data``.

        :param entry: the space's entry in ``data``
        :param where: what to name in errors
        :raises ValueError: if its ``_shape`` is not a list of non-negative integers
        """
        kind = str(entry.get(":type:", "?")).rsplit(".", 1)[-1].rstrip("'>")
        shape = entry.get("_shape")
        return cls(
            kind[:64],
            _parse_shape(shape, f"{where}._shape") if shape is not None else None,
            _parse_array(entry.get("low")),
            _parse_array(entry.get("high")),
        )

    def to_record(self) -> dict[str, Any]:
        """The plain-JSON form written to a prior's sidecar (infinite bounds as the strings 'inf'/'-inf')."""
        record: dict[str, Any] = {"kind": self.kind, "shape": list(self.shape) if self.shape is not None else None}
        if self.low is not None and self.high is not None:
            record["low"] = [_bound_to_json(value) for value in self.low.reshape(-1).tolist()]
            record["high"] = [_bound_to_json(value) for value in self.high.reshape(-1).tolist()]
        if self.keys is not None:
            record["keys"] = [{"key": key, **part.to_record()} for key, part in self.keys]
        return record

    @classmethod
    def from_record(cls, record: object, where: str, depth: int = 0) -> SpaceSummary:
        """
        Read the form :meth:`to_record` writes.

        :param record: the parsed JSON value
        :param where: what to name in errors (the file and the field)
        :param depth: how deep in a Dict's keys this record is (nesting is bounded)
        :raises ValueError: naming the field that is malformed
        """
        if not isinstance(record, Mapping):
            raise ValueError(f"{where} is a JSON {json_type(record)}, expected an object with 'kind' and 'shape'")
        kind = record.get("kind")
        if not isinstance(kind, str) or not 0 < len(kind) <= 64:
            raise ValueError(f"{where}.kind is {short_repr(kind)}, expected a space class name such as 'Box'")
        shape = None if record.get("shape") is None else _parse_shape(record.get("shape"), f"{where}.shape")
        keys = None
        if record.get("keys") is not None:  # a Dict's keys, in order
            entries = record["keys"]
            if not isinstance(entries, list) or len(entries) > _MAX_KEYS or depth >= _MAX_DEPTH:
                raise ValueError(
                    f"{where}.keys is {short_repr(entries)}, expected a list of at most {_MAX_KEYS} spaces"
                )
            parsed = []
            for index, entry in enumerate(entries):
                name = entry.get("key") if isinstance(entry, Mapping) else None
                if not isinstance(name, str) or not 0 < len(name) <= 64:
                    raise ValueError(f"{where}.keys[{index}].key is {short_repr(name)}, expected the key's name")
                parsed.append((name, cls.from_record(entry, f"{where}.keys[{index}]", depth + 1)))
            keys = tuple(parsed)
        elif kind == "Dict":
            raise ValueError(f"{where} is a Dict space without its keys, expected 'keys': a list of its spaces")
        low_high = record.get("low"), record.get("high")
        if low_high == (None, None):
            return cls(kind, shape, keys=keys)
        if shape is None or None in low_high:
            raise ValueError(f"{where}: bounds need a shape and both 'low' and 'high'")
        low = _parse_bounds(low_high[0], shape, f"{where}.low")
        high = _parse_bounds(low_high[1], shape, f"{where}.high")
        return cls(kind, shape, low, high)

    def difference(self, other: SpaceSummary) -> str | None:
        """
        What differs between this space (a prior's) and ``other`` (a model's), or None if they match.

        Kinds and shapes must be equal; bounds are compared (with ``numpy.isclose``) where both are known.
        """
        if self.kind != other.kind:
            return f"the kind differs: {self.kind} in the prior, {other.kind} in the model"
        if self.shape != other.shape:
            return f"the shape differs: {self.shape} in the prior, {other.shape} in the model"
        if self.keys is not None and other.keys is not None:  # compared where both are known
            mine_names, their_names = [key for key, _ in self.keys], [key for key, _ in other.keys]
            if mine_names != their_names:
                return f"the keys differ: {mine_names} in the prior, {their_names} in the model"
            for (key, mine_part), (_, their_part) in zip(self.keys, other.keys, strict=True):
                difference = mine_part.difference(their_part)
                if difference is not None:
                    return f"key {key!r}: {difference}"
        for label, mine, theirs in (("low", self.low, other.low), ("high", self.high, other.high)):
            if mine is None or theirs is None:
                continue
            if mine.shape != theirs.shape:
                return f"the {label} bounds have shape {mine.shape} in the prior, {theirs.shape} in the model"
            differs = ~np.isclose(mine, theirs)
            if differs.any():
                index = tuple(int(i) for i in np.argwhere(differs)[0])
                at = f"index {index[0] if len(index) == 1 else index}" if index else "the only entry"
                return (
                    f"the {label} bound differs in {int(differs.sum())} of {mine.size} entries, first at {at}: "
                    f"{float(mine[index])} in the prior, {float(theirs[index])} in the model"
                )
        return None

    def unordered(self) -> SpaceSummary:
        """This summary with a Dict's keys sorted by name: for comparisons where the order does not matter
        (an action-space prior is fed by key)."""
        if self.keys is None:
            return self
        return dataclasses.replace(self, keys=tuple(sorted(self.keys, key=lambda item: item[0])))

    def matches(self, other: SpaceSummary) -> bool:
        """Same kind and shape, and the same bounds where both are known."""
        return self.difference(other) is None

    def __str__(self) -> str:
        if self.keys is not None:
            return f"{self.kind}({', '.join(f'{key}: {part}' for key, part in self.keys)})"
        text = f"{self.kind}(shape={self.shape}"
        if self.low is not None and self.high is not None and self.low.size <= 8:
            text += f", low={np.array2string(self.low)}, high={np.array2string(self.high)}"
        return text + ")"


def _parse_shape(value: object, where: str) -> tuple[int, ...]:
    """A shape from JSON: a list of at most 32 non-negative integers."""
    if (
        not isinstance(value, list)
        or len(value) > _MAX_DIMS
        or not all(isinstance(size, int) and not isinstance(size, bool) and 0 <= size < 2**31 for size in value)
    ):
        raise ValueError(f"{where} is {short_repr(value)}, expected a list of non-negative integers")
    return tuple(value)


def _bound_to_json(value: float) -> float | str:
    return value if math.isfinite(value) else ("inf" if value > 0 else "-inf")


def _json_number(item: object) -> float | None:
    """A bound from JSON: a number or 'inf'/'-inf'; None for anything else, NaN included."""
    if isinstance(item, str):
        return float(item) if item in ("inf", "-inf") else None
    if isinstance(item, bool) or not isinstance(item, (int, float)):
        return None
    try:
        number = float(item)
    except OverflowError:
        return None
    return None if math.isnan(number) else number


def _parse_bounds(value: object, shape: tuple[int, ...], where: str) -> np.ndarray:
    """Bounds from a sidecar: a flat list of ``prod(shape)`` numbers (or 'inf'/'-inf'), no NaN."""
    size = math.prod(shape)
    if not isinstance(value, list) or len(value) != size:
        got = f"a list of {len(value)}" if isinstance(value, list) else short_repr(value)
        raise ValueError(f"{where} is {got}, expected a list of {size} numbers (the space's shape is {shape})")
    numbers: list[float] = []
    for item in value:
        number = _json_number(item)
        if number is None:
            raise ValueError(f"{where} holds {short_repr(item)}, expected numbers, 'inf' or '-inf'")
        numbers.append(number)
    return np.asarray(numbers, dtype=np.float64).reshape(shape)


def _parse_array(text: object) -> np.ndarray | None:
    """Parse numpy's printed form of a 1-d array ('[-1. -1. -8.]'); None if it was abridged or is not one."""
    if not isinstance(text, str) or "..." in text or "[[" in text:
        return None
    try:
        return np.array([float(tok) for tok in text.strip().strip("[]").split()], dtype=np.float64)
    except ValueError:
        return None


def zip_data_spaces(data: Mapping[str, Any], where: str) -> tuple[SpaceSummary | None, SpaceSummary | None]:
    """The observation and action spaces SB3 records in a zip's ``data``."""
    found: list[SpaceSummary | None] = []
    for key in ("observation_space", "action_space"):
        entry = data.get(key)
        if entry is not None and not isinstance(entry, dict):
            raise ValueError(f"{where}: data.{key} is a JSON {json_type(entry)}, expected an object")
        found.append(SpaceSummary.from_json(entry, f"{where}: data.{key}") if entry is not None else None)
    return found[0], found[1]


def sidecar_spaces(meta: Mapping[str, Any], where: str) -> tuple[SpaceSummary | None, SpaceSummary | None]:
    """
    The spaces a sidecar records (:func:`space_records`' fields), None for a space it does not record.

    :param meta: the parsed sidecar
    :param where: what to name in errors (the file)
    :raises ValueError: naming the field that is malformed, a shape without its space, or a shape that disagrees
        with its space
    """
    found: list[SpaceSummary | None] = []
    for label in ("observation", "action"):
        shape_field = meta.get(f"{label}_shape")
        shape = None if shape_field is None else _parse_shape(shape_field, f"{where}: {label}_shape")
        if meta.get(f"{label}_space") is None:
            if shape is not None:
                raise ValueError(
                    f"{where} records {label}_shape {list(shape)} but no {label}_space; a sidecar records both "
                    "(as export-prior and clone-prior write it) or neither"
                )
            found.append(None)
            continue
        summary = SpaceSummary.from_record(meta[f"{label}_space"], f"{where}: {label}_space")
        if shape is not None and shape != summary.shape:
            raise ValueError(
                f"{where}: {label}_shape {list(shape)} disagrees with {label}_space's shape {summary.shape}"
            )
        found.append(summary)
    return found[0], found[1]


def space_records(observation_space: spaces.Space, action_space: spaces.Space) -> dict[str, Any]:
    """
    The space fields of a ``.pth`` prior's sidecar, which :func:`load_prior` checks against the model's spaces.

    :param observation_space: the observation space the prior was trained on
    :param action_space: its action space
    :return: ``observation_shape``, ``action_shape`` (``None`` for a space without one, e.g. a ``Dict``),
        ``observation_space`` and ``action_space``
    """
    return {
        "observation_shape": None if observation_space.shape is None else list(observation_space.shape),
        "action_shape": None if action_space.shape is None else list(action_space.shape),
        "observation_space": SpaceSummary.of(observation_space).to_record(),
        "action_space": SpaceSummary.of(action_space).to_record(),
    }
