"""export-prior: a run's model as a prior file pair (weights and provenance), loadable as a prior."""

from __future__ import annotations

import json

from _tiny import PENDULUM

import sb3_kreg.common.prior as prior_module
from sb3_kreg.cli import main
from sb3_kreg.runs.models import load_model


def test_export_prior_writes_weights_and_provenance(trained, tmp_path, capsys, monkeypatch):
    from sb3_kreg import KRegDDPG, load_prior

    out = tmp_path / "priors"
    args = ["export-prior", str(trained / "best_model.zip"), "--name", "tiny-prior", "--output", str(out)]
    assert main([*args, "--n_eval_episodes", "2", "--mass_scales", "0.5", "1.0", "--train_command", "sb3-kreg x"]) == 0
    assert "mass_scale 0.5: score" in capsys.readouterr().out
    record = json.loads((out / "tiny-prior.json").read_text())
    prior = load_prior(out / "tiny-prior.pth")
    best = load_model(trained / "best_model.zip")
    assert prior.sha256 == record["sha256"] == load_prior(best).sha256
    assert record["selection"]["epoch"] == json.loads((trained / "best.json").read_text())["epoch"]
    assert record["train_command"] == "sb3-kreg x" and record["run_config"]["env"] == PENDULUM
    assert set(record["scores_by_mass_scale"]) == {"0.5", "1.0"} and record["net_arch"] == [16]
    monkeypatch.setattr(prior_module, "SHIPPED_PRIORS_DIR", out)
    model = KRegDDPG("MlpPolicy", PENDULUM, prior="tiny-prior", policy_kwargs={"net_arch": [16]})
    assert model.prior_info["sha256"] == record["sha256"]
    assert main([*args[:2], "--name", "../bad", "--output", str(out)]) == 2
    # A model picked some other way records that rule instead of the run's best epoch.
    picked = ["export-prior", str(trained / "best_model.zip"), "--name", "tiny-picked", "--output", str(out)]
    assert main([*picked, "--n_eval_episodes", "1", "--selection", "best of 3 over 30 episodes"]) == 0
    assert json.loads((out / "tiny-picked.json").read_text())["selection"] == {"rule": "best of 3 over 30 episodes"}
