"""The world model as a TorchRL ``WorldModel`` and env: imagination one step at a time, for planners.

:func:`tracking_world_model` composes CST-WM as a ``torchrl.modules.WorldModel`` (encoder:
detector + VAE encode; dynamics: the transition step, the evidence read-out and the
kinematics; reward head: the objective; decoder: VAE decode), and
:class:`ImaginedTrackingEnv` is the ``torchrl.envs.model_based.WorldModelEnv`` that rolls it
out, with ``batch_size=()`` so that a planner can feed candidate batches of any shape
([N] or [B, N]). Its state is the paper's structured state plus what the objective needs,
all carried in both ``state_spec`` and ``observation_spec`` (TorchRL carries only state
that is also an observation):

=================  ====================  ===============================================
key                shape                 meaning
=================  ====================  ===============================================
``latent``         [*N, C, h, w] float   Z_t, the (scaled) latent of the view
``evidence``       [*N, 2] float         H_t = (H_vis, H_area) (detector format)
``pose``           [*N, 3] float         x_t, odometry (x, y, yaw)
``prev_action``    [*N, 3] float         a_{t-1}, the previous (for t = 0: last executed) action
``action``         [*N, 3] float         a_t = (vx, vy, omega), bounded by the robot's box
``reward``         [*N, 1] float         r_t of :mod:`cstwm_torchrl.planning.objective`
``clearance``      [*N] float            c_{t+1}, the robot's clearance (m; only with a clearance read-out)
``target_offset``  [*N] float            u_{t+1}, the target box's offset in [-1, 1] (the same)
``target_belief``  [*N, 6] float         (g_x, g_y, v_x, v_y, hidden, seen): where the target was last seen and
                                         its fitted velocity (only for an objective with the pursuit or range
                                         term; a start-state entry, :data:`CARRIED_KEYS`, whose point each
                                         imagined step moves by dt v)
``blocked_planes`` [*N, J, 5] float      (q_x, q_y, n_x, n_y, active): half-planes where the robot's moves
                                         were cut (the same, for the blocked-motion term)
``seen_obstacles`` [*N, K, 3] float      (s_x, s_y, active): obstacle points the camera saw recently (the same,
                                         for the seen-obstacle term)
``seen_views``     [*N, V, 4 + R] float  (x, y, yaw, active, d_1 .. d_R): the recent views and how far each image
                                         column was free (the same, for the unseen-space term)
``rgb``            [*N, S, S, 3] uint8   the decoded view (only with a decoder)
=================  ====================  ===============================================

One imagined step is a chain of separate ``TensorDictModule`` s, any of which a user can
swap; all of them write root keys in place, so the state after a step is the input of the
next one (no ``("next", ...)`` sub-tensordict to move back):

1. transition step (:class:`ImaginedStep`): ``latent, evidence, pose, action -> latent,
   head_evidence``, S DDIM passes with the step context cached;
2. evidence read-out (:class:`HeadEvidence`): ``head_evidence -> evidence``, the head's
   (H_vis, sqrt(H_area)) back in detector format; :class:`DecodedViewEvidence` instead
   decodes the latent and runs a detector on the view (App. D "decode and detect"); an
   objective with the clearance or centring term adds :class:`LatentClearance`
   (``latent -> clearance, target_offset``) after it;
3. kinematics (:class:`Kinematics`): ``pose, action -> pose, displacement``, x_{t+1} = f_x(x_t, a_t)
   (and, for an objective that reads the target belief, :class:`~cstwm_torchrl.planning.belief.TargetMotion`:
   ``target_belief -> target_belief``, the target's point a step on along its fitted velocity);
4. reward (:class:`~cstwm_torchrl.planning.objective.TrackingReward`): ``evidence, action, prev_action,
   displacement -> reward``;
5. ``action -> prev_action`` (the smoothness limit of the next step compares with it).

In the ``WorldModel``, steps 1-3 are its ``dynamics`` and steps 4-5 its ``reward_head``:
the carry ``action -> prev_action`` must run after the reward, the last reader of
a_{t-1}, and TorchRL runs the reward head after the dynamics. :func:`world_model_modules`
builds the same five modules as one flat ``TensorDictSequential``.

Example:
    >>> world_model = tracking_world_model(transition, codec, detector, sampling_steps=4)
    >>> env = ImaginedTrackingEnv(world_model, codec.config.latent_shape, transition.transition.robot)
    >>> start = env.reset(world_model.encode(observation))    # rgb [S, S, 3] uint8, pose [3], prev_action [3]
    >>> rollout = env.rollout(4, auto_reset=False, tensordict=start.expand(32).clone())
    >>> rollout["next", "reward"].shape
    torch.Size([32, 4, 1])
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase, WorldModelEnv
from torchrl.modules import WorldModel

from cstwm_envs.evidence import evidence_scalar
from cstwm_envs.robot import RobotConfig, integrate_pose
from cstwm_torchrl.data.detectors import load_detector
from cstwm_torchrl.planning.belief import (BELIEF_FIELDS, BLOCKED_SLOTS, SEEN_SLOTS, SEEN_VIEW_WIDTH, SEEN_VIEWS,
                                           TargetMotion)
from cstwm_torchrl.planning.objective import REWARD_INPUTS, RewardConfig, TrackingReward
from cstwm_torchrl.world_model.codec import LatentCodec
from cstwm_torchrl.world_model.diffusion import DiffusionTransition, evidence_from_head

STATE_KEYS = ("latent", "evidence", "pose", "prev_action")
# start-state entries an objective may read that the imagined steps carry on: the planner passes them on when its
# objective reads them (the pursuit, range, blocked-motion and seen-obstacle terms' memories,
# cstwm_torchrl.planning.belief; the belief's point moves with its velocity, TargetMotion)
CARRIED_KEYS = ("target_belief", "blocked_planes", "seen_obstacles", "seen_views")


class ImaginedStep(nn.Module):
    """The transition step: Z_{t+1} ~ T_theta(S_t, a_t) with S DDIM passes, and the head's reading.

    Args:
        world_model: the transition with its schedules.
        sampling_steps: S, DDIM passes per imagined step.
        use_cache: reuse the step context (E, R_x, C tokens) in every pass (cacheable variants).
        common_noise: every entry along the *last* batch dimension (the candidates of one start
            state, for a planner) starts its DDIM sampling from the same noise (common random
            numbers), so candidates differ by their actions and not by their noise draws; False
            draws independent noise for every entry.
        seed: seed of the module's own noise generator (:meth:`seed` re-seeds it).

    Inputs: ``latent`` [*N, C, h, w], ``evidence`` [*N, 2] = (H_vis, H_area), ``pose`` [*N, 3],
    ``action`` [*N, 3]. Outputs: next latent [*N, C, h, w] and the head's reading
    [*N, 2] = (H_vis, sqrt(H_area)) at the final pass (u = 0).
    """

    def __init__(self, world_model: DiffusionTransition, sampling_steps: int = 10, use_cache: bool = True,
                 common_noise: bool = True, seed: int = 0):
        super().__init__()
        world_model.check_sampling_steps(sampling_steps)  # >= 1, and a distilled student's own
        self.world_model, self.sampling_steps, self.use_cache = world_model, sampling_steps, use_cache
        self.common_noise = common_noise
        self.generator = None
        self._seed = seed

    def seed(self, seed: int) -> None:
        self._seed = seed
        self.generator = None  # created on the device of the next call

    def forward(self, latent, evidence, pose, action):
        shape = self.world_model.config.latent_shape
        if tuple(latent.shape[-3:]) != tuple(shape):
            raise ValueError(f"latent must be [..., {', '.join(map(str, shape))}], got {tuple(latent.shape)}")
        batch = latent.shape[:-3]
        for name, value in (("evidence", evidence), ("pose", pose), ("action", action)):
            if value.shape[:-1] != batch:
                raise ValueError(f"{name} must have the latent's batch shape {tuple(batch)}, got {tuple(value.shape)}")
        if self.generator is None or self.generator.device != latent.device:
            self.generator = torch.Generator(latent.device).manual_seed(self._seed)
        flat = (latent.reshape(-1, *shape), evidence.reshape(-1, 2), pose.reshape(-1, 3), action.reshape(-1, 3))
        h = evidence_scalar(flat[1][:, 0], flat[1][:, 1])
        noise = None
        if self.common_noise and len(batch) >= 1:
            noise = torch.randn(*batch[:-1], 1, *shape, generator=self.generator, device=latent.device)
            noise = noise.expand(*batch, *shape).reshape(-1, *shape)
        z, reading, _ = self.world_model.sample_next(flat[0], h, flat[2], flat[3], self.sampling_steps,
                                                     self.generator, self.use_cache, noise)
        return z.reshape(*batch, *shape), reading.reshape(*batch, 2)


class HeadEvidence(nn.Module):
    """Evidence read-out from the head: (H_vis, sqrt(H_area)) [..., 2] -> H = (H_vis, H_area) [..., 2]."""

    def forward(self, reading: torch.Tensor) -> torch.Tensor:
        return evidence_from_head(reading)


class DecodedViewEvidence(nn.Module):
    """Evidence read-out by decoding the imagined latent and running a detector on the view.

    Args:
        codec: the :class:`~cstwm_torchrl.world_model.codec.LatentCodec` whose latents the model imagines.
        detector: an :class:`~cstwm_torchrl.data.detectors.ImageEvidenceDetector` (``detect(rgb)``
            on uint8 frames [B, S, S, 3] -> (evidence [B, 2], box [B, 4])).

    Input ``latent`` [..., C, h, w]; output H = (H_vis, H_area) [..., 2].
    """

    def __init__(self, codec, detector):
        super().__init__()
        self.codec, self.detector = codec, detector

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        batch = latent.shape[:-3]
        frames = self.codec.decode(latent.reshape(-1, *latent.shape[-3:]))
        evidence, _ = self.detector.detect(frames)
        return evidence.to(latent.device, latent.dtype).reshape(*batch, 2)


class LatentHeadEvidence(nn.Module):
    """Evidence read-out by a separately trained latent head on the imagined latent (the paper's
    "separate latent head on Z^" read-out, tab:readout_closedloop).

    Args:
        head: a :class:`~cstwm_torchrl.world_model.latent_head.LatentEvidenceHead` (latents [B, C, h, w] ->
            (H_vis, sqrt(H_area)) [B, 2]) trained on the codec's latents.

    Input ``latent`` [..., C, h, w]; output H = (H_vis, H_area) [..., 2].
    """

    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        batch = latent.shape[:-3]
        reading = self.head(latent.reshape(-1, *latent.shape[-3:]))
        return evidence_from_head(reading).to(latent.dtype).reshape(*batch, 2)


class LatentClearance(nn.Module):
    """The clearance and target-offset read-out of the objective's extra terms: a
    :class:`~cstwm_torchrl.world_model.latent_head.LatentClearanceHead` on the imagined latent.

    Args:
        head: latents [B, C, h, w] -> (clearance m, target offset in [-1, 1]) [B, 2].

    Input ``latent`` [..., C, h, w]; outputs ``clearance`` [...] (m) and ``target_offset`` [...].
    """

    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head

    def forward(self, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        batch = latent.shape[:-3]
        reading = self.head(latent.reshape(-1, *latent.shape[-3:])).to(latent.dtype)
        return reading[:, 0].reshape(batch), reading[:, 1].reshape(batch)


class Kinematics(nn.Module):
    """x_{t+1} = f_x(x_t, a_t) (exact arc integration over dt) and the planar displacement |p_{t+1} - p_t|.

    Args:
        robot: the platform (its control period dt).

    Inputs ``pose`` [..., 3], ``action`` [..., 3]; outputs next pose [..., 3] and displacement [...] (m).
    """

    def __init__(self, robot: RobotConfig):
        super().__init__()
        self.robot = robot

    def forward(self, pose: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        next_pose = integrate_pose(pose, action, self.robot.dt)
        return next_pose, (next_pose[..., :2] - pose[..., :2]).norm(dim=-1)


def transition_modules(world_model: DiffusionTransition, sampling_steps: int = 10, use_cache: bool = True,
                       readout: TensorDictModule | None = None, seed: int = 0,
                       common_noise: bool = True) -> list[TensorDictModule]:
    """Steps 1-2 of the module docstring: the :class:`ImaginedStep` and the evidence read-out
    (default :class:`HeadEvidence` on ``head_evidence``). Arguments as :func:`world_model_modules`."""
    return [
        TensorDictModule(ImaginedStep(world_model, sampling_steps, use_cache, common_noise, seed),
                         in_keys=["latent", "evidence", "pose", "action"], out_keys=["latent", "head_evidence"]),
        readout if readout is not None else
        TensorDictModule(HeadEvidence(), in_keys=["head_evidence"], out_keys=["evidence"]),
    ]


def world_model_modules(world_model: DiffusionTransition, sampling_steps: int = 10, use_cache: bool = True,
                        reward: nn.Module | None = None, readout: TensorDictModule | None = None,
                        seed: int = 0, common_noise: bool = True) -> TensorDictSequential:
    """One imagined step as a flat ``TensorDictSequential`` of the five modules of the module docstring
    (the same modules, in the same order, as the ``step_module`` of :func:`tracking_world_model`).

    Args:
        world_model: the trained world model.
        sampling_steps, use_cache, seed, common_noise: of the :class:`ImaginedStep`.
        reward: a module ``(evidence, action, prev_action, displacement) -> reward [..., 1]``;
            default :class:`TrackingReward` with the paper's weights and the model's robot.
        readout: a ``TensorDictModule`` writing ``evidence``; default :class:`HeadEvidence` on
            ``head_evidence``.

    Example:
        >>> step = world_model_modules(model, sampling_steps=4)
        >>> out = imagine_candidates(step, start, actions)     # start batch [B], actions [B, N, T, 3]
    """
    transition = transition_modules(world_model, sampling_steps, use_cache, readout, seed, common_noise)
    objective = objective_modules(world_model.transition.robot, reward)
    check_objective_inputs(transition, objective)
    return TensorDictSequential(*transition, *objective)


def check_objective_inputs(transition: list[TensorDictModule], objective: list[TensorDictModule]) -> None:
    """Raise unless every entry the reward module (``objective[1]``, of :func:`objective_modules`) reads is
    a start-state key, the action, or written by the ``transition`` modules or the kinematics, naming the
    missing ones: an objective whose clearance or centring term is on needs a world model that reads that
    value out of the imagined state."""
    available = {*STATE_KEYS, *CARRIED_KEYS, "action", *(k for m in (*transition, objective[0]) for k in m.out_keys)}
    missing = [key for key in objective[1].in_keys if key not in available]
    if missing:
        raise ValueError(f"the objective reads {missing}, which this world model's imagined state does not "
                         f"have (it has {sorted(available)}); plan with an objective without those "
                         f"terms (RewardConfig.preset('paper')) or add a read-out that writes them")


def carried_inputs(world_model: nn.Module) -> tuple[str, ...]:
    """The :data:`CARRIED_KEYS` that a world model's modules read (a start state must then hold them)."""
    read = {k for m in world_model.modules() if isinstance(m, TensorDictModuleBase) for k in m.in_keys}
    return tuple(k for k in CARRIED_KEYS if k in read)


