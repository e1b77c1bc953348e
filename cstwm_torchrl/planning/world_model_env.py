"""The world model as a TorchRL env: imagination one step at a time, for planners.

:class:`ImaginedTrackingEnv` is a ``torchrl.envs.model_based.ModelBasedEnvBase`` with
``batch_size=()``, so a planner can feed candidate batches of any shape ([N] or [B, N]).
Its state is the paper's structured state plus what the objective needs, all carried in
both ``state_spec`` and ``observation_spec`` (TorchRL carries only state that is also an
observation):

=================  ====================  ===============================================
key                shape                 meaning
=================  ====================  ===============================================
``latent``         [*N, C, h, w] float   Z_t, the (scaled) latent of the view
``evidence``       [*N, 2] float         H_t = (H_vis, H_area) (detector format)
``pose``           [*N, 3] float         x_t, odometry (x, y, yaw)
``prev_action``    [*N, 3] float         a_{t-1}, the previous (for t = 0: last executed) action
``action``         [*N, 3] float         a_t = (vx, vy, omega), bounded by the robot's box
``reward``         [*N, 1] float         r_t of :mod:`cstwm_torchrl.planning.objective`
=================  ====================  ===============================================

Its world model is a ``TensorDictSequential`` of separate ``TensorDictModule`` s, any of
which a user can swap (:func:`world_model_modules` builds the default):

1. transition step (:class:`ImaginedStep`): ``latent, evidence, pose, action -> latent,
   head_evidence``, S DDIM passes with the step context cached;
2. evidence read-out (:class:`HeadEvidence`): ``head_evidence -> evidence``, the head's
   (H_vis, sqrt(H_area)) back in detector format; :class:`DecodedViewEvidence` instead
   decodes the latent and runs a detector on the view (App. D "decode and detect");
3. kinematics (:class:`Kinematics`): ``pose, action -> pose, displacement``, x_{t+1} = f_x(x_t, a_t);
4. reward (:class:`~cstwm_torchrl.planning.objective.TrackingReward`): ``evidence, action, prev_action,
   displacement -> reward``;
5. ``action -> prev_action`` (the smoothness limit of the next step compares with it).

Example:
    >>> env = ImaginedTrackingEnv.from_world_model(world_model, sampling_steps=4)
    >>> start = env.reset(TensorDict(latent=z0, evidence=h0, pose=x0, prev_action=a_prev))
    >>> rollout = env.rollout(4, auto_reset=False, tensordict=start.expand(32).clone())
    >>> rollout["next", "reward"].shape
    torch.Size([32, 4, 1])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from cstwm_envs.evidence import evidence_scalar
from cstwm_envs.robot import RobotConfig, integrate_pose
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward
from cstwm_torchrl.world_model.diffusion import DiffusionTransition, evidence_from_head

STATE_KEYS = ("latent", "evidence", "pose", "prev_action")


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
        if sampling_steps < 1:
            raise ValueError(f"sampling_steps must be >= 1, got {sampling_steps}")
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


def world_model_modules(world_model: DiffusionTransition, sampling_steps: int = 10, use_cache: bool = True,
                        reward: nn.Module | None = None, readout: TensorDictModule | None = None,
                        seed: int = 0, common_noise: bool = True) -> TensorDictSequential:
    """The default ``TensorDictSequential`` of :class:`ImaginedTrackingEnv` (see the module docstring).

    Args:
        world_model: the trained world model.
        sampling_steps, use_cache, seed, common_noise: of the :class:`ImaginedStep`.
        reward: a module ``(evidence, action, prev_action, displacement) -> reward [..., 1]``;
            default :class:`TrackingReward` with the paper's weights and the model's robot.
        readout: a ``TensorDictModule`` writing ``evidence``; default :class:`HeadEvidence` on
            ``head_evidence``.
    """
    robot = world_model.transition.robot
    return TensorDictSequential(
        TensorDictModule(ImaginedStep(world_model, sampling_steps, use_cache, common_noise, seed),
                         in_keys=["latent", "evidence", "pose", "action"], out_keys=["latent", "head_evidence"]),
        readout if readout is not None else
        TensorDictModule(HeadEvidence(), in_keys=["head_evidence"], out_keys=["evidence"]),
        *objective_modules(robot, reward),
    )


def objective_modules(robot: RobotConfig, reward: nn.Module | None = None) -> list[TensorDictModule]:
    """Steps 3-5 of the module docstring, after the evidence of the next view is known: kinematics,
    reward (default :class:`TrackingReward` with the paper's weights) and ``action -> prev_action``."""
    return [
        TensorDictModule(Kinematics(robot), in_keys=["pose", "action"], out_keys=["pose", "displacement"]),
        TensorDictModule(reward if reward is not None else TrackingReward(RewardConfig(), robot),
                         in_keys=["evidence", "action", "prev_action", "displacement"], out_keys=["reward"]),
        TensorDictModule(nn.Identity(), in_keys=["action"], out_keys=["prev_action"]),
    ]


class ImaginedTrackingEnv(ModelBasedEnvBase):
    """Imagined tracking as a TorchRL env (``batch_size=()``, any input batch shape).

    Args:
        world_model: a ``TensorDictSequential`` over the keys of the module docstring
            (:func:`world_model_modules` builds the default one).
        latent_shape: (C, h, w) of the latents.
        robot: the platform, for the action bounds.
        device: device of the env.

    A reset takes the start state from the tensordict it is given (``latent``, ``evidence``,
    ``pose``, ``prev_action``; all four, any batch shape); without one it returns a zero
    state of batch shape () (spec checks). Planners usually skip reset and roll out from
    the start state directly (``auto_reset=False``).

    Example:
        >>> env = ImaginedTrackingEnv.from_world_model(world_model, sampling_steps=4)
        >>> from torchrl.envs.utils import check_env_specs
        >>> check_env_specs(env)
    """

    def __init__(self, world_model: TensorDictSequential, latent_shape, robot: RobotConfig,
                 device: str | torch.device = "cpu"):
        super().__init__(world_model, device=device, batch_size=torch.Size([]))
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
        self.observation_spec = state.clone()
        self.state_spec = state.clone()
        self.action_spec = Bounded(-high, high, (3,), device=device)
        self.reward_spec = Unbounded((1,), device=device)

    @classmethod
    def from_world_model(cls, world_model: DiffusionTransition, sampling_steps: int = 10, use_cache: bool = True,
                         reward: nn.Module | None = None, readout: TensorDictModule | None = None,
                         seed: int = 0, common_noise: bool = True,
                         device: str | torch.device | None = None) -> "ImaginedTrackingEnv":
        """The env over a trained :class:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition` (see :func:`world_model_modules`)."""
        device = device if device is not None else next(world_model.parameters()).device
        modules = world_model_modules(world_model, sampling_steps, use_cache, reward, readout, seed, common_noise)
        return cls(modules, world_model.config.latent_shape, world_model.transition.robot, device)

    @property
    def imagined_step(self) -> ImaginedStep | None:
        """The :class:`ImaginedStep` of the world model, if it has one (sampling steps, cache, generator)."""
        for module in self.world_model.modules():
            if isinstance(module, ImaginedStep):
                return module
        return None

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        if tensordict is None or not any(k in tensordict.keys() for k in STATE_KEYS):
            return self.full_state_spec.zero()
        missing = [k for k in STATE_KEYS if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"a reset from a start state needs {list(STATE_KEYS)}; missing {missing}")
        return tensordict.select(*STATE_KEYS).clone()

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
        world_model: the env's ``TensorDictSequential`` (``ImaginedTrackingEnv.world_model``).
        state: start states, batch [B] (``latent``, ``evidence``, ``pose``, ``prev_action``).
        actions: [B, N, T, 3].
        keys: the keys to return after every step.

    Returns:
        ``{key: [B, N, T, ...]}``.
    """
    if actions.ndim != 4 or actions.shape[-1] != 3 or actions.shape[0] != state.shape[0]:
        raise ValueError(f"actions must be [B={state.shape[0]}, N, T, 3], got {tuple(actions.shape)}")
    b, n, t, _ = actions.shape
    td = state.select(*STATE_KEYS).unsqueeze(1).expand(b, n).clone()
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
