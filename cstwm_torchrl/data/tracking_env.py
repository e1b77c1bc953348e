"""The tracking task as a TorchRL env.

:func:`make_env` builds ``CSTWM-Track-v0`` (``cstwm_envs``), adapts it with
:class:`UnbatchedTrackingEnv` (a gymnasium wrapper that drops ManiSkill's leading
``num_envs = 1`` dimension and returns numpy arrays under named keys), wraps it in
TorchRL's ``GymWrapper`` and registers an info reader for the privileged values that
labels, metrics and the expert need.

Batch conventions: one simulator per process (ManiSkill's CPU backend), so the env has
``batch_size=()``; a ``ParallelEnv`` of N such envs (spawn start method) or a TorchRL
multi-process collector gives a leading batch dimension N. Keys of a step tensordict:

============================  ===============  ======================================
key                           shape, dtype     meaning
============================  ===============  ======================================
``rgb``                       [S, S, 3] uint8  egocentric view (policy input)
``pose``                      [3] float32      odometry (x, y, yaw) since episode start
``prev_action``               [3] float32      previously executed action
``action``                    [3] float32      (vx, vy, omega), robot frame
``distance``, ``bearing``     [1] float32      privileged: target in the robot frame
``target_pixel_fraction``     [1] float32      privileged: visible target pixels / image
``evidence_any``              [2] float32      label H = (H_vis, H_area), top humanoid box
``box_any``                   [4] float32      its box (x0, y0, x1, y1) in [0,1], -1 if none
``evidence_target``           [2] float32      label from the target's pixels only
``box_target``                [4] float32      its box
``contact``                   [1] bool         the move was blocked (collision)
``clearance``                 [1] float32      the robot disc's clearance to the nearest obstacle or
                                               person, m (``PlanarWorld.clearance``)
``lost``                      [1] bool         the task's lost counter ran out (termination)
``target_finished``           [1] bool         the target reached the end of its path
``action_limited``            [1] bool         the platform limited the command
``ended_by_collision``        [1] bool         the step ends the episode by the task's collision
                                               rule (``contact="stop"``: a blocked move;
                                               ``"slide"``: within 0.5 m of the target)
``expert_action``             [3] float32      privileged follower's command (logging)
``exploring``                 [1] bool         that command is an exploration burst's or walk's (drawn
                                               independently of the target)
``scene_seed``                [1] int64        scene of the episode
``episode_seed``              [1] int64        seed the episode was generated from
============================  ===============  ======================================

Example:
    >>> from cstwm_torchrl import make_env
    >>> env = make_env(scene_family="hall", split="val")
    >>> td = env.rollout(5)
    >>> td["next", "rgb"].shape
    torch.Size([5, 64, 64, 3])
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import default_info_dict_reader

import cstwm_envs
from cstwm_envs import TaskConfig
from cstwm_envs.config import check_action, check_seed

INFO_KEYS = {  # key: (shape, dtype) of the privileged values copied from ``info``
    "distance": ((1,), torch.float32),
    "bearing": ((1,), torch.float32),
    "target_pixel_fraction": ((1,), torch.float32),
    "evidence_any": ((2,), torch.float32),
    "box_any": ((4,), torch.float32),
    "evidence_target": ((2,), torch.float32),
    "box_target": ((4,), torch.float32),
    "contact": ((1,), torch.bool),
    "clearance": ((1,), torch.float32),
    "lost": ((1,), torch.bool),
    "target_finished": ((1,), torch.bool),
    "action_limited": ((1,), torch.bool),
    "ended_by_collision": ((1,), torch.bool),
    "expert_action": ((3,), torch.float32),
    "exploring": ((1,), torch.bool),
    "scene_seed": ((1,), torch.int64),
    "episode_seed": ((1,), torch.int64),
}


class UnbatchedTrackingEnv(gym.Wrapper):
    """``CSTWM-Track-v0`` without ManiSkill's leading batch dimension, as numpy.

    Observations: dict ``rgb`` [S, S, 3] uint8, ``pose`` [3], ``prev_action`` [3]
    (float32). ``info`` values become numpy arrays of the shapes in :data:`INFO_KEYS`
    (plus the rest of the task's info, squeezed). Action: [3] float32.

    ``unwrapped`` is this adapter itself (TorchRL reads ``unwrapped.num_envs`` to
    batch ManiSkill envs, which this adapter removes); the ManiSkill task is ``task``.

    Args:
        env: a ``gym.make("CSTWM-Track-v0", ...)`` env.
        episode_seeds: optional sequence of episode seeds. A ``reset`` without a seed
            (as TorchRL's collectors and ``rollout`` do after the first episode) takes the
            next one, so a collection visits exactly these episodes. Past the end the
            schedule goes on with ``last + 1, last + 2, ...``: a collector always starts one
            more episode after the last one it returns, and that episode must not fail (the
            collection driver keeps only the seeds it planned). Without ``episode_seeds``, a
            reset without a seed draws a fresh random one (not reproducible). Each seed is a
            non-negative integer (:func:`cstwm_envs.task.check_seed`).

    Raises:
        TypeError: ``episode_seeds`` is not a sequence of integers.
        ValueError: it is empty or holds a negative (or too large) seed.
    """

    @property
    def unwrapped(self):
        return self

    @property
    def task(self) -> "cstwm_envs.TrackingEnv":
        """The ManiSkill task under the adapter."""
        return self.env.unwrapped

    def __init__(self, env: gym.Env, episode_seeds=None):
        super().__init__(env)
        if episode_seeds is not None:
            if isinstance(episode_seeds, (str, bytes)) or not hasattr(episode_seeds, "__iter__"):
                raise TypeError(f"episode_seeds must be a sequence of integer seeds (or None), got "
                                f"{type(episode_seeds).__name__} {episode_seeds!r}")
            episode_seeds = [check_seed(s, f"episode_seeds[{i}]") for i, s in enumerate(episode_seeds)]
            if not episode_seeds:
                raise ValueError("episode_seeds must hold at least one seed (or be None)")
        self.episode_seeds = episode_seeds
        self._next_seed = 0
        task = env.unwrapped
        s = task.image_size
        high = task.robot_config.action_high
        self.observation_space = gym.spaces.Dict({
            "rgb": gym.spaces.Box(0, 255, (s, s, 3), np.uint8),
            "pose": gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
            "prev_action": gym.spaces.Box(-high, high, (3,), np.float32),
        })
        self.action_space = gym.spaces.Box(-high, high, dtype=np.float32)

    @staticmethod
    def _obs(obs):
        return {k: v[0].cpu().numpy() for k, v in obs.items()}

    @staticmethod
    def _info(info):
        out = {}
        for k, v in info.items():
            if isinstance(v, torch.Tensor):
                v = v[0].cpu().numpy()
                out[k] = v.reshape(INFO_KEYS[k][0]) if k in INFO_KEYS else v
        return out

    def reset(self, *, seed=None, options=None):
        scheduled = seed is None and self.episode_seeds is not None
        if scheduled:
            k = self._next_seed
            seed = self.episode_seeds[k] if k < len(self.episode_seeds) else self.episode_seeds[-1] + k - len(self.episode_seeds) + 1
        obs, info = self.env.reset(seed=seed, options=options)
        if scheduled:  # a refused reset (bad options) does not use up the scheduled seed
            self._next_seed += 1
        return self._obs(obs), self._info(info)

    def step(self, action):
        """One step with ``action`` [3] (vx, vy, omega), real numbers (:func:`cstwm_envs.task.check_action`)."""
        action = check_action(action).astype(np.float32)  # raises on a non-real, mis-shaped or NaN action
        obs, reward, terminated, truncated, info = self.env.step(action)
        return (self._obs(obs), float(np.asarray(reward).reshape(-1)[0]), bool(terminated[0]), bool(truncated[0]),
                self._info(info))


def make_env(scene_family: str | None = None, split: str | None = None, protocol: str | None = None,
             device: str | torch.device = "cpu", episode_seeds=None, **task_options) -> GymWrapper:
    """A TorchRL env over ``CSTWM-Track-v0`` (``batch_size=()``).

    The task options are gathered into one :class:`cstwm_envs.TaskConfig` (checked there) that the
    task is built with, so every one of them, ``max_episode_steps`` included, reaches the task.

    Args:
        scene_family, split, protocol: of the task (:class:`cstwm_envs.TaskConfig`); None: those of
            ``config=`` (default: the TaskConfig defaults).
        device: device of the output tensordicts.
        episode_seeds: optional sequence of episode seeds that resets without a seed take
            in order (see :class:`UnbatchedTrackingEnv`); give each collector worker its own.
        **task_options: further task options: the other :class:`cstwm_envs.TaskConfig` fields
            (``image_size=``, ``num_distractors=``, ``max_episode_steps=``) or ``config=`` a whole
            one, and the task's own (``robot=``, ``expert_noise_std=``, ``humanoid_triangles=`` ...).
            An unknown option raises a TypeError naming it.

    Returns:
        ``GymWrapper`` with the info keys of :data:`INFO_KEYS`; :func:`task_of` gives its live
        task. For reproducible episodes give ``episode_seeds``; ``env.set_seed(s)`` seeds only
        the first reset.

    Example:
        >>> env = make_env("apartment", "val", protocol="long_occlusion")
        >>> from torchrl.envs.utils import check_env_specs
        >>> check_env_specs(env)
    """
    named = {k: v for k, v in dict(scene_family=scene_family, split=split, protocol=protocol).items() if v is not None}
    options = {**task_options, **named}
    config = TaskConfig.pop_from(options, options.pop("config", None))
    # config=, not max_episode_steps=: gym.make would take that keyword for itself (see cstwm_envs.task)
    task = gym.make(cstwm_envs.ENV_ID, config=config, **options)
    env = GymWrapper(UnbatchedTrackingEnv(task, episode_seeds), device=device)
    spec = Composite({k: (Unbounded(shape, dtype=dt) if dt != torch.bool else
                          Bounded(0, 1, shape, dtype=torch.bool)) for k, (shape, dt) in INFO_KEYS.items()})
    env.set_info_dict_reader(default_info_dict_reader(list(INFO_KEYS), spec=spec))
    return env


def task_of(env) -> "cstwm_envs.TrackingEnv":
    """The live ManiSkill task of a :func:`make_env` env (also under TorchRL transforms).

    Its state is the episode's (``world.robot_pose``, ``spec_episode``, ``get_state_dict``), its
    ``robot_config`` the platform's limits. Privileged: a policy under evaluation reads only the
    observation keys; this accessor is for metrics, videos and the simulator planner.

    Example:
        >>> env = make_env("hall", "val", episode_seeds=[0])
        >>> task_of(env).robot_config.dt
        0.2
    """
    base = getattr(env, "base_env", env)  # a TransformedEnv keeps the GymWrapper as base_env
    adapter = getattr(base, "_env", None)
    if not isinstance(adapter, UnbatchedTrackingEnv):
        raise TypeError(f"expected an env built by make_env (a GymWrapper over UnbatchedTrackingEnv), "
                        f"got {type(env).__name__}")
    return adapter.task
