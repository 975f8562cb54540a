"""report and plot of sweep folders with hand-written score curves: the transfer metrics, their intervals and
tests, the paper's numbers beside ours, value estimates, and the comparison scripts."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from _tiny import fake_sweep

from sb3_kreg.cli import main
from sb3_kreg.runs.training_log import TRAINING_COLUMNS


def test_report_differences_and_threshold(tmp_path, capsys):
    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1], [0.1, 0.2, 0.1, 0.2]]
    rising = [[0.3, 0.6, 0.7, 0.7], [0.4, 0.6, 0.8, 0.7], [0.3, 0.7, 0.7, 0.8]]
    fake_sweep(root, {"reference": flat, "kreg": rising, "same": flat})
    assert main(["report", str(root), "--threshold", "0.5"]) == 0
    text = (root / "report.md").read_text()
    table, primary = text.split("## Per run")[0].split("## Primary endpoint")
    rows = {line.split("|")[1].strip(): line for line in table.splitlines() if "|" in line}
    kreg = [cell.strip() for cell in rows["kreg"].split("|")[1:-1]]
    assert kreg[3] == "2" and kreg[4] == "3/3"  # time to the 0.5 threshold, from --threshold
    # initial: first epoch only, 0.3, 0.4, 0.3; t interval 0.3333 ± t_(0.975, 2) × 0.0577 / √3 = ± 4.303 × 0.0333
    assert kreg[5] == "0.333 [0.190, 0.477]" and kreg[6].startswith("+0.200 [+0.069, +0.331] p 0.1")

    def interval_and_p(cell):
        interval, p_values = cell.split("[")[1].split("] p ")
        low, high = (float(x) for x in interval.split(","))
        p_value, holm = p_values.split(", Holm ")
        return low, high, float(p_value), float(holm)

    # The family: 2 arms × 4 metrics = 8 tests; kreg's 4 at p 0.1, same's 4 at p 1: Holm 8 × 0.1 = 0.8.
    assert "family of 8 Δ tests" in table
    for column in (6, 8, 10, 12):  # initial, mean score, asymptotic and min.: better than the reference at 95 %
        low, high, p_value, holm = interval_and_p(kreg[column])
        # every kreg run above every reference run: 2 of the 20 splits of 3 + 3 runs are as extreme
        assert 0 < low < high and p_value == 0.1 and holm == 0.8
    same = [cell.strip() for cell in rows["same"].split("|")[1:-1]]
    assert same[3] == "never" and all(same[column].startswith("+0.000 [") for column in (6, 8, 10))
    low, high, p_value, holm = interval_and_p(same[8])
    assert low <= 0 <= high and p_value == 1.0 and holm == 1.0
    # The primary endpoint, the asymptotic Δ (0.7, 0.7, 0.8 against 0.1, 0.1, 0.2): its own family of 2 tests,
    # Welch's interval 0.6 ± t_(0.975, 4) × 0.0471 and p (t = 12.7), and the runs per arm this Δ needs, from the spread:
    # 7.849 × (0.0577² + 0.0577²) / 0.6² + 0.960 = 1.10: the least, 2.
    assert "Family: the 2 primary tests below" in primary
    assert "| kreg | 3 / 3 | +0.600 | [+0.469, +0.731] | 0.0002 | 0.10 | 0.20 | 2 |" in primary
    assert "| same | 3 / 3 | +0.000 | [-0.131, +0.131] | 1.00 | 1.00 | 1.00 | — |" in primary
    reference = [cell.strip() for cell in rows["reference"].split("|")[1:-1]]
    assert reference[6] == reference[8] == reference[10] == reference[12] == ""  # no difference to itself
    per_run = (root / "report.md").read_text().split("## Per run")[1]
    assert "| kreg | seed-1 | 4 | 2 | 0.400 | 0.625 | 0.700 | 0.600 | 3 (0.800) |" in per_run  # rising[1]
    assert main(["report", str(root)]) == 0 and "| kreg | 3 (3) | 4 | never |" in capsys.readouterr().out
    assert main(["report", str(root), "--threshold", "2"]) == 2
    assert "--threshold: expected a score in [0, 1], got 2.0" in capsys.readouterr().err
    (root / "kreg" / "seed-2" / "done").unlink()  # a run still training
    assert main(["report", str(root)]) == 0 and "| kreg | 3 (2) | 4 |" in capsys.readouterr().out
    assert main(["report", str(root), "--finished"]) == 0 and "| kreg | 2 (2) | 4 |" in capsys.readouterr().out
    # One run per arm: values without intervals; the arm cut to the epochs the reference has.
    single = tmp_path / "single"
    fake_sweep(single, {"reference": [[0.1, 0.1, 0.1, 0.1]], "kreg": [[0.5, 0.5, 0.5, 0.5, 0.9, 0.9]]})
    assert main(["report", str(single)]) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| kreg |"))
    cells = [cell.strip() for cell in row.split("|")[1:-1]]
    assert cells[7] == "0.633" and cells[8] == "+0.400" and "[" not in row and " p " not in row  # 4 common epochs


def test_compare_arms_directly(tmp_path):
    from sb3_kreg.studies.report import compare_arms_markdown
    from sb3_kreg.studies.results import load_results

    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1], [0.1, 0.2, 0.1, 0.2]]
    rising = [[0.3, 0.6, 0.7, 0.7], [0.4, 0.6, 0.8, 0.7], [0.3, 0.7, 0.7, 0.8]]
    fake_sweep(root, {"reference": flat, "kreg": rising, "same": flat})
    text = compare_arms_markdown(load_results(root), "kreg", "same")
    assert text.startswith("# fake: kreg against same\n") and "3 runs against 3, 4 epochs" in text
    # asymptotic 0.7, 0.7, 0.8 against 0.1, 0.1, 0.2: 0.6 ± t_(0.975, 4) × 0.0471; permutation p 2/20 on
    # each of the 4 metrics, Holm 4 × 0.1
    assert "| asymptotic | +0.600 | [+0.469, +0.731] | 0.0002 (" in text
    assert text.count("| 0.10 (0.40) |") == 4
    assert "| initial (epochs 1) | +0.200 | [+0.069, +0.331] |" in text
    reverse = compare_arms_markdown(load_results(root), "same", "kreg")
    assert "| asymptotic | -0.600 | [-0.731, -0.469] |" in reverse
    with pytest.raises(ValueError, match="'nope' is not an arm of"):
        compare_arms_markdown(load_results(root), "kreg", "nope")


def _script(name):
    """A module of ``scripts/`` loaded from its file."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, Path(__file__).parent.parent / "scripts" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_compare_and_interval_width_scripts(tmp_path, capsys):
    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1], [0.1, 0.2, 0.1, 0.2]]
    rising = [[0.3, 0.6, 0.7, 0.7], [0.4, 0.6, 0.8, 0.7], [0.3, 0.7, 0.7, 0.8]]
    fake_sweep(root, {"reference": flat, "kreg": rising, "same": flat})
    out = tmp_path / "compare.md"
    assert _script("compare_arms").main([str(root), "kreg", "reference", "--output", str(out)]) == 0
    assert "| asymptotic | +0.600 | [+0.469, +0.731] |" in out.read_text() == capsys.readouterr().out
    text = _script("interval_widths").interval_widths([root])
    rows = [line for line in text.splitlines() if line.startswith(f"| {root.name} |")]
    assert len(rows) == 8  # 2 arms × 4 metrics
    # with 3 runs per arm Welch's interval is wider than the percentile bootstrap's on every cell
    assert all(float(row.split(" | ")[5]) > 1 for row in rows)
    assert "8 Δ cells" in text


