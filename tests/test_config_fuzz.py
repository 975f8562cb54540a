"""Fuzzing configs: every documented key, with plausible and hostile values, one to three keys a case.

The keys are those a hyperparameter file may set (the runner's keys, :data:`sb3_kreg.config.RUN_KEYS`, and every
constructor argument of each algorithm) and the run's seed. A case is a tiny Pendulum entry of one algorithm with
one to three of them changed, drawn with a fixed seed from values that fit the key's type hint and range
(:data:`~sb3_kreg.config.NUMERIC_RANGES`, kept cheap so that a run takes seconds) and from hostile ones (outside the
range, NaN, inf, a 400-digit int, a 5000-digit one, the wrong type, paths outside the run folder, modules that
would run code). Some values go through ``--set`` instead of the file.

The contract, for every case: ``sb3-kreg train --dry_run`` either ends with exit 2 and one error line (no
traceback) with no folder written, or is valid (exit 0, nothing written), and then ``train`` of the same case
finishes within its budget: exit 0, every epoch scored, ``done`` written, within a wall-clock limit. A refused
case is also run without ``--dry_run``: the same line, and still no folder. The default run checks :data:`N_FAST`
cases (the first of the same seeded draw) and trains the first :data:`N_FAST_TRAINED` valid ones; ``-m slow``
checks :data:`N_SLOW` and trains every valid one.
"""

from __future__ import annotations

import math
import random
import time
import typing
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
from _tiny import PENDULUM, TINY, score_rows, write_pendulum_prior

from sb3_kreg.cli import main
from sb3_kreg.config import ALGOS, NUMERIC_RANGES, RESERVED_KEYS, RUN_KEYS, algo_class
from sb3_kreg.config.values import constructor_hints as _constructor_hints
from sb3_kreg.registry import TRUST_ENV

SEED = 20261218
N_FAST = 100
N_FAST_TRAINED = 10
N_SLOW = 1200
#: The most seconds a valid case may take to train (its budget is 200 to 400 steps of Pendulum).
TRAIN_LIMIT_S = 120.0

#: Every case starts from this entry (``TINY`` on a smaller budget); ``ddpg``/``td3`` without our arguments.
BASE: dict[str, Any] = {**TINY, "n_timesteps": 200, "epoch_steps": 200, "n_eval_episodes": 1}
SB3_ONLY = ("ddpg", "td3")
OURS_ONLY = ("critic_loss", "kreg_coef")

CHECKPOINT = "stable_baselines3.common.callbacks.CheckpointCallback"
BIG = 10**400  # an int no float holds
HUGE_DIGITS = "1" * 5000  # an int of more digits than Python converts from text by default
HOSTILE_ANY: tuple[Any, ...] = (None, True, "", "1e-3", "x" * 300, [1], {"a": 1}, math.nan, math.inf, BIG, -BIG)


def _keys_of(algo: str) -> list[str]:
    hints = _constructor_hints(algo_class(algo))
    constructor = [key for key in hints if key not in RESERVED_KEYS and key not in ("policy", "env")]
    return sorted({*RUN_KEYS, *constructor, "seed"})


#: The documented keys of each algorithm, and all of them.
KEYS = {algo: _keys_of(algo) for algo in ALGOS}
ALL_KEYS = sorted({key for keys in KEYS.values() for key in keys})


def _hint(algo: str, key: str) -> Any:
    return _constructor_hints(algo_class(algo)).get(key, Any)


# --- values --------------------------------------------------------------------------------------------

#: Cheap plausible values of keys whose range allows costly ones (a run of 10⁹ steps is valid, not cheap).
CHEAP: dict[str, tuple[Any, ...]] = {
    "n_timesteps": (200, 400),
    "epoch_steps": (100, 200),
    "n_eval_episodes": (1, 2),
    "eval_seed": (0, 123, 2_000_000_000),
    "demonstrations": (0, 50),
    "n_envs": (1, 2),
    "buffer_size": (300, 5000),
    "learning_starts": (0, 100, 150),
    "batch_size": (1, 8, 64),
    "train_freq": (1, 2, [1, "episode"], [2, "step"]),
    "gradient_steps": (-1, 1, 2),
    "n_steps": (1, 3),
    "stats_window_size": (1, 100),
    "policy_delay": (1, 2),
    "target_update_interval": (1, 4),
    "sde_sample_freq": (-1, 4),
    "prior_steps": (0, 50),
    "critic_warmup_steps": (0, 20),
    "seed": (0, 7, 2**32 - 1),
}