def objective_modules(robot: RobotConfig, reward: nn.Module | None = None) -> list[TensorDictModule]:
    """Steps 3-5 of the module docstring, after the evidence of the next view is known: kinematics (and the
    target belief's motion, for a reward that reads it), reward (default :class:`TrackingReward` with the
    paper's weights; it reads its ``in_keys``, by default the paper's four) and ``action -> prev_action``."""
    reward = reward if reward is not None else TrackingReward(RewardConfig(), robot)
    in_keys = list(getattr(reward, "in_keys", REWARD_INPUTS))
    motion = TensorDictModule(Kinematics(robot), in_keys=["pose", "action"], out_keys=["pose", "displacement"])
    if "target_belief" in in_keys:  # the target moves in the same step as the robot
        motion = TensorDictSequential(motion, TensorDictModule(TargetMotion(robot), in_keys=["target_belief"],
                                                               out_keys=["target_belief"]))
    return [
        motion,
        TensorDictModule(reward, in_keys=in_keys, out_keys=["reward"]),
        TensorDictModule(nn.Identity(), in_keys=["action"], out_keys=["prev_action"]),
    ]


class StartState(TensorDictModuleBase):
    """The encoder's last module: checks that the start state S_0 is complete and makes it contiguous.

    Reads and writes ``latent`` [*B, C, h, w], ``evidence`` [*B, 2], ``pose`` [*B, 3] and
    ``prev_action`` [*B, 3] (same values). The pose (odometry) and the previous action come
    with the real observation; the latent and the evidence come from the encoder's modules
    before it, or from the caller for a state that is already encoded.

    Contiguous because the VAE's posterior mean is a channel slice of its moments: a clone
    keeps those strides, which then differ between an [N] and a [B, N] expansion of the same
    start state, and with them the last bits of the transition's matrix products; from a
    contiguous start, a rollout of N candidates and :func:`imagine_candidates` agree bit for bit.

    Example:
        >>> StartState()(start_state(z0, h0, x0, a_prev))    # the same tensordict
    """

    in_keys = list(STATE_KEYS)
    out_keys = list(STATE_KEYS)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in STATE_KEYS if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"a start state needs {list(STATE_KEYS)}; missing {missing}")
        for key in STATE_KEYS:
            tensordict.set(key, tensordict.get(key).contiguous())
        return tensordict


