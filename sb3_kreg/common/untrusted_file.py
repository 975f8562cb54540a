"""Reading untrusted files within bounds: prior files and model zips.

Sizes are checked before anything is read (file sizes from the file system, entry sizes from the zip
directory), torch files are loaded with ``weights_only=True`` only, and every defect is a
:class:`ValueError` naming the file.
"""

from __future__ import annotations

import io
import json
import os
import stat
import struct
import zipfile
from pathlib import Path
from typing import IO, Any

import torch as th

MiB = 1 << 20

#: The largest zip central directory read (about 20 000 entries; an SB3 model zip has 7, an actor 20 or so).
MAX_ZIP_DIRECTORY_BYTES = MiB

#: What a ``torch.save`` file takes beyond its tensors: pickle, zip headers and alignment.
TORCH_FILE_OVERHEAD_BYTES = MiB

_READ_CHUNK = MiB


def human_bytes(n_bytes: int) -> str:
    """A byte count for messages: '1.5 GiB', '16 MiB', '812 bytes'."""
    for unit, size in (("GiB", 1 << 30), ("MiB", MiB), ("KiB", 1 << 10)):
        if n_bytes >= size:
            value = n_bytes / size
            return f"{value:.0f} {unit}" if value == int(value) else f"{value:.1f} {unit}"
    return f"{n_bytes} bytes"


def short_repr(value: object) -> str:
    """A value for a message, cut at 80 characters."""
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


_JSON_TYPES = {dict: "object", list: "array", str: "string", int: "number", float: "number", bool: "boolean"}


def json_type(value: object) -> str:
    """The JSON name of a parsed value's type, for messages: 'object', 'array', 'null', ..."""
    return "null" if value is None else _JSON_TYPES.get(type(value), type(value).__name__)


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


def safe_torch_load(raw: bytes, where: str) -> Any:
    """``torch.load`` that only rebuilds tensors and plain containers, never arbitrary objects."""
    check_torch_zip(raw, where)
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


def open_zip(file: IO[bytes], size: int, where: str) -> zipfile.ZipFile | None:
    """Open a zip after checking its directory's size; None if it is not a zip at all."""
    directory_bytes = _zip_directory_bytes(file, size)
    if directory_bytes is None:
        return None
    if directory_bytes > MAX_ZIP_DIRECTORY_BYTES:
        raise ValueError(
            f"{where}: its zip directory takes {human_bytes(directory_bytes)}, more than the "
            f"{human_bytes(MAX_ZIP_DIRECTORY_BYTES)} allowed for a prior"
        )
    file.seek(0)
    try:
        return zipfile.ZipFile(file)
    except Exception as error:  # zipfile raises many types on a damaged directory
        raise ValueError(f"{where} is not a readable zip ({type(error).__name__}: {error})") from None


def check_torch_zip(raw: bytes, where: str) -> None:
    """A ``torch.save`` file is a zip of stored entries; refuse compressed entries (they could inflate)."""
    archive = open_zip(io.BytesIO(raw), len(raw), where)
    if archive is None:
        raise ValueError(
            f"{where} is not a torch.save file (the zip format of PyTorch 1.6 and later): no zip end record"
        )
    with archive:
        for info in archive.infolist():
            if info.compress_type != zipfile.ZIP_STORED or info.file_size > len(raw):
                raise ValueError(
                    f"{where}: entry {info.filename[:100]!r} is compressed (method {info.compress_type}, "
                    f"{human_bytes(info.file_size)} inflated); torch.save writes stored entries only"
                )


def read_entry(archive: zipfile.ZipFile, name: str, limit: int, why: str, where: str) -> bytes:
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
            f"{where}: entry {name!r} would inflate to {human_bytes(info.file_size)}, more than the "
            f"{human_bytes(limit)} allowed {why}"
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
        raise ValueError(f"{where}: entry {name!r} inflates to more than {human_bytes(limit)}")
    return b"".join(chunks)


def parse_json(raw: bytes, where: str) -> dict[str, Any]:
    try:
        value = json.loads(raw)
    except (ValueError, RecursionError) as error:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(f"{where} is not JSON ({type(error).__name__}: {str(error)[:200]})") from None
    if not isinstance(value, dict):
        raise ValueError(f"{where} holds a JSON {json_type(value)}, expected an object")
    return value


def file_kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "not a regular file"


def open_regular(path: Path, where: str) -> IO[bytes]:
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
        kind = file_kind(mode)
        raise ValueError(f"{where} is {kind}, not a prior file" if kind.startswith("a ") else f"{where} is {kind}")
    return os.fdopen(fd, "rb")


def read_capped(file: IO[bytes], limit: int, why: str, where: str) -> bytes:
    """Read a whole file of at most ``limit`` bytes, checking its size before reading."""
    size = os.fstat(file.fileno()).st_size
    if size > limit:
        raise ValueError(f"{where} takes {human_bytes(size)}, more than the {human_bytes(limit)} allowed {why}")
    file.seek(0)
    try:
        raw = file.read(limit + 1)
    except OSError as error:
        raise ValueError(f"{where} cannot be read ({error.strerror or error})") from None
    if len(raw) > limit:
        raise ValueError(f"{where} grew while it was read, past the {human_bytes(limit)} allowed {why}")
    return raw
