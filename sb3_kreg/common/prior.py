"""Loading the prior knowledge θᴷ: an actor's weights from a file, a model, a policy or a state dict.

A prior file is read for its weights only. From an SB3 ``.zip`` we read ``policy.pth`` with
``torch.load(weights_only=True)`` and the JSON ``data`` entry with :mod:`json`; the pickled
objects inside ``data`` are never unpickled, so a prior from an untrusted source cannot run code.

Files are treated as untrusted input: what is read is capped before it is read (file sizes from the file
system, entry sizes from the zip directory, see :data:`MAX_ACTOR_BYTES`), the weights must be dense, finite
floating-point tensors, and every defect is reported as a :class:`ValueError` naming the file.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import stat
import struct
import zipfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Union

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from sb3_kreg.common.regularizer import tensor_hash

#: Everything accepted as ``prior=``.
PriorSource = Union[str, os.PathLike, BaseAlgorithm, nn.Module, Mapping[str, th.Tensor], "Prior"]

#: Folder of the priors shipped with the package, addressable by name (``prior="walker-original-mass"``).
SHIPPED_PRIORS_DIR = Path(__file__).resolve().parent.parent / "priors"

_MiB = 1 << 20

#: The most bytes of actor weights a prior file may hold (16 MiB: 4 Mi float32 parameters, 32 times the
#: walker's ``net_arch=[400, 300]`` actor). What is read from a file is capped relative to it, before it is
#: read: a ``.pth`` actor file at this plus 1 MiB; an SB3 zip's ``policy.pth`` entry (actor, critics and
#: their targets) at :data:`POLICY_TO_ACTOR` times this, as its size in the zip directory says before it is
#: inflated; the zip's ``data`` entry and a ``.pth`` prior's sidecar at :data:`MAX_JSON_BYTES`. Pass
#: ``max_actor_bytes`` to :func:`load_prior` for a larger actor.
MAX_ACTOR_BYTES = 16 * _MiB

#: How many times the actor's bytes an SB3 zip's ``policy.pth`` may take.
POLICY_TO_ACTOR = 8

#: The most bytes of a zip's ``data`` entry or of a ``.pth`` prior's sidecar ``.json``.
MAX_JSON_BYTES = 16 * _MiB

#: The largest zip central directory read (about 20 000 entries; an SB3 model zip has 7, an actor 20 or so).
MAX_ZIP_DIRECTORY_BYTES = _MiB

#: The dtypes a prior's tensors may have.
PRIOR_DTYPES = (th.float16, th.float32, th.float64)

_OVERHEAD_BYTES = _MiB  # pickle, zip headers and alignment in a torch.save file, beyond its tensors
_MAX_DIMS = 32
_MAX_KEYS = 64  # keys of a Dict space a sidecar may record
_MAX_DEPTH = 4  # Dict spaces nested in a sidecar's record
_READ_CHUNK = _MiB


def _human(n_bytes: int) -> str:
    """A byte count for messages: '1.5 GiB', '16 MiB', '812 bytes'."""
    for unit, size in (("GiB", 1 << 30), ("MiB", _MiB), ("KiB", 1 << 10)):
        if n_bytes >= size:
            value = n_bytes / size
            return f"{value:.0f} {unit}" if value == int(value) else f"{value:.1f} {unit}"
    return f"{n_bytes} bytes"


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
            raise ValueError(f"{where} is a JSON {_json_type(record)}, expected an object with 'kind' and 'shape'")
        kind = record.get("kind")
        if not isinstance(kind, str) or not 0 < len(kind) <= 64:
            raise ValueError(f"{where}.kind is {_short(kind)}, expected a space class name such as 'Box'")
        shape = None if record.get("shape") is None else _parse_shape(record.get("shape"), f"{where}.shape")
        keys = None
        if record.get("keys") is not None:  # a Dict's keys (sidecars written before they were recorded have none)
            entries = record["keys"]
            if not isinstance(entries, list) or len(entries) > _MAX_KEYS or depth >= _MAX_DEPTH:
                raise ValueError(f"{where}.keys is {_short(entries)}, expected a list of at most {_MAX_KEYS} spaces")
            parsed = []
            for index, entry in enumerate(entries):
                name = entry.get("key") if isinstance(entry, Mapping) else None
                if not isinstance(name, str) or not 0 < len(name) <= 64:
                    raise ValueError(f"{where}.keys[{index}].key is {_short(name)}, expected the key's name")
                parsed.append((name, cls.from_record(entry, f"{where}.keys[{index}]", depth + 1)))
            keys = tuple(parsed)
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


def _short(value: object) -> str:
    """A value for a message, cut at 80 characters."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


