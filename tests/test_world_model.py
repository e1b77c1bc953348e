"""Diffusion training loss and imagination of the world model."""

import pytest
import torch

from cstwm_torchrl.world_model.diffusion import DiffusionTransition, scalar_from_head
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig


def tiny(variant="full"):
    return TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64).variant_of(variant)


def batch(b=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    latent = torch.randn(b, 4, 8, 8, generator=g)
    return {"latent": latent, "next_latent": latent.roll(1, dims=-1) + 0.1 * torch.randn(b, 4, 8, 8, generator=g),
            "evidence": torch.rand(b, 2, generator=g) * torch.tensor([1.0, 0.1]),
            "next_evidence": torch.rand(b, 2, generator=g) * torch.tensor([1.0, 0.1]),
            "pose": torch.randn(b, 3, generator=g), "action": torch.rand(b, 3, generator=g) - 0.5,
            "next_in_range": torch.rand(b, generator=g) > 0.5}


def test_noise_drawn_beforehand_gives_the_loss_of_the_same_draws_inside():
    model = DiffusionTransition(CausalTransition(tiny()))
    data = batch()
    inside = model.loss(data, generator=torch.Generator().manual_seed(3))
    noise, timestep = model.draw_noise(8, torch.Generator().manual_seed(3))
    halves = [model.loss({k: v[s] for k, v in data.items()}, noise=noise[s], timestep=timestep[s])["loss"]
              for s in (slice(0, 4), slice(4, 8))]
    torch.testing.assert_close((halves[0] + halves[1]) / 2, inside["loss"])   # a data-parallel rank's share
    with pytest.raises(ValueError, match="both noise and timestep"):
        model.loss(data, noise=noise)
    with pytest.raises(ValueError, match=r"noise must be \[8, 4, 8, 8\]"):
        model.loss(data, noise=noise[:4], timestep=timestep[:4])


@pytest.mark.parametrize("variant", ["full", "deterministic", "nwm"])
def test_a_few_training_steps_on_a_fixed_batch_reduce_the_loss(variant):
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(tiny(variant)))
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    data = batch()

    def loss():
        return model.loss(data, generator=torch.Generator().manual_seed(1))  # same noise and steps every time

    first = loss()["loss"].item()
    for _ in range(40):
        optimizer.zero_grad()
        loss()["loss"].backward()
        optimizer.step()
    assert loss()["loss"].item() < 0.7 * first


def test_warm_start_and_distance_weight():
    model = DiffusionTransition(CausalTransition(tiny()))
    losses = model.loss(batch(), heads=False)
    assert losses["evidence"] == 0 and losses["distance"] == 0 and losses["loss"] == losses["diffusion"]
    losses = DiffusionTransition(CausalTransition(tiny("no_distance_loss"))).loss(batch())
    assert losses["distance"] == 0 and losses["evidence"] > 0


def test_imagination_shapes_cache_equivalence_and_evidence_feedback():
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(tiny())).eval()
    data = batch(b=3)
    actions = torch.rand(3, 4, 3) - 0.5

    def run(**kwargs):
        return model.imagine(data["latent"], data["evidence"], data["pose"], actions, sampling_steps=3,
                             generator=torch.Generator().manual_seed(7), first_step_evidence=True, **kwargs)

    cached, uncached = run(), run(use_cache=False)
    assert cached["latent"].shape == (3, 4, 4, 8, 8) and cached["evidence"].shape == (3, 4, 2)
    assert cached["pose"].shape == (3, 4, 3) and cached["first_step_evidence"].shape == (3, 4, 2)
    for key in cached:
        torch.testing.assert_close(cached[key], uncached[key], rtol=1e-4, atol=1e-5)
    # the pose follows the kinematics exactly
    from cstwm_envs.robot import integrate_pose

    torch.testing.assert_close(cached["pose"][:, 0], integrate_pose(data["pose"], actions[:, 0], 0.2))
    # the head's reading is fed back: 0.4 H_vis + 0.6 sqrt(H_area) with the head giving sqrt(H_area) directly
    reading = torch.tensor([[0.5, 0.3]])
    assert scalar_from_head(reading).item() == pytest.approx(0.4 * 0.5 + 0.6 * 0.3)
    with pytest.raises(ValueError, match=r"actions must be \[B=3, T, 3\]"):
        model.imagine(data["latent"], data["evidence"], data["pose"], actions[0])