#: Plausible values of the keys that are not numbers (``{prior}``: a Pendulum prior file of the tiny actor).
PLAUSIBLE: dict[str, tuple[Any, ...]] = {
    "policy": ("MlpPolicy",),
    "normalize": (False,),
    "env_kwargs": ({}, {"mass_scale": 0.5}, "dict(mass_scale=2.0)", {"max_episode_steps": 100}),
    "eval_env_kwargs": (None, {"mass_scale": 0.5}, {"max_episode_steps": 50}),
    "noise_type": ("normal", "ornstein-uhlenbeck"),
    "noise_std": (0.0, 0.3, [0.2]),
    "score": ("normalized_return",),
    "score_kwargs": ({"low": -1600, "high": -150}, {"low": -2000, "high": 0}),
    "demonstrator": ("bipedal_heuristic",),
    "callback": (
        [{CHECKPOINT: {"save_freq": 100, "save_path": "saves"}}],
        [{"stable_baselines3.common.callbacks.LogEveryNTimesteps": {"n_steps": 100}}],
        [{"stable_baselines3.common.callbacks.StopTrainingOnMaxEpisodes": {"max_episodes": 100}}],
    ),
    "policy_kwargs": (
        "dict(net_arch=[16])",
        {"net_arch": [8, 8]},
        "dict(net_arch=dict(pi=[16], qf=[8]), activation_fn=nn.Tanh)",
        {"net_arch": [16], "optimizer_class": "th.optim.SGD"},
    ),
    "replay_buffer_class": (None, "ReplayBuffer"),
    "replay_buffer_kwargs": (None, {}),
    "optimize_memory_usage": (False,),
    "prior": (None, "{prior}"),
    "kreg_space": ("weights", "actions"),
    "critic_loss": ("huber", "mse"),
    "step": ("fast", "exact"),
    "precision": ("float32", "bf16"),
    "device": ("cpu", "auto"),
    "learning_rate": (1e-3, "lin_1.0e-3", 0.5),
    "actor_learning_rate": (None, 1e-4, "lin_1.0e-3"),
    "kreg_coef": (0.0, 0.1, "lin_0.1"),
    "prior_noise": (None, 0.1),
    "ent_coef": ("auto", "auto_0.5", 0.1),
    "target_entropy": ("auto", -1.0),
}

#: Hostile values by key, beside those of its range and type (:func:`_hostile`).
HOSTILE: dict[str, tuple[Any, ...]] = {
    "policy": ("CnnPolicy", "MultiInputPolicy", "os:system"),
    "normalize": (True, "false"),
    "env_kwargs": (
        {"mass_scale": -1},
        {"mass_scale": math.nan},
        {"mass_scale": 1e39},
        {"max_episode_steps": 10**12},
        {"max_episode_steps": 0},
        {"no_such_kwarg": 1},
        "dict(mass_scale=__import__('os'))",
    ),
    "eval_env_kwargs": ({"mass_scale": "heavy"}, {"max_episode_steps": 10**12}, [1, 2]),
    "noise_type": ("gaussian", None, 3),
    "noise_std": (-0.1, [], [0.1, 0.2], [math.nan], 1e9),
    "score": ("success", "os:system", "subprocess:Popen", "no_such_score"),
    "score_kwargs": ({"low": 0, "high": 0}, {"low": math.nan, "high": 1}, {"typo": 1}, "dict(low=1)"),
    "demonstrator": ("os:getcwd", "nope", ""),
    "callback": (
        [{CHECKPOINT: {"save_freq": 0, "save_path": "saves"}}],
        [{CHECKPOINT: {"save_freq": 100, "save_path": "{outside}"}}],
        [{CHECKPOINT: {"save_freq": 100, "save_path": "../escape"}}],
        [{CHECKPOINT: {"save_freq": 100, "save_path": "checkpoints/epoch-999999"}}],
        [{CHECKPOINT: {"save_freq": 100, "save_path": "saves", "name_prefix": "../../x"}}],
        [{"stable_baselines3.common.callbacks.LogEveryNTimesteps": {"n_steps": 0}}],
        [{"stable_baselines3.common.callbacks.EvalCallback": {}}],
        [{"os.system": {"command": "touch {outside}"}}],
        ["not a path"],
        "sb3_kreg.callbacks.ScoreCallback",
    ),
    "policy_kwargs": (
        {"net_arch": [0]},
        {"net_arch": [10**6]},
        {"net_arch": "big"},
        {"net_arch": [16] * 40},
        {"activation_fn": "os.system"},
        "dict(net_arch=[16], activation_fn=__import__('os').system)",
        {"n_critics": 0},
        {"no_such_kwarg": 1},
    ),
    "replay_buffer_class": ("HerReplayBuffer", "DictReplayBuffer", "os.system"),
    "replay_buffer_kwargs": ({"n_sampled_goal": 0}, {"no_such_kwarg": 1}),
    "optimize_memory_usage": (True, "yes"),
    "prior": ("missing.zip", "/etc/passwd", "walker-original-mass", "bipedal-heuristic", "os:system", "{outside}"),
    "kreg_space": ("both", ""),
    "critic_loss": ("l1",),
    "step": ("slow",),
    "precision": ("float16", "bf16"),
    "device": ("float16", "meta", "cuda:99", "", 3, "cpu:0:1"),
    "learning_rate": ("lin_5", "lin_-1", "lin_abc", "exp_0.1", 2**63),
    "actor_learning_rate": ("lin_1e9", 0),
    "kreg_coef": (-1.0, "lin_-0.1", 1e30),
    "ent_coef": ("auto_-1", "auto_nan", "auto_inf", "manual", 0),
    "target_entropy": ("auto_1", "high"),
    "seed": (-1, 2**32, 10**30),  # ints only: the command line's --seed takes an int
    "init_from_prior": (True, "yes"),
    "residual": (True, 1),
    "normalize_q": (True, 1),
    "use_sde": (True, "on"),
    "use_sde_at_warmup": (True, None),
}