_JSON_TYPES = {dict: "object", list: "array", str: "string", int: "number", float: "number", bool: "boolean"}


def _json_type(value: object) -> str:
    return "null" if value is None else _JSON_TYPES.get(type(value), type(value).__name__)


def _parse_shape(value: object, where: str) -> tuple[int, ...]:
    """A shape from JSON: a list of at most 32 non-negative integers."""
    if (
        not isinstance(value, list)
        or len(value) > _MAX_DIMS
        or not all(isinstance(size, int) and not isinstance(size, bool) and 0 <= size < 2**31 for size in value)
    ):
        raise ValueError(f"{where} is {_short(value)}, expected a list of non-negative integers")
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
        got = f"a list of {len(value)}" if isinstance(value, list) else _short(value)
        raise ValueError(f"{where} is {got}, expected a list of {size} numbers (the space's shape is {shape})")
    numbers: list[float] = []
    for item in value:
        number = _json_number(item)
        if number is None:
            raise ValueError(f"{where} holds {_short(item)}, expected numbers, 'inf' or '-inf'")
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


@dataclass(frozen=True)
class Prior:
    """
    Prior knowledge θᴷ: an actor's weights by parameter name, and what is known about its origin.

    :param actor_state: the actor's state dict (parameter names as in ``policy.actor``, e.g. ``mu.0.weight``)
    :param source: human-readable origin (a file name, or the type of object it came from)
    :param observation_space: the observation space the prior was trained on, if known
    :param action_space: the action space the prior was trained on, if known
    """

    actor_state: dict[str, th.Tensor]
    source: str
    observation_space: SpaceSummary | None = None
    action_space: SpaceSummary | None = None
    sha256: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if not self.sha256:
            object.__setattr__(self, "sha256", tensor_hash(self.actor_state))

    @property
    def info(self) -> dict[str, str]:
        """Plain provenance, stored in saved models: where the prior came from and the hash of θᴷ."""
        return {"source": self.source, "sha256": self.sha256}


def shipped_priors() -> list[str]:
    """Names of the priors shipped with the package."""
    if not SHIPPED_PRIORS_DIR.is_dir():
        return []
    return sorted(path.stem for path in SHIPPED_PRIORS_DIR.glob("*.pth"))


def _check_tensor(name: str, value: th.Tensor, where: str) -> None:
    """Refuse what cannot be θᴷ: sparse, nested, quantized or meta tensors, non-float dtypes, NaN or inf."""
    if value.is_nested or value.layout != th.strided or value.is_quantized:
        kind = "nested" if value.is_nested else "quantized" if value.is_quantized else str(value.layout)
        raise ValueError(f"{where}: parameter {name!r} is a {kind} tensor; a prior holds dense tensors only")
    if value.is_meta:
        raise ValueError(f"{where}: parameter {name!r} is a meta tensor and has no values")
    if value.dtype not in PRIOR_DTYPES:
        raise ValueError(
            f"{where}: parameter {name!r} has dtype {value.dtype}; a prior holds floating-point tensors only "
            f"({', '.join(str(dtype) for dtype in PRIOR_DTYPES)})"
        )


