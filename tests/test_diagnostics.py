"""The offline diagnostics' measures on synthetic inputs with known answers."""

import math

import numpy as np
import pytest
import torch

from cstwm_torchrl.diagnostics import measures
from cstwm_torchrl.diagnostics.measures import (
    action_swap_invariance, evidence_action_sensitivity, jacobian_distribution,
    pearson_correlation, ranking_agreement, rollout_fidelity, turn_reversal_gap,
)
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, random_inputs


# --------------------------------------------------------------------------- ranking
def test_identical_and_reversed_rankings():
    scores = np.array([[0.1, 0.5, 0.3, 0.9], [3.0, 1.0, 2.0, 0.0]])
    same = ranking_agreement(scores, scores)
    assert same["per_state_spearman"] == [1.0, 1.0] and same["per_state_kendall"] == [1.0, 1.0]
    assert (same["spearman"]["mean"], same["spearman"]["lo"], same["spearman"]["hi"]) == (1.0, 1.0, 1.0)
    reversed_ = ranking_agreement(torch.tensor(scores), torch.tensor(-scores))
    assert reversed_["spearman"]["mean"] == pytest.approx(-1.0) and reversed_["kendall"]["mean"] == pytest.approx(-1.0)
    assert (reversed_["states"], reversed_["excluded"]) == (2, 0)


def test_ranking_with_ties_matches_hand_computation():
    # model ranks [1, 2.5, 2.5, 4], simulator ranks [2, 1, 3, 4]: rho = 3 / sqrt(4.5 * 5);
    # pairs: 4 concordant, 1 discordant, 1 tied in the model: tau_b = (4 - 1) / sqrt((6 - 1) * 6)
    out = ranking_agreement([[1.0, 2.0, 2.0, 3.0]], [[2.0, 1.0, 3.0, 4.0]])
    assert out["per_state_spearman"][0] == pytest.approx(3 / math.sqrt(22.5))
    assert out["per_state_kendall"][0] == pytest.approx(3 / math.sqrt(30))
    assert out["spearman"]["count"] == 1


def test_constant_rows_are_excluded_and_counted():
    model = [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [5.0, 5.0, 5.0]]
    simulator = [[1.0, 2.0, 3.0], [4.0, 4.0, 4.0], [1.0, 2.0, 3.0]]
    out = ranking_agreement(model, simulator)
    assert (out["states"], out["excluded"]) == (1, 2)
    assert out["per_state_spearman"] == [1.0, None, None] and out["spearman"]["mean"] == 1.0
    none = ranking_agreement([[2.0, 2.0]], [[1.0, 3.0]])
    assert none["spearman"] is None and none["kendall"] is None and none["excluded"] == 1
    with pytest.raises(ValueError, match="same shape"):
        ranking_agreement(np.zeros((2, 3)), np.zeros((2, 4)))


def test_mean_interval_shared_with_the_episode_tables():
    from cstwm_envs.metrics import mean_interval

    summary = mean_interval(np.arange(20.0))
    assert summary["mean"] == 9.5 and summary["lo"] < 9.5 < summary["hi"] and summary["count"] == 20
    assert mean_interval([0.3]) == {"mean": 0.3, "lo": 0.3, "hi": 0.3, "count": 1}
    assert mean_interval([0.1, float("nan")])["count"] == 1   # NaN (undefined) values are dropped


