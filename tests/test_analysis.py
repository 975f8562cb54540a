"""The pre-registered analysis: Holm across comparisons with a fixed sequence of endpoints within each, the
registered looks, and its section of ``sb3-kreg report``."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import yaml
from _tiny import fake_sweep

from sb3_kreg.cli import main
from sb3_kreg.studies.analysis import registered_analysis
from sb3_kreg.studies.results import load_results
from sb3_kreg.studies.statistics import holm, holm_fixed_sequence

ALL_ABOVE = 2 / 252  # 5 runs against 5, every run of one arm above every run of the other


def test_holm_fixed_sequence_is_holm_with_one_endpoint_and_a_fixed_sequence_with_one_comparison():
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = rng.random(int(rng.integers(1, 6))) ** 3
        np.testing.assert_allclose(holm_fixed_sequence(p[:, None]).ravel(), holm(p))
        np.testing.assert_allclose(holm_fixed_sequence(p[None, :]).ravel(), np.maximum.accumulate(p))
    # The first comparison's level goes to its own second endpoint before the other comparison gets it.
    np.testing.assert_allclose(holm_fixed_sequence([[0.01, 0.03], [0.02, 0.5]]), [[0.02, 0.06], [0.04, 0.5]])
    adjusted = holm_fixed_sequence(rng.random((3, 4)))
    assert np.all(np.diff(adjusted, axis=1) >= 0)  # never below an endpoint before it
    with pytest.raises(ValueError, match="m × r array"):
        holm_fixed_sequence([0.1, 0.2])
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        holm_fixed_sequence([[0.1, 1.5]])


def test_holm_fixed_sequence_keeps_the_family_wise_error_rate():
    """Simulated p-values: at α = 0.05 no more false rejections than α allows, also where one comparison's
    primary is a true effect and its secondary is not (where Holm on the primaries with each secondary then
    tested at α would reject a true null about twice as often: 1 − 0.95² ≈ 0.098)."""
    rng = np.random.default_rng(1)
    n, alpha = 4000, 0.05
    tolerance = 3 * np.sqrt(alpha * (1 - alpha) / n)
    global_null = sum(bool((holm_fixed_sequence(rng.random((3, 2))) <= alpha).any()) for _ in range(n)) / n
    assert global_null <= alpha + tolerance
    errors = 0
    for _ in range(n):
        p = rng.random((2, 2))
        p[0, 0] = 1e-6  # comparison 0's primary: a real difference; everything else: none
        rejected = holm_fixed_sequence(p) <= alpha
        errors += bool(rejected[0, 1] or rejected[1].any())
    assert errors / n <= alpha + tolerance


def _closed_test(p, alpha):
    """Brute force: the closed test of Bonferroni-weighted intersections for the same graph (comparisons ×
    chains), each intersection's weights found by removing the hypotheses outside it one at a time."""
    m, r = p.shape
    nodes = [(j, k) for j in range(m) for k in range(r)]
    rejected = set()
    for i in nodes:
        holds = True
        for size in range(1, len(nodes) + 1):
            for subset in itertools.combinations(nodes, size):
                if i not in subset:
                    continue
                weight = {n: (1 / m if n[1] == 0 else 0.0) for n in nodes}
                edge = {}
                for j, k in nodes:
                    if k + 1 < r:
                        edge[(j, k), (j, k + 1)] = 1.0
                    elif m > 1:
                        edge.update({((j, k), (o, 0)): 1 / (m - 1) for o in range(m) if o != j})
                alive = list(nodes)
                for gone in [n for n in nodes if n not in subset]:
                    alive.remove(gone)
                    for n in alive:
                        weight[n] += weight[gone] * edge.get((gone, n), 0.0)
                    new = {}
                    for x in alive:
                        for y in alive:
                            if x != y:
                                loop = edge.get((x, gone), 0) * edge.get((gone, x), 0)
                                through = edge.get((x, gone), 0) * edge.get((gone, y), 0)
                                new[x, y] = (edge.get((x, y), 0) + through) / (1 - loop) if loop < 1 else 0.0
                    edge = new
                if not any(p[n] <= weight[n] * alpha for n in subset):
                    holds = False
                    break
            if not holds:
                break
        if holds:
            rejected.add(i)
    return rejected


