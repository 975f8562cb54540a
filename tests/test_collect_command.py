"""``sb3-kreg collect RUNS_DIR RESULTS_DIR [--finished]``: listed in the help, handed to
sb3_kreg.studies.collect.collect_results, and its errors are a bad command line's."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_kreg.cli import main
from sb3_kreg.studies import collect


def test_the_help_lists_collect(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "collect copy a sweep's small result files (scores, configs, training logs) into a results folder" in (
        help_text
    )


def test_collect_calls_collect_results_with_the_two_folders(tmp_path, monkeypatch, capsys):
    calls: list[tuple[Path, Path, bool]] = []

    def collect_results(runs_dir: Path, results_dir: Path, finished_only: bool = False) -> int:
        calls.append((runs_dir, results_dir, finished_only))
        return 3

    monkeypatch.setattr(collect, "collect_results", collect_results)
    assert main(["collect", str(tmp_path / "runs"), str(tmp_path / "results")]) == 0  # not the count of runs
    assert calls == [(tmp_path / "runs", tmp_path / "results", False)]
    assert capsys.readouterr().out == f"collected 3 run folders into {tmp_path / 'results'}\n"
    assert main(["collect", str(tmp_path / "runs"), str(tmp_path / "results"), "--finished"]) == 0
    assert calls[-1] == (tmp_path / "runs", tmp_path / "results", True)
    assert capsys.readouterr().out == f"collected 3 finished run folders into {tmp_path / 'results'}\n"


def test_collect_refuses_a_missing_runs_folder(tmp_path, capsys):
    assert main(["collect", str(tmp_path / "runs"), str(tmp_path / "results")]) == 2
    assert "sb3-kreg collect: error: runs folder" in capsys.readouterr().err
    assert not (tmp_path / "results").exists()
