"""The world model: the transition with its diffusion schedule, its training loss and imagination.

Training (paper Sec. 3.2.4, App. A): diffusers' ``DDPMScheduler`` (linear betas, 1000
steps, the transition's ``prediction_type``) noises the next latent,
L = L_diff + lambda_ev L_ev + lambda_dist L_dist with L_ev the smooth-L1 (threshold
0.05) between the head's reading and [H_vis, sqrt(H_area)] of the real next frame, and
L_dist the binary cross-entropy of g_dist for the in-range next distance. The heads
join after a diffusion-only warm start (``heads=False`` in :meth:`DiffusionTransition.loss`).
A deterministic transition regresses the next latent in one pass (L_diff = MSE).

Imagination: :meth:`DiffusionTransition.sample_next` is one imagined step (the planner runs it
inside :class:`~cstwm_torchrl.planning.world_model_env.ImaginedStep`, the dynamics of the
``torchrl.modules.WorldModel`` that :func:`~cstwm_torchrl.planning.world_model_env.tracking_world_model`
composes), and :meth:`DiffusionTransition.imagine` rolls whole sequences (training's
validation, the diagnostics). From start states (Z_0, H_0, x_0) and action sequences
[B, T, 3], each imagined step samples the next latent with S DDIM steps (``DDIMScheduler``, the train schedule's config), the
step context computed once and reused in every pass (cacheable variants); the head is
read from the final pass (u = 0), and its reading becomes the next evidence input
0.4 H_vis + 0.6 sqrt(H_area) (App. D protocol); the pose follows the kinematics.

Distillation (beyond the paper): :meth:`DiffusionTransition.distillation_loss` trains a one-pass
student (``TransitionConfig.student()``) to give, from the noise a teacher starts from, the teacher's
S-pass DDIM sample (Luhman & Luhman 2021); the student samples with its one pass
(``distilled_steps``, any other S is refused).

Imagined contexts (beyond the paper): :meth:`DiffusionTransition.imagined_context_loss` is :meth:`~DiffusionTransition.loss`
on a logged step whose inputs the model first imagined itself for a few steps from a logged start, without
gradients (scheduled sampling), so that the transition and its heads learn to read their own samples.

Example:
    >>> model = DiffusionTransition(CausalTransition(TransitionConfig.preset("cpu")))
    >>> out = model.imagine(z0, h0, x0, actions, sampling_steps=4)   # actions [B, T, 3]
    >>> out["latent"].shape, out["evidence"].shape, out["pose"].shape
    (torch.Size([B, T, 4, 16, 16]), torch.Size([B, T, 2]), torch.Size([B, T, 3]))
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F
from torch import nn

from cstwm_envs.evidence import evidence_scalar
from cstwm_envs.robot import integrate_pose
from cstwm_torchrl.world_model.transition import CausalTransition, StepContext

EVIDENCE_LOSS_THRESHOLD = 0.05  # smooth-L1 beta of L_ev (paper App. A)
PRECISIONS = ("float32", "bfloat16")  # how the passes can run (DiffusionTransition.prepare_passes)


def head_target(evidence: torch.Tensor) -> torch.Tensor:
    """What the evidence head reads out, [..., 2] = (H_vis, sqrt(H_area)), from a detector reading (H_vis, H_area)."""
    return torch.stack([evidence[..., 0], evidence[..., 1].clamp_min(0).sqrt()], dim=-1)


def evidence_from_head(reading: torch.Tensor) -> torch.Tensor:
    """The detector format (H_vis, H_area) [..., 2] of a head reading [..., 2] = (H_vis, sqrt(H_area))
    (the inverse of :func:`head_target`)."""
    return torch.stack([reading[..., 0], reading[..., 1].clamp_min(0) ** 2], dim=-1)


def scalar_from_head(reading: torch.Tensor) -> torch.Tensor:
    """The transition's evidence input from a head reading [..., 2] = (H_vis, sqrt(H_area))."""
    evidence = evidence_from_head(reading)
    return evidence_scalar(evidence[..., 0], evidence[..., 1])