def test_holm_fixed_sequence_agrees_with_the_closed_test():
    rng = np.random.default_rng(2)
    for _ in range(30):
        p = rng.random((3, 2)) ** 4
        adjusted = holm_fixed_sequence(p)
        for alpha in (0.01, 0.05, 0.2):
            assert {tuple(int(x) for x in n) for n in np.argwhere(adjusted <= alpha)} == _closed_test(p, alpha)


def _analysis(**overrides):
    return {
        "registered": "2026-12-16",
        "primary": "mean_score",
        "secondary": ["asymptotic"],
        "comparisons": ["good", "same"],
        **overrides,
    }


def _runs(level, n=5, epochs=8):
    return [[level + 0.01 * i] * epochs for i in range(n)]


def test_registered_analysis_at_its_look(tmp_path, capsys):
    root = tmp_path / "sweep"
    fake_sweep(
        root,
        {"reference": _runs(0.1), "good": _runs(0.5), "same": _runs(0.1)},
        paper={"good": {"figure": "Fig. 2c", "asymptotic_delta": 0.01, "min_asymptotic_delta": 0.29}},
        analysis=_analysis(stages=[5, 10]),
    )
    analysis = registered_analysis(load_results(root))
    assert analysis is not None and analysis.stage == 5 and analysis.next_stage == 10 and analysis.n_epochs == 8
    tests = {(t.arm, t.metric): t for t in analysis.tests}
    good = tests["good", "mean_score"]
    assert good.diff == pytest.approx(0.4) and good.p_value == pytest.approx(ALL_ABOVE)
    # 2 looks, each at 0.05 / 2; 2 comparisons: the primary at α/2; once it holds, its level passes on.
    assert analysis.level == pytest.approx(0.025) and analysis.seeds == (0, 1, 2, 3, 4)
    assert good.adjusted == pytest.approx(2 * ALL_ABOVE) and good.holds
    assert tests["good", "asymptotic"].adjusted == pytest.approx(2 * ALL_ABOVE) and tests["good", "asymptotic"].holds
    same = tests["same", "mean_score"]
    assert same.p_value == 1.0 and not same.holds and not tests["same", "asymptotic"].tested
    # Runs per arm needed, at the comparisons' first level (0.025 / 2) with 80 % power: each endpoint's observed
    # Δ, then the paper's Δ of an endpoint in the chain (min. asymptotic is not, so its +0.29 is left out).
    needed = {(n.arm, n.metric, n.source): (n.effect, n.runs) for n in analysis.needed}
    assert list(needed) == [
        ("good", "mean_score", "observed"),
        ("good", "asymptotic", "observed"),
        ("good", "asymptotic", "paper"),
        ("same", "mean_score", "observed"),
        ("same", "asymptotic", "observed"),
    ]
    assert needed["good", "mean_score", "observed"] == (pytest.approx(0.4), 2)
    # (2.498 + 0.842)² × (2 × 0.00025) / 0.01² + 2.498² / 4 = 55.76 + 1.56 = 57.3
    assert needed["good", "asymptotic", "paper"] == (0.01, 58)
    assert needed["same", "mean_score", "observed"] == (0.0, None)  # no difference: nothing to need
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "## Pre-registered analysis" in text and "## Primary endpoint: asymptotic performance" not in text
    assert "Look at **5 runs per arm** (seeds 0–4" in text and "the next registered look is at 10" in text
    assert "at most 0.025 (α = 0.05 / 2 looks)" in text
    rows = [line for line in text.split("## Pre-registered analysis")[1].splitlines() if line.startswith("| good |")]
    assert rows[0].startswith("| good | mean score | 5 / 5 | 0.520 [") and rows[0].endswith(
        "| 0.008 | 0.016 | higher than the reference |"
    )
    section = text.split("## Pre-registered analysis")[1]
    same_rows = [line for line in section.splitlines() if line.startswith("| same | ")]
    assert "| 1.000 | 1.000 | not shown |" in same_rows[0]
    assert "| same | mean score | +0.000 | observed | — (no difference) |" in section
    assert "| good | asymptotic | +0.010 | the paper | 58 |" in section
    assert same_rows[1].endswith("| not tested (mean score not shown) |")


