"""The study scripts of ``scripts/``: each has a docstring and a ``--help``, imports only the package's public
names, and is listed in ``scripts/README.md``."""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).parent.parent / "scripts"
NAMES = sorted(path.stem for path in SCRIPTS.glob("*.py"))


def _load(name):
    spec = importlib.util.spec_from_file_location(f"scripts_{name}", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_scripts_are_there():
    assert NAMES and "collect_results" not in NAMES  # `sb3-kreg collect` replaced it


@pytest.mark.parametrize("name", NAMES)
def test_a_script_says_what_it_is_for_and_has_a_help(name, capsys):
    module = _load(name)
    first_line = module.__doc__.strip().splitlines()[0]
    assert f"python scripts/{name}.py" in module.__doc__  # how to run it
    with pytest.raises(SystemExit) as stop:
        module.main(["--help"])
    assert stop.value.code == 0
    assert " ".join(first_line.split()[:4]) in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize("name", NAMES)
def test_a_script_imports_only_public_names(name):
    tree = ast.parse((SCRIPTS / f"{name}.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "sb3_kreg":
            assert not any(part.startswith("_") for part in node.module.split(".")), node.module
            public = importlib.import_module(node.module).__all__
            assert [alias.name for alias in node.names if alias.name not in public] == [], node.module
        elif isinstance(node, ast.Import):
            for alias in node.names:
                assert not any(part.startswith("_") for part in alias.name.split(".")), alias.name


def test_the_readme_lists_every_script():
    readme = (SCRIPTS / "README.md").read_text()
    listed = sorted(line.split("`")[1].removesuffix(".py") for line in readme.splitlines() if line.startswith("| `"))
    assert listed == NAMES