# --------------------------------------------------------------------------- rollout fidelity
def test_rollout_fidelity_on_hand_built_latents():
    k, steps = 4, 5
    simulated = torch.randn(k, steps, 2, 3, 3)
    offset = torch.zeros_like(simulated)
    offset[:, 2] = 0.5  # the prediction is off by 0.5 everywhere at step 3 only
    sim_vis = torch.tensor([[0.9] * steps, [0.8] * steps, [0.1] * steps, [0.2] * steps])
    pred_vis = torch.tensor([[0.6] * steps, [0.7] * steps, [0.3] * steps, [0.4] * steps])  # separates perfectly
    pred_vis[:, 0] = torch.tensor([0.3, 0.4, 0.6, 0.7])  # step 1: exactly reversed
    sim_vis[:, 1] = 0.5  # step 2: every label visible
    out = rollout_fidelity(simulated + offset, simulated, pred_vis, sim_vis, horizons=(1, 2, 3, 5, 10))
    assert out["skipped"] == [10] and list(out["horizons"]) == [1, 2, 3, 5]
    assert out["horizons"][1]["latent_mse"]["mean"] == 0.0 and out["horizons"][5]["latent_mse"]["hi"] == 0.0
    assert out["horizons"][3]["latent_mse"]["mean"] == pytest.approx(0.25)
    assert out["horizons"][5]["visibility_auroc"] == 1.0 and out["horizons"][1]["visibility_auroc"] == 0.0
    assert out["horizons"][2]["visibility_auroc"] is None and out["horizons"][2]["visible"] == 4
    with pytest.raises(ValueError, match="visibility must be"):
        rollout_fidelity(simulated, simulated, pred_vis[:, :3], sim_vis[:, :3])


# --------------------------------------------------------------------------- structure
def tiny_model(variant):
    config = TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64).variant_of(variant)
    torch.manual_seed(0)
    return CausalTransition(config).eval()


def state(model, batch=3):
    x = random_inputs(model.config, batch=batch, seed=1)
    return {"latent": x["context"], "evidence_input": x["evidence"], "pose": x["pose"], "noisy": x["noisy"],
            "timestep": x["timestep"]}, x["action"]


def test_view_sensitivity_on_hand_built_latents():
    rng = np.random.default_rng(0)
    simulated = rng.normal(size=(3, 4, 2, 1, 2, 2))
    # exact imagined views: 1; one latent for every candidate (the mean, or any constant): 0
    exact = measures.view_sensitivity(simulated, simulated, horizons=(1, 2, 5))
    assert exact["skipped"] == [5] and exact["horizons"][1]["mean"] == pytest.approx(1.0)
    same = np.broadcast_to(simulated.mean(1, keepdims=True) + 3.0, simulated.shape)
    assert measures.view_sensitivity(same, simulated, horizons=(1,))["horizons"][1]["mean"] == pytest.approx(0.0)
    # a constant offset does not count (only the across-candidate variation does); half the deviation: 1 - 1/4
    half = simulated.mean(1, keepdims=True) + 0.5 * (simulated - simulated.mean(1, keepdims=True)) + 7.0
    assert measures.view_sensitivity(half, simulated, horizons=(2,))["horizons"][2]["mean"] == pytest.approx(0.75)
    # reversed deviations: 1 - 4 = -3; a state whose simulated latents do not vary is excluded
    mirrored = 2 * simulated.mean(1, keepdims=True) - simulated
    flat = simulated.copy()
    flat[0] = flat[0, :1]
    out = measures.view_sensitivity(mirrored, flat, horizons=(1,))["horizons"][1]
    assert out["count"] == 2 and out["mean"] == pytest.approx(-3.0)
    with pytest.raises(ValueError, match="N >= 2"):
        measures.view_sensitivity(simulated[:, :1], simulated[:, :1])
    with pytest.raises(ValueError, match="6 dimensions"):
        measures.view_sensitivity(simulated[0], simulated[0])


def test_evidence_stability_on_hand_built_runs():
    rng = np.random.default_rng(0)
    # constant along every run, different between runs: robot motion does not move E
    still = np.repeat(rng.normal(size=(4, 3, 1, 5)), 6, axis=2)
    assert measures.evidence_stability(still)["stability"]["mean"] == 1.0
    # the same path along every run, whatever the state: all the variation is robot motion
    moving = np.broadcast_to(rng.normal(size=(1, 1, 6, 5)), (4, 3, 6, 5))
    assert measures.evidence_stability(moving)["stability"]["mean"] == pytest.approx(0.0, abs=1e-12)
    # by hand (F = 1): runs [0, 2] and [4, 4]: total variation 11/4, within 1 and 0 -> 1 - 4/11 and 1
    out = measures.evidence_stability(np.array([[[0.0, 2.0], [4.0, 4.0]]]))
    assert out["per_run"] == pytest.approx([1 - 4 / 11, 1.0])
    assert measures.evidence_stability(np.ones((2, 2, 3, 4))) is None           # nothing varies: undefined
    with pytest.raises(ValueError, match="L >= 2"):
        measures.evidence_stability(still[:, :, :1])