def test_report_initial_leaves_out_the_epochs_before_learning_starts(tmp_path):
    from sb3_kreg.studies.results import load_results

    start, tail = [0.1, 0.1], [0.5] * 6  # the untrained policy's 2 epochs, the same in every arm
    arms = {
        "reference": [[*start, 0.2, 0.3, *tail], [*start, 0.3, 0.2, *tail]],
        "kreg": [[*start, 0.6, 0.7, *tail], [*start, 0.7, 0.6, *tail]],
    }
    root = tmp_path / "sweep"
    fake_sweep(root, arms, learning_starts=20)  # 20 steps: 2 epochs of 10 score the untrained policy
    assert load_results(root).initial_skip == 2
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "epochs 3–4 of 10; the first 2 score the untrained policy" in text  # a quarter of the 8 after them
    assert "| kreg | seed-0 | 10 | never | 0.650 |" in text and "| reference | seed-1 | 10 | never | 0.250 |" in text
    row = next(line for line in text.splitlines() if line.startswith("| kreg | 2 (2) |"))
    assert "| 0.650 [0.650, 0.650] | +0.400 [+0.400, +0.400] p 0.33" in row
    # Counting them, the first quarter would be epochs 1-3: (0.1 + 0.1 + 0.6) / 3 = 0.267.
    unskipped = tmp_path / "unskipped"
    fake_sweep(unskipped, arms, learning_starts=5)  # learning starts within the first epoch: none left out
    assert load_results(unskipped).initial_skip == 0
    assert main(["report", str(unskipped)]) == 0
    text = (unskipped / "report.md").read_text()
    assert "| kreg | seed-0 | 10 | never | 0.267 |" in text and "epochs 3–4" not in text