def _check_finite(name: str, value: th.Tensor, where: str) -> None:
    finite = th.isfinite(value)
    if not bool(finite.all()):
        n_bad = int(finite.numel() - finite.sum())
        raise ValueError(
            f"{where}: parameter {name!r} has {n_bad} non-finite value{'s' if n_bad > 1 else ''} (NaN or inf) "
            f"of {value.numel()}"
        )


def _actor_state_from_policy_state(
    state: Mapping[Any, Any], where: str, max_actor_bytes: int | None = None
) -> dict[str, th.Tensor]:
    """
    Pick the actor's entries out of a state dict of a whole policy, or take an actor's state dict as is.

    :param state: the state dict
    :param where: what to name in errors
    :param max_actor_bytes: the most bytes the actor's tensors may take (None: no cap, for objects in memory)
    :return: checked, detached, contiguous CPU copies of the actor's tensors
    :raises ValueError: naming the first entry that is not a dense, finite floating-point tensor, or if the
        actor's tensors take more than ``max_actor_bytes``
    """
    for key, value in state.items():
        if not isinstance(key, str):
            raise ValueError(
                f"{where}: state dict key {_short(key)} is not a string; a prior must map names to tensors"
            )
        if not isinstance(value, th.Tensor):
            raise ValueError(
                f"{where}: entry {key!r} is a {type(value).__name__}, not a tensor; a prior must hold tensors only"
            )
    if any(key.startswith("actor.") for key in state):
        actor_state = {key[len("actor.") :]: value for key, value in state.items() if key.startswith("actor.")}
    else:
        actor_state = dict(state)
    if not actor_state:
        raise ValueError(f"{where}: no actor weights found (expected keys like 'mu.0.weight' or 'actor.mu.0.weight')")
    total = 0
    for key, value in actor_state.items():
        _check_tensor(key, value, where)
        # The element count, not the storage: a view with zero strides can claim far more than its file holds.
        total += value.numel() * value.element_size()
        if max_actor_bytes is not None and total > max_actor_bytes:
            raise ValueError(
                f"{where}: the actor's tensors take more than {_human(max_actor_bytes)} (at {key!r}, shape "
                f"{tuple(value.shape)}), the most allowed for a prior; pass max_actor_bytes to load_prior for a "
                "larger actor"
            )
    for key, value in actor_state.items():
        _check_finite(key, value, where)
    return {key: value.detach().cpu().clone(memory_format=th.contiguous_format) for key, value in actor_state.items()}


def _torch_reason(error: BaseException) -> str:
    """The cause torch gives for a failed load, without its advice on loading the file with code execution."""
    text = str(error)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    for cut in ("Please use", "Re-running", "Check the documentation", "This is an internal", "\n"):
        text = text.split(cut, 1)[0]
    text = text.strip().rstrip(".")
    if not text or "weights_only" in text:
        return type(error).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def _safe_torch_load(raw: bytes, where: str) -> Any:
    """``torch.load`` that only rebuilds tensors and plain containers, never arbitrary objects."""
    _check_torch_zip(raw, where)
    try:
        return th.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as error:  # the unpickler and the zip reader fail in many ways on malformed bytes
        raise ValueError(
            f"{where} is not a plain tensor file and was refused (weights-only load failed: {_torch_reason(error)})"
        ) from None


def _zip_directory_bytes(file: IO[bytes], size: int) -> int | None:
    """
    The central directory's size as :mod:`zipfile` will read it (from the end record, or its ZIP64
    successor), or None if the file has no end record, i.e. is not a zip.
    """
    tail_size = min(size, 22 + 0xFFFF + 20 + 56)
    file.seek(size - tail_size)
    tail = file.read(tail_size)
    end = len(tail) - 22
    if end < 0:
        return None
    if tail[end : end + 4] != b"PK\x05\x06":
        end = tail.rfind(b"PK\x05\x06")
        if end < 0 or len(tail) - end < 22:
            return None
    directory_bytes: int = struct.unpack("<L", tail[end + 12 : end + 16])[0]
    locator, record = end - 20, end - 20 - 56
    if record >= 0 and tail[locator : locator + 4] == b"PK\x06\x07" and tail[record : record + 4] == b"PK\x06\x06":
        directory_bytes = struct.unpack("<Q", tail[record + 40 : record + 48])[0]
    return directory_bytes