def _with_preset(root, seeds):
    """Record the preset in sweep.yml and its seeds in the sweep's copy of the experiment file."""
    record = yaml.safe_load((root / "sweep.yml").read_text())
    (root / "sweep.yml").write_text(yaml.safe_dump({**record, "preset": "cpu"}))
    (root / "experiment.yml").write_text(yaml.safe_dump({"presets": {"cpu": {"seeds": seeds}}}))


def test_no_test_before_the_first_look(tmp_path):
    early = tmp_path / "early"
    fake_sweep(early, {"reference": _runs(0.1, 4), "good": _runs(0.5, 4), "same": _runs(0.1, 4)}, analysis=_analysis())
    (early / "good" / "seed-3" / "done").unlink()
    analysis = registered_analysis(load_results(early))  # no stages and no preset: no look is known
    assert analysis is not None and analysis.looks == () and analysis.stage is None and analysis.tests == ()
    assert main(["report", str(early)]) == 0
    assert "nothing is tested" in (early / "report.md").read_text()
    _with_preset(early, 5)  # one look, at the preset's 5 seeds
    analysis = registered_analysis(load_results(early))
    assert analysis is not None and analysis.stage is None and analysis.next_stage == 5 and analysis.level == 0.05
    assert analysis.finished == {"reference": 4, "good": 3, "same": 4}
    assert main(["report", str(early)]) == 0
    assert "No registered look yet: the first is at 5 finished runs per arm" in (early / "report.md").read_text()


def test_a_look_waits_for_its_seeds_and_uses_no_others(tmp_path):
    root = tmp_path / "sweep"
    reference = [*_runs(0.1, 5), [0.9] * 8]
    fake_sweep(root, {"reference": reference, "good": _runs(0.5, 6), "same": _runs(0.1, 6)}, analysis=_analysis())
    _with_preset(root, 5)
    (root / "reference" / "seed-1" / "done").unlink()  # seed 1 still training: seed 5 does not stand in
    analysis = registered_analysis(load_results(root))
    assert analysis is not None and analysis.stage is None and analysis.finished["reference"] == 5
    (root / "reference" / "seed-1" / "done").write_text("")
    analysis = registered_analysis(load_results(root))
    assert analysis is not None and analysis.stage == 5 and analysis.seeds == (0, 1, 2, 3, 4)
    test = next(t for t in analysis.tests if t.arm == "good" and t.metric == "mean_score")
    assert test.against_mean == pytest.approx(0.12)  # seeds 0-4: the sixth run (0.9) is left out
    # Of two reached stages the later one is the look.
    staged = tmp_path / "staged"
    arms = {"reference": _runs(0.1, 5), "good": _runs(0.5, 5), "same": _runs(0.1, 5)}
    fake_sweep(staged, arms, analysis=_analysis(stages=[3, 5, 8]))
    analysis = registered_analysis(load_results(staged))
    assert analysis is not None and analysis.stage == 5 and analysis.next_stage == 8
    assert analysis.level == pytest.approx(0.05 / 3)


def test_a_look_that_pools_stages_reports_each_stage_and_a_within_stage_test(tmp_path):
    from sb3_kreg.studies.statistics import permutation_test, stratified_permutation_test

    # Stage 2 (seeds 4-7) ran on a machine that scores every run 0.4 higher; within each stage "good" is ahead.
    def curves(level):
        return [[level + 0.01 * (i % 4) + (0.4 if i >= 4 else 0.0)] * 8 for i in range(8)]

    root = tmp_path / "sweep"
    fake_sweep(
        root,
        {"reference": curves(0.1), "good": curves(0.15), "same": curves(0.1)},
        analysis=_analysis(stages=[4, 8]),
    )
    analysis = registered_analysis(load_results(root))
    assert analysis is not None and analysis.stage == 8
    rows = {(row.arm, row.metric): row for row in analysis.by_stage}
    assert set(rows) == {(c, m) for c in ("good", "same") for m in ("mean_score", "asymptotic")}
    good = rows["good", "mean_score"]
    assert good.stages == ((0, 3), (4, 7))
    assert [w.diff for w in good.welch] == [pytest.approx(0.05), pytest.approx(0.05)]
    ours = np.array([0.15 + 0.01 * (i % 4) + (0.4 if i >= 4 else 0.0) for i in range(8)])
    theirs = ours - 0.05
    stage = [0] * 4 + [1] * 4
    assert good.p_value == pytest.approx(stratified_permutation_test(ours, theirs, stage, stage, exact_splits=10**6))
    assert good.p_value < permutation_test(ours, theirs, exact_splits=10**6)  # the stage shift left out
    assert rows["same", "mean_score"].p_value == 1.0
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "By stage (exploratory" in text and "| good | mean score | +0.050 [" in text
    assert "| Δ, seeds 0–3 | Δ, seeds 4–7 | within-stage permutation p |" in text
    # A look within the first stage, or with a stage of one run, has no by-stage rows.
    single = tmp_path / "single"
    fake_sweep(
        single, {"reference": curves(0.1), "good": curves(0.15), "same": curves(0.1)}, analysis=_analysis(stages=[8])
    )
    analysis = registered_analysis(load_results(single))
    assert analysis is not None and analysis.stage == 8 and analysis.by_stage == ()
    assert main(["report", str(single)]) == 0 and "By stage" not in (single / "report.md").read_text()
    tiny = tmp_path / "tiny"
    fake_sweep(
        tiny, {"reference": curves(0.1), "good": curves(0.15), "same": curves(0.1)}, analysis=_analysis(stages=[7, 8])
    )
    analysis = registered_analysis(load_results(tiny))
    assert analysis is not None and analysis.stage == 8 and analysis.by_stage == ()


