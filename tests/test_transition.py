"""The causal transition: exact zero Jacobians where the design says zero, the read tables of the variants,
caching equivalence, the paper's figures, checkpoints and the model card."""

import json

import pytest
import torch

from cstwm_torchrl.world_model.transition import (
    FULL_READS, VARIANTS, CausalTransition, TransitionConfig, flops_per_pass, load_transition, model_card,
    random_inputs, save_transition, structure_jacobians,
)

MASKED = ("E", "P", "C")
LEAKY = ("E", "P", "C", "Rx", "Ra")


def tiny(variant="full", **changes):
    return TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=4, heads=2, ffn=64, **changes).variant_of(variant)


@pytest.mark.parametrize("variant", VARIANTS)
def test_structure_jacobians_are_exactly_zero_only_where_the_mask_holds(variant):
    torch.manual_seed(0)
    model = CausalTransition(tiny(variant)).eval()
    jac = structure_jacobians(model)
    masked = variant in ("full", "shuffled", "deterministic", "no_distance_loss")
    if masked:
        assert jac["max_abs_dE_da"] == 0.0 and jac["max_abs_dE_dO_directional"] == 0.0
    else:
        assert jac["max_abs_dE_da"] > 1e-6
    # E never reads O in the factorized models (w/o masking opens only the action route)
    if variant in ("no_mask", "mask_shallow", "mask_partial", "mask_deeper"):
        assert jac["max_abs_dE_dO_directional"] == 0.0
    if variant in ("single_branch", "trackvla", "nwm"):
        assert jac["max_abs_dE_dO_directional"] > 1e-6


def test_read_tables_of_the_variants_equal_their_specification():
    assert FULL_READS == {"E": ("E", "P", "C"), "Rx": ("Rx", "Ra", "P"), "Ra": ("Rx", "Ra", "P"),
                          "O": ("O", "C", "E", "Rx", "Ra", "P")}
    expected_e = {  # what E reads in layers 0..3 of a depth-4 model
        "full": [MASKED] * 4, "no_mask": [LEAKY] * 4, "mask_shallow": [MASKED] + [LEAKY] * 3,
        "mask_partial": [MASKED] * 2 + [LEAKY] * 2, "mask_deeper": [MASKED] * 3 + [LEAKY],
        "shuffled": [MASKED] * 4, "deterministic": [MASKED] * 4, "no_distance_loss": [MASKED] * 4,
    }
    for variant, rows in expected_e.items():
        config = tiny(variant)
        assert [config.reads(layer)["E"] for layer in range(4)] == rows, variant
        for layer in range(4):
            assert {g: r for g, r in config.reads(layer).items() if g != "E"} == {
                g: r for g, r in FULL_READS.items() if g != "E"}
    assert tiny("shuffled").order == ("O", "Ra", "Rx", "E")
    assert not tiny("single_branch").factorized and not tiny("trackvla").factorized and tiny("trackvla").action_adaln
    assert tiny("nwm").architecture == "cdit" and not tiny("nwm").has_evidence_branch
    assert tiny("no_distance_loss").distance_loss_weight == 0.0 and tiny("full").distance_loss_weight == 0.2
    assert [tiny(v).cacheable for v in ("full", "no_mask", "single_branch", "trackvla", "nwm")] == [
        True, True, False, False, False]