def check_start_state(state: TensorDictBase, spec: Composite) -> None:
    """Raise, naming the key, unless every :data:`STATE_KEYS` entry of ``state`` (batch [*B]) has the
    shape of its ``spec`` entry after the batch dimensions, holds only finite values, and lies in the
    entry's range where it is :class:`~torchrl.data.Bounded` (``evidence`` in [0, 1], ``prev_action``
    within the action box). A NaN start state would otherwise plan a NaN action.

    Raises:
        KeyError: a key is missing. ValueError: a key is mis-shaped, not finite or out of range.
    """
    missing = [k for k in STATE_KEYS if k not in state.keys()]
    if missing:
        raise KeyError(f"a start state needs {list(STATE_KEYS)}; missing {missing}")
    for key in STATE_KEYS:
        value, entry = state.get(key), spec[key]
        if tuple(value.shape[state.batch_dims:]) != tuple(entry.shape):
            raise ValueError(f"start state {key!r} must be [*B, {', '.join(map(str, entry.shape))}], "
                             f"got {tuple(value.shape)} with batch {tuple(state.batch_size)}")
        if not value.is_floating_point() or not torch.isfinite(value).all():
            raise ValueError(f"start state {key!r} must be finite floats, got {value.dtype} "
                             f"{'with NaN or inf' if value.is_floating_point() else ''}".rstrip())
        if isinstance(entry, Bounded):
            low, high = entry.space.low.to(value.device), entry.space.high.to(value.device)
            tolerance = 1e-5 * (1 + high.abs())
            if bool(((value < low - tolerance) | (value > high + tolerance)).any()):
                bounds = [[float(f"{x:.4g}") for x in bound.tolist()] for bound in (low, high)]
                raise ValueError(f"start state {key!r} must lie in [{bounds[0]}, {bounds[1]}], "
                                 f"got values in [{value.min().item():.4g}, {value.max().item():.4g}]")


