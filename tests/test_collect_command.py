"""``sb3-kreg collect RUNS_DIR RESULTS_DIR``: listed in the help, and handed to sb3_kreg.collect.collect_results."""

from __future__ import annotations

from pathlib import Path

import pytest

from sb3_kreg.cli import main


def test_the_help_lists_collect(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "collect copy a sweep's small result files (scores, configs, training logs) into a results folder" in (
        help_text
    )


def test_collect_calls_collect_results_with_the_two_folders(tmp_path, monkeypatch):
    collect = pytest.importorskip("sb3_kreg.collect")
    calls: list[tuple[Path, Path]] = []

    def collect_results(runs_dir: Path, results_dir: Path) -> int:
        calls.append((runs_dir, results_dir))
        return 0

    monkeypatch.setattr(collect, "collect_results", collect_results)
    assert main(["collect", str(tmp_path / "runs"), str(tmp_path / "results")]) == 0
    assert calls == [(tmp_path / "runs", tmp_path / "results")]
