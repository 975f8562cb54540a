"""The package's modules import each other without cycles (imports inside functions included)."""

from __future__ import annotations

import ast
from pathlib import Path

import sb3_kreg

PACKAGE = Path(sb3_kreg.__file__).parent


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _graph() -> dict[str, set[str]]:
    modules = {_module_name(path): path for path in PACKAGE.rglob("*.py")}
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            targets: list[str] = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            for target in targets:
                # A package and its own submodules (an __init__ re-exporting them) are not a cycle of concern.
                related = target == name or name.startswith(f"{target}.") or target.startswith(f"{name}.")
                if target in modules and not related:
                    graph[name].add(target)
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in sorted(graph[node]):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_no_import_cycles():
    assert _cycles(_graph()) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_imports_where_warnings_are_errors():
    """`python -W error -c "import sb3_kreg"` works (Box2D's SWIG import warning used to crash the interpreter)."""
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, "-W", "error", "-c", "import sb3_kreg, sb3_kreg.envs; print('imported')"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0 and "imported" in result.stdout, (result.returncode, result.stderr[-2000:])


def test_the_fast_kernels_import_nothing_else_of_the_package():
    """`sb3_kreg.fast` is a kernel library: its modules import no `sb3_kreg` module outside `sb3_kreg.fast`."""
    paths = sorted((PACKAGE / "fast").glob("*.py"))
    assert len(paths) > 1
    outside = []
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                targets = [node.module or ""] if node.level == 0 else []
                if node.level > 1:
                    outside.append(f"{path.name}: a relative import from above sb3_kreg.fast")
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                continue
            for target in targets:
                in_package = target == "sb3_kreg" or target.startswith("sb3_kreg.")
                if in_package and not (target == "sb3_kreg.fast" or target.startswith("sb3_kreg.fast.")):
                    outside.append(f"{path.name}: {target}")
    assert outside == []


#: The package's layers, lowest first (docs/architecture.md). A module may import its own layer and those below.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("sb3_kreg.fast", "sb3_kreg.envs", "sb3_kreg.registry", "sb3_kreg.evaluation_defaults"),
    ("sb3_kreg.common",),
    (
        "sb3_kreg.kreg_ddpg",
        "sb3_kreg.kreg_td3",
        "sb3_kreg.kreg_sac",
        "sb3_kreg.population.core",
        "sb3_kreg.population.members",
        "sb3_kreg.population.rollout",
        "sb3_kreg.population.stacked",
        "sb3_kreg.population.tail",
        "sb3_kreg.population",
    ),
    ("sb3_kreg.config", "sb3_kreg.evaluation"),
    ("sb3_kreg.runs", "sb3_kreg.callbacks", "sb3_kreg.priors", "sb3_kreg.population.trainer"),
    ("sb3_kreg.studies",),
    ("sb3_kreg.cli", "sb3_kreg.commands", "sb3_kreg.zoo", "sb3_kreg.__main__"),
)

#: Imports that point up a layer, each made inside the one function that needs it (module: imported module).
UPWARD = {
    # `train --run_dir` of a started run: its config.yml and whether it started (the run folder's layer).
    ("sb3_kreg.config.resolve", "sb3_kreg.runs.run_folder"),
    ("sb3_kreg.config.resolve", "sb3_kreg.runs.run_state"),
}


def _layer(module: str) -> int:
    best = (-1, -1)  # (length of the longest matching prefix, its layer)
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(f"{prefix}.")) and len(prefix) > best[0]:
                best = (len(prefix), rank)
    return best[1]


def test_every_module_has_a_layer():
    graph = _graph()
    assert [name for name in graph if name != "sb3_kreg" and _layer(name) < 0] == []


def test_imports_point_down_the_layers():
    """A module imports only from its layer or those below (docs/architecture.md), but for the listed few."""
    upward = {
        (name, target)
        for name, targets in _graph().items()
        if name != "sb3_kreg"
        for target in targets
        if _layer(target) > _layer(name)
    }
    assert upward == UPWARD