class DiffusionTransition(nn.Module):
    """A :class:`~cstwm_torchrl.world_model.transition.CausalTransition` with its diffusion schedules.

    Args:
        transition: the transition (any variant).
        train_timesteps: DDPM steps (1000, paper).
    """

    def __init__(self, transition: CausalTransition, train_timesteps: int = 1000):
        super().__init__()
        from diffusers import DDIMScheduler, DDPMScheduler

        self.transition = transition
        self.noise_scheduler = DDPMScheduler(num_train_timesteps=train_timesteps, beta_schedule="linear",
                                             prediction_type=transition.config.prediction_type, clip_sample=False)
        self.sampler = DDIMScheduler.from_config(self.noise_scheduler.config,
                                                 timestep_spacing=transition.config.timestep_spacing)

    @property
    def config(self):
        return self.transition.config

    def prepare_passes(self, precision: str = "float32", compile: bool = False, **compile_options) -> None:
        """How the transition's passes (``denoise``, ``context`` and the uncached ``forward``) run at inference
        (in place; the weights and saving are unchanged; a later call replaces an earlier one's choice).

        Args:
            precision: ``"float32"`` (default), or ``"bfloat16"``: each pass under ``torch.autocast`` in
                bfloat16 on the weights' device (matmuls in bf16, normalisations and softmax in float32),
                its outputs returned in float32, so the sampler's update, the read-outs and the reward
                stay float32. Fast where the hardware has bf16 matmuls (CUDA; CPUs with AMX or
                AVX512-BF16, ``torch.backends.mkldnn``); elsewhere correct but slow.
            compile: through ``torch.compile`` (``compile_options``: its keyword arguments, e.g.
                ``mode="reduce-overhead"`` for CUDA graphs; without a mode, inductor's ``freezing`` is on, which
                makes the weights constants of the compiled graph under ``torch.no_grad``, so weights
                loaded after the first call may not be seen: call this again). Compilation happens at the
                first call of each shape; where it fails (no C compiler, an unsupported backend) that pass
                warns once, naming the error, and runs eagerly from then on.

        Example:
            >>> model.prepare_passes(precision="bfloat16", compile=True)   # what PlannerConfig(...) of both does
        """
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
        for name in ("denoise", "context", "forward"):
            eager = getattr(type(self.transition), name).__get__(self.transition)
            if precision == "bfloat16":
                eager = _in_bfloat16(eager, self.transition)
            if compile:
                compiled = torch.compile(eager, **compile_options)
                if "mode" not in compile_options:
                    compiled = _with_freezing(compiled)
                setattr(self.transition, name, _compiled_or_eager(eager, compiled, name))
            else:
                setattr(self.transition, name, eager)

    def check_sampling_steps(self, sampling_steps: int) -> None:
        """Raise ``ValueError`` unless ``sampling_steps`` (S) is >= 1, and S = ``distilled_steps`` for a student."""
        if not (isinstance(sampling_steps, int) and sampling_steps >= 1):
            raise ValueError(f"sampling_steps must be an integer >= 1, got {sampling_steps!r}")
        distilled = self.config.distilled_steps
        if distilled is not None and sampling_steps != distilled:
            raise ValueError(f"this transition is a student distilled to sample in {distilled} pass(es): "
                             f"sampling_steps must be {distilled} (the cpu-distilled budget), got {sampling_steps}")

    def draw_noise(self, batch_size: int, generator: torch.Generator | None = None, device=None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """The training noise [B, C, h, w] and diffusion steps [B] of a batch, drawn as :meth:`loss` draws them
        (a data-parallel rank draws the whole batch's and passes its part to :meth:`loss`)."""
        noise = torch.randn((batch_size, *self.config.latent_shape), generator=generator, device=device)
        timestep = torch.randint(0, self.noise_scheduler.config.num_train_timesteps, (batch_size,),
                                 generator=generator, device=device)
        return noise, timestep

    def loss(self, batch: dict, heads: bool = True, generator: torch.Generator | None = None,
             noise: torch.Tensor | None = None, timestep: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Training losses on a batch of one-step transitions.

        Args:
            batch: ``latent`` [B, C, h, w] (Z_l), ``next_latent`` [B, C, h, w] (Z_{l+1}),
                ``evidence`` [B, 2] label H_l = (H_vis, H_area), ``next_evidence`` [B, 2] label
                H_{l+1}, ``pose`` [B, 3], ``action`` [B, 3], ``next_in_range`` [B] bool; or, instead of
                ``evidence``, the transition's scalar evidence input ``evidence_input`` [B] (an imagined
                step's, :meth:`imagined_context_loss`).
            heads: add L_ev and L_dist (False during the diffusion-only warm start).
            generator: for the noise and the diffusion steps (:meth:`draw_noise`).
            noise, timestep: [B, C, h, w] and [B] drawn beforehand instead (both or neither).

        Returns:
            ``loss`` (the total), ``diffusion``, ``evidence``, ``distance`` (the last two 0 without heads).
        """
        c = self.config
        z, target_latent = batch["latent"], batch["next_latent"]
        b = z.shape[0]
        h = (batch["evidence_input"] if "evidence_input" in batch
             else evidence_scalar(batch["evidence"][:, 0], batch["evidence"][:, 1]))
        if c.deterministic:
            timestep = torch.zeros(b, dtype=torch.long, device=z.device)
            out = self.transition(z, timestep, z, h, batch["pose"], batch["action"])
            diffusion = F.mse_loss(out.prediction, target_latent)
        else:
            if (noise is None) != (timestep is None):
                raise ValueError("give both noise and timestep, or neither")
            if noise is None:
                noise, timestep = self.draw_noise(b, generator, z.device)
            if noise.shape != target_latent.shape or timestep.shape != (b,):
                raise ValueError(f"noise must be {list(target_latent.shape)} and timestep [{b}], got "
                                 f"{list(noise.shape)} and {list(timestep.shape)}")
            noisy = self.noise_scheduler.add_noise(target_latent, noise, timestep)
            target = {"epsilon": noise, "sample": target_latent,
                      "v_prediction": None}[c.prediction_type]
            if target is None:
                target = self.noise_scheduler.get_velocity(target_latent, noise, timestep)
            out = self.transition(noisy, timestep, z, h, batch["pose"], batch["action"])
            diffusion = F.mse_loss(out.prediction, target)
        return self._with_heads(diffusion, out, batch, heads)

    def imagined_context_loss(self, slices: dict, depth: torch.Tensor, sampling_steps: int, heads: bool = True,
                              noise: torch.Tensor | None = None, timestep: torch.Tensor | None = None,
                              context_noise: torch.Tensor | None = None, generator: torch.Generator | None = None
                              ) -> dict[str, torch.Tensor]:
        """:meth:`loss` on one logged transition per element, from inputs the model imagined itself (beyond the
        paper; scheduled sampling, Bengio et al. 2015). From a logged start, element i first imagines ``depth[i]``
        steps under the logged actions, without gradients, as the planner imagines (S DDIM passes each, the head's
        reading fed back as the evidence input, the kinematic pose); from there it learns the logged step that
        follows: to denoise row depth[i] + 1's latent, and the heads that row's labels. Trained on logged inputs
        alone, the transition and its heads never read their own samples, which is all they read after a few
        imagined steps. Depth 0 is :meth:`loss`.

        Args:
            slices: K + 1 consecutive logged rows per element: ``latent`` [B, K + 1, C, h, w] (the start, and
                each depth's target), ``evidence`` [B, K + 1, 2] labels (H_vis, H_area), ``pose`` [B, >= 1, 3]
                (the start is read), ``action`` [B, >= K, 3], ``in_range`` [B, K + 1].
            depth: [B] integers in 0..K - 1, the imagined steps before each element's trained transition.
            sampling_steps: S, the DDIM passes per imagined step (the planner's budget).
            heads: as :meth:`loss`.
            noise, timestep: the trained transition's diffusion noise [B, C, h, w] and steps [B] (:meth:`loss`'s).
            context_noise: [B, K - 1, C, h, w], the imagined steps' initial noise (default: from ``generator``).

        Returns:
            as :meth:`loss`.
        """
        latents, labels = slices["latent"], slices["evidence"]
        b, k = labels.shape[0], labels.shape[1] - 1
        shape = tuple(latents.shape[2:])
        if (k < 1 or latents.shape[:2] != (b, k + 1) or slices["action"].shape[1] < k
                or slices["in_range"].shape[:2] != (b, k + 1)):
            raise ValueError(f"slices need latent [B, K + 1, C, h, w], evidence [B, K + 1, 2] with K >= 1, action "
                             f"[B, >= K, 3] and in_range [B, K + 1]; got {list(latents.shape)}, {list(labels.shape)}, "
                             f"{list(slices['action'].shape)} and {list(slices['in_range'].shape)}")
        if depth.shape != (b,) or depth.dtype != torch.long or bool((depth < 0).any() | (depth >= k).any()):
            found = f" in {int(depth.min())}..{int(depth.max())}" if depth.numel() else ""
            raise ValueError(f"depth must be [{b}] integers in 0..{k - 1} (K = {k}), got {depth.dtype} "
                             f"{list(depth.shape)}{found}")
        if context_noise is None:
            context_noise = torch.randn((b, k - 1, *shape), generator=generator, device=latents.device)
        if context_noise.shape != (b, k - 1, *shape):
            raise ValueError(f"context_noise must be {[b, k - 1, *shape]}, got {list(context_noise.shape)}")
        z, x = latents[:, 0].clone(), slices["pose"][:, 0].clone()
        h = evidence_scalar(labels[:, 0, 0], labels[:, 0, 1])
        for j in range(int(depth.max()) if b else 0):
            on = (depth > j).nonzero().squeeze(1)  # only the elements that go on imagining
            a = slices["action"][on, j]
            z[on], reading, _ = self.sample_next(z[on], h[on], x[on], a, sampling_steps, noise=context_noise[on, j])
            h[on] = scalar_from_head(reading)
            x[on] = integrate_pose(x[on], a, self.transition.robot.dt)
        rows = torch.arange(b, device=latents.device)
        batch = {"latent": z, "evidence_input": h, "pose": x, "action": slices["action"][rows, depth],
                 "next_latent": latents[rows, depth + 1], "next_evidence": labels[rows, depth + 1],
                 "next_in_range": slices["in_range"][rows, depth + 1]}
        return self.loss(batch, heads, noise=noise, timestep=timestep)

    def distillation_loss(self, batch: dict, teacher: "DiffusionTransition", teacher_steps: int,
                          generator: torch.Generator | None = None, noise: torch.Tensor | None = None
                          ) -> dict[str, torch.Tensor]:
        """The losses of this student (``config.distilled_steps == 1``) on a batch: from the noise the teacher
        starts from, one pass at the last training step must give the teacher's ``teacher_steps``-pass DDIM
        sample (Luhman & Luhman 2021, knowledge distillation of a deterministic sampler); the heads learn the
        data's labels as in :meth:`loss`, read from that one pass (where the student's planner reads them).

        Args:
            batch: as :meth:`loss`.
            teacher: the diffusion model to distil (not trained).
            teacher_steps: its DDIM passes per sample (the budget the student replaces).
            generator: for the noise; noise: [B, C, h, w] drawn beforehand instead.

        Returns:
            as :meth:`loss` (``diffusion``: the MSE to the teacher's sample).
        """
        slices = {"latent": batch["latent"][:, None], "evidence": torch.stack([batch["evidence"], batch["next_evidence"]], 1),
                  "pose": batch["pose"][:, None], "action": batch["action"][:, None],
                  "in_range": torch.stack([batch["next_in_range"], batch["next_in_range"]], 1)}
        if noise is not None and noise.shape != batch["latent"].shape:
            raise ValueError(f"noise must be {list(batch['latent'].shape)}, got {list(noise.shape)}")
        return self.rollout_distillation_loss(slices, teacher, teacher_steps, generator,
                                              None if noise is None else noise[:, None])

    def rollout_distillation_loss(self, slices: dict, teacher: "DiffusionTransition", teacher_steps: int,
                                  generator: torch.Generator | None = None, noise: torch.Tensor | None = None
                                  ) -> dict[str, torch.Tensor]:
        """:meth:`distillation_loss` over K imagined steps (beyond the paper): from a logged start, this student
        imagines K steps under the logged actions, each from its own previous sample, head reading and the
        kinematic pose (as the planner imagines), with the gradient through the whole rollout. At every step
        the teacher's sample from the same (imagined) inputs and noise is the target, and the heads learn the
        logged labels of that step: the evidence head reads imagined views, not only teacher-forced ones.
        K = 1 is :meth:`distillation_loss`.

        Args:
            slices: K + 1 consecutive logged rows per element: ``latent`` [B, K + 1 (or 1), C, h, w] (only the
                start is read), ``evidence`` [B, K + 1, 2] labels (H_vis, H_area), ``pose`` [B, K + 1 (or 1), 3]
                (the start), ``action`` [B, K + 1 (or K), 3] (the first K are executed), ``in_range`` [B, K + 1]
                (steps 1..K are the distance labels).
            teacher, teacher_steps: as :meth:`distillation_loss`.
            generator: for the noise; noise: [B, K, C, h, w] drawn beforehand instead.

        Returns:
            as :meth:`loss`, each term the mean over the K steps.
        """
        if self.config.distilled_steps != 1:
            raise ValueError(f"distillation_loss trains a one-pass student (distilled_steps=1), this transition has "
                             f"distilled_steps={self.config.distilled_steps}")
        labels = slices["evidence"]
        b, k = labels.shape[0], labels.shape[1] - 1
        z, x = slices["latent"][:, 0], slices["pose"][:, 0]
        if k < 1 or slices["action"].shape[1] < k or slices["in_range"].shape[:2] != (b, k + 1):
            raise ValueError(f"slices need evidence [B, K + 1, 2] with K >= 1, action [B, >= K, 3] and in_range "
                             f"[B, K + 1]; got {list(labels.shape)}, {list(slices['action'].shape)} and "
                             f"{list(slices['in_range'].shape)}")
        if noise is None:
            noise = torch.randn((b, k, *z.shape[1:]), generator=generator, device=z.device)
        if noise.shape != (b, k, *z.shape[1:]):
            raise ValueError(f"noise must be {[b, k, *z.shape[1:]]}, got {list(noise.shape)}")
        h = evidence_scalar(labels[:, 0, 0], labels[:, 0, 1])
        last = torch.full((b,), self.noise_scheduler.config.num_train_timesteps - 1, dtype=torch.long, device=z.device)
        steps = []
        for i in range(k):
            a = slices["action"][:, i]
            target, _, _ = teacher.sample_next(z.detach(), h.detach(), x, a, teacher_steps, noise=noise[:, i])
            out = self.transition(noise[:, i], last, z, h, x, a)
            step = {"next_evidence": labels[:, i + 1], "next_in_range": slices["in_range"][:, i + 1]}
            steps.append(self._with_heads(F.mse_loss(out.prediction, target), out, step, heads=True))
            z, h, x = out.prediction, scalar_from_head(out.evidence), integrate_pose(x, a, self.transition.robot.dt)
        return {name: torch.stack([s[name] for s in steps]).mean() for name in steps[0]}

    def _with_heads(self, diffusion: torch.Tensor, out, batch: dict, heads: bool) -> dict[str, torch.Tensor]:
        """The loss dict of :meth:`loss`: ``diffusion`` plus, with ``heads``, L_ev and L_dist of ``out``."""
        c = self.config
        zero = diffusion.new_zeros(())
        evidence = distance = zero
        if heads:
            evidence = F.smooth_l1_loss(out.evidence, head_target(batch["next_evidence"]), beta=EVIDENCE_LOSS_THRESHOLD)
            if out.distance_logit is not None and c.distance_loss_weight > 0:
                distance = F.binary_cross_entropy_with_logits(out.distance_logit, batch["next_in_range"].float())
        total = diffusion + c.evidence_loss_weight * evidence + c.distance_loss_weight * distance
        return {"loss": total, "diffusion": diffusion, "evidence": evidence, "distance": distance}

    @torch.no_grad()
    def sample_next(self, latent: torch.Tensor, evidence_input: torch.Tensor, pose: torch.Tensor,
                    action: torch.Tensor, sampling_steps: int = 10, generator: torch.Generator | None = None,
                    use_cache: bool = True, noise: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One imagined step: sample Z_{l+1} with S DDIM passes and read the head.

        Args:
            latent: [B, C, h, w] Z_l.
            evidence_input: [B] the scalar evidence input h_l = 0.4 H_vis + 0.6 sqrt(H_area).
            pose: [B, 3] x_l.
            action: [B, 3] a_l.
            sampling_steps: S (ignored when deterministic).
            generator: seeds the initial noise.
            use_cache: compute the step context once and reuse it in every pass (cacheable variants).
            noise: the initial noise [B, C, h, w] (default: drawn from ``generator``).

        Returns:
            (next latent [B, C, h, w], the head's reading at the final pass (u = 0) [B, 2] =
            (H_vis, sqrt(H_area)), its reading at the first pass [B, 2]).
        """
        model = self.transition
        if self.config.deterministic:
            out = model(latent, torch.zeros(latent.shape[0], dtype=torch.long, device=latent.device), latent,
                        evidence_input, pose, action)
            return out.prediction, out.evidence, out.evidence
        self.check_sampling_steps(sampling_steps)
        self.sampler.set_timesteps(sampling_steps, device=latent.device)
        step = model.context(latent, evidence_input, pose, action) if use_cache and self.config.cacheable else None
        if noise is not None and noise.shape != latent.shape:
            raise ValueError(f"noise must be the latent's shape {tuple(latent.shape)}, got {tuple(noise.shape)}")
        sample = torch.randn(latent.shape, generator=generator, device=latent.device) if noise is None else noise
        first = None
        for u in self.sampler.timesteps:
            timestep = u.expand(latent.shape[0])
            out = (model.denoise(sample, timestep, step) if step is not None
                   else model(sample, timestep, latent, evidence_input, pose, action))
            if first is None:
                first = out.evidence
            sample = self.sampler.step(out.prediction, u, sample).prev_sample
        return sample, out.evidence, first

    @torch.no_grad()
    def imagine(self, latent: torch.Tensor, evidence: torch.Tensor, pose: torch.Tensor, actions: torch.Tensor,
                sampling_steps: int = 10, generator: torch.Generator | None = None, first_step_evidence: bool = False,
                use_cache: bool = True) -> dict[str, torch.Tensor]:
        """Roll the model out under action sequences.

        Args:
            latent: [B, C, h, w] Z_0 (scaled latents).
            evidence: [B, 2] H_0 = (H_vis, H_area) from the detector on the current view.
            pose: [B, 3] x_0.
            actions: [B, T, 3] a_0 .. a_{T-1}.
            sampling_steps: S DDIM steps per imagined step (ignored when deterministic).
            generator: seeds the initial noise of every step.
            first_step_evidence: also return the head's reading at the first sampling pass.
            use_cache: reuse the step context in every pass (cacheable variants; same output).

        Returns:
            ``latent`` [B, T, C, h, w], ``evidence`` [B, T, 2] = (H_vis, sqrt(H_area)) read at u = 0,
            ``pose`` [B, T, 3] and, if asked, ``first_step_evidence`` [B, T, 2].
        """
        if actions.ndim != 3 or actions.shape[-1] != 3 or actions.shape[0] != latent.shape[0]:
            raise ValueError(f"actions must be [B={latent.shape[0]}, T, 3], got {tuple(actions.shape)}")
        if evidence.shape != (latent.shape[0], 2):
            raise ValueError(f"evidence must be [B, 2] = (H_vis, H_area), got {tuple(evidence.shape)}")
        self.check_sampling_steps(sampling_steps)
        h = evidence_scalar(evidence[:, 0], evidence[:, 1])
        latents, readings, poses, firsts = [], [], [], []
        z, x = latent, pose
        for t in range(actions.shape[1]):
            a = actions[:, t]
            z, reading, first = self.sample_next(z, h, x, a, sampling_steps, generator, use_cache)
            x = integrate_pose(x, a, self.transition.robot.dt)
            h = scalar_from_head(reading)
            latents.append(z)
            readings.append(reading)
            poses.append(x)
            firsts.append(first)
        result = {"latent": torch.stack(latents, 1), "evidence": torch.stack(readings, 1), "pose": torch.stack(poses, 1)}
        if first_step_evidence:
            result["first_step_evidence"] = torch.stack(firsts, 1)
        return result


def _in_bfloat16(fn, module: nn.Module):
    """``fn`` under bf16 autocast on ``module``'s device, the outputs that leave the transition (a
    ``TransitionOutput``'s, a ``StepContext``'s evidence tokens and distance) returned in float32; a step
    context's keys and values stay bf16 for the passes that read them."""
    def to_float32(value):
        if isinstance(value, torch.Tensor):
            return value.float() if value.is_floating_point() else value
        if isinstance(value, StepContext):
            return value._replace(evidence_tokens=to_float32(value.evidence_tokens),
                                  distance_logit=to_float32(value.distance_logit))
        if isinstance(value, tuple) and hasattr(value, "_fields"):
            return type(value)(*map(to_float32, value))
        return value

    def call(*args, **kwargs):
        with torch.autocast(module.positions.device.type, dtype=torch.bfloat16):
            return to_float32(fn(*args, **kwargs))

    return call


def _with_freezing(compiled):
    """``compiled`` with inductor's ``freezing`` on in every call. Dynamo reads the setting when it traces, which
    ``torch.compile(options=...)`` does not reach (pytorch/pytorch#139272), so it is set around each call
    (about 20 us), compilations and recompilations included."""
    from torch._inductor import config as inductor_config

    def call(*args, **kwargs):
        with inductor_config.patch(freezing=True):
            return compiled(*args, **kwargs)

    return call


def _compiled_or_eager(eager, compiled, name: str):
    """``compiled`` until a call of it raises, then ``eager`` (with one warning naming the error)."""
    current = [compiled]

    def call(*args, **kwargs):
        if current[0] is compiled:
            try:
                return compiled(*args, **kwargs)
            except Exception as error:  # torch.compile's failures have no common type (backend, compiler, graph)
                warnings.warn(f"torch.compile of CausalTransition.{name} failed ({type(error).__name__}: {error}); "
                              "running it eagerly", RuntimeWarning, stacklevel=2)
                current[0] = eager
        return eager(*args, **kwargs)

    return call
