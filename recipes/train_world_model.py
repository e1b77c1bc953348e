"""Train a world-model transition (any variant) on logged data with precomputed latents.

Usage (from the repository root; data from ``make data-shipped``, latents from ``recipes/encode_latents.py``):

    python recipes/train_world_model.py --preset cpu --variant full --latents vae_cpu \
        --train data/apartment/train data/hall/train --val data/apartment/val data/hall/val \
        --out runs/cstwm_cpu_full

Data-parallel over N processes (gloo on CPU, NCCL with one GPU per process) with torchrun:

    torchrun --nproc-per-node 2 recipes/train_world_model.py ...   # the same options

Every rank draws the same batch of ``--batch-size`` pairs and the same noise (one torch RNG, seeded alike),
trains on its 1/N share of them in ``DistributedDataParallel``, and the averaged gradient is the gradient of
the whole batch: N processes train the weights one process would (to float tolerance), and resume the same
way. Rank 0 alone validates and writes ``OUT``.

``--set FIELD=VALUE`` overrides a field of the preset's ``TransitionConfig`` (e.g.
``--set depth=6``); the variant is applied first. ``--evaluate OUT/best`` (with the same
``--latents``, ``--val``, ``--train``) only validates a saved transition on the same fixed
val material and prints the figures.

A distilled student (beyond the paper), the same recipe with ``--distill-from TEACHER``:

    python recipes/train_world_model.py --latents vae_cpu --train ... --val ... \
        --distill-from cstwm_torchrl/checkpoints/cstwm_cpu --teacher-steps 3 --out runs/cstwm_cpu_student

trains a transition of the teacher's config (``--set`` still applies) with ``prediction_type="sample"``,
``timestep_spacing="trailing"`` and ``distilled_steps=1``, starting from the teacher's weights when the sizes
match. Its loss is :meth:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition.distillation_loss`: from
the noise the teacher starts from, one pass must give the teacher's ``--teacher-steps``-pass DDIM sample
(Luhman & Luhman 2021: the one published distillation that needs neither rounds nor a consistency
schedule). The heads learn the data's labels as in training, from the first step. Validation imagines with
the student's one pass (not ``--sampling-steps``), and ``val_diffusion`` is the distillation loss. The student
keeps the mask (it is the same transition), and plans at the ``cpu-distilled`` budget. ``--evaluate STUDENT
--distill-from TEACHER`` scores both on the same val material, the teacher at ``--teacher-steps``
(``teacher_*``), and how far apart their imagined readings are (``student_teacher_mae_1`` and ``_8``).
``--rollout-steps K`` (a student only) trains on K-step rollouts instead of pairs: from a logged start the student
imagines K steps under the logged actions from its own samples, readings and kinematic poses, the gradient through
all of them; each step's target is the teacher's sample from the same imagined inputs, and the heads learn that
step's logged labels (:meth:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition.rollout_distillation_loss`).

``--imagined-context K`` (a diffusion model; beyond the paper) trains from the model's own imagined inputs as well:
from step ``--imagined-from`` (after the heads have joined), ``--imagined-share`` of each batch first imagines
1..K - 1 steps (uniform) from a logged start under the logged actions, without gradients, at ``--imagined-passes``
DDIM passes (the planner's budget), and then learns the logged step that follows from there
(:meth:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition.imagined_context_loss`): the transition learns to
denoise the real next latent given its own drifted sample, and the heads to read the real labels through it.

What it does, top to bottom:

1. Rows (with their latents) go into a ``TensorDictReplayBuffer`` whose ``SliceSampler``
   draws pairs of consecutive rows of one segment: (Z_l, H_l, x_l, a_l) -> (Z_{l+1}, H_{l+1},
   in-range label). Evidence labels are the segmentation "any humanoid" readings (``--evidence-labels target``:
   the target's own).
2. Loss L = L_diff + 1.0 L_ev + 0.2 L_dist (:meth:`cstwm_torchrl.world_model.diffusion.DiffusionTransition.loss`),
   diffusion only for the first ``--warmup-steps`` (the paper's 12k-step warm start,
   scaled); AdamW without weight decay, gradient-norm clip 10, an EMA of the weights
   (diffusers' ``EMAModel``), bf16 autocast on CUDA.
3. Every ``--val-every`` steps, with the EMA weights: the val diffusion loss on fixed val
   pairs, and the head's evidence after 1 and 8 imagined steps from fixed val starts under
   the logged actions (MAE of (H_vis, sqrt(H_area)) and visibility AUROC against the labels,
   beside the same figures for copying the start's evidence, ``copy_*``).
   The checkpoint with the lowest 8-step evidence MAE is kept in ``OUT/best``.
4. ``OUT/last`` is rewritten at every validation, whole (a temporary directory swapped in) and
   sealed (``digests.json``), in safetensors and JSON only: the weights, the EMA's weights, the
   optimizer's state, the schedule's, the step, the history and the torch RNG state. Running the
   same command again after a kill (even ``kill -9``) resumes from the last verified one and ends
   with the same weights, bit for bit, as a run that was never interrupted: the data sampler and
   the diffusion noise draw from the torch RNG, which is restored. ``OUT/run.json`` records the
   settings that decide the result when a run starts; a resume with other settings is refused,
   naming each difference. One training at a time writes ``OUT`` (a second is refused). Scalars go
   to a TorchRL ``CSVLogger`` under ``OUT/logs`` (appended: a resumed run repeats the steps after
   the last validation); ``OUT/provenance.json`` records the command and figures.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch
import torch.distributed as dist
import tyro
from torch.nn.parallel import DistributedDataParallel
from diffusers.optimization import get_scheduler
from diffusers.training_utils import EMAModel
from torchrl.record.loggers import CSVLogger
from tqdm import tqdm

from cstwm_torchrl.checkpoint import checkpoint_digest
from cstwm_torchrl.data.datasets import provenance, read_rows, slice_buffer
from cstwm_torchrl.data.detectors import auroc, is_visible
from cstwm_torchrl.files import (WriterBusyError, WriterLock, atomic_directory, load_tensors, read_json, save_tensors,
                                 seal, verify, write_json)
from cstwm_torchrl.options import check_options, differences, field_defaults, parse_overrides
from cstwm_torchrl.world_model.codec import PRESETS
from cstwm_torchrl.world_model.diffusion import DiffusionTransition, head_target
from cstwm_torchrl.world_model.transition import (VARIANTS, CausalTransition, TransitionConfig, load_transition,
                                                  save_transition, with_config)

KEYS = ["latent", "pose", "action", "in_range", "segment_id"]  # and the evidence labels, read as "evidence"
LAST_FORMAT = 1  # of OUT/last (state.json's "format")
# the Args fields that do not decide a run's result (all others are recorded in OUT/run.json)
NOT_SETTINGS = ("out", "evaluate")


@dataclass
class Args:
    """Transition training (recipes/train_world_model.py); the transition's sizes and variant are
    :class:`~cstwm_torchrl.world_model.transition.TransitionConfig`'s (a preset, a variant, ``--set`` overrides)."""

    latents: str
    """Name of the precomputed latents (recipes/encode_latents.py)."""
    train: list[Path]
    """The logged training data sets."""
    val: list[Path]
    """The logged validation data sets."""
    preset: Literal[PRESETS] = "cpu"
    """The TransitionConfig preset (TransitionConfig.preset)."""
    variant: Literal[VARIANTS] = TransitionConfig.variant
    """The transition variant (TransitionConfig.variant_of), applied before --set."""
    set: Annotated[list[str], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="FIELD=VALUE")] = field(
        default_factory=list)
    """Override a TransitionConfig field (JSON value), e.g. --set depth=6; repeatable."""
    steps: int = 6000
    warmup_steps: int = 1500
    """Diffusion-only steps before the heads join."""
    batch_size: int = 64
    lr: float = 3e-4
    schedule: Literal["constant_with_warmup", "cosine", "linear"] = "constant_with_warmup"
    """The learning-rate schedule (diffusers' ``get_scheduler``): a linear warm-up over min(500, steps / 10) steps,
    then constant, or a decay to 0 at --steps (cosine or linear; for long runs at scale)."""
    ema_decay: float = 0.999
    val_every: int = 500
    val_starts: int = 128
    """9-row val slices for the 1- and 8-step evidence."""
    sampling_steps: int = 10
    """DDIM steps per imagined step in validation."""
    evidence_labels: Literal["any", "target"] = "any"
    """The evidence H the transition reads and its head learns: any humanoid's (the top box of the segmentation,
    what the paper's "humanoid" prompt reads) or, beyond the paper, the target's own, so that with a tracking
    detector (learned-track) the planner imagines the target's evidence and not a distractor's."""
    seed: int = 0
    val_seed: int = 1
    """Seed of the fixed validation material, independent of --seed so that every training seed is scored on
    the same val pairs and slices."""
    out: Annotated[Path | None, tyro.conf.arg(metavar="DIR")] = None
    """Run directory (required unless --evaluate)."""
    evaluate: Annotated[Path | None, tyro.conf.arg(metavar="CHECKPOINT")] = None
    """Only validate a saved transition (e.g. OUT/best) on the same fixed val material."""
    distill_from: Annotated[Path | None, tyro.conf.arg(metavar="TEACHER")] = None
    """Train a one-pass student of this teacher checkpoint's DDIM sampler instead (--preset and --variant are
    then the teacher's)."""
    teacher_steps: int = 3
    """The teacher's DDIM passes per target sample (--distill-from; 3: the cpu budget the student replaces)."""
    init_from: Annotated[Path | None, tyro.conf.arg(metavar="CHECKPOINT")] = None
    """Start from this transition checkpoint's weights (the same sizes; e.g. a trained student's best, to go on
    with --rollout-steps) instead of fresh ones (or, with --distill-from, the teacher's)."""
    rollout_steps: int = 1
    """Imagined steps per training example (--distill-from only): K > 1 trains the student on K-step rollouts
    from its own samples under the logged actions, with the gradient through them, the heads reading imagined
    views (DiffusionTransition.rollout_distillation_loss); about K times the cost of a step."""
    imagined_context: int = 1
    """K: with K > 1 (not for a student), from step --imagined-from, a share (--imagined-share) of each batch
    learns its logged transition after 1..K - 1 steps the model imagined itself from a logged start
    (DiffusionTransition.imagined_context_loss: scheduled sampling); 1: logged inputs only, the paper's training."""
    imagined_share: float = 0.5
    """The share of a batch's elements that learn from an imagined context (--imagined-context > 1), each at a
    depth drawn uniformly from 1..K - 1; the others learn from logged inputs."""
    imagined_passes: int = 3
    """DDIM passes per imagined step of a context (3: the cpu budget the planner imagines with)."""
    imagined_from: int = 3000
    """The step the imagined contexts start at (at least --warmup-steps: a context feeds the head's reading back,
    so the heads train on logged inputs first)."""

    def __post_init__(self):
        if self.out is None and self.evaluate is None:
            raise ValueError("--out is required (or --evaluate CHECKPOINT)")
        check_options(self, at_least_one=("steps", "batch_size", "val_every", "val_starts", "sampling_steps",
                                          "teacher_steps", "rollout_steps", "imagined_context", "imagined_passes"),
                      positive=("lr",), non_empty=("train", "val"), seeds=("seed", "val_seed"))
        self.overrides()
        if self.rollout_steps > 1 and self.distill_from is None:
            raise ValueError("--rollout-steps > 1 trains a one-pass student (one pass per imagined step keeps a "
                             "rollout cheap): give --distill-from TEACHER")
        if self.imagined_context > 1 and self.distill_from is not None:
            raise ValueError("--imagined-context trains a diffusion model from its own imagined inputs; a student "
                             "learns from its own rollouts with --rollout-steps")
        if not 0.0 < self.imagined_share <= 1.0:
            raise ValueError(f"--imagined-share must be in (0, 1], got {self.imagined_share}")
        if self.imagined_context > 1 and self.imagined_from < self.warmup_steps:
            raise ValueError(f"--imagined-from {self.imagined_from} is before the heads join at --warmup-steps "
                             f"{self.warmup_steps}: an imagined context reads the heads")
        if self.evaluate is None:
            self.transition_config()  # the preset, variant and overrides make a valid TransitionConfig

    def slice_rows(self) -> int:
        """Consecutive rows per training example: a pair, or a rollout's or an imagined context's K + 1."""
        return max(self.rollout_steps, self.imagined_context) + 1

    def overrides(self) -> dict:
        """The ``--set`` fields and their (JSON) values."""
        return parse_overrides(self.set, TransitionConfig)

    def transition_config(self) -> TransitionConfig:
        """The preset made into the variant (or, with --evaluate, the checkpoint's config; with --distill-from,
        the teacher's made a one-pass student), with --set applied."""
        if self.evaluate is not None:
            base = load_transition(self.evaluate).config.to_dict()
        elif self.distill_from is not None:
            base = load_transition(self.distill_from).config.student().to_dict()
        else:
            base = TransitionConfig.preset(self.preset, self.variant).to_dict()
        return TransitionConfig.from_dict({**base, **self.overrides()})