#: Keys drawn with a key they need, now and then, so that the paths behind both are reached: a demonstrator
#: demonstrates only with demonstrations, the keep-the-prior options need a prior.
COMPANIONS: dict[str, dict[str, Any]] = {
    "demonstrator": {"demonstrations": 50},
    "demonstrations": {"demonstrator": "bipedal_heuristic"},
    "init_from_prior": {"prior": "{prior}"},
    "prior_steps": {"prior": "{prior}"},
    "prior_noise": {"prior": "{prior}", "prior_steps": 50},
    "residual": {"prior": "{prior}", "kreg_space": "actions"},
    "kreg_space": {"prior": "{prior}"},
    "n_envs": {"epoch_steps": 200},
}


def _range_values(key: str, rng: random.Random) -> list[Any]:
    """Hostile values of a numeric key: just outside its range, and its ends' neighbours."""
    allowed = NUMERIC_RANGES.get(key)
    if allowed is None:
        return []
    values: list[Any] = [allowed.high * 10 + 1, -abs(allowed.high) - 1, allowed.low - 1]
    if allowed.integer:
        values += [int(allowed.high) + 1, int(allowed.low) - 1, 10**12]
    else:
        values += [allowed.high * (1 + 1e-9) + 1e-12, allowed.low - 1e-9, 1e300]
    if allowed.low_open:
        values.append(allowed.low)
    return [value for value in values if not allowed.contains(value)] or [math.nan]


def _plausible(algo: str, key: str, rng: random.Random) -> Any:
    if key in CHEAP:
        return rng.choice(CHEAP[key])
    if key in PLAUSIBLE:
        return rng.choice(PLAUSIBLE[key])
    allowed = NUMERIC_RANGES.get(key)
    if allowed is not None:  # a float key: anywhere in its range, but not expensive ones
        low = allowed.low if not allowed.low_open else allowed.low + (allowed.high - allowed.low) * 1e-6
        return round(rng.uniform(low, min(allowed.high, max(low, 0) + 5)), 6)
    hint = _hint(algo, key)
    if hint is bool or bool in typing.get_args(hint):
        return rng.choice((True, False))
    raise AssertionError(f"the fuzzer has no plausible value for {key!r} ({hint}): add one to PLAUSIBLE or CHEAP")


def _hostile(algo: str, key: str, rng: random.Random) -> Any:
    pool = [*HOSTILE.get(key, ()), *_range_values(key, rng), *HOSTILE_ANY]
    return rng.choice(pool)


# --- cases ---------------------------------------------------------------------------------------------


@dataclass
class Case:
    """One fuzz case: an algorithm, the keys it changes (in the file or through ``--set``), and the seed."""

    index: int
    algo: str
    values: dict[str, Any]
    via_set: list[str] = field(default_factory=list)
    hostile: list[str] = field(default_factory=list)

    def describe(self) -> str:
        """The case, to reproduce it."""
        shown = {key: (str(value)[:80] + "…" if len(str(value)) > 80 else value) for key, value in self.values.items()}
        return f"case {self.index} (seed {SEED}): algo {self.algo}, {shown}, via --set {self.via_set}"


