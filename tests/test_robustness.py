"""Fig. 4 in its own module: the checks of robustness_rows, the CSV, a sweep folder's selection of policies."""

from __future__ import annotations

import csv

import pytest
import yaml

from sb3_kreg.config import ConfigError
from sb3_kreg.studies.robustness import robustness_rows, sweep_robustness, write_robustness_csv

SETTINGS = {
    "mass_scales": [0.5, 1.0],
    "n_eval_episodes": 1,
    "eval_seed": 0,
    "env_id": "sb3_kreg/PendulumMass-v0",
    "env_kwargs": {},
    "score": "normalized_return",
    "score_kwargs": {"low": -1600, "high": -150},
}


def test_rows_refuse_a_repeated_label_and_bad_jobs(tmp_path):
    models = [("a", tmp_path / "one.zip"), ("a", tmp_path / "two.zip")]
    with pytest.raises(ConfigError, match=r"every model needs its own label; repeated: 'a': .*one.zip, .*two.zip"):
        robustness_rows(models, **SETTINGS)
    with pytest.raises(ConfigError, match="jobs: expected an integer >= 1, got 0"):
        robustness_rows(models[:1], **SETTINGS, jobs=0)


def test_csv_columns_and_rows(tmp_path):
    rows = [
        {"label": "a", "model": "m.zip", "mass_scale": scale, "score_mean": 0.5, "score_min": 0.1, "score_max": 0.9}
        for scale in (0.5, 1.0)
    ]
    path = tmp_path / "robustness.csv"
    write_robustness_csv(path, rows)
    with open(path, newline="") as file:
        read = list(csv.DictReader(file))
    assert list(read[0]) == ["label", "model", "mass_scale", "score_mean", "score_min", "score_max"]
    assert [row["mass_scale"] for row in read] == ["0.5", "1.0"]


def test_sweep_without_a_section_or_a_finished_run_writes_nothing(tmp_path):
    lines: list[str] = []
    (tmp_path / "sweep.yml").write_text(yaml.safe_dump({"experiment": "x", "robustness": None}))
    assert sweep_robustness(tmp_path, echo=lines.append) is None
    (tmp_path / "sweep.yml").write_text(yaml.safe_dump({"experiment": "x", "robustness": {"arms": ["kreg"]}}))
    (tmp_path / "kreg" / "seed-0").mkdir(parents=True)  # started, not finished
    assert sweep_robustness(tmp_path, echo=lines.append) is None
    assert lines == ["[robustness] arm 'kreg' has no finished run yet: skipped"]
    assert not (tmp_path / "robustness.csv").exists()