def _open_zip(file: IO[bytes], size: int, where: str) -> zipfile.ZipFile | None:
    """Open a zip after checking its directory's size; None if it is not a zip at all."""
    directory_bytes = _zip_directory_bytes(file, size)
    if directory_bytes is None:
        return None
    if directory_bytes > MAX_ZIP_DIRECTORY_BYTES:
        raise ValueError(
            f"{where}: its zip directory takes {_human(directory_bytes)}, more than the "
            f"{_human(MAX_ZIP_DIRECTORY_BYTES)} allowed for a prior"
        )
    file.seek(0)
    try:
        return zipfile.ZipFile(file)
    except Exception as error:  # zipfile raises many types on a damaged directory
        raise ValueError(f"{where} is not a readable zip ({type(error).__name__}: {error})") from None


def _check_torch_zip(raw: bytes, where: str) -> None:
    """A ``torch.save`` file is a zip of stored entries; refuse compressed entries (they could inflate)."""
    archive = _open_zip(io.BytesIO(raw), len(raw), where)
    if archive is None:
        raise ValueError(
            f"{where} is not a torch.save file (the zip format of PyTorch 1.6 and later): no zip end record"
        )
    with archive:
        for info in archive.infolist():
            if info.compress_type != zipfile.ZIP_STORED or info.file_size > len(raw):
                raise ValueError(
                    f"{where}: entry {info.filename[:100]!r} is compressed (method {info.compress_type}, "
                    f"{_human(info.file_size)} inflated); torch.save writes stored entries only"
                )


def _read_entry(archive: zipfile.ZipFile, name: str, limit: int, why: str, where: str) -> bytes:
    """
    Read one zip entry, refusing it from the zip directory before inflating anything if it is too large.

    :param archive: the zip
    :param name: the entry
    :param limit: the most bytes it may inflate to
    :param why: what the limit is for, for the message
    :param where: what to name in errors
    """
    info = archive.getinfo(name)
    if info.file_size > limit:
        raise ValueError(
            f"{where}: entry {name!r} would inflate to {_human(info.file_size)}, more than the {_human(limit)} "
            f"allowed {why}"
        )
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise ValueError(
            f"{where}: entry {name!r} uses compression method {info.compress_type}; only stored or deflated "
            "entries are read"
        )
    chunks: list[bytes] = []
    total = 0
    try:
        with archive.open(info) as entry:
            # Chunked: the decompressor yields at most a chunk per read, and reading stops at the
            # directory's size, so a directory that understates it cannot make this read more.
            while total <= limit and (chunk := entry.read(_READ_CHUNK)):
                total += len(chunk)
                chunks.append(chunk)
    except Exception as error:  # damaged data: bad CRC, truncated stream, invalid deflate data, ...
        raise ValueError(f"{where}: entry {name!r} is damaged ({type(error).__name__}: {error})") from None
    if total > limit:
        raise ValueError(f"{where}: entry {name!r} inflates to more than {_human(limit)}")
    return b"".join(chunks)


def _parse_json(raw: bytes, where: str) -> dict[str, Any]:
    try:
        value = json.loads(raw)
    except (ValueError, RecursionError) as error:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(f"{where} is not JSON ({type(error).__name__}: {str(error)[:200]})") from None
    if not isinstance(value, dict):
        raise ValueError(f"{where} holds a JSON {_json_type(value)}, expected an object")
    return value