def test_report_puts_the_papers_numbers_beside_ours(tmp_path):
    root = tmp_path / "sweep"
    flat = [[0.1, 0.1, 0.1, 0.1], [0.2, 0.1, 0.2, 0.1]]
    rising = [[0.3, 0.9, 0.9, 0.9], [0.4, 0.9, 1.0, 0.7]]
    paper = {
        "reference": {"figure": "Fig. 2a", "threshold": 0.9, "time_to_threshold": "never"},
        "kreg": {
            "figure": "Fig. 2c",
            "threshold": 0.9,
            "time_to_threshold": 148,
            "asymptotic_delta": 0.13,
            "min_asymptotic_delta": 0.29,
            "claim": "the best λ",
        },
        "still": {"figure": "Fig. 2e", "asymptotic_delta": 0.01, "claim": "like the reference | a pipe"},
    }
    fake_sweep(root, {"reference": flat, "kreg": rising, "other": flat, "still": flat}, paper)
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    section = text.split("## Beside the paper")[1].split("## Per run")[0]
    assert "ours are the epochs of 10 steps above" in section
    assert "| like the reference \\| a pipe |" in section  # a | in a claim does not end the cell
    section, needed = section.split("Runs per arm")

    def table(text):
        lines = [line.split(" | ") for line in text.splitlines() if line.startswith("| ")]
        return {cells[0][2:]: [cell.strip(" |") for cell in cells[1:]] for cells in lines}

    rows = table(section)
    assert rows["reference"] == ["Fig. 2a", "never / never", "— / 0.100 [0.100, 0.100]", "", "", ""]
    figure, ttt, asym, d_asym, d_min, claim = rows["kreg"]
    assert (figure, ttt, claim) == ("Fig. 2c", "148 / 2", "the best λ")  # same threshold: no "(at …)"
    assert asym == "— / 0.800 [-0.471, 2.071]"  # the paper states no absolute asymptotic for it; 0.8 ± 12.706 × 0.1
    # p 0.33: with 2 + 2 runs the observed split and its mirror are 2 of 6; Holm over 3 arms × 4 metrics: 1.
    # Welch: the reference has no spread, so df = 1 and 0.7 ± 12.706 × 0.1.
    cell = "{} / +0.700 [-0.571, +1.971] p 0.33, Holm 1.00"
    assert (d_asym, d_min) == (cell.format("+0.13"), cell.format("+0.29"))
    assert rows["other"][:3] == ["not in the paper", "— / never", "— / 0.100 [0.100, 0.100]"]
    # The runs per arm each of the paper's Δ would need, from the spread of ours:
    # 7.849 × (0.1414² + 0²) / 0.13² + 0.960 = 10.25 and 7.849 × 0.02 / 0.29² + 0.960 = 2.83.
    needed_rows = [line for line in needed.splitlines() if line.startswith("| kreg |") or line.startswith("| still")]
    assert needed_rows == [
        "| kreg | asymptotic | +0.13 | 0.141 / 0.000 | 11 |",
        "| kreg | min. asymptotic | +0.29 | 0.141 / 0.000 | 3 |",
        "| still | asymptotic | +0.01 | 0.000 / 0.000 | — (no spread yet) |",
    ]
    # Another threshold than the paper's: both times say which threshold they are at.
    assert main(["report", str(root), "--threshold", "0.5"]) == 0
    section = (root / "report.md").read_text().split("## Beside the paper")[1]
    assert "| kreg | Fig. 2c | 148 (at 0.9) / 2 (at 0.5) |" in section
    # An arm without runs yet, and a reference without runs yet.
    empty = tmp_path / "empty"
    fake_sweep(empty, {"reference": flat, "kreg": []}, paper)
    assert main(["report", str(empty)]) == 0
    assert "| kreg | Fig. 2c | 148 / no runs | — / no runs | +0.13 / no runs |" in (empty / "report.md").read_text()
    no_reference = tmp_path / "no-reference"
    fake_sweep(no_reference, {"reference": [], "kreg": rising}, paper)
    assert main(["report", str(no_reference)]) == 0
    rows = table((no_reference / "report.md").read_text().split("## Beside the paper")[1].split("## Per run")[0])
    assert rows["reference"][:4] == ["Fig. 2a", "never / no runs", "— / no runs", ""]
    assert rows["kreg"][3:5] == ["+0.13 / no reference runs", "+0.29 / no reference runs"]
    # Without the paper's numbers there is no such section.
    bare = tmp_path / "bare"
    fake_sweep(bare, {"reference": flat, "kreg": rising})
    assert main(["report", str(bare)]) == 0 and "Beside the paper" not in (bare / "report.md").read_text()