def process_group() -> tuple[int, int, int]:
    """(rank, world size, local rank) of this process under torchrun; (0, 1, 0) when run alone."""
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("LOCAL_RANK", 0))


class TrainingLoss(torch.nn.Module):
    """:meth:`DiffusionTransition.loss` as a module's forward, for ``DistributedDataParallel`` (which prepares
    its gradient reduction in ``forward``)."""

    def __init__(self, model: DiffusionTransition, teacher: DiffusionTransition | None = None, teacher_steps: int = 3,
                 imagined_passes: int = 3):
        super().__init__()
        # the teacher is frozen (DDP reduces only the gradients of trained parameters) and moves with the student
        self.model, self.teacher, self.teacher_steps = model, teacher, teacher_steps
        self.imagined_passes = imagined_passes

    def forward(self, batch: dict, heads: bool, noise: torch.Tensor, timestep: torch.Tensor) -> dict:
        if "depth" in batch:  # K + 1-row slices with each element's imagined depth (--imagined-context)
            slices = {k: v for k, v in batch.items() if k not in ("depth", "context_noise")}
            return self.model.imagined_context_loss(slices, batch["depth"], self.imagined_passes, heads, noise,
                                                    timestep, batch["context_noise"])
        if self.teacher is not None:  # a student: the heads learn from the first step (its weights start from the teacher's)
            if "next_latent" not in batch:  # K-step slices (--rollout-steps), noise [B, K, C, h, w]
                return self.model.rollout_distillation_loss(batch, self.teacher, self.teacher_steps, noise=noise)
            return self.model.distillation_loss(batch, self.teacher, self.teacher_steps, noise=noise)
        return self.model.loss(batch, heads=heads, noise=noise, timestep=timestep)