def test_an_imagined_context_is_the_models_own_rollout_and_depth_zero_is_the_logged_step(logged_slices):
    from cstwm_envs.evidence import evidence_scalar
    from cstwm_envs.robot import integrate_pose

    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(tiny()))
    g = torch.Generator().manual_seed(5)
    b, k = 6, 3
    slices = logged_slices(b, k, g)
    context_noise = torch.randn(b, k - 1, 4, 8, 8, generator=g)
    noise, timestep = model.draw_noise(b, torch.Generator().manual_seed(2))
    depth = torch.tensor([0, 1, 2, 0, 2, 1])
    ours = model.imagined_context_loss(slices, depth, 3, noise=noise, timestep=timestep, context_noise=context_noise)
    # the same inputs by hand: every element imagines 2 steps from its start; each keeps the step of its depth
    z, x = [slices["latent"][:, 0]], [slices["pose"][:, 0]]
    h = [evidence_scalar(slices["evidence"][:, 0, 0], slices["evidence"][:, 0, 1])]
    for j in range(k - 1):
        latent, reading, _ = model.sample_next(z[j], h[j], x[j], slices["action"][:, j], 3, noise=context_noise[:, j])
        z.append(latent)
        h.append(scalar_from_head(reading))
        x.append(integrate_pose(x[j], slices["action"][:, j], model.transition.robot.dt))
    rows = torch.arange(b)
    by_hand = {"latent": torch.stack(z, 1)[rows, depth], "evidence_input": torch.stack(h, 1)[rows, depth],
               "pose": torch.stack(x, 1)[rows, depth], "action": slices["action"][rows, depth],
               "next_latent": slices["latent"][rows, depth + 1], "next_evidence": slices["evidence"][rows, depth + 1],
               "next_in_range": slices["in_range"][rows, depth + 1]}
    expected = model.loss(by_hand, noise=noise, timestep=timestep)
    for name in ("loss", "diffusion", "evidence", "distance"):
        torch.testing.assert_close(ours[name], expected[name], rtol=1e-5, atol=1e-6)
    # the imagined inputs are data to the step that learns: the gradient is that of the logged loss from them
    grads = [torch.autograd.grad(out["loss"], list(model.parameters()), allow_unused=True) for out in (ours, expected)]
    for a, c in zip(*grads):
        assert (a is None) == (c is None)
        if a is not None:
            torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-6)
    # depth 0 everywhere is the logged pair's loss, bit for bit
    zero = model.imagined_context_loss(slices, torch.zeros(b, dtype=torch.long), 3, noise=noise, timestep=timestep,
                                       context_noise=context_noise)
    pair = {"latent": slices["latent"][:, 0], "next_latent": slices["latent"][:, 1], "evidence": slices["evidence"][:, 0],
            "next_evidence": slices["evidence"][:, 1], "pose": slices["pose"][:, 0], "action": slices["action"][:, 0],
            "next_in_range": slices["in_range"][:, 1]}
    assert torch.equal(zero["loss"], model.loss(pair, noise=noise, timestep=timestep)["loss"])
    with pytest.raises(ValueError, match=r"depth must be \[6\] integers in 0..2"):
        model.imagined_context_loss(slices, torch.full((b,), 3), 3)
    with pytest.raises(ValueError, match=r"context_noise must be \[6, 2, 4, 8, 8\]"):
        model.imagined_context_loss(slices, depth, 3, context_noise=context_noise[:, :1])
    with pytest.raises(ValueError, match="K >= 1"):
        model.imagined_context_loss({key: value[:, :1] for key, value in slices.items()}, depth, 3)