def test_report_and_plot_value_estimates(tmp_path, capsys):
    root = tmp_path / "sweep"
    curves = {"reference": [[0.1, 0.1, 0.1, 0.1]] * 3, "kreg": [[0.3, 0.9, 0.9, 0.9], [0.3, 0.9, 0.2, 0.1]]}
    fake_sweep(root, curves)
    for arm, seed, values in (
        ("reference", 0, ",,20,30"),
        ("reference", 1, ",,20"),  # collected before its last epoch: too short for these 4 epochs
        ("kreg", 0, ",5,30,12"),
        ("kreg", 1, ",50,400,900"),
    ):
        rows = [f"{i + 1},{(i + 1) * 10},{v},," for i, v in enumerate(values.split(","))]
        (root / arm / f"seed-{seed}" / "training.csv").write_text("\n".join([",".join(TRAINING_COLUMNS), *rows]) + "\n")
    assert main(["plot", str(root)]) == 0 and (root / "figures" / "value_estimates.png").stat().st_size > 0
    assert main(["report", str(root)]) == 0
    per_run = (root / "report.md").read_text().split("## Per run")[1]
    assert per_run.count("value estimate (max)") == 1
    assert "| reference | seed-0 | 4 | never | 0.100 | 0.100 | 0.100 | 0.000 | 1 (0.100) | 30 (30) |" in per_run
    assert "| reference | seed-1 | 4 | never | 0.100 | 0.100 | 0.100 | 0.000 | 1 (0.100) | — |" in per_run
    assert "| reference | seed-2 | 4 | never | 0.100 | 0.100 | 0.100 | 0.000 | 1 (0.100) | — |" in per_run  # no file
    assert "| kreg | seed-0 | 4 | 2 | 0.300 | 0.750 | 0.900 | 0.800 | 2 (0.900) | 12 (30) |" in per_run
    assert "| kreg | seed-1 | 4 | 2 | 0.300 | 0.375 | 0.100 | 0.000 | 2 (0.900) | 900 (900) |" in per_run
    # Without training.csv: no column, no figure.
    bare = tmp_path / "bare"
    fake_sweep(bare, {"reference": [[0.1, 0.1]]})
    assert main(["plot", str(bare)]) == 0 and not (bare / "figures" / "value_estimates.png").exists()
    assert main(["report", str(bare)]) == 0 and "value estimate" not in (bare / "report.md").read_text()


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda root: _edit_record(root, threshold="high"), "threshold: expected a score in (0, 1], got 'high'"),
        (lambda root: _edit_record(root, threshold=1.5), "threshold: expected a score in (0, 1], got 1.5"),
        (lambda root: _edit_record(root, epoch_steps="5k"), "epoch_steps: expected an int >= 1, got '5k'"),
        (lambda root: _edit_record(root, arms=["reference", "kreg"]), "arms: expected a mapping"),
        (lambda root: _edit_record(root, arms={"../x": {}}), "'../x' is not an arm folder's name"),
        (lambda root: _edit_record(root, reference=["reference"]), "reference: expected a non-empty string"),
        (lambda root: _edit_record(root, experiment=["fake"]), "experiment: expected a non-empty string"),
        (
            lambda root: _edit_record(root, arms={"reference": {}, "kreg": {"paper": {"asymptotic": "high"}}}),
            "arms: kreg: paper: asymptotic: expected a number in [0, 1], got 'high'",
        ),
        (lambda root: (root / "sweep.yml").write_text("arms: [unclosed\n"), "sweep.yml: invalid YAML at line 2"),
        (lambda root: (root / "sweep.yml").write_text("- a list\n"), "expected a mapping"),
        (
            lambda root: (root / "kreg" / "seed-0" / "config.yml").write_text("hyperparams: {\n"),
            "seed-0/config.yml: invalid YAML at line 2",
        ),
        (
            lambda root: (root / "kreg" / "seed-0" / "training.csv").write_text(
                "epoch,timesteps,q_estimate\n1,10,lots\n"
            ),
            "training.csv': line 2, q_estimate: expected a number or nothing, got 'lots'",
        ),
        (
            lambda root: (root / "kreg" / "seed-0" / "training.csv").write_text("timesteps,q_estimate\n10,1\n"),
            "training.csv': its header is ['timesteps', 'q_estimate'], expected a training log's",
        ),
        (
            lambda root: (root / "kreg" / "seed-1" / "scores.csv").write_text(
                "epoch,timesteps,score_mean,score_min,score_max\n1,10,0.3,0.2,0.4\n2,20,nan,0.4,0.6\n"
            ),
            "seed-1/scores.csv: score_mean is nan at epoch 2, expected a finite score",
        ),
        (
            lambda root: (root / "robustness.csv").write_bytes(b"label,mass_scale\nx,heavy\n"),
            "robustness.csv', line 2: not a robustness CSV",
        ),
    ],
)
def test_a_damaged_sweep_folder_is_one_clear_error(tmp_path, capsys, damage, message):
    root = tmp_path / "sweep"
    fake_sweep(root, {"reference": [[0.1, 0.2]] * 2, "kreg": [[0.3, 0.5]] * 2}, learning_starts=0)
    damage(root)
    for command in (["report", str(root)], ["plot", str(root)]):
        assert main(command) == 2
        error = capsys.readouterr().err
        assert message in error and "Traceback" not in error, error
    assert not (root / "report.md").exists() and not (root / "figures").exists()


