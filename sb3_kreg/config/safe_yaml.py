"""YAML from files a user did not write: bounded in size, depth and alias expansion, no duplicate keys.

Every YAML file the package reads (hyperparameter and experiment files, a run's ``config.yml``, a sweep's
``sweep.yml``, ``--set`` values) goes through :func:`load_yaml_text`. It uses PyYAML's safe loader (plain
data only: no tags that build objects) and refuses, with one :class:`YamlError` naming the file:

- a file over :data:`MAX_BYTES`, or one that is not UTF-8 text (a binary file);
- nesting deeper than :data:`MAX_DEPTH` (a 5000-deep list would otherwise exhaust the stack);
- a document whose aliases expand to more than :data:`MAX_NODES` values ("billion laughs": a few lines of
  nested aliases that stand for billions of values once copied or written out);
- a key given twice in one mapping (YAML would keep the last one silently). Merge keys (``<<: *anchor``)
  are not duplicates: a key written beside a merge overrides the merged one, as YAML specifies.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

__all__ = ["MAX_BYTES", "MAX_DEPTH", "MAX_NODES", "YamlError", "load_yaml_file", "load_yaml_text"]

#: The largest YAML file read (a hyperparameter file is a few KiB).
MAX_BYTES = 1 << 20
#: The deepest nesting of lists and mappings.
MAX_DEPTH = 32
#: The most values a document may stand for once its aliases are expanded.
MAX_NODES = 100_000

_MERGE_TAG = "tag:yaml.org,2002:merge"


class YamlError(ValueError):
    """A YAML file or text that cannot be read safely; the message says where and why."""


class _BoundedLoader(yaml.SafeLoader):
    """The safe loader with a nesting bound and duplicate keys refused."""

    _depth = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise YamlError(f"nested deeper than {MAX_DEPTH} levels at line {mark.line + 1}")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        if isinstance(node, yaml.MappingNode):
            seen: dict[Any, Any] = {}
            for key_node, _ in node.value:
                if key_node.tag == _MERGE_TAG:
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    hash(key)
                except TypeError:
                    continue  # SafeLoader refuses it with its own message
                if key in seen:
                    raise YamlError(
                        f"duplicate key {key!r} at line {key_node.start_mark.line + 1} (first at line "
                        f"{seen[key].start_mark.line + 1}): each key may appear once in a mapping"
                    )
                seen[key] = key_node
        return super().construct_mapping(node, deep=deep)


def _count_nodes(data: Any) -> None:
    """Walk ``data`` as if its aliases were copies, and stop past :data:`MAX_NODES` values."""
    count = 0
    stack = [data]
    while stack:
        item = stack.pop()
        count += 1
        if count > MAX_NODES:
            raise YamlError(
                f"its aliases expand to more than {MAX_NODES} values (an alias bomb?); write the values out instead"
            )
        if isinstance(item, dict):
            stack.extend(item.keys())
            stack.extend(item.values())
        elif isinstance(item, list):
            stack.extend(item)


def load_yaml_text(text: str, where: str) -> Any:
    """Parse YAML text safely (see the module docstring).

    :param text: the YAML document.
    :param where: how to name it in errors (a path, or ``--set key``).
    :raises YamlError: naming ``where``, the line where known, and the problem.
    """
    if len(text) > MAX_BYTES:
        raise YamlError(f"{where}: {len(text)} characters is more than the {MAX_BYTES} a YAML config may have")
    try:
        data = yaml.load(text, Loader=_BoundedLoader)  # a subclass of SafeLoader: plain data only
    except YamlError as error:
        raise YamlError(f"{where}: {error}") from None
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        problem = getattr(error, "problem", None) or str(error)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise YamlError(f"{where}: invalid YAML{at}: {problem}") from None
    except RecursionError:
        raise YamlError(f"{where}: nested too deeply to read") from None
    except (ValueError, OverflowError) as error:  # a value the constructor cannot build: a 5000-digit int, a bad date
        raise YamlError(f"{where}: a value YAML cannot read ({type(error).__name__}: {str(error)[:200]})") from None
    try:
        _count_nodes(data)
    except YamlError as error:
        raise YamlError(f"{where}: {error}") from None
    return data


def load_yaml_file(path: Path) -> Any:
    """Read and parse a YAML file safely (see the module docstring).

    :param path: the file.
    :raises YamlError: if it cannot be read, is too large, is not UTF-8 text or not valid, safe YAML.
    """
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise YamlError(f"cannot read {str(path)!r}: not a regular file")
        if size > MAX_BYTES:
            raise YamlError(f"{path}: {size} bytes is more than the {MAX_BYTES} a YAML config may have")
        raw = path.read_bytes()
    except OSError as error:
        raise YamlError(f"cannot read {str(path)!r}: {error.strerror or error}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as error:
        raise YamlError(
            f"{path}: not a UTF-8 text file (byte {error.start} is {raw[error.start : error.start + 1]!r}); "
            "expected a YAML config"
        ) from None
    if "\x00" in text:
        raise YamlError(f"{path}: holds NUL bytes, so it is not a YAML text file")
    return load_yaml_text(text, str(path))
