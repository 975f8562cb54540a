"""Pick a prior the way the paper does: the candidate policy that scores best over many evaluation episodes.

Scores every candidate model on the same episodes (fresh start states: an evaluation seed none of the
training-time evaluations used), one torch thread, and writes one CSV row per candidate, best first. The
training-time "best epoch" of a run is the maximum over its epochs of a 10-episode mean, so it is biased
upward; rescoring on many other episodes removes that bias before the pick.

    python scripts/select_prior.py runs/fig2-cpu/reference/seed-*/{best,final}_model.zip \\
        --env sb3_kreg/BipedalWalkerHalfMass-v0 --episodes 30 --out results/priors/half-mass-candidates.csv
    python scripts/select_prior.py runs/priors/walker-half-mass/best_model.zip --append \\
        --env sb3_kreg/BipedalWalkerHalfMass-v0 --episodes 30 --out results/priors/half-mass-candidates.csv

Then ship the first row with ``sb3-kreg export-prior <model> --name <name> --output sb3_kreg/priors``.
A candidate may also be a prior file pair ``<name>.pth``/``.json`` (``sb3-kreg clone-prior`` writes one): its
actor, of the sidecar's ``net_arch``, is scored as a DDPG actor.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path
from typing import Any

import gymnasium as gym

from sb3_kreg import KRegDDPG  # (importing sb3_kreg registers the sb3_kreg/ env ids)
from sb3_kreg.evaluation import evaluate_score, one_torch_thread
from sb3_kreg.runs.models import load_model

FIELDS = ["model", "env", "episodes", "eval_seed", "score_mean", "score_min", "score_max", "return_mean", "length_mean"]


def _policy(path: Path, env_id: str) -> Any:
    """A model zip loaded, or a prior file's actor in a DDPG model (its sidecar gives the layer sizes)."""
    if path.suffix != ".pth":
        env = gym.make(env_id)
        try:  # opened without unpickling, on the env's spaces
            return load_model(path, observation_space=env.observation_space, action_space=env.action_space)
        finally:
            env.close()
    net_arch = json.loads(path.with_suffix(".json").read_text())["net_arch"]
    return KRegDDPG(
        "MlpPolicy", env_id, prior=str(path), init_from_prior=True, kreg_coef=0.0, policy_kwargs={"net_arch": net_arch}
    )


def score_candidates(models: list[Path], env_id: str, episodes: int, eval_seed: int) -> list[dict[str, object]]:
    """Score each model on the same episodes, with the walker's score.

    :param models: the candidate model zips (or prior files, ``.pth`` with their sidecar)
    :param env_id: the task the prior must solve
    :param episodes: evaluation episodes per model
    :param eval_seed: seed of the first episode
    :return: one row per model (see ``FIELDS``), sorted by mean score, best first
    """
    rows = []
    for path in models:
        model = _policy(path, env_id)
        env = gym.make(env_id)
        try:
            with one_torch_thread():
                summary = evaluate_score(model, env, n_episodes=episodes, seed=eval_seed).summary()
        finally:
            env.close()
        row = {"model": str(path), "env": env_id, "episodes": episodes, "eval_seed": eval_seed}
        row.update({key: round(summary[key], 4) for key in FIELDS[4:]})
        print(f"{path}: {row['score_mean']:.3f} [{row['score_min']:.3f}, {row['score_max']:.3f}]", flush=True)
        rows.append(row)
    return sorted(rows, key=lambda row: -float(row["score_mean"]))  # type: ignore[arg-type]


def main(argv: list[str] | None = None) -> int:
    """Score the candidates and write the CSV."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("models", nargs="+", type=Path, help="candidate model zips or .pth prior files")
    parser.add_argument("--env", required=True, help="the task the prior must solve")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--eval-seed", type=int, default=2_000_000, help="seed of the first episode")
    parser.add_argument("--out", type=Path, required=True, help="CSV to write")
    parser.add_argument(
        "--append", action="store_true", help="keep --out's other rows (a rescored model's row is replaced)"
    )
    args = parser.parse_args(argv)
    missing = [str(path) for path in args.models if not path.is_file()]
    if missing:
        parser.error(f"no such model file(s): {', '.join(missing)}")
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    old: list[dict[str, str]] = []
    if args.append and args.out.is_file():
        with args.out.open(newline="") as handle:
            old = list(csv.DictReader(handle))
        settings = (args.env, str(args.episodes), str(args.eval_seed))
        other = [row for row in old if (row["env"], row["episodes"], row["eval_seed"]) != settings]
        if other:  # one ranking needs the same episodes for every row
            parser.error(
                f"--append: {args.out} was scored with env, episodes, eval seed {other[0]['env']}, "
                f"{other[0]['episodes']}, {other[0]['eval_seed']}, not {', '.join(settings)}"
            )
    rows = score_candidates(args.models, args.env, args.episodes, args.eval_seed)
    if old:
        scored = {str(row["model"]) for row in rows}
        rows += [row for row in old if row["model"] not in scored]
        rows.sort(key=lambda row: -float(row["score_mean"]))  # type: ignore[arg-type]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp")
    with tmp.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    tmp.replace(args.out)
    print(f"best: {rows[0]['model']} ({rows[0]['score_mean']}); wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