def _edit_record(root: Path, **fields: object) -> None:
    record = yaml.safe_load((root / "sweep.yml").read_text())
    (root / "sweep.yml").write_text(yaml.safe_dump({**record, **fields}))


def test_stray_seed_folders_are_not_runs(tmp_path):
    root = tmp_path / "sweep"
    fake_sweep(root, {"reference": [[0.1, 0.2]] * 2, "kreg": [[0.3, 0.5]] * 2})
    for stray in ("seed-old", "seed-01", "seed-٣"):  # not as a sweep names its runs
        (root / "kreg" / stray).mkdir()
        (root / "kreg" / stray / "scores.csv").write_text("garbage")
    (root / "kreg" / "seed-10").mkdir()  # a run without an epoch yet
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "| kreg | 2 (2) |" in text and "seed-old" not in text and "seed-01" not in text


def test_a_sweep_without_its_reference_arm_or_labels_is_reported(tmp_path):
    # A sweep of some arms only (`sweep --arms kreg`) records the experiment's reference, but not its runs.
    root = tmp_path / "sweep"
    fake_sweep(root, {"kreg": [[0.3, 0.5]] * 2})
    record = yaml.safe_load((root / "sweep.yml").read_text())
    record["arms"]["kreg"]["label"] = ""
    (root / "sweep.yml").write_text(yaml.safe_dump(record))
    assert main(["report", str(root)]) == 0
    assert "| kreg | 2 (2) |" in (root / "report.md").read_text()  # an empty label: the arm's folder name


