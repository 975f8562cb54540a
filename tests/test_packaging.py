"""The package metadata and the sdist: a licence, links, and every file the tests read."""

import re
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")

ROOT = Path(__file__).resolve().parent.parent
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
PROJECT = PYPROJECT["project"]


def test_license_is_spdx_with_its_file_and_no_legacy_classifier():
    assert PROJECT["license"] == "MIT" and PROJECT["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("MIT License") and "Copyright (c) 2026 the sb3-kreg developers" in text
    assert not [c for c in PROJECT["classifiers"] if c.startswith("License ::")]  # an error beside an SPDX licence


def test_urls_progress_dependencies_and_the_zoo_extra_in_the_tests_extra():
    assert {"Homepage", "Repository", "Issues", "Documentation", "Changelog"} <= set(PROJECT["urls"])
    names = {dep.split(">")[0].split("[")[0].split("<")[0] for dep in PROJECT["dependencies"]}
    assert {"tqdm", "rich"} <= names
    extras = PROJECT["optional-dependencies"]
    assert set(extras["zoo"]) <= set(extras["tests"])  # CI installs .[tests,docs]: the zoo tests run there
    readme = (ROOT / "README.md").read_text()
    assert "](docs/" not in readme and "](https://raw.githubusercontent.com/" in readme  # images work on PyPI


def test_sdist_has_what_the_tests_read(tmp_path):
    build = "import sys; from setuptools import build_meta; print(build_meta.build_sdist(sys.argv[1]))"
    result = subprocess.run(
        [sys.executable, "-c", build, str(tmp_path)], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "License classifiers are deprecated" not in result.stderr and "license` as a TOML table" not in result.stderr
    with tarfile.open(tmp_path / result.stdout.strip().splitlines()[-1]) as sdist:
        names = {name.split("/", 1)[1] for name in sdist.getnames() if "/" in name}
    needed = ["LICENSE", "README.md", "pyproject.toml", "hyperparams/kreg_ddpg.yml", "sb3_kreg/version.txt"]
    needed += ["Makefile", "constraints/check-tools.txt"]
    needed += [str(path.relative_to(ROOT)) for path in (ROOT / "tests").glob("*.py")]
    needed += [str(path.relative_to(ROOT)) for path in (ROOT / "examples").glob("*.py")]
    needed += [str(path.relative_to(ROOT)) for path in (ROOT / "scripts").glob("*")]
    assert not [name for name in needed if name not in names]


def _name(requirement: str) -> str:
    match = re.match(r"[A-Za-z0-9._-]+", requirement)
    assert match, requirement
    return re.sub(r"[-_.]+", "-", match.group()).lower()


def test_check_tools_are_pinned_and_runtime_dependencies_stay_ranges():
    lines = [line.split("#")[0].strip() for line in (ROOT / "constraints" / "check-tools.txt").read_text().splitlines()]
    pins = [line for line in lines if line]
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+==[0-9][0-9A-Za-z.]*", pin) for pin in pins), pins
    pinned = {_name(pin) for pin in pins}
    assert {"ruff", "mypy", "types-pyyaml", "pytest", "sphinx", "myst-parser", "sphinx-rtd-theme"} <= pinned
    assert not pinned & {_name(dep) for dep in PROJECT["dependencies"]}
    assert not [dep for dep in PROJECT["dependencies"] if "==" in dep]
    makefile = (ROOT / "Makefile").read_text()
    assert "CHECK_TOOLS := constraints/check-tools.txt" in makefile and "-c $(CHECK_TOOLS)" in makefile
    assert '$(INSTALL_OPTS) "$(TORCH_PIN)" -e' in makefile  # check-latest's upgrade keeps torch at its pin