def test_deterministic_imagination_is_one_pass_per_step():
    model = DiffusionTransition(CausalTransition(tiny("deterministic"))).eval()
    data = batch(b=2)
    out = model.imagine(data["latent"], data["evidence"], data["pose"], torch.zeros(2, 3, 3))
    again = model.imagine(data["latent"], data["evidence"], data["pose"], torch.zeros(2, 3, 3))
    torch.testing.assert_close(out["latent"], again["latent"], rtol=0, atol=0)   # no noise


def test_world_model_recipes_end_to_end_with_resume(tmp_path, recipe, bench, tiny_data, monkeypatch):
    """VAE -> latents -> transition training on a tiny data set; the same command again resumes (nothing is
    redone), another step count is refused (the schedule depends on it)."""
    import json

    recipe("train_vae").main(["--train", str(tiny_data / "train"), "--val", str(tiny_data / "val"), "--steps", "2",
                              "--batch-size", "4", "--out", str(tmp_path / "vae_tiny")])
    encode = ["--codec", str(tmp_path / "vae_tiny"), "--data", str(tiny_data / "train"), str(tiny_data / "val")]
    encoded = recipe("encode_latents").main(encode + ["--force"])
    assert not any(r.get("skipped") for r in encoded.values())
    # up to date (same codec, same rows): kept as they are; --force re-encodes
    assert all(r.get("skipped") for r in recipe("encode_latents").main(encode).values())
    assert not any(r.get("skipped") for r in recipe("encode_latents").main(encode[:4] + ["--force"]).values())
    common = ["--preset", "cpu", "--variant", "full", "--latents", "vae_tiny", "--train", str(tiny_data / "train"),
              "--val", str(tiny_data / "val"), "--set", "latent_size=8", "--set", "hidden=32", "--set", "depth=2",
              "--set", "heads=2", "--set", "ffn=64", "--batch-size", "4", "--warmup-steps", "2", "--val-every", "2",
              "--val-starts", "2", "--sampling-steps", "2", "--out", str(tmp_path / "wm")]
    first = recipe("train_world_model").main(common + ["--steps", "4"])
    assert [h["step"] for h in first["history"]] == [2, 4]
    second = recipe("train_world_model").main(common + ["--steps", "4"])   # the same command: resumed, nothing redone
    assert json.dumps(second["history"]) == json.dumps(first["history"])  # as text: NaN figures compare equal
    with pytest.raises(ValueError, match=r"steps: 4 -> 6"):
        recipe("train_world_model").main(common + ["--steps", "6"])
    with pytest.raises(ValueError, match=r"schedule: \"constant_with_warmup\" -> \"cosine\""):
        recipe("train_world_model").main(common + ["--steps", "4", "--schedule", "cosine"])
    # the learning rate after the last step: held by the default schedule, decayed to 0 by cosine
    # --evidence-labels picks the labels the head learns (and the transition reads): any humanoid's or the target's
    from cstwm_torchrl.data.datasets import read_rows

    module = recipe("train_world_model")
    labels, _ = read_rows([tiny_data / "train"], ["evidence_any", "evidence_target"])
    assert not torch.equal(labels["evidence_any"], labels["evidence_target"])   # the distractor: they differ here
    for name in ("any", "target"):
        args = module.Args(latents="vae_tiny", train=[tiny_data / "train"], val=[tiny_data / "val"], out=tmp_path / "x",
                           set=["latent_size=8"], evidence_labels=name)
        assert torch.equal(module.material(args, args.transition_config())[0]["evidence"], labels[f"evidence_{name}"])
    lr_at_end = lambda run: json.loads((run / "last" / "state.json").read_text())["optimizer"]["param_groups"][0]["lr"]  # noqa: E731
    assert lr_at_end(tmp_path / "wm") == pytest.approx(3e-4)
    recipe("train_world_model").main([*common[:-1], str(tmp_path / "wm_cosine"), "--steps", "4", "--schedule", "cosine"])
    assert lr_at_end(tmp_path / "wm_cosine") == pytest.approx(0.0, abs=1e-12)
    assert set(second["history"][-1]) >= {"val_diffusion", "evidence_mae_1", "evidence_mae_8", "visibility_auroc_8"}
    from cstwm_torchrl.world_model.transition import load_transition

    best = load_transition(tmp_path / "wm" / "best")
    assert best.config.hidden == 32 and json.loads((tmp_path / "wm" / "best" / "config.json").read_text())["extra"]["ema"]
    assert (tmp_path / "wm" / "logs").is_dir()
    # a one-pass student of that run's best (--distill-from): the teacher's config made a student, its weights to start
    student = [*common[:-1], str(tmp_path / "student"), "--steps", "2", "--distill-from", str(tmp_path / "wm" / "best")]
    distilled = recipe("train_world_model").main(student)
    config = load_transition(tmp_path / "student" / "best").config
    assert (config.distilled_steps, config.prediction_type, config.hidden) == (1, "sample", 32)
    assert distilled["history"][-1]["val_diffusion"] > 0          # the distillation loss, against the teacher
    with pytest.raises(ValueError, match="distill_from"):         # another teacher is another run
        recipe("train_world_model").main([*student[:-1], str(tmp_path / "wm_cosine" / "best")])
    # --rollout-steps 3: the student learns on 3-step rollouts of its own (a student only)
    rollout = [*common[:-1], str(tmp_path / "rollout"), "--steps", "2", "--distill-from", str(tmp_path / "wm" / "best"),
               "--rollout-steps", "3"]
    rolled = recipe("train_world_model").main(rollout)
    assert rolled["settings"]["rollout_steps"] == 3 and rolled["history"][-1]["val_diffusion"] > 0
    ours, ones = (load_transition(tmp_path / run / "best").state_dict() for run in ("rollout", "student"))
    assert any(not torch.equal(ours[key], ones[key]) for key in ours)   # the same start and steps, another loss
    # --init-from: the rollouts go on from the trained student's weights (recorded with their digest)
    recipe("train_world_model").main([*common[:-1], str(tmp_path / "went_on"), "--steps", "1", "--distill-from",
                                      str(tmp_path / "wm" / "best"), "--rollout-steps", "3", "--init-from",
                                      str(tmp_path / "student" / "best")])
    recorded = json.loads((tmp_path / "went_on" / "run.json").read_text())["settings"]["init_from"]
    assert recorded["path"] == str(tmp_path / "student" / "best") and len(recorded["digest"]) == 16
    went_on, teacher = (load_transition(tmp_path / run / "best").state_dict() for run in ("went_on", "wm"))
    gap = lambda a: sum(float((a[key] - went_on[key]).abs().sum()) for key in went_on)  # noqa: E731
    assert gap(ones) < gap(teacher)   # one step from the student's weights, not from the teacher's
    with pytest.raises(ValueError, match="rollout-steps > 1 trains a one-pass student"):
        module.Args(latents="vae_tiny", train=[tiny_data / "train"], val=[tiny_data / "val"], out=tmp_path / "y",
                    rollout_steps=3)
    # --imagined-context 3: from step 3 (where the heads join here), half of each batch learns after 1-2 imagined steps
    imagined_run = [*common[:-1], str(tmp_path / "imagined"), "--steps", "4", "--imagined-from", "2",
                    "--imagined-passes", "2", "--imagined-context", "3"]
    depths = []
    learn = DiffusionTransition.imagined_context_loss
    monkeypatch.setattr(DiffusionTransition, "imagined_context_loss",
                        lambda self, slices, depth, *rest: depths.append(depth.tolist()) or learn(self, slices, depth, *rest))
    imagined = recipe("train_world_model").main(imagined_run)
    assert [max(d) for d in depths[:2]] == [0, 0] and all(0 < max(d) <= 2 for d in depths[2:]) and len(depths) == 4
    assert imagined["settings"]["imagined_context"] == 3 and [h["step"] for h in imagined["history"]] == [2, 4]
    assert json.dumps(recipe("train_world_model").main(imagined_run)["history"]) == json.dumps(imagined["history"])
    with pytest.raises(ValueError, match="imagined_context: 3 -> 2"):   # another context is another run
        recipe("train_world_model").main([*imagined_run[:-1], "2"])
    # cstwm run-histories: the two runs' validations side by side, and each one's best step
    from cstwm_torchrl.cli import main as cstwm

    assert cstwm(["run-histories", str(tmp_path / "wm"), str(tmp_path / "imagined"), "--every", "2", "--out",
                  str(tmp_path / "histories.md")]) == 0
    text = (tmp_path / "histories.md").read_text()
    for run in (first, imagined):
        row = {h["step"]: h for h in run["history"]}[4]
        assert f"{row['evidence_mae_8']:.3f}" in text
    assert "| wm | " in text and "| imagined | " in text and text.count("\n| 2 |") == 1 and text.count("\n| 4 |") == 1
    written = json.loads((tmp_path / "histories.json").read_text())["imagined"]
    assert json.dumps(written) == json.dumps(imagined["history"])   # as text: NaN == NaN
    for wrong, message in (({"imagined_context": 3, "distill_from": tmp_path / "wm" / "best"}, "--rollout-steps"),
                           ({"imagined_share": 0.0}, r"imagined-share must be in \(0, 1\]"),
                           ({"imagined_context": 3, "imagined_from": 1000}, "before the heads join")):
        with pytest.raises(ValueError, match=message):
            module.Args(latents="vae_tiny", train=[tiny_data / "train"], val=[tiny_data / "val"], out=tmp_path / "y",
                        **wrong)
    # --evaluate STUDENT --distill-from TEACHER: both on the same material, and how far apart they imagine
    both = recipe("train_world_model").main([*student, "--evaluate", str(tmp_path / "student" / "best")])
    teacher_alone = recipe("train_world_model").main([*common, "--sampling-steps", "3", "--evaluate",
                                                      str(tmp_path / "wm" / "best")])
    assert both["teacher_evidence_mae_8"] == teacher_alone["evidence_mae_8"]   # the teacher at --teacher-steps 3
    assert both["student_teacher_mae_8"] > 0 and "evidence_mae_8" in both
    # benchmarks/bench_planner.py --agreement calls the same evaluation and gets the same figures
    import shlex

    benched = bench("bench_planner").recipe_agreement(tmp_path / "wm" / "best", tmp_path / "student" / "best",
                                                      shlex.join(common[:-2]))
    assert json.dumps(benched, sort_keys=True) == json.dumps(both, sort_keys=True)   # as text: NaN == NaN
    # --evaluate re-scores the best checkpoint on the same fixed val material
    figures = recipe("train_world_model").main(common + ["--evaluate", str(tmp_path / "wm" / "best")])
    recorded = min(second["history"], key=lambda h: h["evidence_mae_8"])
    assert round(figures["evidence_mae_8"], 5) == recorded["evidence_mae_8"]
    assert "copy_evidence_mae_8" in figures
    # the val material does not depend on the training seed: every seed is scored on the same slices
    scored = lambda *extra: json.dumps(recipe("train_world_model").main(  # noqa: E731  (json: NaN == NaN)
        common + [*extra, "--evaluate", str(tmp_path / "wm" / "best")]), sort_keys=True)
    assert scored("--seed", "7") == json.dumps(figures, sort_keys=True)
    assert scored("--val-seed", "2") != json.dumps(figures, sort_keys=True)
    # --set reaches the scored checkpoint (here: where the DDIM steps fall), not only the material's shapes
    assert scored("--set", 'timestep_spacing="trailing"') != json.dumps(figures, sort_keys=True)


@pytest.mark.parametrize("variant", ["no_mask", "mask_partial", "single_branch", "shuffled", "no_distance_loss",
                                     "trackvla", "nwm"])
def test_every_variant_trains_and_imagines(variant):
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(tiny(variant)))
    losses = model.loss(batch(b=4))
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"]) and losses["evidence"] > 0
    assert all(p.grad is not None for p in model.transition.evidence_head.parameters())
    data = batch(b=2)
    out = model.eval().imagine(data["latent"], data["evidence"], data["pose"], torch.zeros(2, 2, 3), sampling_steps=2)
    assert out["latent"].shape == (2, 2, 4, 8, 8) and torch.isfinite(out["latent"]).all()