@pytest.mark.parametrize("variant", ["full", "shuffled", "mask_partial", "no_mask", "deterministic"])
def test_cached_step_context_gives_the_uncached_output(variant):
    torch.manual_seed(0)
    model = CausalTransition(tiny(variant)).eval()
    inputs = random_inputs(model.config, batch=3)
    with torch.no_grad():
        full = model(**inputs)
        step = model.context(inputs["context"], inputs["evidence"], inputs["pose"], inputs["action"])
        for timestep in (inputs["timestep"], torch.tensor([999, 0, 500])):
            cached = model.denoise(inputs["noisy"], timestep, step)
            again = model(**{**inputs, "timestep": timestep})
            torch.testing.assert_close(cached.prediction, again.prediction, rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(cached.evidence, again.evidence, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(step.distance_logit, full.distance_logit, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(step.evidence_tokens, full.evidence_tokens, rtol=1e-5, atol=1e-6)


def test_uncacheable_variants_refuse_a_step_context():
    model = CausalTransition(tiny("single_branch"))
    inputs = random_inputs(model.config)
    with pytest.raises(ValueError, match="cannot cache"):
        model.context(inputs["context"], inputs["evidence"], inputs["pose"], inputs["action"])


def test_outputs_shapes_and_input_errors():
    model = CausalTransition(tiny())
    inputs = random_inputs(model.config, batch=2)
    out = model(**inputs)
    assert out.prediction.shape == (2, 4, 8, 8) and out.evidence.shape == (2, 2) and out.distance_logit.shape == (2,)
    assert ((out.evidence >= 0) & (out.evidence <= 1)).all()
    with pytest.raises(ValueError, match=r"noisy must be \[B, 4, 8, 8\]"):
        model(**{**inputs, "noisy": torch.zeros(2, 4, 16, 16)})
    with pytest.raises(ValueError, match=r"action must be \[B, 3\]"):
        model(**{**inputs, "action": torch.zeros(2, 2)})
    with pytest.raises(ValueError, match=r"evidence must be \[B\]"):
        model(**{**inputs, "evidence": torch.zeros(2, 2)})
    with pytest.raises(ValueError, match="patch_size"):
        TransitionConfig(latent_size=10, patch_size=4)
    with pytest.raises(ValueError, match="prediction_type must be 'sample'"):
        TransitionConfig(deterministic=True)
    with pytest.raises(ValueError, match="variant must be one of"):
        TransitionConfig.preset("cpu", "leaky")


def test_paper_preset_figures():
    card = model_card(TransitionConfig.preset("paper"), jacobians=False)
    assert card["parameters"] == pytest.approx(153.6e6, rel=0.015)
    assert card["evidence_head_parameters"] == pytest.approx(0.26e6, rel=0.03)
    assert card["gflops_per_pass"] == pytest.approx(89.0, rel=0.15)
    assert card["gflops_per_cached_pass"] < card["gflops_per_pass"]


def test_flop_counter_calibration_on_the_adapted_nwm_at_cdit_xl2():
    config = TransitionConfig.preset("paper", "nwm")
    assert (config.depth, config.hidden, config.heads, config.patch_size, config.context_frames) == (28, 1152, 16, 2, 4)
    model = CausalTransition(config)
    assert sum(p.numel() for p in model.parameters()) == pytest.approx(1.01e9, rel=0.03)
    assert flops_per_pass(model) / 1e9 == pytest.approx(321.0, rel=0.03)


def test_checkpoint_round_trip_and_mismatch_error(tmp_path):
    torch.manual_seed(0)
    model = CausalTransition(tiny()).eval()
    save_transition(model, tmp_path / "wm", extra={"note": "test"})
    loaded = load_transition(tmp_path / "wm", expected=tiny())
    inputs = random_inputs(model.config)
    torch.testing.assert_close(loaded(**inputs).prediction, model(**inputs).prediction, rtol=0, atol=0)
    assert json.loads((tmp_path / "wm" / "config.json").read_text())["extra"] == {"note": "test"}
    with pytest.raises(ValueError, match=r"mask_layers.*variant"):
        load_transition(tmp_path / "wm", expected=tiny("no_mask"))


def test_model_info_command_prints_the_card(capsys):
    from cstwm_torchrl.cli import main

    assert main(["model-info", "--preset", "cpu", "--variant", "no_mask", "--json"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card["variant"] == "no_mask" and card["max_abs_dE_da"] > 0 and card["max_abs_dE_dO_directional"] == 0
    assert main(["model-info", "--preset", "cpu", "--variant", "nwm"]) == 0
    assert "no E branch" in capsys.readouterr().out


def test_a_derived_checkpoint_keeps_the_weights_and_changes_only_what_was_set(tmp_path, recipe):
    import dataclasses

    from cstwm_torchrl.checkpoint import checkpoint_digest

    torch.manual_seed(0)
    save_transition(CausalTransition(tiny()), tmp_path / "source")
    derive = ["--source", str(tmp_path / "source"), "--out", str(tmp_path / "trailing")]
    out = recipe("derive_checkpoint").main([*derive, "--set", 'timestep_spacing="trailing"'])
    source, derived = load_transition(tmp_path / "source"), load_transition(out)
    assert derived.config.timestep_spacing == "trailing"
    assert dataclasses.replace(derived.config, timestep_spacing="leading") == source.config
    assert all(torch.equal(a, b) for a, b in zip(source.state_dict().values(), derived.state_dict().values()))
    assert checkpoint_digest(out) != checkpoint_digest(tmp_path / "source")   # its own label in the benchmark
    assert json.loads((out / "provenance.json").read_text())["derived"]["changed"] == {"timestep_spacing": "trailing"}
    with pytest.raises(ValueError, match="shapes"):
        recipe("derive_checkpoint").main([*derive[:3], str(tmp_path / "wide"), "--set", "hidden=64"])
    with pytest.raises(ValueError, match="at least one"):
        recipe("derive_checkpoint").main([*derive[:3], str(tmp_path / "same")])