def test_action_sensitivity_is_exactly_zero_only_under_the_mask():
    full = tiny_model("full")
    inputs, action = state(full)
    assert torch.equal(evidence_action_sensitivity(full, action=action, **inputs), torch.zeros(3))
    leaky = tiny_model("no_mask")
    values = evidence_action_sensitivity(leaky, action=action, **inputs)
    assert values.shape == (3,) and (values > 1e-6).all()
    # batched jvp gives each sample its own Jacobian
    one = evidence_action_sensitivity(leaky, action=action[1:2], **{k: v[1:2] for k, v in inputs.items()})
    assert one[0].item() == pytest.approx(values[1].item(), rel=1e-4)
    with pytest.raises(ValueError, match="action must be"):
        evidence_action_sensitivity(leaky, action=action[:2], **inputs)


def test_action_swap_invariance_is_exactly_zero_only_under_the_mask():
    high = torch.tensor(tiny_model("full").robot.action_high)
    actions = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [-0.5, 0.5, -1.0]]) * high
    for variant, zero in (("full", True), ("no_mask", False)):
        model = tiny_model(variant)
        inputs, _ = state(model)
        out = action_swap_invariance(model, actions=actions, **inputs)
        assert (out["states"], out["actions"]) == (3, 3)
        if zero:
            assert out["per_state_variance"] == [0.0] * 3 and out["per_state_w1"] == [0.0] * 3
        else:
            assert min(out["per_state_variance"]) > 0 and min(out["per_state_w1"]) > 0
    with pytest.raises(ValueError, match="valid"):
        action_swap_invariance(model, actions=actions * 2, **inputs)


def test_jacobian_distribution_groups():
    values = torch.tensor([0.1, 0.2, 0.3, 0.4, 1.0])
    visible = torch.tensor([True, False, True, False, False])
    out = jacobian_distribution(values, visible)
    assert out["all"]["count"] == 5 and out["all"]["max"] == pytest.approx(1.0)
    assert out["in_view"]["mean"] == pytest.approx(0.2) and out["in_view"]["count"] == 2
    assert out["out_of_view"]["median"] == pytest.approx(0.4)
    assert out["out_of_view"]["p95"] == pytest.approx(0.94)  # 0.4 + 0.9 * (1.0 - 0.4)
    empty = jacobian_distribution([0.1, 0.2], [True, True])["out_of_view"]
    assert empty == {"mean": None, "median": None, "p95": None, "max": None, "count": 0}
    with pytest.raises(ValueError, match="bool"):
        jacobian_distribution([0.1, 0.2], [0.9, 0.1])


def test_pearson_correlation():
    x = np.arange(12.0)
    perfect = pearson_correlation(x, 3 * x - 2)
    assert perfect["r"] == pytest.approx(1.0) and perfect["lo"] == pytest.approx(1.0) and perfect["count"] == 12
    assert pearson_correlation(x, -x)["r"] == pytest.approx(-1.0)
    assert pearson_correlation(x, np.full(12, 0.5)) is None


def test_turn_reversal_gap_on_hand_made_readings():
    forward = [[0.5, 0.6, 0.70], [0.2, 0.2, 0.10], [0.9, 0.9, 0.90]]
    reversed_ = [[0.5, 0.9, 0.60], [0.2, 0.1, 0.30], [0.0, 0.0, 0.90]]  # final-step changes 0.1, 0.2, 0
    out = turn_reversal_gap(forward, reversed_)
    assert out["per_start"] == pytest.approx([0.1, 0.2, 0.0]) and out["step"] == 3
    assert out["delta_turn"]["mean"] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="same shape"):
        turn_reversal_gap(forward, [r[:2] for r in reversed_])