class ViewEncoder(nn.Module):
    """Z = E(O): uint8 views [*B, S, S, 3] -> scaled latents [*B, C, h, w] (posterior mean).

    Args:
        codec: the :class:`~cstwm_torchrl.world_model.codec.LatentCodec` the world model was trained on.
    """

    def __init__(self, codec: LatentCodec):
        super().__init__()
        self.codec = codec

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        if rgb.ndim < 3:
            raise ValueError(f"rgb must be [*B, H, W, 3] uint8, got {tuple(rgb.shape)}")
        batch = rgb.shape[:-3]
        latent = self.codec.encode(rgb.reshape(-1, *rgb.shape[-3:]))
        return latent.reshape(*batch, *latent.shape[1:]).to(rgb.device)


class ViewDecoder(nn.Module):
    """O = D(Z): scaled latents [*B, C, h, w] -> uint8 views [*B, S, S, 3] with the world model's VAE.

    Args:
        codec: the :class:`~cstwm_torchrl.world_model.codec.LatentCodec` the world model was trained on.

    Example:
        >>> ViewDecoder(codec)(torch.zeros(2, 5, *codec.config.latent_shape)).shape
        torch.Size([2, 5, 64, 64, 3])
    """

    def __init__(self, codec):
        super().__init__()
        self.codec = codec

    @property
    def view_shape(self) -> tuple[int, int, int]:
        """(S, S, 3) of the decoded views."""
        side = self.codec.config.image_size
        return (side, side, 3)

    @torch.no_grad()
    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        batch = latent.shape[:-3]
        frames = self.codec.decode(latent.reshape(-1, *latent.shape[-3:]))
        return frames.reshape(*batch, *frames.shape[1:]).to(latent.device)


