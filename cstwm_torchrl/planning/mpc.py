"""The MPC policy: detector -> H_0, encoder -> Z_0, odometry -> x_0, CEM planner -> action.

:class:`MPCPolicy` is a ``TensorDictSequential`` that TorchRL collectors run on the
simulator env of :func:`~cstwm_torchrl.make_env` (batch () or a ``ParallelEnv``'s [B]):

1. an evidence detector (default: the shipped RGB CNN) reads ``rgb`` and writes
   ``evidence`` (H_0 = (H_vis, H_area)) and ``evidence_box``;
2. :class:`~cstwm_torchrl.planning.world_model_env.ViewEncoder` encodes ``rgb`` into ``latent`` (Z_0) with the model's VAE;
3. with a budget of prior candidates (``PlannerBudget.prior_candidates``), a prior policy (default: the
   shipped BC baseline, :class:`~cstwm_torchrl.baselines.reactive.ReactivePolicy`) reads ``rgb`` and
   ``prev_action`` and writes ``prior_action``, the plan the planner samples part of its candidates around;
4. with an objective whose pursuit or range term is on, a :class:`~cstwm_torchrl.planning.belief.TargetBelief` reads
   ``evidence``, ``evidence_box`` and ``pose`` and writes ``target_belief``, where the target was last seen;
   with its blocked-motion term on, a :class:`~cstwm_torchrl.planning.belief.BlockedMotionMemory` reads ``pose``
   and ``prev_action`` and writes ``blocked_planes``, where the robot's recent moves were cut; with its
   seen-obstacle term on, a :class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory` reads ``latent`` and
   ``pose`` with a free-space head and writes ``seen_obstacles``, where the camera saw obstacles recently (with
   ``people_memory`` > 0 also where a people-space head saw people, but in the columns of the target's
   ``evidence_box``: :class:`~cstwm_torchrl.planning.belief.SeenPeopleMemory`); with its unseen-space term on,
   a :class:`~cstwm_torchrl.planning.belief.SeenViewMemory` reads the same and writes ``seen_views``, the recent
   views and the space they saw free;
5. the :class:`~cstwm_torchrl.planning.cem.TrackingCEMPlanner` reads ``latent``, ``evidence``, ``pose``
   (the env's odometry, x_0) and ``prev_action`` and writes ``action`` with the chosen
   sequence ``plan_actions`` [*B, T, 3], its imagined evidence ``plan_evidence`` [*B, T, 2]
   and ``plan_return`` [*B, 1].

Nothing privileged is read (unless the segmentation reference detector is chosen).
The planner warm-starts from its previous plan and the memories keep what they saw; call
:meth:`MPCPolicy.reset` at an episode start (``InitTracker``'s ``is_init`` drops the warm start only).
The benchmark runner (:mod:`cstwm_torchrl.evaluation`) runs it like every other method.

Example:
    >>> policy = MPCPolicy.from_checkpoint("runs/cpu_full/best", "cpu")
    >>> env = make_env("apartment", "val", episode_seeds=[0])
    >>> td = env.rollout(3, policy)
    >>> td["plan_evidence"].shape
    torch.Size([3, 4, 2])
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

from cstwm_torchrl.baselines.reactive import SHIPPED_POLICY, ReactivePolicy
from cstwm_torchrl.data.detectors import EvidenceDetector, load_detector
from cstwm_torchrl.planning.belief import (FREE_SPACE_MEMORIES, BlockedMotionMemory, SeenObstacleMemory,
                                           SeenPeopleMemory, SeenViewMemory, TargetBelief)
from cstwm_torchrl.planning.cem import DEFAULT_BUDGET, PlannerBudget, PlannerConfig, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward
from cstwm_torchrl.planning.simulator_cem import SimulatorCEMPlanner
from cstwm_torchrl.planning.world_model_env import HeadEvidence, LatentClearance, LatentHeadEvidence, ViewEncoder
from cstwm_torchrl.world_model.codec import SHIPPED_CODEC, LatentCodec
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.latent_head import FreeSpaceHead, LatentClearanceHead, LatentEvidenceHead
from cstwm_torchrl.world_model.transition import load_transition


class PriorAction(nn.Module):
    """A reactive policy's executed action as the planner's prior: ``rgb`` [*B, S, S, 3] uint8 and
    ``prev_action`` [*B, 3] -> [*B, 3] (:meth:`~cstwm_torchrl.baselines.reactive.ReactivePolicy.batched_actions`);
    a module, so that the policy moves with the MPC policy."""

    def __init__(self, policy: ReactivePolicy):
        super().__init__()
        self.policy = policy

    def forward(self, rgb: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        return self.policy.batched_actions(rgb, prev_action)


def prior_module(planner: TrackingCEMPlanner, prior: str | os.PathLike | None, device) -> TensorDictModule | None:
    """The module writing ``prior_action`` for a budget with prior candidates (``prior``: a ReactivePolicy
    directory, default the shipped BC baseline); None for a budget without (a ``prior`` is then refused)."""
    if not planner.budget.prior_candidates:
        if prior is not None:
            raise ValueError(f"a prior policy ({prior}) needs a budget with prior candidates (@cpu,prior_candidates=8)")
        return None
    policy = ReactivePolicy.load(SHIPPED_POLICY if prior is None else prior, device).eval()
    return TensorDictModule(PriorAction(policy), in_keys=["rgb", "prev_action"], out_keys=["prior_action"])


def load_head(head_class, path: str | os.PathLike, latent_shape: tuple, device) -> nn.Module:
    """A latent head of ``head_class`` from ``path``, in eval mode, refused unless it reads the world model's
    latents [C, h, w] = ``latent_shape``."""
    head = head_class.load(path).to(device).eval()
    if head.config.latent_shape != tuple(latent_shape):
        raise ValueError(f"the {head_class.__name__} {path} reads latents {head.config.latent_shape} but the world "
                         f"model imagines {tuple(latent_shape)}")
    return head


def load_view_modules(detector: str | EvidenceDetector, codec: str | os.PathLike,
                      free_space_head: str | os.PathLike | None, device,
                      people_space_head: str | os.PathLike | None = None) -> tuple:
    """The modules reading the real view: the detector (loaded by name unless given), the codec (eval mode) and
    the optional free-space and people-space heads (:class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead`
    of ``label`` ``"free_space"`` and ``"people_space"``), each refused unless it reads the codec's latents and
    the distance it is given for."""
    detector = load_detector(detector, device) if isinstance(detector, (str, Path)) else detector
    codec = LatentCodec.load(codec, device).eval()
    heads = []
    for path, label in ((free_space_head, "free_space"), (people_space_head, "people_space")):
        head = None if path is None else load_head(FreeSpaceHead, path, codec.config.latent_shape, device)
        if head is not None and head.config.label != label:
            raise ValueError(f"{path} reads {head.config.label}, but it is given as the {label} head")
        heads.append(head)
    return detector, codec, *heads


def memory_modules(planner: TrackingCEMPlanner, free_space_head: FreeSpaceHead | None = None,
                   people_space_head: FreeSpaceHead | None = None) -> list[TensorDictModule]:
    """The modules writing the start-state memories that the planner's objective reads (``target_belief``,
    ``blocked_planes``, ``seen_obstacles``, ``seen_views``), with its
    :class:`~cstwm_torchrl.planning.objective.TrackingReward`'s memories and robot; ``seen_obstacles`` and
    ``seen_views`` need ``free_space_head``, and ``seen_obstacles`` of an objective with ``people_memory`` > 0
    ``people_space_head`` too (its person points, :class:`~cstwm_torchrl.planning.belief.SeenPeopleMemory`)."""
    if not planner.carried_keys:
        return []
    if set(FREE_SPACE_MEMORIES) & set(planner.carried_keys) and free_space_head is None:
        raise ValueError("this objective's seen-obstacle and unseen-space terms (seen_weight, unseen_weight) need a "
                         "free-space head: pass "
                         "free_space_head= (the shipped one: cstwm_torchrl/checkpoints/free_space_head_cpu)")
    reward = next(m for m in planner.modules() if isinstance(m, TrackingReward))
    config, robot = reward.config, reward.robot
    if (config.people_memory > 0) != (people_space_head is not None):
        raise ValueError("an objective with people_memory > 0 needs a people-space head (people_space_head=, the "
                         "shipped one: cstwm_torchrl/checkpoints/people_space_head_cpu), and one without refuses it; "
                         f"got people_memory={config.people_memory} and "
                         f"{'a' if people_space_head is not None else 'no'} head")

    def seen_obstacles():
        people = None if people_space_head is None else SeenPeopleMemory(
            people_space_head, robot, config.memory_steps(config.people_memory, robot),
            clear_margin=config.people_clear_margin)
        memory = SeenObstacleMemory(free_space_head, robot, config.memory_steps(config.seen_memory, robot),
                                    people=people)
        # with people, the target's box too: its columns add no person point
        return TensorDictModule(memory, in_keys=["latent", "pose", *(["evidence_box"] if people else [])],
                                out_keys=["seen_obstacles"])

    built = {
        "target_belief": lambda: TensorDictModule(
            TargetBelief(robot, config.memory_steps(config.pursuit_memory, robot), gate_speed=config.belief_gate_speed,
                         velocity_window=config.optional_steps(config.belief_velocity_window, robot),
                         coast=config.optional_steps(config.belief_coast, robot), feet_weight=config.range_feet_weight),
            in_keys=["evidence", "evidence_box", "pose"], out_keys=["target_belief"]),
        "blocked_planes": lambda: TensorDictModule(
            BlockedMotionMemory(robot, config.memory_steps(config.blocked_memory, robot)),
            in_keys=["pose", "prev_action"], out_keys=["blocked_planes"]),
        "seen_obstacles": seen_obstacles,
        "seen_views": lambda: TensorDictModule(
            SeenViewMemory(free_space_head, config.memory_steps(config.seen_memory, robot)),
            in_keys=["latent", "pose"], out_keys=["seen_views"]),
    }
    return [built[key]() for key in planner.carried_keys]


class MPCPolicy(TensorDictSequential):
    """Detector, encoder, optional prior policy and planner as one TorchRL policy module (see the module docstring).

    Args:
        detector: an :class:`~cstwm_torchrl.data.detectors.EvidenceDetector` writing ``evidence``.
        codec: the VAE of the world model's latents.
        planner: the :class:`~cstwm_torchrl.planning.cem.TrackingCEMPlanner` (on the world model's env).
        prior: a module writing ``prior_action`` (:func:`prior_module`), required by a budget with prior
            candidates and refused by one without.
        free_space_head: the :class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead` of an objective with
            the seen-obstacle term (it reads the encoded view).
        people_space_head: the people-space head (a ``FreeSpaceHead`` of ``label="people_space"``) of an
            objective with ``people_memory`` > 0.
    """

    name = "cst-wm"

    def __init__(self, detector: EvidenceDetector, codec: LatentCodec, planner: TrackingCEMPlanner,
                 prior: TensorDictModule | None = None, free_space_head: FreeSpaceHead | None = None,
                 people_space_head: FreeSpaceHead | None = None):
        if tuple(codec.config.latent_shape) != tuple(planner.env.latent_shape):
            raise ValueError(f"the codec makes latents {tuple(codec.config.latent_shape)} but the world model "
                             f"imagines {tuple(planner.env.latent_shape)}")
        if (prior is None) != (planner.budget.prior_candidates == 0):
            raise ValueError(f"the planner's budget has {planner.budget.prior_candidates} prior candidates: "
                             + ("give a prior module" if prior is None else "a prior module is not used"))
        encoder = TensorDictModule(ViewEncoder(codec), in_keys=["rgb"], out_keys=["latent"])
        memories = memory_modules(planner, free_space_head, people_space_head)
        planner.env.size_memories({key: m.module.entry_shape for key, m in zip(planner.carried_keys, memories)})
        super().__init__(detector, encoder, *([] if prior is None else [prior]), *memories, planner)
        self.planner, self.memories = planner, [m.module for m in memories]
        self.plan_evidence = None  # the last plan's imagined evidence [T, 2] (videos)

    @classmethod
    def from_checkpoint(cls, world_model: str | os.PathLike, planner: PlannerConfig | PlannerBudget | str = DEFAULT_BUDGET,
                        detector: str | EvidenceDetector = "learned", codec: str | os.PathLike = SHIPPED_CODEC,
                        reward: RewardConfig = RewardConfig(), device: str | torch.device = "cpu",
                        latent_head: str | os.PathLike | None = None,
                        clearance_head: str | os.PathLike | None = None, prior: str | os.PathLike | None = None,
                        free_space_head: str | os.PathLike | None = None,
                        people_space_head: str | os.PathLike | None = None, **planner_options) -> "MPCPolicy":
        """The policy from a transition checkpoint (``recipes/train_world_model.py`` output).

        Args:
            world_model: checkpoint directory of the transition.
            planner: a :class:`~cstwm_torchrl.planning.cem.PlannerConfig`, or a budget (a
                :class:`PlannerBudget` or preset name) for the default one; its seed also seeds the
                imagined noise.
            detector: a detector or a :func:`~cstwm_torchrl.data.detectors.load_detector` name.
            codec: directory of the VAE (default: the shipped ``cpu`` codec).
            reward: the objective's weights (paper defaults).
            latent_head: directory of a :class:`~cstwm_torchrl.world_model.latent_head.LatentEvidenceHead` trained on
                this codec's latents: it reads the evidence of every imagined future from the imagined
                latent (:class:`~cstwm_torchrl.planning.world_model_env.LatentHeadEvidence`); default (None): the
                transition's own evidence head.
            clearance_head: directory of a :class:`~cstwm_torchrl.world_model.latent_head.LatentClearanceHead`
                trained on this codec's latents: it reads ``clearance`` and ``target_offset`` of every imagined
                future (:class:`~cstwm_torchrl.planning.world_model_env.LatentClearance`), which an objective with
                the clearance or centring term needs (such an objective without it is refused).
            prior: with a budget of prior candidates, the :class:`~cstwm_torchrl.baselines.reactive.ReactivePolicy`
                directory of the prior policy (default: the shipped BC baseline).
            free_space_head: directory of a :class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead` trained on
                this codec's latents, which an objective with the seen-obstacle term needs: it reads the real view's
                free space for the :class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory`.
            people_space_head: directory of a people-space head (``recipes/train_free_space_head.py --label
                people_space``) trained on this codec's latents, which an objective with ``people_memory`` > 0
                needs: it reads where the real view shows people, for the same memory.
            **planner_options: :class:`~cstwm_torchrl.planning.cem.PlannerConfig` fields that replace
                ``planner``'s (``seed=``, ``rate_limit=``, ``covariance=`` ...).
        """
        transition = load_transition(world_model).to(device).eval()
        model = DiffusionTransition(transition)
        readout, latent_shape = None, tuple(transition.config.latent_shape)
        if latent_head is not None:
            head = load_head(LatentEvidenceHead, latent_head, latent_shape, device)
            readout = TensorDictModule(LatentHeadEvidence(head), in_keys=["latent"], out_keys=["evidence"])
        if clearance_head is not None:
            head = load_head(LatentClearanceHead, clearance_head, latent_shape, device)
            evidence = readout or TensorDictModule(HeadEvidence(), in_keys=["head_evidence"], out_keys=["evidence"])
            readout = TensorDictSequential(evidence, TensorDictModule(
                LatentClearance(head), in_keys=["latent"], out_keys=["clearance", "target_offset"]))
        cem = TrackingCEMPlanner.from_world_model(model, planner, reward=TrackingReward(reward, transition.robot),
                                          readout=readout, **planner_options)
        detector, codec, *heads = load_view_modules(detector, codec, free_space_head, device, people_space_head)
        return cls(detector, codec, cem, prior_module(cem, prior, device), *heads)

    @classmethod
    def on_simulator(cls, robot, planner: PlannerConfig | PlannerBudget | str = DEFAULT_BUDGET,
                     detector: str | EvidenceDetector = "learned", codec: str | os.PathLike = SHIPPED_CODEC,
                     reward: RewardConfig = RewardConfig(), device: str | torch.device = "cpu",
                     prior: str | os.PathLike | None = None, free_space_head: str | os.PathLike | None = None,
                     people_space_head: str | os.PathLike | None = None, **planner_options) -> "MPCPolicy":
        """The same chain with the simulator as the planner's world model (privileged: ``sim-cem``).

        The planner is a :class:`~cstwm_torchrl.planning.simulator_cem.SimulatorCEMPlanner`: it executes its
        candidates in the live task (``policy.planner.attach(task)`` before an episode; the benchmark's
        ``run_episode`` does it) and reads their simulated views with the same detector as H_0. The
        memories are the world-model planners': a free-space head reads the real views only, never the
        simulated ones.

        Args:
            robot: the task's platform (:class:`~cstwm_envs.robot.RobotConfig`).
            planner, detector, codec, reward, device, prior, free_space_head, people_space_head, **planner_options:
                as :meth:`from_checkpoint`.
        """
        detector, codec, *heads = load_view_modules(detector, codec, free_space_head, device, people_space_head)
        cem = SimulatorCEMPlanner(detector, TrackingReward(reward, robot), planner,
                                  latent_shape=codec.config.latent_shape, **planner_options)
        policy = cls(detector, codec, cem, prior_module(cem, prior, device), *heads)
        policy.name = "sim-cem"
        return policy

    def reset(self, seed: int | None = None) -> None:
        """A new episode: drop the warm start (and re-seed the planner, if ``seed`` is given) and the
        memories; a tracking detector (:class:`~cstwm_torchrl.data.detectors.TrackingEvidenceDetector`) drops its track."""
        self.planner.reset(seed)
        for memory in self.memories:
            memory.reset()
        detector_reset = getattr(self.module[0], "reset", None)
        if detector_reset is not None:
            detector_reset()
        self.plan_evidence = None

    @torch.no_grad()
    def forward(self, tensordict, *args, **kwargs):
        out = super().forward(tensordict, *args, **kwargs)
        self.plan_evidence = out.get("plan_evidence").reshape(-1, *out.get("plan_evidence").shape[-2:])[0].cpu()
        return out
