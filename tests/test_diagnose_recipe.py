"""The diagnostics recipe end to end on --quick: paired interventions on the real simulator, two models."""

import json

import pytest
import torch

from cstwm_torchrl.interventions import CANDIDATES, candidate_actions, load_interventions
from cstwm_torchrl.transition import CausalTransition, TransitionConfig, save_transition


def test_candidates_are_executable_and_cover_turning_both_ways():
    import numpy as np

    from cstwm_envs.robot import RobotConfig

    robot = RobotConfig()
    previous = np.array([0.6, -0.2, 0.9])
    behaviour = np.tile(previous, (6, 1))  # an executed continuation: valid from the previous action
    actions = candidate_actions(robot, previous, 6, behaviour, np.random.default_rng(0))
    assert actions.shape == (CANDIDATES, 6, 3)
    steps = np.concatenate([np.broadcast_to(previous, (CANDIDATES, 1, 3)), actions], axis=1)
    assert np.all(np.abs(np.diff(steps, axis=1)) <= robot.delta_max + 1e-6)     # within the rate limit
    assert np.all(np.abs(actions) <= robot.action_high + 1e-6)                  # within the box
    final_turn = actions[:, -1, 2]
    assert (final_turn > 0.5).sum() >= 4 and (final_turn < -0.5).sum() >= 4 and (np.abs(final_turn) < 1e-6).sum() >= 4
    assert np.allclose(actions[0], behaviour)


@pytest.fixture(scope="module")
def two_models(tmp_path_factory):
    paths = {}
    for variant in ("full", "no_mask"):
        torch.manual_seed(0)
        config = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1, heads=2, ffn=64).variant_of(variant)
        paths[variant] = tmp_path_factory.mktemp(variant)
        save_transition(CausalTransition(config), paths[variant])
    return paths


def test_diagnose_quick_end_to_end_with_resume(tmp_path, recipe, two_models):
    out = tmp_path / "diag"
    argv = ["--models", f"full={two_models['full']}", f"no_mask={two_models['no_mask']}", "--family", "hall",
            "--quick", "--out", str(out)]
    report = recipe("diagnose").main(argv)
    assert report["states"] == 2 and [r["model"] for r in report["results"]] == ["full", "no_mask"]
    full, leaky = report["results"]
    assert full["jacobian"]["all"]["max"] == 0.0 and leaky["jacobian"]["all"]["max"] > 0   # the mask, on real states
    assert full["invariance"]["variance"]["mean"] == 0.0 and leaky["invariance"]["variance"]["mean"] > 0
    assert set(full["fidelity"]["horizons"]) == {1, 5} and full["fidelity"]["skipped"] == [10, 20, 40]
    assert -1 <= (full["ranking"]["spearman"] or {"mean": 0})["mean"] <= 1 and full["regret"]["mean"] >= 0
    bank = load_interventions(out / "interventions")
    assert bank["sim_latent"].shape == (2, CANDIDATES, 5, 4, 16, 16) and bank["sim_evidence"].shape == (2, CANDIDATES, 5, 2)
    assert "Spearman" in (out / "diagnostics.md").read_text() and (out / "fidelity.png").stat().st_size > 0
    copy = report["copy_reference"]["fidelity"]["horizons"]
    assert set(copy) == {1, 5} and copy[1]["latent_mse"]["mean"] > 0   # the start is not the simulated next view
    # a rerun reuses the bank and the finished models
    cached = json.loads((out / "models" / "full.json").read_text())
    (out / "models" / "full.json").write_text(json.dumps({**cached, "seconds": -1.0}))
    again = recipe("diagnose").main(argv)
    assert again["results"][0]["seconds"] == -1.0