def test_stages_go_by_the_seeds_order_not_their_values():
    """A look at n uses the n smallest seeds, so a stage of n runs per arm is the next seeds in order, wherever
    the seeds start and whatever gaps they have."""
    from sb3_kreg.studies.analysis import Comparison, _by_stage

    comparison = (Comparison("good", "reference", ("mean_score",)),)
    values = {("good", "mean_score"): np.arange(8.0) + 1.0, ("reference", "mean_score"): np.arange(8.0)}
    for seeds in [tuple(range(100, 108)), (5, 6, 7, 8, 20, 21, 22, 30)]:
        (row,) = _by_stage(comparison, values, seeds, (4, 8, 20))
        assert row.stages == ((seeds[0], seeds[3]), (seeds[4], seeds[7]))
        assert [w.diff for w in row.welch] == [pytest.approx(1.0), pytest.approx(1.0)]
    assert _by_stage(comparison, values, tuple(range(100, 108)), (8, 16)) == ()  # one stage


def test_a_look_with_unequal_epochs_or_a_missing_arm_tests_nothing(tmp_path):
    root = tmp_path / "sweep"
    reference = [*_runs(0.1, 4), [0.1, 0.1]]  # a finished run of another budget
    fake_sweep(root, {"reference": reference, "good": _runs(0.5), "same": _runs(0.1)}, analysis=_analysis(stages=[5]))
    analysis = registered_analysis(load_results(root))
    assert analysis is not None and analysis.stage == 5 and analysis.tests == ()
    assert analysis.problem is not None and "2 to 8 epochs" in analysis.problem
    assert main(["report", str(root)]) == 0 and "nothing is tested until" in (root / "report.md").read_text()
    # A comparison the sweep did not run (--arms): no runs yet, not a broken analysis.
    partial = tmp_path / "partial"
    fake_sweep(partial, {"reference": _runs(0.1), "good": _runs(0.5)}, analysis=_analysis(stages=[5]))
    analysis = registered_analysis(load_results(partial))
    assert analysis is not None and analysis.finished["same"] == 0 and analysis.stage is None
    assert main(["report", str(partial)]) == 0


def test_a_verdict_is_no_stronger_than_its_welch_interval(tmp_path):
    root = tmp_path / "sweep"
    skewed = [[0.2] * 8] * 4 + [[0.9] * 8]  # every run above every reference run, one run carries the mean
    analysis = _analysis(comparisons=["skewed"], secondary=[], stages=[5])
    fake_sweep(root, {"reference": _runs(0.1), "skewed": skewed}, analysis=analysis)
    result = registered_analysis(load_results(root))
    assert result is not None
    (test,) = result.tests
    assert test.p_value == pytest.approx(ALL_ABOVE) and test.holds and test.welch.ci[0] < 0
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "higher than the reference (permutation test; the Welch interval includes 0)" in text