def tracking_encoder(codec=None, detector=None) -> TensorDictSequential:
    """The encoder of :func:`tracking_world_model`: a real observation -> the start state S_0 (in place).

    Args:
        codec: the :class:`~cstwm_torchrl.world_model.codec.LatentCodec` whose encoder writes ``latent``
            [*B, C, h, w] from ``rgb`` [*B, S, S, 3] uint8 (:class:`ViewEncoder`,
            as the MPC policy encodes); None: the observation carries ``latent`` already.
        detector: an :class:`~cstwm_torchrl.data.detectors.EvidenceDetector` writing ``evidence``
            [*B, 2] (and ``evidence_box`` [*B, 4]), or a :func:`~cstwm_torchrl.data.detectors.load_detector`
            name; None: the observation carries ``evidence`` already.

    ``pose`` [*B, 3] and ``prev_action`` [*B, 3] pass through; :class:`StartState` checks that
    all four state keys are there.

    Example:
        >>> encoder = tracking_encoder(LatentCodec.load(SHIPPED_CODEC), "learned")
        >>> encoder(make_env("hall", "val").reset())["latent"].shape
        torch.Size([4, 16, 16])
    """
    modules = []
    if detector is not None:
        modules.append(load_detector(detector) if isinstance(detector, (str, Path)) else detector)
    if codec is not None:
        modules.append(TensorDictModule(ViewEncoder(codec), in_keys=["rgb"], out_keys=["latent"]))
    return TensorDictSequential(*modules, StartState())


