"""The distilled one-pass student (issue 24): its sampler is its prediction, distillation brings its one pass to
the teacher's DDIM sample, it keeps the mask's exact zero Jacobian, and it refuses other step counts."""

import pytest
import torch

from cstwm_envs.evidence import evidence_scalar
from cstwm_torchrl.planning.cem import PlannerBudget
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, structure_jacobians

def tiny(**changes):
    return TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64, **changes)


def batch(b=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"latent": torch.randn(b, 4, 8, 8, generator=g), "evidence": torch.rand(b, 2, generator=g) * torch.tensor([1.0, 0.1]),
            "next_evidence": torch.rand(b, 2, generator=g) * torch.tensor([1.0, 0.1]),
            "pose": torch.randn(b, 3, generator=g), "action": torch.rand(b, 3, generator=g) - 0.5,
            "next_in_range": torch.rand(b, generator=g) > 0.5}


def student_of(teacher: DiffusionTransition) -> DiffusionTransition:
    student = DiffusionTransition(CausalTransition(teacher.config.student()))
    student.transition.load_state_dict(teacher.transition.state_dict())
    return student


def test_trailing_spacing_starts_at_the_last_step_and_a_students_sample_is_its_one_prediction():
    leading = DiffusionTransition(CausalTransition(tiny()))
    trailing = DiffusionTransition(CausalTransition(tiny(timestep_spacing="trailing")))
    leading.sampler.set_timesteps(3)
    trailing.sampler.set_timesteps(3)
    assert leading.sampler.timesteps.tolist() == [666, 333, 0]      # diffusers' default: every older checkpoint's
    assert trailing.sampler.timesteps.tolist() == [999, 666, 332]
    torch.manual_seed(0)
    student = DiffusionTransition(CausalTransition(tiny().student()))
    data, noise = batch(4), torch.randn(4, 4, 8, 8)
    h = torch.rand(4)
    sample, reading, _ = student.sample_next(data["latent"], h, data["pose"], data["action"], 1, noise=noise)
    out = student.transition(noise, torch.full((4,), 999), data["latent"], h, data["pose"], data["action"])
    torch.testing.assert_close(sample, out.prediction, rtol=0, atol=1e-6)   # what distillation_loss trains
    torch.testing.assert_close(reading, out.evidence, rtol=0, atol=0)


def test_distillation_brings_the_students_one_pass_to_the_teachers_sample_and_keeps_the_mask():
    torch.manual_seed(0)
    teacher = DiffusionTransition(CausalTransition(tiny())).eval().requires_grad_(False)
    student = student_of(teacher)
    data, noise = batch(), torch.randn(16, 4, 8, 8)
    h = evidence_scalar(data["evidence"][:, 0], data["evidence"][:, 1])   # the evidence input the loss computes
    target, _, _ = teacher.sample_next(data["latent"], h, data["pose"], data["action"], 3, noise=noise)

    def gap():
        with torch.no_grad():
            mine, _, _ = student.sample_next(data["latent"], h, data["pose"], data["action"], 1, noise=noise)
        return float(((mine - target) ** 2).mean())

    before = gap()
    optimizer = torch.optim.Adam(student.parameters(), lr=3e-3)
    for _ in range(60):
        losses = student.distillation_loss(data, teacher, 3, noise=noise)
        optimizer.zero_grad()
        losses["loss"].backward()
        optimizer.step()
    with torch.no_grad():
        losses = student.distillation_loss(data, teacher, 3, noise=noise)
    assert losses["diffusion"].item() == pytest.approx(gap(), rel=1e-4)  # the loss is the gap to the teacher's sample
    assert gap() < 0.2 * before
    assert losses["evidence"] > 0 and losses["distance"] > 0          # the heads learn too, from the first step
    jac = structure_jacobians(student.transition.eval())
    assert jac["max_abs_dE_da"] == 0.0 and jac["max_abs_dE_dO_directional"] == 0.0


def test_a_student_samples_with_its_own_passes_only_and_validates_its_config():
    student = DiffusionTransition(CausalTransition(tiny().student()))
    data = batch(2)
    with pytest.raises(ValueError, match="distilled to sample in 1 pass"):
        student.imagine(data["latent"], data["evidence"], data["pose"], data["action"][:, None], sampling_steps=3)
    assert PlannerBudget.preset("cpu-distilled").denoising_passes * 3 == PlannerBudget.preset("cpu").denoising_passes
    with pytest.raises(ValueError, match="predicts the teacher's sample from pure noise"):
        tiny(distilled_steps=1)                                       # a v-prediction model is no student
    with pytest.raises(ValueError, match="timestep_spacing must be one of"):
        tiny(timestep_spacing="linspace-ish")
    with pytest.raises(ValueError, match="one-pass student"):
        DiffusionTransition(CausalTransition(tiny())).distillation_loss(batch(2), student, 3)