def _file_kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def _open_regular(path: Path, where: str) -> IO[bytes]:
    """
    Open a regular file for reading, without blocking on a FIFO or reading a device.

    :raises FileNotFoundError: if it does not exist
    :raises ValueError: if it is not a regular file or cannot be opened
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except FileNotFoundError:
        raise FileNotFoundError(f"{where} not found") from None
    except OSError as error:
        raise ValueError(f"{where} cannot be opened ({error.strerror or error})") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = _file_kind(mode)
        raise ValueError(f"{where} is {kind}, not a prior file" if kind.startswith("a ") else f"{where} is {kind}")
    return os.fdopen(fd, "rb")


def _read_capped(file: IO[bytes], limit: int, why: str, where: str) -> bytes:
    """Read a whole file of at most ``limit`` bytes, checking its size before reading."""
    size = os.fstat(file.fileno()).st_size
    if size > limit:
        raise ValueError(f"{where} takes {_human(size)}, more than the {_human(limit)} allowed {why}")
    file.seek(0)
    try:
        raw = file.read(limit + 1)
    except OSError as error:
        raise ValueError(f"{where} cannot be read ({error.strerror or error})") from None
    if len(raw) > limit:
        raise ValueError(f"{where} grew while it was read, past the {_human(limit)} allowed {why}")
    return raw


def _space_fields(data: Mapping[str, Any], where: str) -> tuple[SpaceSummary | None, SpaceSummary | None]:
    """The observation and action spaces SB3 records in a zip's ``data``."""
    found: list[SpaceSummary | None] = []
    for key in ("observation_space", "action_space"):
        entry = data.get(key)
        if entry is not None and not isinstance(entry, dict):
            raise ValueError(f"{where}: data.{key} is a JSON {_json_type(entry)}, expected an object")
        found.append(SpaceSummary.from_json(entry, f"{where}: data.{key}") if entry is not None else None)
    return found[0], found[1]


#: Why a model trained with ``residual=True`` is no prior of weights.
RESIDUAL_NOT_A_PRIOR = (
    "{where} was trained with residual=True: its actor's weights are a residual on its own prior, not a policy; "
    "use it as an action-space prior (kreg_space='actions', prior=the loaded model) instead"
)


def _load_zip(archive: zipfile.ZipFile, where: str, name: str, max_actor_bytes: int) -> Prior:
    names = archive.namelist()
    policy_limit = POLICY_TO_ACTOR * max_actor_bytes
    why = (
        f"for the policy of an actor of at most {_human(max_actor_bytes)} "
        f"({POLICY_TO_ACTOR} times the actor: actor, critics and their targets)"
    )
    policy_raw = _read_entry(archive, "policy.pth", policy_limit, why, where)
    data_raw = None
    if "data" in names:
        data_raw = _read_entry(archive, "data", MAX_JSON_BYTES, "for the JSON of a prior zip's 'data'", where)
    state = _safe_torch_load(policy_raw, f"{where}: policy.pth")
    if not isinstance(state, Mapping):
        raise ValueError(f"{where}: policy.pth holds a {type(state).__name__}, expected a state dict of tensors")
    observation_space = action_space = None
    if data_raw is not None:
        data = _parse_json(data_raw, f"{where}: its 'data' entry")
        if isinstance(data, Mapping) and data.get("residual") is True:
            raise ValueError(RESIDUAL_NOT_A_PRIOR.format(where=where))
        observation_space, action_space = _space_fields(data, where)
    actor_state = _actor_state_from_policy_state(state, f"{where}: policy.pth", max_actor_bytes)
    return Prior(actor_state, name, observation_space, action_space)


