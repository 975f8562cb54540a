"""Does DAgger-style relabelling pay for ``clone-prior``? Clones of the walker heuristic with and without it.

For each seed, clones ``bipedal-heuristic`` into a [400, 300] DDPG/TD3 actor (as ``sb3-kreg clone-prior``
does, one torch thread) in four variants:

- ``plain``: ``n`` states visited by the heuristic with exploration noise (the default);
- ``plain-2n``: ``2n`` such states (the label budget of one DAgger round, without DAgger);
- ``dagger-1``, ``dagger-2``: ``n`` states, then 1 or 2 rounds of ``n`` states each visited by the clone
  (with the same noise) and labelled by the heuristic, refitting on all states after each round.

and records per clone: the held-out RMS action error on the heuristic's own states (the sidecar's), the
RMS error on states the finished clone visits when it acts alone without noise (labelled by the heuristic,
which runs alongside so that its gait phase is right), and the clone's paper score on the original- and
half-mass walkers (10 episodes each, the sidecar's episodes). A row for the heuristic itself comes first.

    python scripts/clone_dagger.py --seeds 0 1 2 --out results/priors/clone-dagger.csv

Rows already in ``--out`` are kept and not recomputed, so an interrupted run continues where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

from sb3_kreg import load_prior  # (importing sb3_kreg registers the sb3_kreg/ env ids)
from sb3_kreg.common.action_prior import PriorActor
from sb3_kreg.evaluation import evaluate_score
from sb3_kreg.priors.clone import CloneController, clone_prior, collect_states, rms_error
from sb3_kreg.priors.demonstrations import BipedalHeuristic

ENV = "sb3_kreg/BipedalWalkerOriginalMass-v0"
FIELDS = [
    "variant",
    "seed",
    "n_states",
    "dagger_rounds",
    "labels",
    "held_out_rms_error",
    "on_clone_rms_error",
    "score_1.0",
    "min_1.0",
    "max_1.0",
    "score_0.5",
    "min_0.5",
    "max_0.5",
    "cpu_s",
]
#: States collected with the finished clone acting alone, to measure its error where it goes.
ON_CLONE_STATES = 5000


def _variants(n: int) -> list[tuple[str, int, int]]:
    return [("plain", n, 0), ("plain-2n", 2 * n, 0), ("dagger-1", n, 1), ("dagger-2", n, 2)]


def _controller_row(episodes: int) -> dict[str, object]:
    row: dict[str, object] = {"variant": "controller", "seed": "", "n_states": "", "dagger_rounds": "", "labels": ""}
    for mass in (1.0, 0.5):
        env = gym.make(ENV, mass_scale=mass)
        summary = evaluate_score(BipedalHeuristic(), env, n_episodes=episodes, seed=1_000_000).summary()
        env.close()
        row[f"score_{mass}"], row[f"min_{mass}"], row[f"max_{mass}"] = (
            round(summary[key], 4) for key in ("score_mean", "score_min", "score_max")
        )
    return row


def _clone_row(variant: str, seed: int, n_states: int, rounds: int, epochs: int, episodes: int) -> dict[str, object]:
    start = time.process_time()
    with tempfile.TemporaryDirectory() as folder:
        weights, _, record = clone_prior(
            BipedalHeuristic(),
            ENV,
            "clone",
            folder,
            net_arch=(400, 300),
            n_states=n_states,
            dagger_rounds=rounds,
            epochs=epochs,
            seed=seed,
            n_eval_episodes=episodes,
        )
        network = PriorActor.from_state(load_prior(weights).actor_state)
    env = gym.make(ENV)
    obs, actions = collect_states(
        env,
        BipedalHeuristic(),
        ON_CLONE_STATES,
        0.0,
        np.random.default_rng(seed),
        actor=CloneController(network, env.observation_space, env.action_space),  # type: ignore[arg-type]
        seed=500_000 + 1000 * seed,
    )
    env.close()
    scores = record["scores_by_mass_scale"]
    row: dict[str, object] = {
        "variant": variant,
        "seed": seed,
        "n_states": n_states,
        "dagger_rounds": rounds,
        "labels": n_states * (rounds + 1),
        "held_out_rms_error": record["held_out_rms_error"],
        "on_clone_rms_error": round(rms_error(network, obs, actions), 5),
    }
    for mass in ("1.0", "0.5"):
        row[f"score_{mass}"] = scores[mass]["score_mean"]
        row[f"min_{mass}"] = scores[mass]["score_min"]
        row[f"max_{mass}"] = scores[mass]["score_max"]
    row["cpu_s"] = round(time.process_time() - start, 1)
    return row


def main(argv: list[str] | None = None) -> int:
    """Clone in every variant and seed not yet in ``--out``, appending one row per clone."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--n_states", type=int, default=50_000, help="states per collection (clone-prior's default)")
    parser.add_argument("--epochs", type=int, default=30, help="fit epochs (clone-prior's default)")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per mass")
    parser.add_argument("--out", type=Path, required=True, help="CSV to append to")
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    done: set[tuple[str, str]] = set()
    if args.out.is_file():
        with args.out.open(newline="") as handle:
            done = {(row["variant"], row["seed"]) for row in csv.DictReader(handle)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    new_file = not args.out.is_file()
    with args.out.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        if new_file:
            writer.writeheader()
        if ("controller", "") not in done:
            writer.writerow(_controller_row(args.episodes))
            handle.flush()
        for seed in args.seeds:
            for variant, n_states, rounds in _variants(args.n_states):
                if (variant, str(seed)) in done:
                    continue
                row = _clone_row(variant, seed, n_states, rounds, args.epochs, args.episodes)
                print(row, flush=True)
                writer.writerow(row)
                handle.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