def make_cases(n: int, seed: int = SEED) -> list[Case]:
    """``n`` cases; case ``i`` changes ``ALL_KEYS[i % len(ALL_KEYS)]`` first, so that every key is drawn.

    :param n: the number of cases.
    :param seed: the seed of the draw.
    """
    rng = random.Random(seed)
    cases = []
    for index in range(n):
        first = ALL_KEYS[index % len(ALL_KEYS)]
        algo = rng.choice([algo for algo in ALGOS if first in KEYS[algo]])
        others = [key for key in KEYS[algo] if key != first]
        keys = [first, *rng.sample(others, rng.randint(0, 2))]
        values, hostile = {}, []
        for key in keys:
            if rng.random() < 0.55:
                values[key] = _hostile(algo, key, rng)
                hostile.append(key)
            else:
                values[key] = _plausible(algo, key, rng)
        for key in list(values):
            for companion, value in COMPANIONS.get(key, {}).items():
                if companion not in values and companion in KEYS[algo] and rng.random() < 0.5:
                    values[companion] = value
        keys = list(values)
        via_set = [key for key in keys if key != "seed" and rng.random() < 0.25]
        if ("seed" in values and not isinstance(values["seed"], int)) or isinstance(values.get("seed"), bool):
            values["seed"] = rng.choice(HOSTILE["seed"])
        cases.append(Case(index, algo, values, via_set, hostile))
    return cases


def _flow(value: Any) -> str:
    """``value`` as ``--set`` reads it (YAML flow style, one line)."""
    if isinstance(value, str):
        return value
    return yaml.safe_dump(value, default_flow_style=True, width=10**6).strip().removesuffix("\n...").strip()


def _materialize(value: Any, prior: Path, outside: Path) -> Any:
    if isinstance(value, str):
        return value.replace("{prior}", str(prior)).replace("{outside}", str(outside))
    if isinstance(value, list):
        return [_materialize(item, prior, outside) for item in value]
    if isinstance(value, dict):
        return {key: _materialize(item, prior, outside) for key, item in value.items()}
    return value


@dataclass
class Outcome:
    """What a case did: ``error`` (one line), ``valid`` (dry run), ``trained``."""

    kind: str
    detail: str = ""


def _argv(case: Case, folder: Path, prior: Path) -> tuple[list[str], Path, Path]:
    """The ``train`` command of a case, its run folder and the path outside it that it must not write."""
    outside = folder / "outside"
    values = {key: _materialize(value, prior, outside) for key, value in case.values.items()}
    entry = {key: value for key, value in BASE.items() if not (case.algo in SB3_ONLY and key in OURS_ONLY)}
    seed_args: list[str] = []
    sets = []
    for key, value in values.items():
        if key == "seed":
            seed_args = ["--seed", _flow(value)]
        elif key in case.via_set:
            sets.append(f"{key}={_flow(value)}")
        else:
            entry[key] = value
    if case.index % 41 == 7:  # now and then a number too long to convert, on the command line
        sets.append(f"gamma={HUGE_DIGITS}")
    file = folder / "hyperparams.yml"
    text = yaml.safe_dump({PENDULUM: entry}, width=10**6)
    if case.index % 37 == 5:  # now and then a number YAML cannot convert
        text = text.replace("n_eval_episodes: 1\n", f"n_eval_episodes: {HUGE_DIGITS}\n")
    file.write_text(text)
    run_dir = folder / "run"
    argv = ["train", "--algo", case.algo, "--env", PENDULUM, "--hyperparams", str(file), "--run_dir", str(run_dir)]
    return [*argv, *seed_args, *(["--set", *sets] if sets else [])], run_dir, outside