def _sidecar_spaces(meta: Mapping[str, Any], where: str) -> tuple[SpaceSummary | None, SpaceSummary | None]:
    """The spaces a sidecar records: ``observation_space``/``action_space`` if present, else only shapes."""
    found: list[SpaceSummary | None] = []
    for label in ("observation", "action"):
        shape_field = meta.get(f"{label}_shape")
        shape = None if shape_field is None else _parse_shape(shape_field, f"{where}: {label}_shape")
        if meta.get(f"{label}_space") is not None:
            summary = SpaceSummary.from_record(meta[f"{label}_space"], f"{where}: {label}_space")
            if shape == () and summary.shape is None:  # a Dict space, as earlier versions of space_records wrote it
                shape = None
            if shape is not None and shape != summary.shape:
                raise ValueError(
                    f"{where}: {label}_shape {list(shape)} disagrees with {label}_space's shape {summary.shape}"
                )
            found.append(summary)
        else:
            found.append(SpaceSummary("Box", shape) if shape is not None else None)
    return found[0], found[1]


def _load_sidecar(path: Path, where: str) -> dict[str, Any] | None:
    """The parsed sidecar ``<stem>.json`` of a ``.pth`` prior, or None if there is none."""
    sidecar = path.with_suffix(".json")
    label = f"{where}: its sidecar {sidecar.name!r}"
    if not os.path.lexists(sidecar):
        return None
    try:
        file = _open_regular(sidecar, label)
    except FileNotFoundError:  # a dangling link: no sidecar
        return None
    with file:
        raw = _read_capped(file, MAX_JSON_BYTES, "for a prior's sidecar", label)
    return _parse_json(raw, label)


def _load_pth(file: IO[bytes], path: Path, where: str, max_actor_bytes: int) -> Prior:
    raw = _read_capped(
        file, max_actor_bytes + _OVERHEAD_BYTES, f"for an actor of at most {_human(max_actor_bytes)}", where
    )
    state = _safe_torch_load(raw, where)
    if not isinstance(state, Mapping):
        raise ValueError(f"{where} holds a {type(state).__name__}, expected a state dict of tensors")
    meta = _load_sidecar(path, where)
    observation_space = action_space = None
    if meta is not None:
        observation_space, action_space = _sidecar_spaces(
            meta, f"{where}: its sidecar {path.with_suffix('.json').name!r}"
        )
    prior = Prior(
        _actor_state_from_policy_state(state, where, max_actor_bytes), path.name, observation_space, action_space
    )
    recorded = None if meta is None else meta.get("sha256")
    if recorded is not None and recorded != prior.sha256:
        raise ValueError(
            f"{where}: its sidecar {path.with_suffix('.json').name!r} records sha256 {_short(recorded)}, but the "
            f"weights hash to {prior.sha256!r}: the sidecar belongs to other weights"
        )
    return prior


def _load_file(path: Path, max_actor_bytes: int = MAX_ACTOR_BYTES) -> Prior:
    where = f"Prior {str(path)!r}"
    with _open_regular(path, where) as file:
        size = os.fstat(file.fileno()).st_size
        archive = _open_zip(file, size, where)
        if archive is None:
            if path.suffix == ".zip":
                raise ValueError(f"{where} is not a readable SB3 model zip (it is not a zip file)")
            return _load_pth(file, path, where, max_actor_bytes)
        with archive:
            names = archive.namelist()
            if "policy.pth" in names:
                zip_limit = (POLICY_TO_ACTOR + 1) * max_actor_bytes + MAX_JSON_BYTES
                if size > zip_limit:
                    raise ValueError(
                        f"{where} takes {_human(size)}, more than the {_human(zip_limit)} allowed for the model zip "
                        f"of an actor of at most {_human(max_actor_bytes)}"
                    )
                return _load_zip(archive, where, path.name, max_actor_bytes)
            if path.suffix == ".zip":
                shown = [name[:60] for name in names[:10]]
                more = f" and {len(names) - 10} more" if len(names) > 10 else ""
                raise ValueError(
                    f"{where} is a zip but not an SB3 model: it has no 'policy.pth' (entries: {shown}{more})"
                )
        return _load_pth(file, path, where, max_actor_bytes)


