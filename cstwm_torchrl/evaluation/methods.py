"""The methods of the closed-loop benchmark, and how each is built as a TorchRL policy module.

A method is a :class:`MethodSpec` (name, checkpoints, budget, objective, training seed), written
``name[.seedK][=checkpoint[+latent_head]][@budget][:objective]`` on the command line:

==================  ===========================================================================
``cst-wm``          CST-WM + CEM (:class:`~cstwm_torchrl.planning.mpc.MPCPolicy`), the shipped ``cpu`` checkpoint
``NAME=DIR``        the same planner on another transition checkpoint (NWM, an ablation, a seed)
``NAME=DIR+HEAD``   the same, the imagined evidence read by a separately trained latent head
``sim-cem``         the same CEM and objective on the simulator itself (privileged: the planners' ceiling,
                    :mod:`~cstwm_torchrl.planning.simulator_cem`)
``pid``             the PID tracker on the learned detector (:class:`~cstwm_envs.policies.PIDPolicy`)
``bc``              the behaviour-cloned reactive CNN (:mod:`cstwm_torchrl.baselines.reactive`)
``expert``          the privileged expert (upper bound; reads the simulator state)
``random``          uniform actions in the velocity box (lower bound)
==================  ===========================================================================

``@budget`` picks the planner budget of a planner (default ``cpu``), e.g. ``cst-wm@robot``, with fields
replaced as ``@cpu,horizon=6`` (:meth:`~cstwm_torchrl.planning.cem.PlannerBudget.parse`;
``@cpu,prior_candidates=8`` samples 8 of the candidates around the shipped BC baseline's action), and
``:objective`` its objective (:data:`~cstwm_torchrl.planning.objective.OBJECTIVES`; default ``paper``,
the paper's Eq.), e.g. ``cst-wm:tracking`` (the centring term), with fields replaced as
``:tracking,clearance_weight=2`` (:meth:`~cstwm_torchrl.planning.objective.RewardConfig.parse`). Labels
``NAME.seedK`` are training seeds of ``NAME`` (the report's spread over seeds). Each record names the
scene families its learned part was trained on (:func:`method_train_families`) and the weights it came
from (:func:`method_weights`: a digest per checkpoint the method loads).
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Annotated

import tyro

from cstwm_envs.policies import make_policy
from cstwm_torchrl.baselines.reactive import SHIPPED_POLICY, ReactivePolicy
from cstwm_torchrl.baselines.reference import ActPolicyModule
from cstwm_torchrl.checkpoint import checkpoint_digest
from cstwm_torchrl.data.datasets import trained_families
from cstwm_torchrl.data.detectors import detector_checkpoint, load_detector
from cstwm_torchrl.data.expert import ExpertActor
from cstwm_torchrl.planning.belief import FREE_SPACE_MEMORIES
from cstwm_torchrl.planning.cem import DEFAULT_BUDGET, PlannerConfig
from cstwm_torchrl.planning.mpc import MPCPolicy
from cstwm_torchrl.planning.objective import DEFAULT_OBJECTIVE, RewardConfig
from cstwm_torchrl.world_model.codec import SHIPPED_CODEC
from cstwm_torchrl.world_model.latent_head import (SHIPPED_CLEARANCE_HEAD, SHIPPED_FREE_SPACE_HEAD,
                                                  SHIPPED_PEOPLE_SPACE_HEAD)
from cstwm_torchrl.world_model.transition import SHIPPED_WORLD_MODEL


BUILTIN_METHODS = ("cst-wm", "sim-cem", "pid", "bc", "expert", "random")
SEED_SUFFIX = ".seed"  # "cst-wm.seed1=DIR": another training seed of cst-wm (the report's spread over seeds)


def method_label(name: str, budget: str = DEFAULT_BUDGET, seed: int | None = None,
                 objective: str = DEFAULT_OBJECTIVE) -> str:
    """The label of a method in records, directories and tables: ``name``, ``.seedK`` for training
    seed K, ``@budget`` for a budget other than ``cpu``, ``:objective`` for an objective other than
    ``paper`` (e.g. ``cst-wm.seed1@robot:tracking``)."""
    return (name + ("" if seed is None else f"{SEED_SUFFIX}{seed}") + ("" if budget == DEFAULT_BUDGET else f"@{budget}")
            + ("" if objective == DEFAULT_OBJECTIVE else f":{objective}"))


@dataclass(frozen=True)
class MethodSpec:
    """One method of the benchmark; written ``name[.seedK][=checkpoint[+latent_head]][@budget][:objective]``
    on the command line (:meth:`parse`), stored as its fields in every record (:meth:`to_dict`).

    Args:
        name: a built-in method (:data:`BUILTIN_METHODS`) or, with ``checkpoint``, any
            name of a world-model method (letters, digits, ``-``, ``_``, ``.``).
        checkpoint: a transition checkpoint directory (planned with CEM like ``cst-wm``).
        budget: the planner budget of a planner (``cpu``, ``robot``, ``fast``, ``paper``), optionally with
            fields of its :class:`~cstwm_torchrl.planning.cem.PlannerBudget` replaced (``cpu,horizon=6``).
        latent_head: a :class:`~cstwm_torchrl.world_model.latent_head.LatentEvidenceHead` directory: the planner
            reads the evidence of the imagined futures with it from the imagined latents
            (:class:`~cstwm_torchrl.planning.world_model_env.LatentHeadEvidence`) instead of with the
            transition's own head. Such a method needs a name of its own (not a built-in one),
            so its records never mix with those of the same transition read by its head.
        seed: the training seed of ``checkpoint`` when it is another seed of method ``name``
            (label ``name.seedK``; the report's spread over seeds); None for the method itself.
        objective: a planner's objective, ``NAME[,FIELD=VALUE...]``: a name of
            :data:`~cstwm_torchrl.planning.objective.OBJECTIVES` (``paper``: the paper's Eq.; ``tracking``: with
            the centring term, the val sweep's choice), optionally with fields of its
            :class:`~cstwm_torchrl.planning.objective.RewardConfig` replaced.

    Example:
        >>> MethodSpec.parse("nwm=runs/cpu_nwm/best@robot")
        MethodSpec(name='nwm', checkpoint='runs/cpu_nwm/best', budget='robot', latent_head=None, seed=None, objective='paper')
        >>> MethodSpec.parse("sim-cem:tracking").label
        'sim-cem:tracking'
        >>> MethodSpec.parse("cst-wm.seed1=runs/cpu_full_seed1/best").label
        'cst-wm.seed1'
        >>> MethodSpec.parse("cst-wm-lh=cstwm_torchrl/checkpoints/cstwm_cpu+runs/latent_head").latent_head
        'runs/latent_head'
    """

    name: str
    checkpoint: str | None = None
    budget: str = DEFAULT_BUDGET
    latent_head: str | None = None
    seed: int | None = None
    objective: str = DEFAULT_OBJECTIVE

    def __post_init__(self):
        if not re.fullmatch(r"[A-Za-z0-9._-]+", self.name) or re.search(rf"{re.escape(SEED_SUFFIX)}\d+$", self.name):
            raise ValueError(f"method name {self.name!r}: use letters, digits, '-', '_' or '.' (a training seed "
                             f"is the seed field, written NAME{SEED_SUFFIX}K=DIR)")
        if self.latent_head is not None and (self.checkpoint is None or self.name in BUILTIN_METHODS):
            raise ValueError(f"a latent-head read-out is written NAME=CHECKPOINT+HEAD with a name of its own "
                             f"(not one of {list(BUILTIN_METHODS)}), got {str(self)!r}")
        if self.checkpoint is None and self.name not in BUILTIN_METHODS:
            raise ValueError(f"unknown method {self.name!r}: choose one of {list(BUILTIN_METHODS)} "
                             f"or give a world-model checkpoint as NAME=DIR")
        if self.checkpoint is not None and self.name in BUILTIN_METHODS and self.name != "cst-wm":
            raise ValueError(f"{self.name!r} is a built-in method without a checkpoint; name the world model otherwise")
        if self.seed is not None and (self.checkpoint is None or not isinstance(self.seed, int) or self.seed < 0):
            raise ValueError(f"a training seed is written NAME{SEED_SUFFIX}K=DIR (K >= 0, the checkpoint of that "
                             f"seed), got {str(self)!r}")
        if self.budget != DEFAULT_BUDGET and not self.plans:
            raise ValueError(f"method {self.name!r} does not plan; '@{self.budget}' applies to planners only")
        PlannerConfig(self.budget)  # an unknown budget fails here, before any episode runs
        if self.objective != DEFAULT_OBJECTIVE and not self.plans:
            raise ValueError(f"method {self.name!r} does not plan; ':{self.objective}' applies to planners only")
        self.reward  # an unknown objective or field fails here

    @classmethod
    def parse(cls, text: str) -> "MethodSpec":
        """The method written ``name[.seedK][=checkpoint[+latent_head]][@budget][:objective]`` (the one parser)."""
        text, colon, objective = text.rpartition(":") if ":" in text else (text, "", "")
        if colon and not objective:
            raise ValueError(f"{text + colon!r}: ':' must be followed by an objective name")
        rest, _, budget = text.partition("@")
        name, equals, checkpoint = rest.partition("=")
        if equals:
            checkpoint, plus, latent_head = checkpoint.partition("+")
        else:  # "name+head": no checkpoint, refused with its reason below
            name, plus, latent_head = name.partition("+")
        if plus and not latent_head:
            raise ValueError(f"{text!r}: '+' must be followed by a latent-head directory")
        seeded = re.fullmatch(rf"(.+){re.escape(SEED_SUFFIX)}(\d+)", name)
        name, seed = (seeded.group(1), int(seeded.group(2))) if seeded else (name, None)
        return cls(name, checkpoint or None, budget or DEFAULT_BUDGET, latent_head or None, seed,
                   objective or DEFAULT_OBJECTIVE)

    @property
    def is_world_model(self) -> bool:
        return self.checkpoint is not None or self.name == "cst-wm"

    @property
    def plans(self) -> bool:
        """A CEM planner: a world-model method, or ``sim-cem`` (the same planner on the simulator)."""
        return self.is_world_model or self.name == "sim-cem"

    @property
    def transition(self) -> Path | None:
        """The transition checkpoint a world-model method plans with (``cst-wm``: the shipped one)."""
        if not self.is_world_model:
            return None
        return SHIPPED_WORLD_MODEL if self.checkpoint is None else Path(self.checkpoint)

    @property
    def reward(self) -> RewardConfig:
        """The resolved objective (:meth:`~cstwm_torchrl.planning.objective.RewardConfig.parse` of ``objective``)."""
        return RewardConfig.parse(self.objective)

    @property
    def clearance_head(self) -> Path | None:
        """The clearance head a world-model method reads its objective's clearance and target offset with:
        the shipped one when its objective has those terms (:data:`SHIPPED_CLEARANCE_HEAD`), else None."""
        needs = set(self.reward.inputs) & {"clearance", "target_offset"}
        return SHIPPED_CLEARANCE_HEAD if self.is_world_model and needs else None

    @property
    def free_space_head(self) -> Path | None:
        """The free-space head a planner's seen-obstacle and seen-view memories read the real views with (a
        world-model method's or ``sim-cem``'s): the shipped one when its objective has either term
        (:data:`SHIPPED_FREE_SPACE_HEAD`), else None."""
        needs = set(self.reward.inputs) & set(FREE_SPACE_MEMORIES)
        return SHIPPED_FREE_SPACE_HEAD if self.plans and needs else None

    @property
    def people_space_head(self) -> Path | None:
        """The people-space head whose person points a planner's seen-obstacle memory adds: the shipped one
        (:data:`SHIPPED_PEOPLE_SPACE_HEAD`) when its objective has ``people_memory`` > 0, else None."""
        return SHIPPED_PEOPLE_SPACE_HEAD if self.plans and self.reward.people_memory > 0 else None

    @property
    def label(self) -> str:
        """The directory and table name (:func:`method_label`)."""
        return method_label(self.name, self.budget, self.seed, self.objective)

    @property
    def denoising_passes(self) -> int:
        """M T S of the budget; 0 for a method that does not plan (a deterministic checkpoint runs M T:
        the records take :attr:`~cstwm_torchrl.planning.cem.TrackingCEMPlanner.denoising_passes` of the built planner)."""
        return PlannerConfig(self.budget).planner_budget.denoising_passes if self.is_world_model else 0

    def to_dict(self) -> dict:
        """The fields, as records store them (``method_spec``)."""
        return asdict(self)

    def __str__(self) -> str:
        text = method_label(self.name, seed=self.seed)
        text += "" if self.checkpoint is None else f"={self.checkpoint}"
        text += "" if self.latent_head is None else f"+{self.latent_head}"
        text += "" if self.budget == DEFAULT_BUDGET else f"@{self.budget}"
        return text if self.objective == DEFAULT_OBJECTIVE else f"{text}:{self.objective}"


# A MethodSpec on the command line (tyro): written as MethodSpec.parse reads it
MethodArg = Annotated[MethodSpec, tyro.constructors.PrimitiveConstructorSpec(
    nargs=1, metavar="NAME[.seedK][=DIR[+HEAD]][@BUDGET][:OBJECTIVE]", instance_from_str=lambda args: MethodSpec.parse(args[0]),
    is_instance=lambda value: isinstance(value, MethodSpec), str_from_instance=lambda spec: [str(spec)])]


def build_method(spec: MethodSpec, robot, detector: str = "learned", planner: PlannerConfig | None = None,
                 target_scale: float | None = None):
    """The TorchRL policy module of a method (each but the expert has ``reset(seed)``).

    Args:
        spec: the method.
        robot: the platform (:class:`~cstwm_envs.robot.RobotConfig` of the env).
        detector: evidence detector of the PID tracker and of the planners.
        planner: how a planner plans (:class:`~cstwm_torchrl.planning.cem.PlannerConfig`: rate limit,
            covariance, seed ...); its budget is the method's (``spec.budget``). Default: the defaults.
        target_scale: a planner's alpha (default: its objective's, the task's
            :data:`~cstwm_torchrl.planning.objective.TASK_TARGET_SCALE`).
    """
    if spec.plans:
        planner = replace(planner or PlannerConfig(), budget=spec.budget)
        reward = spec.reward
        reward = reward if target_scale is None else replace(reward, target_scale=target_scale)
        if spec.is_world_model:
            return MPCPolicy.from_checkpoint(spec.transition, planner, detector, reward=reward,
                                             latent_head=spec.latent_head, clearance_head=spec.clearance_head,
                                             free_space_head=spec.free_space_head,
                                             people_space_head=spec.people_space_head)
        if robot is None:
            raise ValueError("sim-cem plans on the task's platform: pass its RobotConfig as robot")
        return MPCPolicy.on_simulator(robot, planner, detector, reward=reward, free_space_head=spec.free_space_head,
                                      people_space_head=spec.people_space_head)
    if planner is not None or target_scale is not None:
        given = (["planner"] if planner is not None else []) + (["target_scale"] if target_scale is not None else [])
        raise ValueError(f"{spec.name} does not plan; the planner options {given} do not apply")
    if spec.name == "expert":
        return ExpertActor(robot)
    if spec.name == "bc":
        return ReactivePolicy.load()  # the shipped checkpoint
    kwargs = {}
    if spec.name == "pid" and detector != "segmentation":
        kwargs["detector"] = load_detector(detector).read_frame
    return ActPolicyModule(make_policy(spec.name, robot, **kwargs))


def method_checkpoints(spec: MethodSpec, detector: str = "learned") -> dict[str, Path]:
    """The checkpoints a method loads, by role: ``transition``, ``codec``, ``detector``, ``latent_head`` and
    ``clearance_head``, ``free_space_head`` and ``people_space_head`` of a world-model method, ``policy`` of ``bc``,
    ``detector`` of ``pid``, ``codec``, ``detector``, ``free_space_head`` and ``people_space_head`` of ``sim-cem``,
    and ``prior`` (the shipped BC policy)
    of a planner whose budget has prior candidates; none for the expert, random and the privileged
    ``segmentation`` detector."""
    detector_path = detector_checkpoint(detector)
    parts: dict[str, Path | None] = {}
    if spec.is_world_model:
        parts = {"transition": spec.transition,
                 "codec": SHIPPED_CODEC, "detector": detector_path,
                 "latent_head": None if spec.latent_head is None else Path(spec.latent_head),
                 "clearance_head": spec.clearance_head, "free_space_head": spec.free_space_head,
                 "people_space_head": spec.people_space_head}
    elif spec.name == "bc":
        parts = {"policy": SHIPPED_POLICY}
    elif spec.name == "pid":
        parts = {"detector": detector_path}
    elif spec.name == "sim-cem":
        parts = {"codec": SHIPPED_CODEC, "detector": detector_path, "free_space_head": spec.free_space_head,
                 "people_space_head": spec.people_space_head}
    if spec.plans and PlannerConfig(spec.budget).planner_budget.prior_candidates:
        parts["prior"] = SHIPPED_POLICY
    return {role: path for role, path in parts.items() if path is not None}


def method_weights(spec: MethodSpec, detector: str = "learned") -> dict[str, str]:
    """``{role: checkpoint_digest}`` of :func:`method_checkpoints`: which weights a record came from; for a
    planner whose objective is not the paper's, also ``objective``: a digest of its resolved
    :class:`~cstwm_torchrl.planning.objective.RewardConfig`, so that records of one label planned with a
    preset whose weights were since changed are refused like records of other weights."""
    weights = {role: checkpoint_digest(path) for role, path in method_checkpoints(spec, detector).items()}
    if spec.plans and spec.objective != DEFAULT_OBJECTIVE:
        settings = json.dumps(spec.reward.digest_dict(), sort_keys=True)
        weights["objective"] = hashlib.sha256(settings.encode()).hexdigest()[:16]
    return weights


def method_train_families(spec: MethodSpec, detector: str = "learned") -> list[str] | None:
    """The scene families the learned part of a method was trained on (from its checkpoint's
    provenance): the transition of a world-model method (and its latent-head read-out, if any: the
    union), the CNN of ``bc``, the detector of ``pid``; None for the expert, random, and a learned
    part without provenance.

    The VAE and the detector that a world-model method reads through are the shipped ones, trained
    on both families; they stand in for the paper's pretrained SD-VAE and GroundingDINO, which saw
    neither benchmark, so only the transition and its evidence head are on one family in transfer.
    """
    parts = method_checkpoints(spec, detector)
    if detector.startswith("grounding-dino:"):  # a pretrained detector: no provenance of ours
        parts.pop("detector", None)
    roles = (("transition", "latent_head", "clearance_head", "free_space_head", "people_space_head", "prior")
             if spec.is_world_model
             else ("policy", "detector", "prior"))
    families: set[str] = set()
    for role in roles:
        if role in parts:
            found = trained_families(parts[role])
            if found is None:
                return None
            families |= set(found)
    return sorted(families) if families else None