def test_report_and_plot_of_some_seeds_only_leave_the_others_out_and_say_so(tmp_path, capsys):
    root = tmp_path / "sweep"
    low = [[0.1 + 0.01 * i] * 4 for i in range(4)]
    high = [[0.5 + 0.01 * i] * 4 for i in range(3)] + [[0.9] * 4]  # seed 3 far above the others
    analysis = {"registered": "2026-12-16", "primary": "mean_score", "comparisons": ["kreg"], "stages": [3, 4]}
    fake_sweep(root, {"reference": low, "kreg": high}, analysis=analysis, seeds=[0, 1, 2, 3])
    assert main(["report", str(root), "--finished", "--seeds", "0", "1", "2", "--output", str(tmp_path / "a.md")]) == 0
    first = (tmp_path / "a.md").read_text()
    assert first.startswith("# fake, seeds 0–2\n")
    assert "| kreg | 3 (3) | 4 |" in first and "seed-3" not in first
    assert "Look at **3 runs per arm**" in first and "the next registered look is at 4." in first
    # +0.400: the mean score of seeds 0-2 (0.51 against 0.11); seed 3 would make it +0.475
    assert "| +0.400 |" in first.split("## Pre-registered analysis")[1]
    assert main(["report", str(root), "--finished"]) == 0
    every = (root / "report.md").read_text()
    assert every.startswith("# fake\n") and "| kreg | 4 (4) | 4 |" in every and "Look at **4 runs per arm**" in every
    # A selection without one of a look's seeds gives no look: a later seed never stands in for it.
    assert main(["report", str(root), "--seeds", "0", "1", "3", "--output", str(tmp_path / "b.md")]) == 0
    assert "Look at" not in (tmp_path / "b.md").read_text()
    assert main(["plot", str(root), "--finished", "--seeds", "0", "2", "--output", str(tmp_path / "figures")]) == 0
    assert (tmp_path / "figures" / "scores.png").stat().st_size > 0
    capsys.readouterr()
    for seeds, message in (
        (["7"], "holds no scored run of seeds 7"),
        (["-1"], "--seeds: expected one or more seeds (integers >= 0), got [-1]"),
    ):
        assert main(["report", str(root), "--seeds", *seeds]) == 2
        assert message in capsys.readouterr().err
    assert main(["report", str(root / "kreg" / "seed-0"), "--seeds", "0"]) == 2
    assert "--seeds selects the runs of a sweep folder" in capsys.readouterr().err