def test_registered_endpoints_time_to_threshold_and_initial(tmp_path):
    root = tmp_path / "sweep"
    # 2 epochs before learning starts score the untrained policy, 0 in every arm; then a constant per run.
    fast = [[0.0, 0.0] + [0.91 + 0.01 * i] * 6 for i in range(5)]
    slow = [[0.0, 0.0] + [0.1 + 0.01 * i] * 6 for i in range(5)]
    analysis = {"registered": "2026-12-16", "primary": "time_to_threshold", "secondary": ["initial"], "stages": [5]}
    arms = {"reference": slow, "fast": fast, "late": [[0.0, 0.0, 0.1, 0.1, 0.9, 0.9, 0.9, 0.9]] * 5}
    fake_sweep(root, arms, learning_starts=20, analysis={**analysis, "comparisons": ["fast", "late"]})
    result = registered_analysis(load_results(root))
    assert result is not None
    ttt, initial, late, _ = result.tests
    # Every fast run reaches 0.9 at epoch 3, no reference run within 8 epochs (counted as 9): 3 − 9.
    assert ttt.diff == pytest.approx(-6) and ttt.holds
    assert initial.diff == pytest.approx(0.81) and initial.holds  # the untrained epochs left out
    assert main(["report", str(root)]) == 0
    assert "| time to threshold | 5 / 5 | 3.000 [" in (root / "report.md").read_text()
    assert "earlier than the reference" in (root / "report.md").read_text()
    # "late" reaches 0.9 at epoch 5, after "fast" (epoch 3): against it, later.
    slower = tmp_path / "slower"
    fake_sweep(slower, {"reference": fast, "late": arms["late"]}, analysis={**analysis, "comparisons": ["late"]})
    assert main(["report", str(slower)]) == 0 and "later than the reference" in (slower / "report.md").read_text()
    assert late.diff == pytest.approx(5 - 9)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"analysis": _analysis(primary="area")}, "analysis: unknown metric 'area'"),
        ({"analysis": "primary: mean_score"}, "analysis: expected a mapping of key: value, got str"),
        ({"analysis": _analysis(comparisons=["good", "good"])}, "comparisons"),
        ({"analysis": _analysis(secondary=["mean_score"])}, "tested twice"),
        ({"analysis": _analysis(order="adaptive")}, "order: expected one of ['fixed'], got 'adaptive'"),
        ({"seeds": "0-4"}, "seeds: expected a list of ints >= 0, got '0-4'"),
    ],
)
def test_a_damaged_recorded_analysis_is_one_clear_error(tmp_path, capsys, edit, message):
    root = tmp_path / "sweep"
    fake_sweep(root, {"reference": _runs(0.1), "good": _runs(0.5), "same": _runs(0.1)}, analysis=_analysis())
    record = yaml.safe_load((root / "sweep.yml").read_text())
    (root / "sweep.yml").write_text(yaml.safe_dump({**record, **edit}))
    assert main(["report", str(root)]) == 2
    error = capsys.readouterr().err
    assert message in error and "sweep.yml" in error and "Traceback" not in error
    assert not (root / "report.md").exists()


def test_comparisons_against_other_arms_with_their_own_endpoints_including_retention(tmp_path, capsys):
    """The confirmatory design: a remedy against fine-tune on retention, and against the reference on mean score,
    Holm over the two."""
    root = tmp_path / "sweep"
    remedy = [[0.85 + 0.01 * i] * 8 for i in range(5)]  # keeps ≈ all of its 0.9 prior
    fine_tune = [[0.9, 0.04 + 0.01 * i, *[0.3] * 6] for i in range(5)]  # falls to 0.04–0.08, then 0.3
    analysis = {
        "registered": "2026-12-24",
        "comparisons": [
            {"arm": "remedy", "against": "fine-tune", "primary": "retention"},
            {"arm": "remedy", "primary": "mean_score"},
        ],
        "stages": [5],
    }
    arms = {"reference": _runs(0.5), "remedy": remedy, "fine-tune": fine_tune}
    fake_sweep(root, arms, analysis=analysis, prior_score={"remedy": 0.9, "fine-tune": 0.9})
    result = registered_analysis(load_results(root))
    assert result is not None and result.problem is None and result.family == ("reference", "remedy", "fine-tune")
    retention, mean_score = result.tests
    assert (retention.arm, retention.against, retention.metric) == ("remedy", "fine-tune", "retention")
    # Retention from epoch 1 (learning_starts 0): min over the epochs / 0.9.
    assert retention.mean == pytest.approx(np.mean([(0.85 + 0.01 * i) / 0.9 for i in range(5)]))
    assert retention.against_mean == pytest.approx(np.mean([(0.04 + 0.01 * i) / 0.9 for i in range(5)]))
    assert (mean_score.against, mean_score.metric) == ("reference", "mean_score")
    # Holm over two comparisons of one endpoint each: the smaller p doubled, the larger kept (both at 2/252).
    assert retention.p_value == pytest.approx(ALL_ABOVE) and retention.adjusted == pytest.approx(2 * ALL_ABOVE)
    assert retention.holds and mean_score.holds
    assert [(n.arm, n.against, n.metric) for n in result.needed] == [
        ("remedy", "fine-tune", "retention"),
        ("remedy", "reference", "mean_score"),
    ]
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "Comparisons, each with its endpoints (primary first): remedy against fine-tune: retention; remedy " in text
    assert "| remedy vs fine-tune | retention | 5 / 5 |" in text and "higher than fine-tune |" in text
    assert "| remedy | mean score | 5 / 5 |" in text and "higher than the reference |" in text