def test_evidence_readout_on_logged_style_rollouts():
    from cstwm_torchrl.data.detectors import load_detector
    from cstwm_torchrl.world_model.codec import SHIPPED_CODEC, LatentCodec
    from cstwm_torchrl.world_model.diffusion import DiffusionTransition

    torch.manual_seed(0)
    config = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1, heads=2, ffn=64)
    model = DiffusionTransition(CausalTransition(config)).eval()
    k = 6
    g = torch.Generator().manual_seed(0)
    latent = torch.randn(k, 9, 4, 16, 16, generator=g)
    evidence = torch.stack([torch.tensor([0.9, 0.04]), torch.tensor([0.1, 0.0])] * 3)[:, None].expand(k, 9, 2).clone()
    pose, actions = torch.zeros(k, 9, 3), torch.rand(k, 9, 3, generator=g) * 0.4
    actions[..., 2] = 0.0  # no turns: reversing every turn changes nothing (same noise)
    out = measures.evidence_readout(model, latent, evidence, pose, actions, sampling_steps=2,
                                       codec=LatentCodec.load(SHIPPED_CODEC), detector=load_detector("learned"))
    assert set(out) == {"copy", "head", "head_first_pass", "decode_and_detect", "delta_turn", "person_kept"}
    assert out["person_kept"]["starts"] == 3 and 0 <= out["person_kept"]["kept"] <= 1
    # copying the start's reading is exact here: every start's future keeps its start's label
    assert out["copy"]["auroc"] == {1: 1.0, 8: 1.0} and out["copy"]["mae_1"] == pytest.approx(0.0, abs=1e-7)
    assert out["delta_turn"]["mean"] == 0.0
    assert all(0 <= out[r]["auroc"][8] <= 1 for r in ("head", "head_first_pass", "decode_and_detect"))
    with pytest.raises(ValueError, match="horizons"):
        measures.evidence_readout(model, latent[:, :5], evidence[:, :5], pose[:, :5], actions[:, :5])

    # a separate latent head reads the same imagined latents: a constant one has AUROC 0.5 (all ties) and a
    # known MAE against the labels (0.9, sqrt 0.04) and (0.1, 0): mean(|0.5-0.9|, 0, |0.5-0.1|, 0.2) = 0.25
    seen = []

    def constant_head(z):
        seen.append(tuple(z.shape))
        return torch.tensor([0.5, 0.2]).expand(len(z), 2)

    out = measures.evidence_readout(model, latent, evidence, pose, actions, sampling_steps=2,
                                       latent_head=constant_head)
    assert seen == [(k * 8, 4, 16, 16)] and out["latent_head"]["auroc"] == {1: 0.5, 8: 0.5}
    assert out["latent_head"]["mae_1"] == pytest.approx(0.25)


def test_decoded_person_kept_on_a_hand_built_model_codec_and_detector():
    from cstwm_torchrl.diagnostics.measures import decoded_person_kept

    class HoldStill:  # imagines the start latent at every step, and records the actions it was given
        def imagine(self, latent, evidence, pose, actions, sampling_steps, generator):
            self.actions = actions
            return {"latent": latent[:, None].expand(-1, actions.shape[1], *latent.shape[1:])}

    class Identity:
        def decode(self, latent):
            return latent

    class SignDetector:  # "visible" where the view's mean is positive
        def detect(self, views):
            visible = (views.mean((1, 2, 3)) > 0).float()
            return torch.stack([visible, 0.1 * visible], 1), None

    latent = torch.stack([torch.full((4, 2, 2), v) for v in (1.0, -1.0, 1.0, 1.0)])
    evidence = torch.tensor([[0.9, 0.1], [0.9, 0.1], [0.9, 0.1], [0.0, 0.0]])   # the last start sees nobody
    model = HoldStill()
    out = decoded_person_kept(model, latent, evidence, torch.zeros(4, 3), Identity(), SignDetector(), steps=3)
    assert out == {"kept": pytest.approx(2 / 3), "starts": 3, "rollouts": 6}
    assert model.actions.shape == (6, 3, 3) and model.actions[:3, :, 2].eq(0.3).all() and model.actions[3:, :, 2].eq(-0.3).all()
    assert model.actions[..., :2].abs().sum() == 0   # a turn on the spot
    nobody = decoded_person_kept(model, latent, torch.zeros(4, 2), torch.zeros(4, 3), Identity(), SignDetector())
    assert nobody == {"kept": None, "starts": 0, "rollouts": 0}


