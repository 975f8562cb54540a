"""Speed, ETA and the epoch progress bar of ``sb3-kreg train``."""

import pytest

from sb3_kreg.runs.progress import EpochBar, SpeedEstimate


def _feed(estimate: SpeedEstimate, epochs: list[tuple[int, float]]) -> None:
    """Feed (steps, seconds) per epoch, from step 0 at time 0."""
    now, steps = 0.0, 0
    estimate.update(steps, now)
    for epoch_steps, seconds in epochs:
        steps, now = steps + epoch_steps, now + seconds
        estimate.update(steps, now)


def test_eta_after_the_random_warm_up_is_the_training_rates_not_the_average_since_start():
    # The main job's shape: 10k random warm-up steps at 2000 steps/s, then training at 100 steps/s.
    estimate = SpeedEstimate(learning_starts=10_000, n_timesteps=120_000)
    _feed(estimate, [(2000, 1.0)] * 5)
    assert estimate.speed is None and estimate.eta(10_000) is None  # nothing known yet of training's rate
    assert estimate.warmup_speed == pytest.approx(2000)
    estimate.update(12_000, 25.0)  # one training epoch: 2000 steps in 20 s
    assert estimate.speed == pytest.approx(100)
    true_eta = (120_000 - 12_000) / 100
    assert estimate.eta(12_000) == pytest.approx(true_eta)
    average_since_start = 12_000 / 25.0
    assert (120_000 - 12_000) / average_since_start < true_eta / 4  # what the line printed before


def test_an_epoch_that_straddles_the_warm_ups_end_takes_its_warm_up_time_out():
    estimate = SpeedEstimate(learning_starts=1000, n_timesteps=10_000)
    # 600 warm-up steps in 0.3 s; then 400 warm-up steps (0.2 s at that rate) and 200 training steps in 2 s.
    _feed(estimate, [(600, 0.3), (600, 2.2)])
    assert estimate.speed == pytest.approx(100)
    assert estimate.eta(1200) == pytest.approx(8800 / 100)


def test_during_the_warm_up_the_eta_adds_the_warm_up_left_at_its_own_rate():
    estimate = SpeedEstimate(learning_starts=1000, n_timesteps=10_000)
    _feed(estimate, [(500, 0.5), (1000, 10.5)])  # 500 warm-up at 1000/s; 500 more (0.5 s) + 500 training in 10 s
    assert estimate.speed == pytest.approx(50)
    assert estimate.eta(500) == pytest.approx(0.5 + 9000 / 50)


def test_speed_is_smoothed_over_epochs_and_follows_a_change():
    estimate = SpeedEstimate(learning_starts=0, n_timesteps=100_000, smoothing=0.5)
    _feed(estimate, [(1000, 10.0)] * 3)
    assert estimate.speed == pytest.approx(100)
    estimate.update(4000, 35.0)  # one epoch at 200 steps/s
    assert estimate.speed == pytest.approx(150)
    for steps in range(5000, 12_000, 1000):
        estimate.update(steps, 35.0 + (steps - 4000) / 200)
    assert estimate.speed == pytest.approx(200, rel=0.01)


def test_a_resumed_run_starts_measuring_where_it_resumes():
    estimate = SpeedEstimate(learning_starts=1000, n_timesteps=20_000)
    estimate.update(8000, 100.0)  # resumed at 8000 steps
    estimate.update(10_000, 120.0)
    assert estimate.speed == pytest.approx(100) and estimate.eta(10_000) == pytest.approx(100)
    with pytest.raises(ValueError, match="smoothing"):
        SpeedEstimate(1000, 2000, smoothing=0)


def test_epoch_bar_only_on_a_terminal_and_moves_within_the_epoch(capsys):
    assert not EpochBar(100, "run").enabled  # pytest's captured output is no terminal
    assert not EpochBar(None, "run", enabled=True).enabled
    bar = EpochBar(100, "run", enabled=True)
    bar.update(5)
    bar.update(50)
    bar._bar.refresh()
    assert "[run] epoch 1" in capsys.readouterr().err and bar._bar.n == 50
    bar.update(130)  # the next epoch: a new bar
    assert bar._bar.desc == "[run] epoch 2" and bar._bar.n == 30
    bar.close()
    assert bar._bar is None