def test_retention_of_an_arm_that_does_not_start_from_its_prior_is_not_tested(tmp_path):
    root = tmp_path / "sweep"
    analysis = {
        "registered": "2026-12-24",
        "comparisons": [{"arm": "remedy", "primary": "retention"}],  # the reference has no prior
        "stages": [5],
    }
    fake_sweep(root, {"reference": _runs(0.5), "remedy": _runs(0.8)}, analysis=analysis, prior_score={"remedy": 0.9})
    result = registered_analysis(load_results(root))
    assert result is not None and result.tests == ()
    assert result.problem is not None and "reference/seed-0 has no retention" in result.problem


@pytest.mark.parametrize(
    ("comparisons", "message"),
    [
        ([{"arm": "good", "against": "good", "primary": "retention"}], "'good' against 'good': expected another arm"),
        ([{"arm": "good", "secondary": ["asymptotic"]}], "secondary without primary"),
        ([{"arm": "good", "primary": "retention", "versus": "same"}], "versus"),
        ([{"against": "same", "primary": "retention"}], "arm is missing"),
        (["good", {"arm": "good", "primary": "retention"}], "'good' against 'reference' is made twice"),
        (
            ["good", {"arm": "same", "against": "good", "primary": "retention"}],
            "every comparison tests the same number of endpoints",
        ),
        ([3], "expected an arm or a mapping"),
        (
            [
                {"arm": "good", "against": "same", "primary": "retention"},
                {"arm": "same", "against": "good", "primary": "retention"},
            ],
            "'same' against 'good' is made twice",
        ),
    ],
)
def test_a_bad_comparison_is_one_clear_error(tmp_path, capsys, comparisons, message):
    root = tmp_path / "sweep"
    fake_sweep(
        root,
        {"reference": _runs(0.1), "good": _runs(0.5), "same": _runs(0.1)},
        analysis=_analysis(comparisons=comparisons),
    )
    assert main(["report", str(root)]) == 2
    error = capsys.readouterr().err
    assert message in error and "Traceback" not in error
    assert not (root / "report.md").exists()


def test_a_comparison_against_an_arm_the_experiment_lacks_is_refused():
    from sb3_kreg.config import ConfigError
    from sb3_kreg.config.experiment import check_analysis

    section = _analysis(comparisons=[{"arm": "good", "against": "nobody"}])
    with pytest.raises(ConfigError, match="'good' against 'nobody': expected another arm of"):
        check_analysis(section, "x.yml: analysis", ["reference", "good"], "reference")


def test_arms_compared_on_retention_alone_may_have_other_budgets(tmp_path):
    """Retention is a ratio within each run: a warm-up arm of 10 epochs against fine-tune of 8 is tested; the same
    arms compared on mean score are not."""
    remedy = [[0.85 + 0.01 * i] * 10 for i in range(5)]
    fine_tune = [[0.9, 0.04 + 0.01 * i, *[0.3] * 6] for i in range(5)]
    arms = {"reference": _runs(0.5), "remedy": remedy, "fine-tune": fine_tune}
    for endpoints, tested in ((["retention"], True), (["mean_score"], False)):
        root = tmp_path / endpoints[0]
        comparison = {"arm": "remedy", "against": "fine-tune", "primary": endpoints[0]}
        analysis = {"registered": "2026-12-24", "comparisons": [comparison], "stages": [5]}
        fake_sweep(root, arms, analysis=analysis, prior_score={"remedy": 0.9, "fine-tune": 0.9})
        result = registered_analysis(load_results(root))
        assert result is not None and bool(result.tests) is tested
        assert (result.problem is None) is tested