def _diagnostics_dir(path, family, models):
    """A recipes/diagnose.py output holding only what the mask verdict reads: name -> per-state rho."""
    from cstwm_torchrl.files import write_json

    write_json(path / "diagnostics.json", {"interventions": {"family": family}, "results": [
        {"model": name, "ranking": {"per_state_spearman": rho}} for name, rho in models.items()]})
    return path


def test_seed_state_difference_pools_seeds_and_states_and_skips_excluded_states():
    from cstwm_torchrl.diagnostics.measures import seed_state_difference

    nan = float("nan")
    d = seed_state_difference([[0.6, 0.4, nan], [0.4, 0.6, nan]], [[0.3, 0.3, 0.9]], n_resamples=200)
    assert d["mean"] == pytest.approx(0.2) and d["states"] == 2 and (d["seeds_a"], d["seeds_b"]) == (2, 1)
    assert d["a"] == pytest.approx(0.5) and d["b"] == pytest.approx(0.3)
    assert d["lo"] <= d["mean"] <= d["hi"] and d["lo"] >= 0.0   # every resample of these rows is >= 0
    assert seed_state_difference([[nan]], [[0.1]]) is None
    with pytest.raises(ValueError, match=r"\[R_a, K\]"):
        seed_state_difference([[0.1, 0.2]], [[0.1]])


def test_mask_verdict_on_hand_built_diagnostics(tmp_path, recipe):
    rng = np.random.default_rng(0)
    states = 40
    base = rng.uniform(0.0, 0.6, states)
    series = lambda label, shift, seeds=(0, 1, 2): {  # noqa: E731
        f"{label}_s{s}": (base + shift + rng.normal(0, 0.02, states)).tolist() for s in seeds}
    apartment = _diagnostics_dir(tmp_path / "a", "apartment", {
        **series("full", 0.2), **series("no_mask", 0.0), **series("nwm", 0.2), "cst-wm": base.tolist()})
    hall = _diagnostics_dir(tmp_path / "h", "hall", {**series("full", 0.2), **series("no_mask", 0.0),
                                                      **series("nwm", 0.2)})
    verdict = recipe("mask_verdict")
    report = verdict.main(["--diagnostics", str(apartment), str(hall), "--out", str(tmp_path / "out"),
                           "--resamples", "300"])
    against_no_mask, against_nwm = report["comparisons"]["no_mask"], report["comparisons"]["nwm"]
    assert [row["families"] for row in against_no_mask] == [["apartment"], ["hall"], ["apartment", "hall"]]
    pooled = against_no_mask[-1]["difference"]
    assert pooled["mean"] == pytest.approx(0.2, abs=0.02) and pooled["lo"] > 0.15 and pooled["states"] == 2 * states
    assert against_no_mask[-1]["verdict"].startswith("full ranks better")
    assert against_nwm[-1]["verdict"].startswith("not resolved")   # the same rho up to noise
    assert (tmp_path / "out" / "report.md").read_text().count("full - no_mask") == 3
    # a label missing from one family, or other seeds in another family, is refused
    with pytest.raises(ValueError, match="no nwm_sSEED"):
        verdict.main(["--diagnostics", str(_diagnostics_dir(tmp_path / "x", "hall", series("full", 0.2) | series(
            "no_mask", 0.0))), "--out", str(tmp_path / "out2")])
    fewer = _diagnostics_dir(tmp_path / "y", "hall", {**series("full", 0.2, seeds=(0, 1)), **series("no_mask", 0.0),
                                                      **series("nwm", 0.2)})
    with pytest.raises(ValueError, match="cannot be pooled"):
        verdict.main(["--diagnostics", str(apartment), str(fewer), "--out", str(tmp_path / "out3")])