def test_report_marks_the_resumed_runs_and_says_how_many(tmp_path):
    import json

    root = tmp_path / "sweep"
    fake_sweep(root, {"reference": [[0.1, 0.2], [0.2, 0.3]], "kreg": [[0.3, 0.4], [0.5, 0.6], [0.4, 0.5]]})
    records = {
        ("reference", 0): {"wall_time_s": 50.0, "train_time_s": 49.0, "resumed_after": []},
        ("kreg", 0): {"wall_time_s": 20.0, "train_time_s": 60.0, "resumed_after": [1]},
        ("kreg", 1): {"wall_time_s": 20.0, "train_time_s": 90.0},  # recorded before the epochs were: its times
        ("kreg", 2): {"wall_time_s": 20.0, "train_time_s": 90.0, "resumed_after": [1, 3]},
        ("reference", 1): {"wall_time_s": 20.0},  # before training times were recorded: not known
    }
    for (arm, seed), record in records.items():
        (root / arm / f"seed-{seed}" / "done").write_text(json.dumps(record))
    assert main(["report", str(root)]) == 0
    per_run = (root / "report.md").read_text().split("## Per run")[1]
    rows = {tuple(cell.strip() for cell in line.split("|")[1:3]) for line in per_run.splitlines() if "| seed-" in line}
    assert rows == {
        ("reference", "seed-0"),
        ("reference", "seed-1"),  # not known: not marked
        ("kreg", "seed-0 (resumed after epoch 1)"),
        ("kreg", "seed-1 (resumed)"),
        ("kreg", "seed-2 (resumed after epochs 1, 3)"),
    }
    assert "Resumed from a checkpoint: 3 of 5 finished runs (marked); not known for 1, whose records" in per_run
    (root / "kreg" / "seed-1" / "done").unlink()  # still training: partial, and not counted
    assert main(["report", str(root)]) == 0
    per_run = (root / "report.md").read_text().split("## Per run")[1]
    assert "| kreg | seed-1 (partial) |" in per_run
    assert "Resumed from a checkpoint: 2 of 4 finished runs (marked); not known for 1," in per_run
    for seed in (0, 2):
        (root / "kreg" / f"seed-{seed}" / "done").write_text(json.dumps({"resumed_after": []}))
    assert main(["report", str(root)]) == 0 and "Resumed" not in (root / "report.md").read_text()


def test_report_says_which_machines_and_releases_the_runs_trained_with(tmp_path):
    import json

    root = tmp_path / "sweep"
    fake_sweep(root, {"reference": [[0.1, 0.2], [0.2, 0.3]], "kreg": [[0.3, 0.4], [0.5, 0.6]]})
    a = {"cpu": "EPYC", "torch": "2.13.0", "numpy": "2.4.6"}
    b = {"cpu": "Xeon", "torch": "2.13.0", "numpy": "2.3.5"}

    def report(machines_by_run):
        for (arm, seed), machines in machines_by_run.items():
            record = {"resumed_after": []} if machines is None else {"resumed_after": [], "machines": machines}
            (root / arm / f"seed-{seed}" / "done").write_text(json.dumps(record))
        assert main(["report", str(root)]) == 0
        return (root / "report.md").read_text().split("## Per run")[1]

    runs = [("reference", 0), ("reference", 1), ("kreg", 0), ("kreg", 1)]
    assert "Trained on" not in report(dict.fromkeys(runs))  # none recorded: nothing said
    per_run = report({key: [a] for key in runs})
    assert "Trained on one machine and set of releases (CPU EPYC, torch 2.13.0, NumPy 2.4.6)." in per_run
    per_run = report({**{key: [a] for key in runs}, ("kreg", 1): [a, b], ("reference", 1): None})
    assert (
        "Trained on 2 machines or sets of releases (CPU EPYC, NumPy 2.4.6: 3 runs; CPU Xeon, NumPy 2.3.5: 1 run)"
        in per_run
    )
    assert "not draws of the same kind" in per_run
    assert "; not recorded for 1 of 4 finished runs (or some of their processes)." in per_run
    # a hand-edited record cannot break the report's layout: one short line whatever it holds
    per_run = report({key: [{"cpu": "EPYC\n\n# not a heading " + "x" * 500}] for key in runs})
    (line,) = [line for line in per_run.splitlines() if line.startswith("Trained on")]
    assert "CPU EPYC # not a heading x" in line and line.endswith("…).") and len(line) < 200
    assert not any(line.startswith("# not a heading") for line in per_run.splitlines())