def test_beside_the_tests_how_many_runs_carry_a_difference_and_the_mean_after_learning_starts(tmp_path):
    """Exploratory tables of a look: the difference with the arm's strongest runs left out one by one, and the mean
    score over the epochs after learning starts (here 2 epochs of 10 steps before learning_starts = 20)."""
    from sb3_kreg.studies.analysis import carried_by

    # two strong runs carry the difference: without both, the arm is the reference
    arm = [[0.9, 0.9] + [0.8] * 6, [0.9, 0.9] + [0.7] * 6] + [[0.9, 0.9] + [0.1] * 6] * 3
    root = tmp_path / "sweep"
    fake_sweep(
        root,
        {"reference": [[0.0, 0.0] + [0.1] * 6] * 5, "good": arm, "same": _runs(0.1)},
        learning_starts=20,
        analysis=_analysis(stages=[5]),
    )
    analysis = registered_analysis(load_results(root))
    assert analysis is not None and analysis.stage == 5
    rows = {(row.arm, row.metric): row for row in analysis.carried}
    good = rows["good", "mean_score"]
    # per-run mean scores: (1.8 + 6·0.8) / 8 = 0.825, 0.75, 0.3 × 3, against 0.075
    assert good.diff == pytest.approx((0.825 + 0.75 + 0.9) / 5 - 0.075)
    assert good.without[:2] == (pytest.approx((0.75 + 0.9) / 4 - 0.075), pytest.approx(0.3 - 0.075))
    assert good.carried_by is None  # the three runs at 0.3 stay above 0.075: no number of runs left out takes it to 0
    assert rows["good", "asymptotic"].carried_by == 2
    after = {row.arm: row for row in analysis.after_start}
    assert after["good"].skipped == 2 and after["good"].mean == pytest.approx((0.8 + 0.7 + 0.3) / 5)
    assert after["good"].welch.diff == pytest.approx((0.8 + 0.7 + 0.3) / 5 - 0.1)
    assert carried_by(np.array([0.1, 0.2]), np.array([0.1, 0.2])) == (0.0, (), None)  # no difference
    # Δ < 0: its lowest runs are left out first
    assert carried_by(np.array([0.0, 0.3, 0.4]), np.array([0.3])) == (
        pytest.approx(-0.066666666667),
        (pytest.approx(0.05), pytest.approx(0.1)),
        1,
    )
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    assert "How many runs carry each difference (exploratory)" in text
    # the last quarter: 0.8, 0.7 and 0.1 × 3 against 0.1
    assert "| good | asymptotic | +0.260 | +0.150 | +0.000 | +0.000 | 2 of 5 runs |" in text
    assert "| good | mean score | +0.420 | +0.338 | +0.225 | +0.225 | — (Δ stays with any number left out) |" in text
    assert "Mean score after learning starts (exploratory): over epochs 3–8, leaving out the first 2" in text


def test_the_carried_table_of_arms_equal_but_for_rounding(tmp_path):
    """Arms whose means differ only by floating-point error have no difference, and every row of the table has
    one cell per column."""
    from sb3_kreg.studies.analysis import carried_by

    root = tmp_path / "sweep"
    fake_sweep(
        root,
        {"reference": [[0.2] * 8, [0.2] * 8], "good": [[0.5] * 8, [0.6] * 8], "same": [[0.1] * 8, [0.3] * 8]},
        analysis=_analysis(stages=[2]),
    )
    assert main(["report", str(root)]) == 0
    text = (root / "report.md").read_text()
    table = text.split("How many runs carry each difference")[1].split("\n\n")[1].splitlines()
    assert {line.count("|") for line in table} == {6}  # comparison, endpoint, Δ, without 1, carried by
    assert "| good | mean score | +0.350 | +0.300 | — (Δ stays with any number left out) |" in table
    assert "| same | mean score | +0.000 |  | — (no difference) |" in table
    assert carried_by(np.array([0.1, 0.2, 0.3]), np.array([0.2])) == (0.0, (), None)  # 2.8e-17 apart: the same