def tracking_world_model(transition: DiffusionTransition, codec=None, detector=None, sampling_steps: int = 10,
                         use_cache: bool = True, reward: nn.Module | None = None,
                         readout: TensorDictModule | None = None, seed: int = 0, common_noise: bool = True,
                         decoder: bool = False) -> WorldModel:
    """CST-WM as a ``torchrl.modules.WorldModel`` (module docstring).

    - ``encoder``: :func:`tracking_encoder` (detector -> ``evidence``, VAE encode -> ``latent``);
    - ``dynamics``: the :class:`ImaginedStep`, the evidence read-out and the :class:`Kinematics`
      (steps 1-3);
    - ``reward_head``: the reward and ``action -> prev_action`` (steps 4-5; the carry follows the
      reward because the reward reads a_{t-1} and TorchRL runs the reward head after the dynamics);
    - ``decoder`` (``decoder=True``): :class:`ViewDecoder`, ``latent -> rgb``. TorchRL's
      ``step_module`` includes the decoder, so every imagined step then also decodes its view
      (imagined videos); planners leave it off.

    Its ``step_module`` computes exactly what :func:`world_model_modules` computes for the same
    arguments (the same modules in the same order), and :func:`imagine_candidates` drives it.

    Args:
        transition: the trained :class:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition`.
        codec, detector: of :func:`tracking_encoder` (None: the start state is given encoded).
        sampling_steps, use_cache, reward, readout, seed, common_noise: as :func:`world_model_modules`.
        decoder: add the VAE decoder (needs ``codec``).

    Example:
        >>> world_model = tracking_world_model(transition, codec, "learned", sampling_steps=4)
        >>> start = world_model.encode(observation)           # rgb [*B, S, S, 3], pose [*B, 3], prev_action [*B, 3]
        >>> start["action"] = torch.zeros(*start.shape, 3)
        >>> world_model.step(start)["reward"].shape             # [*B, 1]; latent, evidence, pose, prev_action advanced
    """
    latent_shape = tuple(transition.config.latent_shape)
    if codec is not None and tuple(codec.config.latent_shape) != latent_shape:
        raise ValueError(f"the codec makes latents {tuple(codec.config.latent_shape)} but the world model "
                         f"imagines {latent_shape}")
    if decoder and codec is None:
        raise ValueError("decoder=True needs the codec")
    objective = objective_modules(transition.transition.robot, reward)
    steps = transition_modules(transition, sampling_steps, use_cache, readout, seed, common_noise)
    check_objective_inputs(steps, objective)
    kinematics, reward_module, carry = objective
    dynamics = TensorDictSequential(*steps, kinematics)
    view_decoder = TensorDictModule(ViewDecoder(codec), in_keys=["latent"], out_keys=["rgb"]) if decoder else None
    return WorldModel(tracking_encoder(codec, detector), dynamics, TensorDictSequential(reward_module, carry),
                      decoder=view_decoder)


