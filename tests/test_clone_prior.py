"""sb3-kreg clone-prior: a controller cloned into an actor whose held-out action error is small."""

import json

import pytest
import torch as th

from sb3_kreg.cli import main

#: sqrt(E‖clone(s) − controller(s)‖²) on held-out states, in the normalised action space ([-1, 1]).
PENDULUM_BOUND = 0.1


def test_clone_prior_of_a_user_controller_on_pendulum(tmp_path):
    args = [
        "clone-prior", "_pendulum_controller:pendulum_pd", "--trust-module", "_pendulum_controller",
        "--env", "sb3_kreg/PendulumMass-v0", "--name", "pd", "--output", str(tmp_path), "--net_arch", "32", "32",
        "--n_states", "3000", "--epochs", "150", "--batch_size", "64", "--n_eval_episodes", "1",
        "--score", "normalized_return", "--score_kwargs", "low=-1600", "high=-150",
    ]  # fmt: skip
    assert main(args) == 0
    record = json.loads((tmp_path / "pd.json").read_text())
    assert record["held_out_rms_error"] < PENDULUM_BOUND, record["rounds"]
    assert record["n_states"] == 3000 and record["n_held_out"] == 300
    assert record["controller"] == "pendulum_pd" and record["env"] == "sb3_kreg/PendulumMass-v0"
    assert set(record["scores_by_mass_scale"]) == {"1.0", "0.5"}
    # The file is a prior of a [32, 32] actor for both spaces of regularizer.
    from sb3_kreg import KRegTD3

    weights = KRegTD3("MlpPolicy", "sb3_kreg/PendulumMass-v0", policy_kwargs={"net_arch": [32, 32]},
                      prior=tmp_path / "pd.pth")  # fmt: skip
    assert weights.kreg is not None
    actions = KRegTD3("MlpPolicy", "sb3_kreg/PendulumMass-v0", policy_kwargs={"net_arch": [8]},
                      prior=tmp_path / "pd.pth", kreg_space="actions")  # fmt: skip
    assert actions.action_prior is not None
    assert th.is_tensor(actions.action_prior(th.zeros(2, 3)))


def test_an_untrusted_controller_module_is_refused(tmp_path, capsys):
    assert main(["clone-prior", "os:system", "--name", "x", "--output", str(tmp_path)]) == 2
    assert "not trusted" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["bipedal-heuristic", "bipedal_heuristic"])
def test_the_bipedal_heuristic_is_registered(tmp_path, name):
    args = ["clone-prior", name, "--name", "h", "--output", str(tmp_path), "--net_arch", "16", "--n_states", "300",
            "--epochs", "2", "--mass_scales", "1.0", "--n_eval_episodes", "1"]  # fmt: skip
    assert main(args) == 0
    assert json.loads((tmp_path / "h.json").read_text())["controller"] == "BipedalHeuristic"
