"""The diagnostics recipe end to end on --quick: paired interventions on the real simulator, two models."""

import json

import pytest
import torch

from cstwm_torchrl.diagnostics.interventions import CANDIDATES, candidate_actions, load_interventions
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, load_transition, save_transition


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
    # a distilled one-pass student is diagnosed beside its teacher, with its own passes per imagined step
    save_transition(CausalTransition(load_transition(two_models["full"]).config.student()), tmp_path / "student")
    with_student = recipe("diagnose").main([*argv[:3], f"student={tmp_path / 'student'}", *argv[3:]])
    by_name = {r["model"]: r for r in with_student["results"]}
    assert (by_name["student"]["sampling_steps"], by_name["full"]["sampling_steps"]) == (1, 3)
    assert by_name["student"]["jacobian"]["all"]["max"] == 0.0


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


def test_a_bank_of_other_settings_or_with_damaged_files_is_refused_before_the_simulator_starts(tmp_path):
    from dataclasses import replace

    from cstwm_torchrl.diagnostics.interventions import InterventionConfig, collect_held_still, collect_interventions
    from cstwm_torchrl.files import WriterBusyError, WriterLock, save_tensors, write_json

    config = InterventionConfig(family="hall", episodes=1, states_per_episode=2, first_step=2, stride=3, horizon=5)
    out = tmp_path / "bank"
    write_json(out / "config.json", {"config": config.to_dict(), "candidates": CANDIDATES})  # as collect writes it
    # other settings: each difference named, old -> new (no detector, codec or simulator is needed to refuse)
    with pytest.raises(ValueError, match=r"other settings \(config\.horizon: 5 -> 6; config\.stride: 3 -> 4\)"):
        collect_interventions(out, replace(config, horizon=6, stride=4), None, None)
    with pytest.raises(ValueError, match=r'made_with: \(absent\) -> \{"codec": "abc"\}'):
        collect_interventions(out, config, None, None, made_with={"codec": "abc"})
    # a truncated state file is an error naming it, not a finished state
    save_tensors({"a": torch.zeros(3), "b": torch.ones(2, 2)}, out / "state_0000.safetensors")
    whole = (out / "state_0000.safetensors").read_bytes()
    (out / "state_0001.safetensors").write_bytes(whole[:-5])
    (out / ".state_0001.safetensors.123.tmp").write_bytes(whole[:9])   # what a killed writer leaves
    with pytest.raises(ValueError, match=r"state_0001\.safetensors is truncated or not a safetensors file"):
        collect_interventions(out, config, None, None)
    assert not (out / ".state_0001.safetensors.123.tmp").exists()       # cleared by the bank's writer
    with pytest.raises(ValueError, match=r"state_0001\.safetensors is truncated"):
        load_interventions(out)
    # every state file must hold the same keys and shapes
    save_tensors({"a": torch.zeros(4), "b": torch.ones(2, 2)}, out / "state_0001.safetensors")
    with pytest.raises(ValueError, match=r"state_0001\.safetensors does not hold what state_0000\.safetensors holds "
                                         r"\(a is F32 \[4\], not F32 \[3\]\)"):
        load_interventions(out)
    save_tensors({"a": torch.zeros(3)}, out / "state_0001.safetensors")
    with pytest.raises(ValueError, match="b is missing"):
        load_interventions(out)
    # one writer per bank
    with WriterLock(out / "held", "test"), pytest.raises(WriterBusyError, match="held-still bank"):
        collect_held_still(out / "held", config, None, None)


def test_intervention_config_keeps_every_candidate_run_within_the_episode():
    from cstwm_torchrl.diagnostics.interventions import InterventionConfig

    assert InterventionConfig().last_saved_step() + InterventionConfig().horizon <= InterventionConfig().max_episode_steps
    InterventionConfig(first_step=10, stride=25, states_per_episode=7, horizon=40)           # 160 + 40 = 200: fits
    with pytest.raises(ValueError, match=r"last saved state \(step 185 = first_step 10 \+ \(states_per_episode 8 - 1\) "
                                         r"x stride 25\) plus the horizon \(40\) is step 225, past the episode's end "
                                         r"\(max_episode_steps 200\)"):
        InterventionConfig(first_step=10, stride=25, states_per_episode=8, horizon=40)


def test_a_model_cache_is_reused_only_for_the_weights_and_settings_it_was_computed_from(tmp_path, recipe, two_models,
                                                                                       capsys):
    from cstwm_torchrl.files import write_json

    diagnose = recipe("diagnose")
    args = diagnose.Args(models=[f"full={two_models['full']}"], out=tmp_path, family="hall", quick=True)
    config, used = args.interventions(), diagnose.instruments(args)
    made_from = diagnose.computed_from(two_models["full"], args, config, used)
    cache = tmp_path / "models" / "full.json"
    result = {**{key: {} for key in diagnose.RESULT_KEYS}, "ranking": {"per_state_spearman": [0.5]}, "model": "full",
              "computed_from": made_from}
    write_json(cache, result)
    assert diagnose.cached_result(cache, made_from) == result
    # one without the per-state ranking (written before the mask verdict read it) is computed again
    write_json(cache, {**result, "ranking": {}})
    assert diagnose.cached_result(cache, made_from) is None
    assert "lacks the per-state ranking" in capsys.readouterr().out
    write_json(cache, result)
    # other settings, or other weights under the same name: computed again, saying what differs
    other = diagnose.Args(models=[f"full={two_models['full']}"], out=tmp_path, family="hall", quick=True,
                          sampling_steps=5)
    assert diagnose.cached_result(cache, diagnose.computed_from(two_models["full"], other, config, used)) is None
    assert "settings.sampling_steps: 3 -> 5" in capsys.readouterr().out
    assert diagnose.cached_result(cache, diagnose.computed_from(two_models["no_mask"], args, config, used)) is None
    assert "checkpoint: " in capsys.readouterr().out
    # a cache that does not say what it was computed from (written before it was recorded) is computed again
    write_json(cache, {key: value for key, value in result.items() if key != "computed_from"})
    assert diagnose.cached_result(cache, made_from) is None
    assert "does not record what it was computed from" in capsys.readouterr().out
    # a truncated one is an error naming it
    cache.write_text('{"model": "fu')
    with pytest.raises(ValueError, match="full.json is truncated or not JSON"):
        diagnose.cached_result(cache, made_from)
