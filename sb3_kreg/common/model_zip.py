"""Reading a saved model's zip as untrusted input: each member capped before and while it is read.

:func:`read_model_zip` reads the members SB3's loader and this package read (``data``, the ``.pth`` state
dicts, θᴷ and the action prior, the version and system-info texts) into memory, each refused from its size in
the zip directory before anything is inflated, then read in bounded chunks so that a directory that
understates a size cannot make it read more (see :func:`max_model_bytes`). The :class:`ModelZip` it returns
parses ``data`` as JSON (nothing in it is unpickled), loads tensors with ``torch.load(weights_only=True)``,
and writes a fresh zip of what was read for SB3's own loader. Every defect is one :class:`ValueError` naming
the file and the member.
"""

from __future__ import annotations

import io
import os
import pathlib
import zipfile
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

from stable_baselines3.common.save_util import open_path

from sb3_kreg.common.prior import MAX_ACTOR_BYTES, MAX_JSON_BYTES, POLICY_TO_ACTOR
from sb3_kreg.common.untrusted_file import (
    TORCH_FILE_OVERHEAD_BYTES,
    check_torch_zip,
    human_bytes,
    open_zip,
    parse_json,
    read_entry,
    safe_torch_load,
)

__all__ = ["MAX_TEXT_BYTES", "ModelZip", "max_model_bytes", "member_limit", "read_model_zip"]

#: The most bytes of a text member (``_stable_baselines3_version``, ``system_info.txt``).
MAX_TEXT_BYTES = 64 << 10

_TEXT_MEMBERS = ("_stable_baselines3_version", "system_info.txt")


def max_model_bytes(max_actor_bytes: int = MAX_ACTOR_BYTES) -> int:
    """The most bytes all members read from one model zip may inflate to, together: the policy, two optimizers'
    states as large as it (Adam keeps two tensors per parameter), θᴷ, an action prior and ``data``.

    :param max_actor_bytes: the most bytes of actor weights (default :data:`~sb3_kreg.common.prior.MAX_ACTOR_BYTES`)
    """
    return (2 * POLICY_TO_ACTOR + 2) * max_actor_bytes + MAX_JSON_BYTES


def member_limit(name: str, max_actor_bytes: int = MAX_ACTOR_BYTES) -> tuple[int, str] | None:
    """
    The most bytes a model zip's member may inflate to, and what the limit is for; None for a member that is
    not read (SB3 ignores it too).

    :param name: the member's name
    :param max_actor_bytes: the most bytes of actor weights
    """
    actor = human_bytes(max_actor_bytes)
    if name == "data":
        return MAX_JSON_BYTES, "for a model's JSON 'data'"
    if name.endswith(".pt"):  # this package's members: θᴷ and an action prior's network (SB3 reads none)
        return max_actor_bytes + TORCH_FILE_OVERHEAD_BYTES, f"for the prior of an actor of at most {actor}"
    if name.endswith(".pth"):
        return (
            POLICY_TO_ACTOR * max_actor_bytes + TORCH_FILE_OVERHEAD_BYTES,
            f"for a state dict of the model of an actor of at most {actor} ({POLICY_TO_ACTOR} times the actor)",
        )
    if name in _TEXT_MEMBERS:
        return MAX_TEXT_BYTES, "for a text member"
    return None


@dataclass(frozen=True)
class ModelZip:
    """
    The members of a model zip that were read, each within its cap.

    :param where: how errors name the file (``"Model '…/final_model.zip'"``)
    :param members: the bytes of each member read, by name
    """

    where: str
    members: dict[str, bytes]

    def data(self) -> dict[str, Any]:
        """``data`` parsed as JSON (an object; ``{}`` if the zip has none). Nothing in it is unpickled.

        :raises ValueError: if it is not JSON or not a JSON object
        """
        raw = self.members.get("data")
        return {} if raw is None else parse_json(raw, f"{self.where}: its 'data' entry")

    def tensors(self, name: str) -> Any:
        """A ``torch.save`` member loaded with ``torch.load(weights_only=True)`` onto the CPU; None if absent.

        :param name: the member
        :raises ValueError: naming the member, if it holds anything but tensors and plain containers
        """
        raw = self.members.get(name)
        return None if raw is None else safe_torch_load(raw, f"{self.where}: {name}")

    def as_file(self) -> io.BytesIO:
        """A new zip of the members read (stored, sizes as written), for SB3's loader: it reads no more than
        was read here."""
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, mode="w", compression=zipfile.ZIP_STORED) as archive:
            for name, raw in self.members.items():
                archive.writestr(name, raw)
        buffer.seek(0)
        return buffer


def _describe(path: str | os.PathLike[str] | io.BufferedIOBase) -> str:
    return f"Model {str(path)!r}" if isinstance(path, (str, os.PathLike)) else "The model file"


def read_model_zip(
    path: str | pathlib.Path | io.BufferedIOBase,
    max_actor_bytes: int | None = None,
    names: Collection[str] | None = None,
) -> ModelZip:
    """
    Read a model zip's members, each capped (:func:`member_limit`) and all together capped
    (:func:`max_model_bytes`), from the zip directory before anything is inflated and while it is read.

    :param path: the zip, as SB3's ``load`` takes it (``.zip`` may be left out; a file-like is read and rewound)
    :param max_actor_bytes: the most bytes of actor weights the model may have (the caps follow from it;
        default :data:`~sb3_kreg.common.prior.MAX_ACTOR_BYTES`)
    :param names: the members to read where present (default: every member :func:`member_limit` caps)
    :return: the members read
    :raises ValueError: naming the file and the member, for a damaged zip or a member over its cap
    """
    if max_actor_bytes is None:
        max_actor_bytes = MAX_ACTOR_BYTES
    if isinstance(max_actor_bytes, bool) or not isinstance(max_actor_bytes, int) or max_actor_bytes <= 0:
        raise ValueError(f"max_actor_bytes must be a positive int, got {max_actor_bytes!r}")
    where = _describe(path)
    file = open_path(path, "r", verbose=0, suffix="zip")
    position = file.tell()
    try:
        file.seek(0, io.SEEK_END)
        size = file.tell()
        archive = open_zip(file, size, where)
        if archive is None:
            raise ValueError(f"{where} is not a zip file (no zip end record), so not an SB3 model")
        with archive:
            wanted: list[tuple[str, int, str]] = []
            for info in archive.infolist():
                capped = member_limit(info.filename, max_actor_bytes)
                if capped is not None and (names is None or info.filename in names):
                    wanted.append((info.filename, *capped))
            total_limit = max_model_bytes(max_actor_bytes)
            declared = sum(archive.getinfo(name).file_size for name, _, _ in wanted)
            if declared > total_limit:
                raise ValueError(
                    f"{where}: its members would inflate to {human_bytes(declared)}, more than the "
                    f"{human_bytes(total_limit)} allowed for the model of an actor of at most "
                    f"{human_bytes(max_actor_bytes)}"
                )
            members: dict[str, bytes] = {}
            for name, limit, why in wanted:
                raw = read_entry(archive, name, limit, why, where)
                if name.endswith((".pth", ".pt")):
                    check_torch_zip(raw, f"{where}: {name}")  # stored records only: torch inflates nothing
                members[name] = raw
    finally:
        if isinstance(path, (str, os.PathLike)):
            file.close()
        else:
            file.seek(position)
    return ModelZip(where, members)