class ImaginedTrackingEnv(WorldModelEnv):
    """Imagined tracking as TorchRL's ``WorldModelEnv`` (``batch_size=()``, any input batch shape).

    Args:
        world_model: a ``torchrl.modules.WorldModel`` over the keys of the module docstring
            (:func:`tracking_world_model` builds the default), or a bare step module (a
            ``TensorDictModuleBase`` writing the next state and ``reward`` in place, e.g.
            :func:`world_model_modules`), which becomes the dynamics of a ``WorldModel`` whose
            encoder is :class:`StartState` and whose reward head is empty.
        latent_shape: (C, h, w) of the latents.
        robot: the platform, for the action bounds.
        device: device of the env.
        view_shape: (S, S, 3) of the ``rgb`` observation of a world model with a decoder (default:
            its :class:`ViewDecoder`'s).
        blocked_slots: J of the ``blocked_planes`` [J, 5] entry, for an objective with the blocked-motion term
            (default: :class:`~cstwm_torchrl.planning.belief.BlockedMotionMemory`'s).
        seen_slots: K of the ``seen_obstacles`` [K, 3] entry, for an objective with the seen-obstacle term
            (default: :class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory`'s at the default ``seen_memory``
            and an 8-column head; it is ``seen_memory / dt`` x the head's columns).
        seen_views: V of the ``seen_views`` [V, 4 + R] entry, for an objective with the unseen-space term
            (default: :class:`~cstwm_torchrl.planning.belief.SeenViewMemory`'s at the default ``seen_memory``,
            ``seen_memory / dt``). :meth:`size_memories` resizes these entries to the memories that write them
            (``MPCPolicy`` does).

    ``env.world_model`` is the ``WorldModel``'s ``step_module``, as in ``WorldModelEnv``
    (:func:`imagine_candidates` drives it); :attr:`full_model` is the whole ``WorldModel``,
    and :meth:`encode` / :meth:`decode` reach its encoder and decoder. A reset takes the
    start state from the tensordict it is given (``latent``, ``evidence``, ``pose``,
    ``prev_action``; all four, any batch shape; with a decoder also ``rgb``, decoded from
    the latent if absent; and the :data:`CARRIED_KEYS` the objective reads, :attr:`carried_keys`);
    without one it returns a zero state of batch shape () (spec checks). The carried memories are
    in the specs too, so ``env.rollout`` keeps them from step to step as the planner does.
    Planners usually skip reset and roll out from the start state directly (``auto_reset=False``).

    ``WorldModelEnv``'s contract holds: a step runs the step module in latent space, never
    the encoder, and a reset starts from the caller's encoded state. Three parts of its
    implementation assume what this env cannot have, and are overridden:

    - ``__init__``: ``WorldModelEnv`` copies the specs of a reference env and expands them to
      a fixed batch size. The planner's candidates come as [N] or [B, N] batches whose sizes
      change with the budget, so the batch size is () (which ``WorldModelEnv`` cannot expand
      leaf specs to), and the imagined state (latent, evidence, pose, previous action) has no
      real env to copy from; the specs are built here and ``ModelBasedEnvBase.__init__`` is
      called directly.
    - ``_step``: ``WorldModelEnv`` reads the step's outputs under ``("next", ...)``. Here every
      module writes root keys in place: the planner's hot loop (:func:`imagine_candidates`)
      feeds each step's output to the next step without moving keys, and the swappable
      read-outs and rewards (``in_keys=["latent"]`` meaning the imagined latent) are written
      against root keys; ``ModelBasedEnvBase``'s root-key step is used.
    - ``_reset``: ``WorldModelEnv`` needs only ``latent`` and fills the done flags with the
      spec's zeros at its batch size ([1] for a () batch, which does not fit an [N] batch).
      Here a reset needs the whole start state, and neither it nor a step writes done flags
      (imagined episodes never end): ``EnvBase`` completes them at the input's batch shape.

    Example:
        >>> env = ImaginedTrackingEnv.from_world_model(world_model, sampling_steps=4)
        >>> from torchrl.envs.utils import check_env_specs
        >>> check_env_specs(env)
    """

    def __init__(self, world_model: WorldModel | TensorDictModuleBase, latent_shape, robot: RobotConfig,
                 device: str | torch.device = "cpu", view_shape=None, blocked_slots: int = BLOCKED_SLOTS,
                 seen_slots: int = SEEN_SLOTS, seen_views: int = SEEN_VIEWS):
        if not isinstance(world_model, WorldModel):
            world_model = WorldModel(TensorDictSequential(StartState()), world_model, TensorDictSequential())
        # WorldModelEnv.__init__ would expand a reference env's specs to a fixed batch (class docstring)
        ModelBasedEnvBase.__init__(self, world_model.step_module, device=device, batch_size=torch.Size([]))
        self._world_model = world_model.to(self.device)
        self.latent_key = "latent"
        self.robot = robot
        self.latent_shape = tuple(latent_shape)
        high = torch.as_tensor(robot.action_high, dtype=torch.float32)
        state = Composite(
            latent=Unbounded(self.latent_shape, device=device),
            evidence=Bounded(0.0, 1.0, (2,), device=device),
            pose=Unbounded((3,), device=device),
            prev_action=Bounded(-high, high, (3,), device=device),
            device=device,
        )
        # the memories the objective reads: TorchRL carries a state entry to the next step only if it is an observation
        self.carried_keys = carried_inputs(world_model.step_module)
        carried = {"target_belief": (len(BELIEF_FIELDS),), "blocked_planes": (blocked_slots, 5),
                   "seen_obstacles": (seen_slots, 3), "seen_views": (seen_views, SEEN_VIEW_WIDTH)}
        for key in self.carried_keys:
            state[key] = Unbounded(carried[key], device=device)
        observation = state.clone()
        if world_model.decoder is not None:
            view_shape = view_shape or getattr(getattr(world_model.decoder, "module", None), "view_shape", None)
            if view_shape is None:
                raise ValueError("a world model with a decoder needs view_shape=(S, S, 3) for its rgb observation")
            observation["rgb"] = Bounded(0, 255, tuple(view_shape), dtype=torch.uint8, device=device)
        self.observation_spec = observation
        self.state_spec = state
        self.action_spec = Bounded(-high, high, (3,), device=device)
        self.reward_spec = Unbounded((1,), device=device)

    @classmethod
    def from_world_model(cls, world_model: DiffusionTransition, sampling_steps: int = 10, use_cache: bool = True,
                         reward: nn.Module | None = None, readout: TensorDictModule | None = None,
                         seed: int = 0, common_noise: bool = True, device: str | torch.device | None = None, *,
                         codec=None, detector=None, decoder: bool = False) -> "ImaginedTrackingEnv":
        """The env over a trained :class:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition`, driven by
        :func:`tracking_world_model` (all arguments but ``device`` are its; without ``codec`` and ``detector``
        :meth:`encode` only checks a given start state)."""
        device = device if device is not None else next(world_model.parameters()).device
        model = tracking_world_model(world_model, codec, detector, sampling_steps, use_cache, reward, readout, seed,
                                     common_noise, decoder)
        return cls(model, world_model.config.latent_shape, world_model.transition.robot, device)

    def size_memories(self, shapes: dict[str, tuple[int, ...]]) -> None:
        """Size the specs of carried memories to what their memory modules write.

        The specs built at construction assume the objective's default memory lengths and an 8-column
        free-space head (``blocked_slots``, ``seen_slots``, ``seen_views``); a longer memory, another head or
        the people memory writes other shapes, which the planner refuses until they are sized here.

        Args:
            shapes: ``{key: shape after the batch}`` for keys of :attr:`carried_keys`, e.g. a memory's
                ``entry_shape`` (:class:`~cstwm_torchrl.planning.belief.SeenObstacleMemory`'s ...).

        Example:
            >>> env.size_memories({"seen_obstacles": memory.entry_shape})   # (200, 3) with 1 s of people
        """
        unknown = sorted(set(shapes) - set(self.carried_keys))
        if unknown:
            raise KeyError(f"{unknown} are not memories this env carries (its carried_keys: {list(self.carried_keys)})")
        state, observation = self.state_spec.clone(), self.observation_spec.clone()  # the env's specs are locked
        for key, shape in shapes.items():
            for spec in (state, observation):
                spec[key] = Unbounded(tuple(shape), device=self.device)
        self.state_spec, self.observation_spec = state, observation

    @property
    def full_model(self) -> WorldModel:
        """The ``torchrl.modules.WorldModel`` (encoder, dynamics, reward head, decoder) this env rolls out."""
        return self._world_model

    def encode(self, observation: TensorDictBase) -> TensorDictBase:
        """The start state of a real observation (``rgb`` [*B, S, S, 3] uint8, ``pose``, ``prev_action``),
        written into ``observation`` by the world model's encoder (its keys: the module docstring's)."""
        return self._world_model.encode(observation)

    def decode(self, state: TensorDictBase) -> TensorDictBase:
        """``rgb`` [*B, S, S, 3] uint8 from ``latent`` [*B, C, h, w], written into ``state`` by the decoder."""
        return self._world_model.decode(state)

    @property
    def imagined_step(self) -> ImaginedStep | None:
        """The :class:`ImaginedStep` of the world model, if it has one (sampling steps, cache, generator)."""
        for module in self.world_model.modules():
            if isinstance(module, ImaginedStep):
                return module
        return None

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if tensordict is None or not any(k in tensordict.keys() for k in STATE_KEYS):
            return self.full_observation_spec.zero()
        needed = (*STATE_KEYS, *self.carried_keys)
        missing = [k for k in needed if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"a reset from a start state needs {list(needed)}; missing {missing}")
        state = tensordict.select(*needed).clone()
        if "rgb" in self.observation_spec.keys():
            if "rgb" in tensordict.keys():  # the real view of an encoded observation
                state.set("rgb", tensordict.get("rgb").clone())
            else:
                self.decode(state)
        return state

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the modules write root keys in place (class docstring)
        return ModelBasedEnvBase._step(self, tensordict)

    def _set_seed(self, seed: int | None) -> None:
        step = self.imagined_step
        if step is not None and seed is not None:
            step.seed(int(seed))