def _one_error_line(case: Case, mode: str, code: int, err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, f"{case.describe()}: {mode} exit {code}: {err}"
    assert len(lines) == 1 and lines[0].startswith("sb3-kreg train: error: "), f"{case.describe()}: {err!r}"
    assert "Traceback" not in err, f"{case.describe()}: {err}"
    return lines[0]


def check_case(case: Case, folder: Path, prior: Path, capsys: Any, train: bool = True) -> Outcome:
    """Hold one case to the contract (see the module docstring); ``train``: train it when it is valid.

    :param case: the case.
    :param folder: an empty folder of its own (made here).
    :param prior: θᴷ for the ``{prior}`` values.
    :param capsys: pytest's capture fixture (or anything with its ``readouterr``).
    :param train: train a valid case.
    :return: what it did.
    """
    folder.mkdir()
    argv, run_dir, outside = _argv(case, folder, prior)
    capsys.readouterr()
    try:
        code = main([*argv, "--dry_run", "--quiet"])
    except BaseException as error:  # the contract: no exception escapes the command
        raise AssertionError(f"{case.describe()}: --dry_run raised {type(error).__name__}: {error}") from error
    out, err = capsys.readouterr()
    assert not run_dir.exists() and not outside.exists(), f"{case.describe()}: --dry_run wrote {run_dir}"
    if code != 0:
        line = _one_error_line(case, "--dry_run", code, err)
        code = main([*argv, "--quiet"])  # the same refusal without --dry_run, before any folder is written
        assert _one_error_line(case, "train", code, capsys.readouterr()[1]) == line
        assert not run_dir.exists() and not outside.exists(), f"{case.describe()}: train wrote {run_dir}"
        return Outcome("error", line)
    assert "nothing written" in out, f"{case.describe()}: {out}"
    if not train:
        return Outcome("valid")
    start = time.perf_counter()
    try:
        code = main([*argv, "--quiet"])
    except BaseException as error:
        raise AssertionError(f"{case.describe()}: train raised {type(error).__name__}: {error}") from error
    seconds = time.perf_counter() - start
    out, err = capsys.readouterr()
    assert code == 0, f"{case.describe()}: valid in --dry_run, but train exited {code}: {err}"
    assert (run_dir / "done").is_file(), f"{case.describe()}: no done marker"
    config = yaml.safe_load((run_dir / "config.yml").read_text())["hyperparams"]
    epochs = [row["epoch"] for row in score_rows(run_dir) if row["epoch"] != "0"]
    expected = config["n_timesteps"] // config["epoch_steps"]
    stopped_early = "StopTrainingOnMaxEpisodes" in str(config.get("callback"))
    assert stopped_early or len(epochs) == expected, f"{case.describe()}: {len(epochs)} epochs of {expected}"
    assert seconds < TRAIN_LIMIT_S, f"{case.describe()}: trained in {seconds:.0f} s, over {TRAIN_LIMIT_S:.0f} s"
    assert not outside.exists(), f"{case.describe()}: wrote {outside}"
    return Outcome("trained", f"{seconds:.1f} s")


@pytest.fixture(autouse=True)
def _no_trusted_modules(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(TRUST_ENV, raising=False)


@pytest.fixture(scope="module")
def prior(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """θᴷ of the tiny Pendulum actor (``net_arch=[16]``)."""
    return write_pendulum_prior(tmp_path_factory.mktemp("fuzz-prior"))


def _run(n: int, trained: int | None, tmp_path: Path, prior: Path, capsys: pytest.CaptureFixture[str]) -> Counter[str]:
    outcomes: Counter[str] = Counter()
    for case in make_cases(n):
        train = trained is None or outcomes["trained"] < trained
        outcomes[check_case(case, tmp_path / f"case-{case.index}", prior, capsys, train).kind] += 1
    with capsys.disabled():
        print(f"\nconfig fuzz, seed {SEED}: {n} cases: {dict(outcomes)}")
    return outcomes


def test_the_fuzzer_draws_every_key_and_both_kinds_of_value():
    cases = make_cases(N_FAST)
    drawn = {key for case in cases for key in case.values}
    assert drawn == set(ALL_KEYS)
    assert sum(bool(case.hostile) for case in cases) > N_FAST / 3
    assert sum(not case.hostile for case in cases) > N_FAST / 10
    assert make_cases(N_FAST)[17].values == cases[17].values  # seeded: the same cases every run


def test_configs_keep_the_contract(tmp_path, prior, capsys):
    """The fast subset: every case through --dry_run, the refused ones through train too, a few valid ones trained."""
    outcomes = _run(N_FAST, N_FAST_TRAINED, tmp_path, prior, capsys)
    assert outcomes["error"] > N_FAST / 2 and outcomes["trained"] == N_FAST_TRAINED


@pytest.mark.slow
def test_configs_keep_the_contract_long(tmp_path, prior, capsys):
    """The long run: more cases of the same draw, every valid one trained."""
    outcomes = _run(N_SLOW, None, tmp_path, prior, capsys)
    assert outcomes["error"] > N_SLOW / 2 and outcomes["trained"] > N_SLOW / 20
