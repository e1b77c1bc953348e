"""``CSTWM-Track-v0``: embodied visual tracking as a ManiSkill3 task.

A kinematic planar camera robot must keep a walking Unitree G1 in view at 1-3 m in
procedural indoor scenes, avoid collisions, and re-find the target after occlusion,
out-of-view drift or a distractor crossing (paper Sec. 4, App. C).

Observation (to the policy, nothing else):
    ``rgb``          uint8 [1, S, S, 3], the egocentric view (S = ``image_size``);
    ``pose``         float32 [1, 3], odometry (x, y, yaw) integrated from the executed
                     actions since the episode start (episode-start frame);
    ``prev_action``  float32 [1, 3], the previously executed action (zeros at reset).

Action: float32 [1, 3] (vx, vy, omega) in the robot frame. The platform executes the
command limited to ``RobotConfig`` (|v|_inf <= v_max, |omega| <= omega_max, per-step
change <= delta_max) and flags any limiting in ``info["action_limited"]``; a NaN or
mis-shaped action raises. A move whose robot disc would overlap an obstacle or a human
is blocked (the translation is not executed, the rotation is) and flagged as
``info["contact"]``.

Privileged values, in ``info`` only (labels, metrics and the expert): ``distance`` and
``bearing`` of the target in the robot frame, ``target_pixel_fraction``,
``distractor_pixel_fraction``, the evidence labels ``evidence_any`` / ``box_any`` (top
humanoid box, as a "humanoid" prompt gives) and ``evidence_target`` / ``box_target``
(see :mod:`cstwm_envs.evidence`), ``contact``, ``distance_collision`` (< 0.5 m),
``lost_steps``, ``target_finished``, the protocol ``event_windows`` [E, 2] and
``in_event``.

Episodes end (``terminated``) on contact or when the target has been beyond 4 m for more
than 20 consecutive steps (lost); they are ``truncated`` at ``max_episode_steps``.

Seeding: ``reset(seed=s)`` picks the scene ``SPLITS[split][s % n]`` of the family and
generates the episode from ``s`` (a protocol maneuver that does not fit that scene moves
to the next scene of the split, deterministically; ``options={"scene_seed": k}`` pins
the scene); everything after is deterministic. The scene is
rebuilt (ManiSkill reconfiguration) only when it changes. ``get_state_dict`` /
``set_state_dict`` cover the simulator and every task variable, so a restored state
replays bit-identically.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import gymnasium as gym
import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SimConfig

from cstwm_envs import metrics as metrics_lib
from cstwm_envs.evidence import read_evidence
from cstwm_envs.geometry import Box
from cstwm_envs.humanoid import Humanoid, decimated_g1_urdf
from cstwm_envs.policies import ExplorationNoise
from cstwm_envs.protocols import (OCCLUDER_HEIGHT, OCCLUDERS, PROTOCOLS, STRIDE, EpisodeGenerationError,
                                  EpisodeGenerator, EpisodeSpec)
from cstwm_envs.robot import RobotConfig, relative_pose
from cstwm_envs.scenes import FAMILIES, SPLITS, WALL_HEIGHT, Scene, make_scene, scene_seed_for

ENV_ID = "CSTWM-Track-v0"
_PARKED = sapien.Pose([0.0, 0.0, -20.0])  # unused occluders wait below the floor, out of every view
_THRESHOLDS = metrics_lib.MetricThresholds()


@dataclass(frozen=True)
class TaskConfig:
    """The options of one tracking task: the single definition of their defaults and checks.

    Collection, the paired interventions and the benchmark hold these options and validate
    them here; :class:`TrackingEnv` takes them as keyword options (or ``config=``).

    Args:
        scene_family: ``"apartment"`` or ``"hall"``.
        split: ``"train"``, ``"val"`` or ``"test"`` (scene-disjoint seed ranges).
        protocol: one of :data:`~cstwm_envs.protocols.PROTOCOLS`.
        image_size: side of the square RGB view in pixels, 16-1024 (the ``cpu`` preset's 64;
            the paper uses 224).
        num_distractors: other humanoids, 0-3 (``distractor_crossing`` needs at least one).
        max_episode_steps: step limit (truncation), at least 10.

    Example:
        >>> TaskConfig(scene_family="hall", protocol="long_occlusion").image_size
        64
        >>> TaskConfig(num_distractors=0, protocol="distractor_crossing")
        Traceback (most recent call last):
        ValueError: protocol 'distractor_crossing' needs num_distractors >= 1
    """

    scene_family: str = "apartment"
    split: str = "train"
    protocol: str = "standard"
    image_size: int = 64
    num_distractors: int = 2
    max_episode_steps: int = 200

    def __post_init__(self):
        if self.scene_family not in FAMILIES:
            raise ValueError(f"scene_family must be one of {FAMILIES}, got {self.scene_family!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {sorted(SPLITS)}, got {self.split!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if not (isinstance(self.image_size, int) and 16 <= self.image_size <= 1024):
            raise ValueError(f"image_size must be an int in [16, 1024], got {self.image_size!r}")
        if not (isinstance(self.num_distractors, int) and 0 <= self.num_distractors <= 3):
            raise ValueError(f"num_distractors must be an int in [0, 3], got {self.num_distractors!r}")
        if self.protocol == "distractor_crossing" and self.num_distractors < 1:
            raise ValueError("protocol 'distractor_crossing' needs num_distractors >= 1")
        if not (isinstance(self.max_episode_steps, int) and self.max_episode_steps >= 10):
            raise ValueError(f"max_episode_steps must be an int >= 10, got {self.max_episode_steps!r}")

    @classmethod
    def pop_from(cls, options: dict, config: "TaskConfig | None" = None) -> "TaskConfig":
        """``config`` (default: the defaults) with the task options that ``options`` names, which are
        removed from ``options`` (the rest are the caller's own)."""
        given = {f.name: options.pop(f.name) for f in fields(cls) if f.name in options}
        return replace(config or cls(), **given)

    def to_dict(self) -> dict:
        return asdict(self)


@register_env(ENV_ID, max_episode_steps=None)
class TrackingEnv(BaseEnv):
    """The tracking task. Keyword options (all validated):

    Args:
        config: the task's :class:`TaskConfig`; its fields can also be given one by one as
            keyword options (``scene_family=``, ``split=``, ``protocol=``, ``image_size=``,
            ``num_distractors=``, ``max_episode_steps=``), which replace the config's.
        robot: a :class:`RobotConfig` or a dict of its fields (v_max, omega_max, delta_max, dt, ...).
        expert_noise_std, expert_burst_prob: exploration noise of the privileged expert's
            command ``info["expert_action"]`` (see :mod:`cstwm_envs.policies`); 0 (default)
            for the noise-free reference, e.g. 0.2 / 0.05 for logging.
        humanoid_triangles: requested triangle budget of each decimated G1 (see :mod:`cstwm_envs.humanoid`).
        mesh_cache_dir: where decimated meshes are cached (default ``~/.cache/cstwm_torchrl``).

    Example:
        >>> import gymnasium as gym, cstwm_envs
        >>> env = gym.make("CSTWM-Track-v0", scene_family="hall", protocol="standard")
        >>> obs, info = env.reset(seed=0)
        >>> obs["rgb"].shape
        torch.Size([1, 64, 64, 3])
    """

    SUPPORTED_OBS_MODES = ("rgb+segmentation",)
    SUPPORTED_REWARD_MODES = ("none",)

    def __init__(self, *args, config: TaskConfig | None = None, robot: RobotConfig | dict | None = None,
                 expert_noise_std: float = 0.0, expert_burst_prob: float = 0.0, humanoid_triangles: int = 12000,
                 mesh_cache_dir: str | None = None, **kwargs):
        self.config = TaskConfig.pop_from(kwargs, config)
        self.robot_config = robot if isinstance(robot, RobotConfig) else RobotConfig(**(robot or {}))
        ExplorationNoise(self.robot_config.action_high, expert_noise_std, expert_burst_prob)  # validates now
        self.expert_noise = (float(expert_noise_std), float(expert_burst_prob))
        self.scene_family, self.split, self.protocol = self.config.scene_family, self.config.split, self.config.protocol
        self.image_size, self.num_distractors = self.config.image_size, self.config.num_distractors
        self.max_episode_steps = self.config.max_episode_steps
        self._urdf = decimated_g1_urdf(humanoid_triangles, mesh_cache_dir)
        self._scene_seed = scene_seed_for(self.split, 0)
        self.layout: Scene = make_scene(self.scene_family, self._scene_seed)
        self.spec_episode: EpisodeSpec | None = None
        kwargs.setdefault("obs_mode", "rgb+segmentation")
        kwargs.setdefault("reward_mode", "none")
        kwargs.setdefault("sim_backend", "physx_cpu")
        kwargs.setdefault("render_backend", "cpu" if not torch.cuda.is_available() else "gpu")
        super().__init__(*args, robot_uids="none", **kwargs)
        high = self.robot_config.action_high
        self.single_action_space = gym.spaces.Box(-high, high, dtype=np.float32)
        self._orig_single_action_space = self.single_action_space
        self.action_space = gym.spaces.Box(-high[None], high[None], dtype=np.float32)

    # ------------------------------------------------------------------ simulator set-up
    @property
    def _default_sim_config(self):
        # Nothing is simulated dynamically (every body is kinematic): one physics step per control.
        hz = max(1, int(round(1.0 / self.robot_config.dt)))
        return SimConfig(sim_freq=hz, control_freq=hz, spacing=50)

    @property
    def _default_sensor_configs(self):
        c = self.robot_config
        pitch = c.camera_pitch
        pose = sapien.Pose([0.0, 0.0, c.camera_height], [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
        return [CameraConfig("ego", pose, self.image_size, self.image_size, fov=c.fov, near=0.05, far=40.0,
                             mount=self.rig)]

    @property
    def _default_human_render_camera_configs(self):
        return []

    def _load_scene(self, options: dict):
        layout = self.layout
        scene = self.scene
        x0, y0, x1, y1 = layout.bounds
        cx, cy, w, h = (x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0
        self._add_box("floor", (cx, cy, -0.05), (w / 2 + 1, h / 2 + 1, 0.05), 0.0, layout.floor_rgb)
        self._add_box("ceiling", (cx, cy, WALL_HEIGHT + 0.05), (w / 2 + 1, h / 2 + 1, 0.05), 0.0, layout.ceiling_rgb)
        for i, prop in enumerate(layout.props):
            shape = prop.shape
            if isinstance(shape, Box):
                self._add_box(f"{prop.kind}_{i}", (*shape.center, shape.height / 2), (*shape.half_size, shape.height / 2),
                              shape.yaw, prop.rgb)
            else:
                builder = scene.create_actor_builder()
                builder.add_cylinder_visual(radius=shape.radius, half_length=shape.height / 2,
                                            material=sapien.render.RenderMaterial(base_color=[*prop.rgb, 1.0]))
                # ManiSkill cylinders lie along x: stand them up
                builder.initial_pose = sapien.Pose([*shape.center, shape.height / 2], [math.sqrt(0.5), 0, math.sqrt(0.5), 0])
                builder.build_static(name=f"{prop.kind}_{i}")
        # per-episode occluders of the occlusion protocols (kinematic, parked when unused)
        self.occluder_actors = {}
        for name, half in OCCLUDERS.items():
            builder = scene.create_actor_builder()
            builder.add_box_visual(half_size=[*half, OCCLUDER_HEIGHT / 2],
                                   material=sapien.render.RenderMaterial(base_color=[0.55, 0.52, 0.5, 1.0]))
            builder.initial_pose = _PARKED
            self.occluder_actors[name] = builder.build_kinematic(name=name)
        builder = scene.create_actor_builder()
        builder.initial_pose = sapien.Pose()
        self.rig = builder.build_kinematic(name="camera_rig")
        grey = (0.6, 0.6, 0.6)
        self.humans = [Humanoid(scene, self._urdf, f"human_{i}", grey, grey)
                       for i in range(1 + self.num_distractors)]
        self._human_ids = [np.asarray(h.segmentation_ids) for h in self.humans]

    def _add_box(self, name, centre, half, yaw, rgb):
        builder = self.scene.create_actor_builder()
        builder.add_box_visual(half_size=list(half), material=sapien.render.RenderMaterial(base_color=[*rgb, 1.0]))
        builder.initial_pose = sapien.Pose(list(centre), [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        builder.build_static(name=name)

    def _load_lighting(self, options: dict):
        s = self.layout.light
        self.scene.set_ambient_light([0.45 * s] * 3)
        self.scene.add_directional_light([0.3, 0.5, -1.0], [0.7 * s] * 3, shadow=False)
        self.scene.add_directional_light([-0.4, -0.2, -1.0], [0.3 * s] * 3, shadow=False)

    # ------------------------------------------------------------------ episodes
    def reset(self, seed=None, options=None):
        options = dict(options or {})
        if seed is None:
            seed = int(np.random.SeedSequence().entropy % (2**31))
        seed = int(seed if np.isscalar(seed) else seed[0])
        if "scene_seed" in options:
            candidates = [int(options.pop("scene_seed"))]
            if candidates[0] not in SPLITS[self.split]:
                raise ValueError(f"scene_seed {candidates[0]} is not in the {self.split} split {SPLITS[self.split]}")
        else:
            # A protocol whose maneuver does not fit the seed's scene uses the next scene that fits.
            seeds = SPLITS[self.split]
            first = seeds.index(scene_seed_for(self.split, seed))
            candidates = [seeds[(first + k) % len(seeds)] for k in range(len(seeds))]
        for scene_seed in candidates:
            layout = self.layout if scene_seed == self._scene_seed else make_scene(self.scene_family, scene_seed)
            generator = EpisodeGenerator(layout, self.robot_config, self.max_episode_steps, self.num_distractors)
            try:
                spec = generator.generate(self.protocol, seed)
                break
            except EpisodeGenerationError:
                continue
        else:
            raise EpisodeGenerationError(f"no {self.split} scene of {self.scene_family} fits protocol {self.protocol}")
        if scene_seed != self._scene_seed:
            self._scene_seed, self.layout = scene_seed, layout
            options["reconfigure"] = True
        self._task_seed, self._next_spec = seed, spec
        return super().reset(seed=seed, options=options)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        self.spec_episode = spec = self._next_spec
        for name, actor in self.occluder_actors.items():
            box = spec.occluders.get(name)
            actor.set_pose(_PARKED if box is None else sapien.Pose(
                [*box.center, OCCLUDER_HEIGHT / 2], [math.cos(box.yaw / 2), 0, 0, math.sin(box.yaw / 2)]))
        for human, track in zip(self.humans, [spec.target] + spec.distractors):
            human.set_colors(track.shirt_rgb, track.trouser_rgb)
        self._events = np.array([[s, e] for _, s, e in spec.events], dtype=np.int64).reshape(-1, 2)
        self.world = spec.world(self.layout, self.robot_config, *self.expert_noise)
        self._place_actors()

    def human_positions(self) -> np.ndarray:
        """Current positions [N, 2] of the humans (target first)."""
        return self.world.human_positions()

    def hold_humans(self, held: bool = True) -> None:
        """Hold every human still (``held``) or let them walk on, until the next ``reset``, which
        lets them walk. Not part of :meth:`get_state_dict`: restoring a state keeps the setting."""
        self.world.humans_held = bool(held)

    def _place_actors(self):
        world = self.world
        for human, xy, yaw, s in zip(self.humans, world.human_positions(), world.human_yaw, world.human_progress):
            human.place(xy, float(yaw), float(2 * np.pi * s / STRIDE))
        x, y, yaw = world.robot_pose
        self.rig.set_pose(sapien.Pose([x, y, 0.0], [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]))

    # ------------------------------------------------------------------ stepping
    def _step_action(self, action):
        if action is None:
            raise ValueError("CSTWM-Track-v0 needs an action of shape [3] or [1, 3]")
        a = action.detach().cpu().numpy() if isinstance(action, torch.Tensor) else np.asarray(action)
        a = a.astype(np.float64)
        if a.shape == (1, 3):
            a = a[0]
        if a.shape != (3,):
            raise ValueError(f"action must have shape [3] or [1, 3] = (vx, vy, omega), got {a.shape}")
        if self.world.step_count >= self.max_episode_steps:
            raise RuntimeError("episode is over (max_episode_steps reached): call reset()")
        executed = self.world.step(a)
        self._place_actors()
        return torch.as_tensor(executed, dtype=torch.float32)[None]

    def step(self, action):
        obs, reward, terminated, _, info = super().step(action)
        truncated = torch.tensor([self.world.step_count >= self.max_episode_steps and not bool(terminated[0])])
        return obs, reward, terminated, truncated, info

    # ------------------------------------------------------------------ measurements
    def evaluate(self) -> dict:
        """Render the view and compute every privileged value of the current step (cached for get_obs)."""
        sensor = self._get_obs_sensor_data()["ego"]
        self._rgb = sensor["rgb"]  # [1, S, S, 3] uint8
        seg = sensor["segmentation"][0, ..., 0].cpu().numpy()
        reading = read_evidence(seg, self._human_ids)
        world = self.world
        t = world.step_count
        distance, bearing = world.target_distance_bearing()
        lost = world.lost_steps > _THRESHOLDS.lost_steps
        in_event = bool(np.any((self._events[:, 0] <= t) & (t <= self._events[:, 1]))) if len(self._events) else False
        self._last_reading = reading
        f = torch.float32
        return {
            "fail": torch.tensor([world.contact or lost]),
            "lost": torch.tensor([lost]),
            "contact": torch.tensor([world.contact]),
            "distance": torch.tensor([distance], dtype=f),
            "bearing": torch.tensor([bearing], dtype=f),
            "distance_collision": torch.tensor([distance < _THRESHOLDS.collision_distance]),
            "target_pixel_fraction": torch.tensor([reading["pixel_fraction"][0]], dtype=f),
            "distractor_pixel_fraction": torch.tensor(reading["pixel_fraction"][1:][None], dtype=f),
            "evidence_any": torch.tensor(reading["evidence_any"][None], dtype=f),
            "box_any": torch.tensor(reading["box_any"][None], dtype=f),
            "evidence_target": torch.tensor(reading["evidence"][0][None], dtype=f),
            "box_target": torch.tensor(reading["box"][0][None], dtype=f),
            "action_limited": torch.tensor([world.action_limited]),
            "lost_steps": torch.tensor([world.lost_steps]),
            "target_finished": torch.tensor([world.target_finished()]),
            "in_event": torch.tensor([in_event]),
            "event_windows": torch.tensor(self._events[None]),
            "expert_action": torch.tensor(world.expert_action()[None], dtype=f),
            "scene_seed": torch.tensor([self._scene_seed]),
            "episode_seed": torch.tensor([self._task_seed]),
        }

    def get_obs(self, info=None, unflattened: bool = False):
        if info is None:
            info = self.get_info()
        odom = relative_pose(self.spec_episode.robot_start, self.world.robot_pose)
        return {
            "rgb": self._rgb.clone(),
            "pose": torch.tensor(odom[None], dtype=torch.float32),
            "prev_action": torch.tensor(self.world.prev_action[None], dtype=torch.float32),
        }

    def compute_dense_reward(self, obs, action, info):
        return torch.zeros(1)

    # ------------------------------------------------------------------ state
    def get_state_dict(self) -> dict:
        """Simulator state plus every task variable (numpy copies), enough for a bit-exact replay."""
        state = dict(sim=self.scene.get_sim_state())
        state["task"] = {"scene_seed": self._scene_seed, "episode_seed": self._task_seed, **self.world.state()}
        return state

    def set_state_dict(self, state: dict, env_idx=None):
        """Restore a state from :meth:`get_state_dict` of the same episode (same ``reset`` seed)."""
        task = state["task"]
        if (task["scene_seed"], task["episode_seed"]) != (self._scene_seed, self._task_seed):
            raise ValueError(f"state belongs to scene {task['scene_seed']} / episode seed {task['episode_seed']}; "
                             f"call reset(seed={task['episode_seed']}) first")
        self.scene.set_sim_state(state["sim"])
        self._elapsed_steps[:] = int(task["step"])  # ManiSkill's own step counter (info["elapsed_steps"])
        self.world.load(task)
        self._place_actors()