@torch.no_grad()
def imagine_candidates(world_model: TensorDictSequential, state: TensorDictBase, actions: torch.Tensor,
                       keys=("reward", "evidence")) -> dict[str, torch.Tensor]:
    """Roll N candidate sequences from each of B start states through a world model, step by step.

    The planner's rollout and the diagnostics' imagination both go through here: the world
    model's modules on a [B, N] batch (the N candidates of a start state share their DDIM
    noise with the default :class:`ImaginedStep`), without ``env.rollout``'s machinery
    (imagined episodes never end, so there are no done checks or ``step_mdp``).

    Args:
        world_model: a step module writing root keys in place: the env's ``ImaginedTrackingEnv.world_model``
            (its ``WorldModel``'s ``step_module``), or :func:`world_model_modules`.
        state: start states, batch [B] (``latent``, ``evidence``, ``pose``, ``prev_action``, and the
            :data:`CARRIED_KEYS` it holds, which every step keeps).
        actions: [B, N, T, 3].
        keys: the keys to return after every step.

    Returns:
        ``{key: [B, N, T, ...]}``.
    """
    if actions.ndim != 4 or actions.shape[-1] != 3 or actions.shape[0] != state.shape[0]:
        raise ValueError(f"actions must be [B={state.shape[0]}, N, T, 3], got {tuple(actions.shape)}")
    b, n, t, _ = actions.shape
    td = state.select(*STATE_KEYS, *(k for k in CARRIED_KEYS if k in state.keys())).unsqueeze(1).expand(b, n).clone()
    steps = {key: [] for key in keys}
    for step in range(t):
        td.set("action", actions[:, :, step])
        td = world_model(td)
        for key in keys:
            steps[key].append(td.get(key))
    return {key: torch.stack(values, 2) for key, values in steps.items()}


def start_state(latent: torch.Tensor, evidence: torch.Tensor, pose: torch.Tensor,
                prev_action: torch.Tensor) -> TensorDict:
    """A start-state tensordict S_0 for :class:`ImaginedTrackingEnv` from tensors with a common batch shape."""
    batch = latent.shape[:-3]
    return TensorDict(latent=latent, evidence=evidence, pose=pose, prev_action=prev_action, batch_size=batch,
                      device=latent.device)