def resolve_prior_path(name: str | os.PathLike) -> Path:
    """
    The file behind ``prior=``: a shipped prior's name or a path.

    :param name: a shipped prior's name (see :func:`shipped_priors`) or a path to a ``.zip`` / ``.pth``
    :raises FileNotFoundError: naming the path and the shipped priors
    :raises ValueError: if the path exists but is not a regular file (a directory, a FIFO, ...)
    """
    text = os.fspath(name)
    if not isinstance(text, str):
        raise TypeError(f"prior path must be a str or os.PathLike of str, got {type(text).__name__}")
    shipped = SHIPPED_PRIORS_DIR / f"{text}.pth"
    if text and os.sep not in text and "/" not in text and "\0" not in text and shipped.is_file():
        return shipped
    if "\0" in text:
        raise ValueError(f"Prior path {text!r} contains a NUL character")
    try:
        path = Path(text).expanduser()
    except RuntimeError as error:  # '~user' of no known user
        raise FileNotFoundError(f"Prior {text!r} not found: {error}") from None
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        mode = None
    except OSError as error:
        raise ValueError(f"Prior {text!r} cannot be read ({error.strerror or error})") from None
    if mode is None:
        raise FileNotFoundError(
            f"Prior {text!r} not found: expected an existing .zip/.pth file or a shipped prior name {shipped_priors()}"
        )
    if not stat.S_ISREG(mode):
        raise ValueError(f"Prior {text!r} is {_file_kind(mode)}, not a .zip/.pth prior file")
    return path


def load_prior(source: PriorSource, max_actor_bytes: int | None = None) -> Prior:
    """
    Read θᴷ from any supported source.

    :param source: a path to an SB3 ``.zip`` saved by DDPG, TD3, SAC or their KReg variants, or to a ``.pth``
        actor state dict; a shipped prior's name; a loaded SB3 model; a ``TD3Policy``; its actor; an actor
        (or policy) state dict; or a :class:`Prior`
    :param max_actor_bytes: for files, the most bytes of actor weights accepted (default
        :data:`MAX_ACTOR_BYTES`); what is read from the file is capped relative to it
    :return: the prior
    :raises FileNotFoundError: if a path does not exist
    :raises ValueError: naming the file and what is wrong with it, for any damaged or unsuitable file
    :raises TypeError: for a source of an unsupported type
    """
    if isinstance(source, Prior):
        return source
    if isinstance(source, (str, os.PathLike)):
        limit = MAX_ACTOR_BYTES if max_actor_bytes is None else max_actor_bytes
        if isinstance(limit, bool) or not isinstance(limit, int) or limit <= 0:
            raise ValueError(f"max_actor_bytes must be a positive int, got {limit!r}")
        return _load_file(resolve_prior_path(source), limit)
    if isinstance(source, BaseAlgorithm):
        if getattr(source, "residual", False) is True:
            raise ValueError(RESIDUAL_NOT_A_PRIOR.format(where=f"this {type(source).__name__} model"))
        return _from_module(source.policy, f"{type(source).__name__} model")
    if isinstance(source, nn.Module):
        return _from_module(source, type(source).__name__)
    if isinstance(source, Mapping):
        return Prior(_actor_state_from_policy_state(source, "Prior state dict"), "state dict")
    raise TypeError(
        f"prior must be a path, a shipped prior name, an SB3 model, a TD3Policy, an actor or a state dict, "
        f"got {type(source).__name__}"
    )


def _from_module(module: nn.Module, where: str) -> Prior:
    actor = getattr(module, "actor", None)
    if isinstance(actor, nn.Module):
        module, where = actor, f"{where} (its actor)"
    elif not hasattr(module, "mu"):
        raise TypeError(f"prior {where} has no actor (expected a DDPG/TD3/SAC policy or its actor)")
    observation_space = getattr(module, "observation_space", None)
    action_space = getattr(module, "action_space", None)
    return Prior(
        _actor_state_from_policy_state(module.state_dict(), f"Prior {where}"),
        where,
        SpaceSummary.of(observation_space) if isinstance(observation_space, spaces.Space) else None,
        SpaceSummary.of(action_space) if isinstance(action_space, spaces.Space) else None,
    )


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