def objective(args: Args, model: DiffusionTransition, device: torch.device) -> TrainingLoss:
    """The training loss of ``args``: the diffusion loss, or with --distill-from the distillation loss
    against the teacher (loaded on ``device``, frozen)."""
    if args.distill_from is None:
        return TrainingLoss(model, imagined_passes=args.imagined_passes)
    teacher = DiffusionTransition(load_transition(args.distill_from)).to(device).eval().requires_grad_(False)
    return TrainingLoss(model, teacher, args.teacher_steps)


def _same_shapes(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    """Whether the two modules' state dicts have the same keys and shapes (a student of the teacher's sizes)."""
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(sa[k].shape == sb[k].shape for k in sa)


def rollouts(sample, batch_size: int) -> dict:
    """A [L * B] slice sample (B slices of L consecutive rows) as [B, L, ...] slices (latent, evidence, pose,
    action, in_range) for :meth:`DiffusionTransition.rollout_distillation_loss`."""
    s = sample.reshape(batch_size, -1)
    return {"latent": s["latent"], "evidence": s["evidence"], "pose": s["pose"], "action": s["action"],
            "in_range": s["in_range"].reshape(batch_size, -1)}


def pairs(sample, batch_size: int) -> dict:
    """A [2 * B] slice sample (B slices of 2 consecutive rows) as a batch of one-step transitions."""
    s = sample.reshape(batch_size, 2)
    return {"latent": s["latent"][:, 0], "next_latent": s["latent"][:, 1], "evidence": s["evidence"][:, 0],
            "next_evidence": s["evidence"][:, 1], "pose": s["pose"][:, 0], "action": s["action"][:, 0],
            "next_in_range": s["in_range"][:, 1].reshape(-1)}


@torch.no_grad()
def imagined_evidence(model: DiffusionTransition, starts, sampling_steps: int) -> torch.Tensor:
    """The head's readings [B, 8, 2] over 8 imagined steps from the val starts under their logged actions."""
    s = starts
    return model.imagine(s["latent"][:, 0], s["evidence"][:, 0], s["pose"][:, 0], s["action"][:, :8],
                         sampling_steps=sampling_steps, generator=torch.Generator().manual_seed(0))["evidence"]


def validate(model: DiffusionTransition, val_pairs: list[dict], starts, sampling_steps: int,
             loss: TrainingLoss | None = None, agreement: bool = False) -> dict[str, float]:
    """Val diffusion loss on fixed pairs (``loss``'s, a student's distillation loss; default ``model.loss``);
    evidence after 1 and 8 imagined steps from fixed 9-row val slices, with ``sampling_steps`` DDIM passes (a
    student's own ``distilled_steps``). With ``agreement`` and a student's ``loss``, also its teacher's figures
    (``teacher_*``, at the teacher's passes) and the mean absolute difference of the two readings
    (``student_teacher_mae_*``)."""
    model.eval()
    loss = loss or TrainingLoss(model)
    losses = []
    for i, b in enumerate(val_pairs):
        noise, timestep = model.draw_noise(len(b["latent"]), torch.Generator().manual_seed(i))
        losses.append(loss(b, True, noise, timestep)["diffusion"].item())
    figures = {"val_diffusion": sum(losses) / len(losses)}
    s = starts
    readings = imagined_evidence(model, starts, model.config.distilled_steps or sampling_steps)
    theirs = (imagined_evidence(loss.teacher, starts, loss.teacher_steps)
              if agreement and loss.teacher is not None else None)
    for horizon in (1, 8):
        label = s["evidence"][:, horizon]
        reading = readings[:, horizon - 1]
        target = head_target(label)
        figures[f"evidence_mae_{horizon}"] = float((reading - target).abs().mean())
        figures[f"visibility_auroc_{horizon}"] = auroc(reading[:, 0].numpy(), is_visible(label[:, 0]).numpy())
        # reference: copying the start's evidence (what a model that ignores the action and the view would say)
        copied = head_target(s["evidence"][:, 0])
        figures[f"copy_evidence_mae_{horizon}"] = float((copied - target).abs().mean())
        figures[f"copy_visibility_auroc_{horizon}"] = auroc(copied[:, 0].numpy(), is_visible(label[:, 0]).numpy())
        if theirs is not None:
            teacher = theirs[:, horizon - 1]
            figures[f"teacher_evidence_mae_{horizon}"] = float((teacher - target).abs().mean())
            figures[f"teacher_visibility_auroc_{horizon}"] = auroc(teacher[:, 0].numpy(), is_visible(label[:, 0]).numpy())
            figures[f"student_teacher_mae_{horizon}"] = float((reading - teacher).abs().mean())
    model.train()
    return figures


def run_settings(args: Args, config: TransitionConfig, sources: dict[str, list[dict]], device: torch.device) -> dict:
    """What decides a run's result, as ``OUT/run.json`` records it: every option but --out and --evaluate
    (--set as the fields it sets, in any order), the TransitionConfig they make, the data sets (resolved
    path, rows, the latents' codec fingerprint, so that re-collected data or re-encoded latents count
    as other settings) and the device type (CUDA trains in bf16)."""
    options = {k: v for k, v in vars(args).items() if k not in (*NOT_SETTINGS, "train", "val", "set")}
    data = {split: [{"path": str(Path(s["path"]).resolve()), "rows": s["rows"],
                     "latents_fingerprint": read_json(Path(s["path"]) / "latents" / f"{args.latents}.json").get(
                         "fingerprint")} for s in described]
            for split, described in sources.items()}
    for name in ("distill_from", "init_from"):  # the teacher's weights decide the targets, the start's the start
        if getattr(args, name) is not None:
            options[name] = {"path": str(getattr(args, name)), "digest": checkpoint_digest(getattr(args, name))}
    return json.loads(json.dumps({**options, "set": args.overrides(), "transition": config.to_dict(), "data": data,
                                  "device": device.type}))


def open_run(out: Path, settings: dict, command: str) -> None:
    """Record ``settings`` in ``out/run.json`` when a run starts; when it resumes, refuse other settings,
    naming each (old -> new)."""
    run_file = out / "run.json"
    if run_file.exists():
        saved = read_json(run_file).get("settings", {})
        # a setting added since the run started, at its default, is what the run did then
        changed = differences(saved, settings, defaults={**field_defaults(Args),
                                                         "transition": field_defaults(TransitionConfig)})
        if changed:
            raise ValueError(f"{out} holds a run made with other settings ({'; '.join(changed)}): run the command "
                             f"it was made with to resume it, or train into another --out")
        return
    left = [name for name in ("last", "best", "provenance.json") if (out / name).exists()]
    if left:
        raise ValueError(f"{out} holds {', '.join(left)} but no run.json: it was written by an older version of this "
                         "recipe, with settings that cannot be checked (and a pickled last/state.pt, which is not "
                         "read); train into another --out, or remove those to start over")
    write_json(run_file, {"command": command, "settings": settings})


def split_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """An optimizer's ``state_dict()`` as safetensors (its per-parameter tensors, ``INDEX.NAME``) and JSON
    (``param_groups`` and any per-parameter value that is not a tensor)."""
    tensors, other = {}, {}
    for index, values in state["state"].items():
        other[str(index)] = {}
        for name, value in values.items():
            if isinstance(value, torch.Tensor):
                tensors[f"{index}.{name}"] = value
            else:
                other[str(index)][name] = value
    return tensors, {"state": other, "param_groups": state["param_groups"]}


def join_optimizer(tensors: dict[str, torch.Tensor], saved: dict, groups: list[dict]) -> dict:
    """The ``state_dict()`` that :func:`split_optimizer` split (``groups``: the optimizer's own param groups,
    whose tuples, e.g. AdamW's betas, JSON made lists)."""
    state = {int(index): dict(values) for index, values in saved["state"].items()}
    for key, value in tensors.items():
        index, name = key.split(".", 1)
        state.setdefault(int(index), {})[name] = value
    param_groups = [{k: tuple(v) if isinstance(ours.get(k), tuple) else v for k, v in group.items()}
                    for group, ours in zip(saved["param_groups"], groups)]
    return {"state": state, "param_groups": param_groups}


def save_last(path: Path, model, ema: EMAModel, optimizer, schedule, step: int, best: float, history: list,
              seconds: float) -> None:
    """Write ``OUT/last`` whole and sealed: ``model``, ``ema`` (shadow weights), ``optimizer`` and ``rng``
    (the torch RNG states) ``.safetensors``, and ``state.json`` (step, best, history, seconds, the
    optimizer's param groups, the schedule's and the EMA's scalars)."""
    optimizer_tensors, optimizer_rest = split_optimizer(optimizer.state_dict())
    rng = {"cpu": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng.update({f"cuda_{i}": r for i, r in enumerate(torch.cuda.get_rng_state_all())})
    with atomic_directory(path) as tmp:
        save_tensors(model.state_dict(), tmp / "model.safetensors")
        save_tensors({str(i): p for i, p in enumerate(ema.shadow_params)}, tmp / "ema.safetensors")
        save_tensors(optimizer_tensors, tmp / "optimizer.safetensors")
        save_tensors(rng, tmp / "rng.safetensors")
        write_json(tmp / "state.json", {
            "format": LAST_FORMAT, "step": step, "best": best, "history": history, "seconds": seconds,
            "optimizer": optimizer_rest, "schedule": schedule.state_dict(),
            "ema": {k: v for k, v in ema.state_dict().items() if k != "shadow_params"}})
        seal(tmp)


def load_last(path: Path, model, ema: EMAModel, optimizer, schedule, device: torch.device
              ) -> tuple[int, float, list, float]:
    """Restore what :func:`save_last` wrote in ``path`` (verified against its digests first) into the
    modules and the torch RNG; returns ``(step, best, history, seconds)``.

    Raises:
        FileNotFoundError, ValueError: ``path`` is incomplete, damaged or of another format (named).
    """
    if (path / "state.pt").exists():
        raise ValueError(f"{path} was written by an older version of this recipe (state.pt, a pickle, is not read): "
                         "remove it to start the run over, or train into another --out")
    verify(path)
    state = read_json(path / "state.json")
    if state.get("format") != LAST_FORMAT:
        raise ValueError(f"{path / 'state.json'} is of format {state.get('format')!r}, not {LAST_FORMAT}")
    model.load_state_dict(load_tensors(path / "model.safetensors", device))
    shadow = load_tensors(path / "ema.safetensors", device)
    ema.load_state_dict({**state["ema"], "shadow_params": [shadow[str(i)] for i in range(len(shadow))]})
    optimizer.load_state_dict(join_optimizer(load_tensors(path / "optimizer.safetensors"), state["optimizer"],
                                             optimizer.state_dict()["param_groups"]))
    schedule.load_state_dict(state["schedule"])
    rng = load_tensors(path / "rng.safetensors")
    torch.set_rng_state(rng["cpu"])
    if torch.cuda.is_available():
        torch.cuda.set_rng_state_all([rng[f"cuda_{i}"] for i in range(torch.cuda.device_count())])
    best = math.inf if state["best"] is None else state["best"]
    return state["step"], best, state["history"], state["seconds"]


def material(args: Args, config: TransitionConfig):
    """The training rows and buffer, and the fixed validation material (drawn with --val-seed); leaves the
    torch RNG seeded with --seed."""
    labels = f"evidence_{args.evidence_labels}"
    rows, train_sources = read_rows(args.train, [*KEYS, labels], latents=args.latents)
    val_rows, val_sources = read_rows(args.val, [*KEYS, labels], latents=args.latents)
    rows.rename_key_(labels, "evidence")
    val_rows.rename_key_(labels, "evidence")
    if tuple(rows["latent"].shape[1:]) != (config.latent_channels, config.latent_size, config.latent_size):
        raise ValueError(f"latents {args.latents!r} are {tuple(rows['latent'].shape[1:])}, the {args.preset} preset "
                         f"needs {(config.latent_channels, config.latent_size, config.latent_size)}")
    train = slice_buffer(rows, args.slice_rows(), args.batch_size)
    # fixed validation material: drawn once, with its own seed (1 was seed + 1 for the shipped seed 0)
    torch.manual_seed(args.val_seed)
    val_pairs = [pairs(slice_buffer(val_rows, 2, args.batch_size).sample(), args.batch_size) for _ in range(4)]
    starts = slice_buffer(val_rows, 9, args.val_starts).sample().reshape(args.val_starts, 9)
    torch.manual_seed(args.seed)
    return rows, train_sources, val_rows, val_sources, train, val_pairs, starts


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    if args.evaluate is not None:
        torch.manual_seed(args.seed)
        config = args.transition_config()  # the checkpoint's, with --set applied (e.g. timestep_spacing)
        *_, val_pairs, starts = material(args, config)
        # --set may change how it samples, not its shapes
        model = DiffusionTransition(with_config(load_transition(args.evaluate), config))
        figures = validate(model, val_pairs, starts, args.sampling_steps, objective(args, model, torch.device("cpu")),
                           agreement=True)
        print(json.dumps(figures, indent=1))
        return figures
    rank, world, local_rank = process_group()
    if world == 1:
        with WriterLock(args.out, "training run"):
            return train_run(args, argv)
    if args.batch_size % world:
        raise ValueError(f"--batch-size {args.batch_size} must be a multiple of the {world} processes")
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(local_rank)
    dist.init_process_group("nccl" if cuda else "gloo")
    try:
        with contextlib.ExitStack() as held:
            busy = None
            if rank == 0:  # rank 0 alone writes OUT, so it alone holds the lock
                try:
                    held.enter_context(WriterLock(args.out, "training run"))
                except WriterBusyError as error:
                    busy = str(error)
            message = [busy]
            dist.broadcast_object_list(message, src=0)  # every rank stops if another process writes OUT
            if message[0] is not None:
                raise WriterBusyError(message[0])
            return train_run(args, argv)
    finally:
        dist.destroy_process_group()


def train_run(args: Args, argv=None) -> dict:
    """Train (or resume) the run of ``args`` in ``args.out``; returns its provenance record (on every rank of a
    data-parallel run; rank 0 writes it)."""
    rank, world, local_rank = process_group()
    device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    torch.manual_seed(args.seed)
    config = args.transition_config()
    rows, train_sources, val_rows, val_sources, train, val_pairs, starts = material(args, config)
    command = provenance("recipes/train_world_model.py", argv, args)["command"]
    refused = None
    if rank == 0:
        try:
            open_run(args.out, run_settings(args, config, {"train": train_sources, "val": val_sources}, device),
                     command)
        except ValueError as error:
            refused = str(error)
        for stale in args.out.glob(".*.tmp"):  # what a killed run was writing (this process holds the run's lock)
            shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
    if world > 1:  # every rank stops if rank 0 refused the run, and reads OUT/last only once it is clean
        message = [refused]
        dist.broadcast_object_list(message, src=0)
        refused = message[0]
    if refused is not None:
        raise ValueError(refused)

    model = DiffusionTransition(CausalTransition(config)).to(device)
    loss = objective(args, model, device)
    if args.init_from is not None:
        start = load_transition(args.init_from)
        if not _same_shapes(model.transition, start):
            raise ValueError(f"--init-from {args.init_from} has other sizes than the transition trained here")
        model.transition.load_state_dict(start.state_dict())  # a resume then loads OUT/last
    elif loss.teacher is not None and _same_shapes(model.transition, loss.teacher.transition):
        model.transition.load_state_dict(loss.teacher.transition.state_dict())
    # unused parameters: the heads sit out the diffusion-only warm start
    trained = loss if world == 1 else DistributedDataParallel(
        loss, device_ids=[local_rank] if device.type == "cuda" else None, find_unused_parameters=True)
    share = slice(rank * args.batch_size // world, (rank + 1) * args.batch_size // world)
    optimizer = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=0.0)
    schedule = get_scheduler(args.schedule, optimizer, num_warmup_steps=min(500, args.steps // 10),
                             num_training_steps=args.steps)
    ema = EMAModel(model.parameters(), decay=args.ema_decay, foreach=True)
    last, best_dir = args.out / "last", args.out / "best"
    step, best, history, seconds = 0, float("inf"), [], 0.0
    if last.exists():  # resume after an interruption (a kill leaves the last complete one: it is written whole)
        step, best, history, seconds = load_last(last, model, ema, optimizer, schedule, device)
        print(f"[train_world_model] resumed from {last} at step {step}", flush=True)
    writer = rank == 0
    logger = CSVLogger(exp_name=f"{args.preset}_{args.variant}", log_dir=str(args.out / "logs")) if writer else None
    print(f"[train_world_model] rank {rank} of {world}: " if world > 1 else "[train_world_model] ", end="")
    print(f"{config.variant}: {sum(q.numel() for q in model.parameters()) / 1e6:.2f}M parameters, "
          f"{len(rows)} train rows, {len(val_rows)} val rows", flush=True)

    bar = tqdm(total=args.steps, initial=step, desc=f"{args.preset}/{args.variant}", unit="step", disable=not writer)
    started = time.time() - seconds
    model.train()
    while step < args.steps:
        # the sampler and the noise draw from the torch RNG (restored on resume): the steps after a resume are
        # those of an uninterrupted run. Every rank draws the whole batch and its noise, and trains on its share.
        heads = step >= args.warmup_steps
        batch = (pairs if args.slice_rows() == 2 else rollouts)(train.sample(), args.batch_size)
        noise, timestep = (None, None) if config.deterministic else (
            x[share].to(device) for x in model.draw_noise(args.batch_size))
        if args.rollout_steps > 1:  # one noise per imagined step, drawn as a one-step run draws its first
            noise = torch.stack([noise, *(model.draw_noise(args.batch_size)[0][share].to(device)
                                          for _ in range(args.rollout_steps - 1))], 1)
        if args.imagined_context > 1:  # drawn at every step, so that a resume draws what an uninterrupted run does
            k, b = args.imagined_context, args.batch_size
            imagined = (torch.rand(b) < args.imagined_share) & (step >= args.imagined_from)
            batch["depth"] = torch.where(imagined, torch.randint(1, k, (b,)), 0)
            batch["context_noise"] = torch.randn((b, k - 1, *config.latent_shape))
        batch = {key: value[share].to(device) for key, value in batch.items()}
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
            losses = trained(batch, heads, noise, timestep)
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        optimizer.step()
        schedule.step()
        ema.step(model.parameters())
        step += 1
        bar.update()
        bar.set_postfix({k: f"{v.item():.4f}" for k, v in losses.items()})
        if not writer:
            continue
        if step % 50 == 0:
            for k, v in losses.items():
                logger.log_scalar(f"train/{k}", v.item(), step=step)
        if step % args.val_every == 0 or step == args.steps:
            ema.store(model.parameters())
            ema.copy_to(model.parameters())
            figures = validate(model.cpu(), val_pairs, starts, args.sampling_steps, loss.cpu())
            loss.to(device)
            for k, v in figures.items():
                logger.log_scalar(f"val/{k}", v, step=step)
            history.append({"step": step, **{k: round(v, 5) for k, v in figures.items()}})
            if figures["evidence_mae_8"] < best:
                best = figures["evidence_mae_8"]
                save_transition(model.transition, best_dir, extra={"step": step, "val": history[-1], "ema": True})
            ema.restore(model.parameters())
            bar.write(f"step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in figures.items()))
            save_last(last, model, ema, optimizer, schedule, step, best, history, time.time() - started)
    bar.close()
    if not writer:
        dist.barrier()  # rank 0 writes the last validation and the provenance
        return read_json(args.out / "provenance.json")
    seconds = time.time() - started
    record = provenance(
        "recipes/train_world_model.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
        config=config.to_dict(), train_data=train_sources, val_data=val_sources, train_rows=len(rows),
        best=min(history, key=lambda h: h["evidence_mae_8"]), history=history)
    write_json(args.out / "provenance.json", record)
    if world > 1:
        dist.barrier()
    print(json.dumps({"best": record["best"], "train_seconds": record["train_seconds"]}, indent=1))
    return record


if __name__ == "__main__":
    main()
