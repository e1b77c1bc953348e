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


def test_a_rollout_imagines_each_step_from_the_students_own_sample_reading_and_pose_with_the_gradient_through(logged_slices):
    from cstwm_envs.robot import integrate_pose
    from cstwm_torchrl.world_model.diffusion import evidence_from_head

    torch.manual_seed(0)
    teacher = DiffusionTransition(CausalTransition(tiny())).eval().requires_grad_(False)
    student = student_of(teacher)
    g = torch.Generator().manual_seed(3)
    b, k = 6, 2
    slices = logged_slices(b, k, g)
    noise = torch.randn(b, k, 4, 8, 8, generator=g)
    rollout = student.rollout_distillation_loss(slices, teacher, 3, noise=noise)

    def pair(latent, evidence, pose, i):  # the one-step batch of step i from the given inputs
        return {"latent": latent, "evidence": evidence, "next_evidence": slices["evidence"][:, i + 1], "pose": pose,
                "action": slices["action"][:, i], "next_in_range": slices["in_range"][:, i + 1]}

    first = student.distillation_loss(pair(slices["latent"][:, 0], slices["evidence"][:, 0], slices["pose"][:, 0], 0),
                                      teacher, 3, noise=noise[:, 0])
    h0 = evidence_scalar(slices["evidence"][:, 0, 0], slices["evidence"][:, 0, 1])
    z1, reading, _ = student.sample_next(slices["latent"][:, 0], h0, slices["pose"][:, 0], slices["action"][:, 0], 1,
                                         noise=noise[:, 0])
    x1 = integrate_pose(slices["pose"][:, 0], slices["action"][:, 0], student.transition.robot.dt)
    second = student.distillation_loss(pair(z1, evidence_from_head(reading), x1, 1), teacher, 3, noise=noise[:, 1])
    for name in ("loss", "diffusion", "evidence", "distance"):  # step 2 starts from the student's own step 1
        torch.testing.assert_close(rollout[name], (first[name] + second[name]) / 2, rtol=1e-5, atol=1e-6)
    # the gradient runs through the rollout: step 2's loss also trains what step 1 produced
    through = torch.autograd.grad(rollout["loss"], list(student.parameters()), allow_unused=True)
    cut = torch.autograd.grad((first["loss"] + second["loss"]) / 2, list(student.parameters()), allow_unused=True)
    assert any(a is not None and c is not None and not torch.allclose(a, c) for a, c in zip(through, cut))
    # one step of a rollout is the pairs' loss, and shapes are checked at the boundary
    one = {key: value[:, :2] for key, value in slices.items()}
    torch.testing.assert_close(student.rollout_distillation_loss(one, teacher, 3, noise=noise[:, :1])["loss"],
                               first["loss"])
    with pytest.raises(ValueError, match=r"noise must be \[6, 2, 4, 8, 8\]"):
        student.rollout_distillation_loss(slices, teacher, 3, noise=noise[:, :1])
    with pytest.raises(ValueError, match="K >= 1"):
        student.rollout_distillation_loss({key: value[:, :1] for key, value in slices.items()}, teacher, 3)