def check_prior_fits(
    prior: Prior, actor: nn.Module, observation_space: spaces.Space, action_space: spaces.Space
) -> dict[str, th.Tensor]:
    """
    Check that a prior fits an actor and return θᴷ for the actor's parameters.

    Spaces are compared as far as the prior records them: kind, shape and bounds from an SB3 zip, a model or a
    sidecar with space fields; shapes only from an older sidecar; nothing from a bare state dict (then only the
    parameters' shapes are checked).

    :param prior: the prior
    :param actor: the actor to regularize
    :param observation_space: the model's observation space
    :param action_space: the model's action space
    :return: θᴷ by parameter name, with the actor's dtypes
    :raises ValueError: naming both spaces and what differs, or the first mismatching parameter and both shapes
    """
    for label, theirs, space in (
        ("observation", prior.observation_space, observation_space),
        ("action", prior.action_space, action_space),
    ):
        mine = SpaceSummary.of(space)
        difference = theirs.difference(mine) if theirs is not None else None
        if difference is not None:
            raise ValueError(
                f"Prior {prior.source!r} was trained for {label} space {theirs}, "
                f"but the model's {label} space is {mine}: {difference}"
            )
    names = [name for name, _ in actor.named_parameters()]
    prior_family, actor_family = _actor_family(prior.actor_state), _actor_family(names)
    if prior_family is not None and actor_family is not None and prior_family != actor_family:
        raise ValueError(
            f"Prior {prior.source!r} is {_FAMILY_NAMES[prior_family]}, but the model's actor is "
            f"{_FAMILY_NAMES[actor_family]}: their weights do not correspond, so a weight-space prior must come "
            "from the same kind of actor. Pass kreg_space='actions' to regularize toward its actions instead"
        )
    fitted: dict[str, th.Tensor] = {}
    for name, param in actor.named_parameters():
        if name not in prior.actor_state:
            raise ValueError(
                f"Prior {prior.source!r} does not fit the actor: it has no parameter {name!r} "
                f"(actor shape {tuple(param.shape)}); the prior needs the same actor architecture (net_arch)"
            )
        tensor = prior.actor_state[name]
        if tuple(tensor.shape) != tuple(param.shape):
            raise ValueError(
                f"Prior {prior.source!r} does not fit the actor: parameter {name!r} has shape {tuple(tensor.shape)} "
                f"in the prior but {tuple(param.shape)} in the actor; the prior needs the same actor architecture "
                "and spaces"
            )
        fitted[name] = tensor.to(dtype=param.dtype)
        if not bool(th.isfinite(fitted[name]).all()):
            raise ValueError(
                f"Prior {prior.source!r}: parameter {name!r} has values beyond the range of the actor's dtype "
                f"{param.dtype} (they become inf when cast from {tensor.dtype})"
            )
    known = set(names) | {name for name, _ in actor.named_buffers()}
    extra = [name for name in prior.actor_state if name not in known]
    if extra:
        raise ValueError(
            f"Prior {prior.source!r} does not fit the actor: it has parameter {extra[0]!r} "
            f"(shape {tuple(prior.actor_state[extra[0]].shape)}) that the actor lacks; "
            "the prior needs the same actor architecture (net_arch)"
        )
    return fitted


_FAMILY_NAMES = {
    "deterministic": "a DDPG/TD3 actor (deterministic, layers 'mu.*')",
    "gaussian": "a SAC actor (Gaussian, layers 'latent_pi.*', 'mu', 'log_std')",
}


def _actor_family(names: Iterable[str]) -> str | None:
    """Which SB3 actor a set of parameter names belongs to: 'deterministic' (DDPG/TD3), 'gaussian' (SAC) or None."""
    names = list(names)
    if any(name.startswith("latent_pi.") or name.startswith("log_std") for name in names):
        return "gaussian"
    if any(name.startswith("mu.") for name in names):
        return "deterministic"
    return None
