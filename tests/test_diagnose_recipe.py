"""The diagnostics recipe end to end on --quick: paired interventions on the real simulator, two models."""

import json

import pytest
import torch

from cstwm_torchrl.diagnostics.interventions import CANDIDATES, candidate_actions, load_interventions
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, save_transition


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
    held = load_interventions(out / "held_still", "held")   # robot-motion-only runs: 8 commands x 3 steps
    assert held["latent"].shape == (2, 8, 4, 4, 16, 16) and held["evidence"].shape == (2, 8, 4, 2)
    assert torch.equal(held["humans"], held["humans"][:, :, :1].expand_as(held["humans"]))   # nobody else moved
    assert not torch.equal(held["pose"], held["pose"][:, :, :1].expand_as(held["pose"]))    # the robot did
    for r in (full, leaky):
        assert r["stability"]["count"] == 16 and r["stability"]["mean"] <= 1.0
    copy = report["copy_reference"]["fidelity"]["horizons"]
    assert set(copy) == {1, 5} and copy[1]["latent_mse"]["mean"] > 0   # the start is not the simulated next view
    # a rerun reuses the bank and the finished models
    cached = json.loads((out / "models" / "full.json").read_text())
    (out / "models" / "full.json").write_text(json.dumps({**cached, "seconds": -1.0}))
    again = recipe("diagnose").main(argv)
    assert again["results"][0]["seconds"] == -1.0


def _closed_loop_dir(root, labels, episodes=3, steps=4, weights=None):
    """A benchmark directory by hand: per label, episodes with saved planner states and known F / TR
    (and, for the labels of ``weights``, the transition digest the records name)."""
    from safetensors.torch import save_file

    g = torch.Generator().manual_seed(0)
    for label in labels:
        for seed in range(episodes):
            path = root / "episodes" / label / "hall-val-standard" / f"seed_{seed:04d}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            save_file({"latent": torch.randn(steps, 4, 16, 16, generator=g), "evidence": torch.rand(steps, 2, generator=g),
                       "pose": torch.randn(steps, 3, generator=g), "prev_action": torch.zeros(steps, 3),
                       "action": torch.rand(steps, 3, generator=g) - 0.5}, path.with_suffix(".states.safetensors"))
            record = {"seed": seed, "steps": steps, "metrics": {"F": 0.1 * seed, "TR": 0.2 * seed}}
            if label in (weights or {}):
                record["weights"] = {"transition": weights[label]}
            path.write_text(json.dumps(record))
    return root


def test_diagnose_correlates_closed_loop_sensitivity_with_performance(tmp_path, recipe, two_models):
    from cstwm_torchrl.checkpoint import checkpoint_digest

    loops = _closed_loop_dir(tmp_path / "bench", ["full", "no_mask"], weights={"full": checkpoint_digest(two_models["full"])})
    out = tmp_path / "diag"
    argv = ["--models", f"full={two_models['full']}", f"no_mask={two_models['no_mask']}",
            "--family", "hall", "--quick", "--closed-loop", str(loops), "--out", str(out)]
    report = recipe("diagnose").main(argv)
    full, leaky = (r["closed_loop"] for r in report["results"])
    # the mask: exactly zero |dE/da| in every episode, so no correlation is defined; the leaky model has one
    assert full["episodes"] == 3 and full["sensitivity"]["mean"] == 0.0 and full["corr_F"] is None
    assert leaky["sensitivity"]["mean"] > 0 and -1 <= leaky["corr_F"]["r"] <= 1 and leaky["corr_TR"]["count"] == 3
    # F and TR are proportional here, so their correlations with the same sensitivities agree
    assert leaky["corr_F"]["r"] == pytest.approx(leaky["corr_TR"]["r"])
    assert "corr. with performance" in (out / "diagnostics.md").read_text()
    # episodes planned by other weights than the model measured (a retrained checkpoint) are refused
    _closed_loop_dir(tmp_path / "bench", ["no_mask"], weights={"no_mask": checkpoint_digest(two_models["full"])})
    with pytest.raises(SystemExit, match="the episodes of 'no_mask' were planned with transition weights"):
        recipe("diagnose").main(argv)
