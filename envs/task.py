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
change <= delta_max) and flags any limiting in ``info["action_limited"]``; a NaN, infinite,
mis-shaped or non-real (complex, bool, string, object) action raises (:func:`check_action`).
A move whose robot disc would overlap an obstacle or a human is blocked and flagged as
``info["contact"]``; the rotation is executed, and the task option ``contact`` says what of
the translation is: ``"slide"`` (the default; EVT-Bench's semantics, Habitat's navmesh
sliding: the part along the obstacle or person, and the episode goes on; the target is no
obstacle there, see below; :meth:`~cstwm_envs.world.PlanarWorld.step`) or ``"stop"`` (the
strict setting: none of it, and the episode ends).

Privileged values, in ``info`` only (labels, metrics and the expert): ``distance`` and
``bearing`` of the target in the robot frame, ``target_pixel_fraction``,
``distractor_pixel_fraction``, the evidence labels ``evidence_any`` / ``box_any`` (top
humanoid box, as a "humanoid" prompt gives) and ``evidence_target`` / ``box_target``
(see :mod:`cstwm_envs.evidence`), ``contact``, ``distance_collision`` (< 0.5 m), ``clearance`` (the
robot disc's signed distance to the nearest obstacle or person, m:
:meth:`~cstwm_envs.world.PlanarWorld.clearance`),
``ended_by_collision`` (this step ends the episode by the contact mode's collision rule, below),
``lost_steps``, ``target_finished``, the protocol ``event_windows`` [E, 2] and
``in_event``.

Episodes end (``terminated``) by collision, or when the target has been beyond 4 m for more
than 20 consecutive steps (lost). Collision is the contact mode's: in ``"stop"`` a blocked move
(``contact``), in ``"slide"`` the robot within 0.5 m of the target (``distance_collision``,
EVT-Bench's CR; contact neither ends nor names the end there); either way
``info["ended_by_collision"]`` says so, and ``info["fail"]`` is it or lost. (A robot disc and a
person's touch at exactly 0.5 m, so in ``"slide"`` the target does not block: a move toward it is
executed and ends the episode when it lands within 0.5 m.) Episodes are ``truncated`` at
``max_episode_steps``, the task's own option: ``gym.make(ENV_ID, max_episode_steps=n)`` hands
``n`` to the task (gymnasium takes that keyword for its ``TimeLimit``; :class:`TaskStepLimit`,
the wrapper this id is registered with, moves it to the task and removes that ``TimeLimit``),
so the episode is generated for ``n`` steps and ``n`` is checked by :class:`TaskConfig`.

Seeding: ``reset(seed=s)`` picks the scene ``SPLITS[split][s % n]`` of the family and
generates the episode from ``s`` (a protocol maneuver that does not fit that scene moves
to the next scene of the split, deterministically; ``options={"scene_seed": k}`` pins
the scene); everything after is deterministic. Seeds are integers in [0, 2**32 - 1]
(:func:`check_seed`); the reset options are :data:`RESET_OPTIONS`, anything else raises.
The scene is rebuilt (ManiSkill reconfiguration) only when it changes. ``get_state_dict`` /
``set_state_dict`` cover the simulator and every task variable, so a restored state
replays bit-identically; ``set_state_dict`` checks the whole state before it writes anything.
"""

from __future__ import annotations

import difflib
import inspect
import math
from collections.abc import Mapping
from dataclasses import fields, replace

import gymnasium as gym
import numpy as np
import sapien
import torch
from gymnasium.envs.registration import WrapperSpec
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.types import SimConfig

from cstwm_envs import metrics as metrics_lib
from cstwm_envs.config import ACTION_FORMAT, ENV_ID, SEED_MAX, TaskConfig, check_action, check_seed  # noqa: F401
from cstwm_envs.evidence import read_evidence
from cstwm_envs.geometry import Box
from cstwm_envs.humanoid import Humanoid, decimated_g1_urdf
from cstwm_envs.policies import ExplorationNoise
from cstwm_envs.protocols import (OCCLUDER_HEIGHT, OCCLUDERS, PROTOCOLS, STRIDE, EpisodeGenerationError,
                                  EpisodeGenerator, EpisodeSpec)
from cstwm_envs.robot import RobotConfig, relative_pose
from cstwm_envs.scenes import FAMILIES, SPLITS, WALL_HEIGHT, Scene, make_scene, scene_seed_for
from cstwm_envs.world import CONTACT_MODES

_PARKED = sapien.Pose([0.0, 0.0, -20.0])  # unused occluders wait below the floor, out of every view
_THRESHOLDS = metrics_lib.MetricThresholds()
RESET_OPTIONS = ("scene_seed", "reconfigure", "env_idx")  # the task's and ManiSkill's BaseEnv.reset's


_BASE_ENV_OPTIONS = tuple(name for name in inspect.signature(BaseEnv.__init__).parameters
                          if name not in ("self", "robot_uids"))  # robot_uids: the task sets it ("none")
_OWN_OPTIONS = ("config", "robot", "expert_noise_std", "expert_burst_prob", "expert_raw_bursts", "expert_walk_prob", "humanoid_triangles",
                "mesh_cache_dir")


def generate_episode(config: TaskConfig, robot: RobotConfig, seed: int, scene_seed: int | None = None,
                     scenes: dict | None = None) -> tuple[int, "Scene", EpisodeSpec]:
    """The episode of ``seed`` under the task options ``config``: (its scene seed, the scene, its
    :class:`~cstwm_envs.protocols.EpisodeSpec`), what :meth:`TrackingEnv.reset` starts, without a simulator.

    The scene is ``scene_seed`` (of the split) or, by default, the seed's scene of the split; a protocol
    whose maneuver does not fit a scene uses the next scene of the split that fits. ``scenes`` maps scene
    seeds to scenes already built (reused instead of rebuilt).

    Raises:
        ValueError: ``scene_seed`` is not in the split. EpisodeGenerationError: no scene of the split fits.
    """
    seeds = SPLITS[config.split]
    if scene_seed is not None:
        if scene_seed not in seeds:
            raise ValueError(f"scene_seed {scene_seed} is not in the {config.split} split {seeds}")
        candidates = [scene_seed]
    else:
        first = seeds.index(scene_seed_for(config.split, seed))
        candidates = [seeds[(first + k) % len(seeds)] for k in range(len(seeds))]
    scenes = scenes or {}
    for scene_seed in candidates:
        layout = scenes[scene_seed] if scene_seed in scenes else make_scene(config.scene_family, scene_seed)
        generator = EpisodeGenerator(layout, robot, config.max_episode_steps, config.num_distractors)
        try:
            return scene_seed, layout, generator.generate(config.protocol, seed)
        except EpisodeGenerationError:
            continue
    raise EpisodeGenerationError(f"no {config.split} scene of {config.scene_family} fits protocol {config.protocol}")


def _check_base_env_options(options: dict) -> None:
    """Refuse keyword options that neither :class:`TaskConfig`, :class:`TrackingEnv` nor ManiSkill's
    ``BaseEnv`` take (``options``: what is left after the task's own), and ``num_envs`` other than 1."""
    unknown = [k for k in options if k not in _BASE_ENV_OPTIONS]
    if unknown:
        valid = [f.name for f in fields(TaskConfig)] + list(_OWN_OPTIONS) + list(_BASE_ENV_OPTIONS)
        hints = [f"{k!r} (did you mean {close[0]!r}?)" if (close := difflib.get_close_matches(str(k), valid, n=1))
                 else repr(k) for k in unknown]
        raise TypeError(f"{ENV_ID} got unknown option(s) {', '.join(hints)}; it takes the TaskConfig fields "
                        f"{[f.name for f in fields(TaskConfig)]}, its own {list(_OWN_OPTIONS)} and ManiSkill "
                        f"BaseEnv's {list(_BASE_ENV_OPTIONS)}")
    num_envs = options.get("num_envs", 1)
    if isinstance(num_envs, bool) or num_envs != 1:
        raise ValueError(f"{ENV_ID} runs one simulator per process: num_envs must be 1, got {num_envs!r}")


def _check_env_idx(env_idx) -> None:
    """ManiSkill's ``env_idx`` (which parallel envs): this task has one, so only [0] (or 0)."""
    try:
        idx = np.asarray(env_idx.cpu() if isinstance(env_idx, torch.Tensor) else env_idx)
    except (TypeError, ValueError):
        idx = None
    if idx is None or idx.dtype.kind not in "iu" or idx.reshape(-1).tolist() != [0]:
        raise ValueError(f"env_idx must select the single env of {ENV_ID}, [0]; got {env_idx!r}")


@register_env(ENV_ID, max_episode_steps=None)
class TrackingEnv(BaseEnv):
    """The tracking task. Keyword options (all validated; any other keyword raises a TypeError
    naming it and the valid ones):

    Args:
        config: the task's :class:`TaskConfig`; its fields can also be given one by one as
            keyword options (``scene_family=``, ``split=``, ``protocol=``, ``image_size=``,
            ``num_distractors=``, ``max_episode_steps=``, ``contact=``), which replace the config's.
            ``gym.make``'s own ``max_episode_steps=`` reaches the task too (:class:`TaskStepLimit`).
        robot: a :class:`RobotConfig` or a dict of its fields (v_max, omega_max, delta_max, dt, ...).
        expert_noise_std, expert_burst_prob: exploration noise of the privileged expert's
            command ``info["expert_action"]`` (see :mod:`cstwm_envs.policies`); 0 (default)
            for the noise-free reference, e.g. 0.2 / 0.05 for logging.
        expert_raw_bursts: the expert's bursts run past its keep-away and braking rules, into walls,
            furniture and people (near-contact data; :class:`~cstwm_envs.policies.ExplorationNoise`).
        expert_walk_prob: per-step probability of a random-walk segment of the expert's command (actions
            drawn independently of the target; :class:`~cstwm_envs.policies.ExplorationNoise`); 0 (default): none.
        humanoid_triangles: requested triangle budget of each decimated G1 (see :mod:`cstwm_envs.humanoid`).
        mesh_cache_dir: where decimated meshes are cached (default ``~/.cache/cstwm_torchrl``).
        **kwargs: ManiSkill's ``BaseEnv`` options (``obs_mode``, ``sim_backend``, ``render_backend``, ...;
            ``num_envs`` must be 1: one simulator per process).

    Raises:
        TypeError: an unknown keyword option, or ``config`` / ``robot`` of the wrong type.
        ValueError: an option's value (:class:`TaskConfig`, :class:`RobotConfig`, the expert noise).

    Example:
        >>> import gymnasium as gym, cstwm_envs
        >>> env = gym.make("CSTWM-Track-v0", scene_family="hall", protocol="standard")
        >>> obs, info = env.reset(seed=0)
        >>> obs["rgb"].shape
        torch.Size([1, 64, 64, 3])
    """

    SUPPORTED_OBS_MODES = ("rgb+segmentation",)
    SUPPORTED_REWARD_MODES = ("none",)

    def __init__(self, config: TaskConfig | None = None, robot: RobotConfig | dict | None = None,
                 expert_noise_std: float = 0.0, expert_burst_prob: float = 0.0, expert_raw_bursts: bool = False,
                 expert_walk_prob: float = 0.0, humanoid_triangles: int = 12000, mesh_cache_dir: str | None = None, **kwargs):
        self.config = TaskConfig.pop_from(kwargs, config)
        _check_base_env_options(kwargs)
        if not (robot is None or isinstance(robot, (RobotConfig, Mapping))):
            raise TypeError(f"robot must be a RobotConfig or a dict of its fields, got {type(robot).__name__}")
        self.robot_config = robot if isinstance(robot, RobotConfig) else RobotConfig(**(robot or {}))
        ExplorationNoise(self.robot_config.action_high, expert_noise_std, expert_burst_prob,
                         raw_bursts=expert_raw_bursts, walk_prob=expert_walk_prob)  # validates now
        self.expert_noise = (float(expert_noise_std), float(expert_burst_prob), bool(expert_raw_bursts),
                             float(expert_walk_prob))
        self.scene_family, self.split, self.protocol = self.config.scene_family, self.config.split, self.config.protocol
        self.image_size, self.num_distractors = self.config.image_size, self.config.num_distractors
        self.max_episode_steps = self.config.max_episode_steps
        self.contact = self.config.contact
        self._urdf = decimated_g1_urdf(humanoid_triangles, mesh_cache_dir)
        self._scene_seed = scene_seed_for(self.split, 0)
        self.layout: Scene = make_scene(self.scene_family, self._scene_seed)
        self.spec_episode: EpisodeSpec | None = None
        kwargs.setdefault("obs_mode", "rgb+segmentation")
        kwargs.setdefault("reward_mode", "none")
        kwargs.setdefault("sim_backend", "physx_cpu")
        kwargs.setdefault("render_backend", "cpu" if not torch.cuda.is_available() else "gpu")
        super().__init__(robot_uids="none", **kwargs)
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
        """Start the episode of ``seed`` (see the module docstring).

        Args:
            seed: the episode seed, an integer in [0, 2**32 - 1] (:func:`check_seed`; a list of one
                such seed too, as ManiSkill passes); None draws a fresh one.
            options: a dict of :data:`RESET_OPTIONS`: ``scene_seed`` (pins the scene: a seed of the
                split's :data:`~cstwm_envs.scenes.SPLITS`), ManiSkill's ``reconfigure`` (a bool;
                rebuild the scene) and ``env_idx`` (which envs: only the single env [0]).

        Raises:
            TypeError: a seed or an option of the wrong type.
            ValueError: a seed out of range, an unknown option key, a ``scene_seed`` not in the split.
        """
        options = self._check_reset_options(options)
        if seed is None:
            seed = int(np.random.SeedSequence().entropy % (2**31))
        elif isinstance(seed, (list, tuple)) or (isinstance(seed, (np.ndarray, torch.Tensor)) and seed.ndim > 0):
            if len(seed) != 1:
                raise ValueError(f"{ENV_ID} runs one env: a seed list must hold exactly one seed, got {len(seed)}")
            seed = seed[0]
        seed = check_seed(seed)
        scene_seed = None
        if "scene_seed" in options:
            scene_seed = check_seed(options.pop("scene_seed"), "options['scene_seed']")
        scene_seed, layout, spec = generate_episode(self.config, self.robot_config, seed, scene_seed,
                                                    {self._scene_seed: self.layout})
        if scene_seed != self._scene_seed:
            self._scene_seed, self.layout = scene_seed, layout
            options["reconfigure"] = True
        self._task_seed, self._next_spec = seed, spec
        return super().reset(seed=seed, options=options)

    @staticmethod
    def _check_reset_options(options) -> dict:
        """A copy of the reset ``options`` after checking their keys and values."""
        if options is None:
            return {}
        if not isinstance(options, Mapping):
            raise TypeError(f"reset options must be a dict (keys {list(RESET_OPTIONS)}) or None, "
                            f"got {type(options).__name__}")
        options = dict(options)
        unknown = [k for k in options if k not in RESET_OPTIONS]
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; {ENV_ID} takes {list(RESET_OPTIONS)}")
        if "reconfigure" in options and not isinstance(options["reconfigure"], (bool, np.bool_)):
            raise TypeError(f"options['reconfigure'] must be a bool, got {options['reconfigure']!r}")
        if "env_idx" in options:
            _check_env_idx(options["env_idx"])
        return options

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
        self.world.contact_mode = self.contact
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
        a = check_action(action)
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
        distance_collision = distance < _THRESHOLDS.collision_distance  # EVT-Bench's CR rule, 0.5 m
        collision = world.contact if self.contact == "stop" else distance_collision
        self._last_reading = reading
        f = torch.float32
        return {
            "fail": torch.tensor([collision or lost]),
            "lost": torch.tensor([lost]),
            "contact": torch.tensor([world.contact]),
            "ended_by_collision": torch.tensor([collision]),
            "distance": torch.tensor([distance], dtype=f),
            "bearing": torch.tensor([bearing], dtype=f),
            "distance_collision": torch.tensor([distance_collision]),
            "clearance": torch.tensor([world.clearance()], dtype=f),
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
            "exploring": torch.tensor([world.noise is not None and world.noise.exploring]),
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

    def _set_max_episode_steps(self, steps) -> None:
        """Apply ``gym.make``'s ``max_episode_steps`` (:class:`TaskStepLimit`), checked by :class:`TaskConfig`;
        the next ``reset`` generates its episode for that many steps."""
        self.config = replace(self.config, max_episode_steps=steps)
        self.max_episode_steps = self.config.max_episode_steps

    # ------------------------------------------------------------------ state
    def get_state_dict(self) -> dict:
        """Simulator state plus every task variable (numpy copies), enough for a bit-exact replay.

        ``task`` holds the episode's identity and the world's state
        (:meth:`~cstwm_envs.world.PlanarWorld.state`); ``sim`` the simulator's. The identity is
        numbers only (ManiSkill turns a task's state into tensors): ``scene_family_id`` and
        ``protocol_id`` (indices into :data:`~cstwm_envs.scenes.FAMILIES` and
        :data:`~cstwm_envs.protocols.PROTOCOLS`), ``num_humans`` (target + distractors),
        ``max_episode_steps``, ``contact_id`` (index into :data:`~cstwm_envs.world.CONTACT_MODES`),
        ``scene_seed``, ``episode_seed``.
        """
        state = dict(sim=self.scene.get_sim_state())
        state["task"] = {**self._identity(), "scene_seed": self._scene_seed, "episode_seed": self._task_seed,
                         **self.world.state()}
        return state

    def _identity(self) -> dict:
        """What, besides the seeds, makes the episode of a state: the task options it is generated from,
        and the contact mode it is stepped under (a slide-mode state may carry a contact that a
        stop-mode episode would have ended at)."""
        return {"scene_family_id": FAMILIES.index(self.scene_family), "protocol_id": PROTOCOLS.index(self.protocol),
                "num_humans": 1 + self.num_distractors, "max_episode_steps": self.max_episode_steps,
                "contact_id": CONTACT_MODES.index(self.contact)}

    def set_state_dict(self, state: dict, env_idx=None):
        """Restore a state from :meth:`get_state_dict` of the same episode (same ``reset`` seed).

        The whole state is checked first (:meth:`check_state_dict`); when that raises, nothing of the
        env has changed.

        Args:
            state: a :meth:`get_state_dict` (states without the identity keys that this version adds,
                ``scene_family_id``, ``protocol_id``, ``num_humans``, ``max_episode_steps`` and
                ``contact_id``, load too).
            env_idx: ManiSkill's; only the single env, None or [0].
        """
        if env_idx is not None:
            _check_env_idx(env_idx)
        sim, task = self.check_state_dict(state)
        self.scene.set_sim_state(sim)
        self._elapsed_steps[:] = int(task["step"])  # ManiSkill's own step counter (info["elapsed_steps"])
        self.world.load(task)
        self._place_actors()

    def check_state_dict(self, state) -> tuple[dict, dict]:
        """Check that ``state`` can be restored here, writing nothing; returns its simulator part (as
        tensors of the scene's dtypes and device) and its task part.

        Checks: ``sim`` and ``task`` parts; the episode's identity (scene family, protocol, number of
        humans, step limit, contact mode, scene and episode seed) is this env's; the world's state is whole, of the
        right shapes and finite (:meth:`~cstwm_envs.world.PlanarWorld.check_state`), its step within
        ``max_episode_steps``; the simulator state has the actors and articulations of
        ``scene.get_sim_state()`` with the same tensor shapes, finite.

        Raises:
            TypeError: a part that is not a dict, a tensor of a non-real dtype.
            ValueError: a missing key, a state of another episode / protocol / distractor count, a
                wrong shape or a non-finite value.
        """
        if not isinstance(state, Mapping):
            raise TypeError(f"state must be a dict from get_state_dict() (keys 'sim', 'task'), "
                            f"got {type(state).__name__}")
        missing = [k for k in ("sim", "task") if k not in state]
        if missing:
            raise ValueError(f"state lacks {missing}: a get_state_dict() state has 'sim' and 'task'")
        task, sim = state["task"], state["sim"]
        if not isinstance(task, Mapping):
            raise TypeError(f"state['task'] must be a dict, got {type(task).__name__}")
        missing = [k for k in ("scene_seed", "episode_seed") if k not in task]
        if missing:
            raise ValueError(f"state['task'] lacks {missing}")
        names = {"scene_family_id": FAMILIES, "protocol_id": PROTOCOLS, "contact_id": CONTACT_MODES}
        for key, value in self._identity().items():
            given = np.asarray(task[key]).tolist() if key in task else value  # older states lack these keys
            if given != value:
                if key in names:
                    known = names[key]
                    given_name = known[given] if isinstance(given, int) and 0 <= given < len(known) else given
                    raise ValueError(f"state is of another task: its {key[:-3]} is {given_name!r}, this env's is "
                                     f"{known[value]!r}")
                what = {"num_humans": "number of humans (target + distractors)"}.get(key, key)
                raise ValueError(f"state is of another task: its {key} is {given!r}, this env's {what} is {value!r}")
        if (task["scene_seed"], task["episode_seed"]) != (self._scene_seed, self._task_seed):
            raise ValueError(f"state belongs to scene {task['scene_seed']} / episode seed {task['episode_seed']}; "
                             f"call reset(seed={task['episode_seed']}) first")
        self.world.check_state(task)
        if int(task["step"]) > self.max_episode_steps:
            raise ValueError(f"state step {int(task['step'])} is beyond max_episode_steps {self.max_episode_steps}")
        return self._check_sim_state(sim), task

    def _check_sim_state(self, sim) -> dict:
        """``sim`` against ``scene.get_sim_state()``: the same parts, names and tensor shapes, finite."""
        current = self.scene.get_sim_state()
        if not isinstance(sim, Mapping):
            raise TypeError(f"state['sim'] must be a dict (scene.get_sim_state()), got {type(sim).__name__}")
        if set(sim) != set(current):
            raise ValueError(f"state['sim'] has parts {sorted(map(str, sim))}, this scene's has {sorted(current)}")
        checked = {}
        for part, reference in current.items():
            given = sim[part]
            if not isinstance(given, Mapping):
                raise TypeError(f"state['sim'][{part!r}] must be a dict, got {type(given).__name__}")
            missing = sorted(set(reference) - set(given))
            extra = sorted(map(str, set(given) - set(reference)))
            if missing or extra:
                raise ValueError(f"state['sim'][{part!r}] does not match this scene: missing {missing}, "
                                 f"unknown {extra} (a state of another scene or distractor count?)")
            checked[part] = {}
            for name, ref in reference.items():
                where = f"state['sim'][{part!r}][{name!r}]"
                try:
                    value = torch.as_tensor(given[name])
                except (TypeError, ValueError, RuntimeError) as error:
                    raise TypeError(f"{where} must be a tensor of shape {tuple(ref.shape)}, got "
                                    f"{type(given[name]).__name__} ({error})") from None
                if value.dtype.is_complex or value.dtype == torch.bool:
                    raise TypeError(f"{where} must be real numbers, got dtype {value.dtype}")
                if tuple(value.shape) != tuple(ref.shape):
                    raise ValueError(f"{where} must have shape {tuple(ref.shape)}, got {tuple(value.shape)}")
                if not bool(torch.isfinite(value).all()):
                    raise ValueError(f"{where} must be finite, got {value}")
                checked[part][name] = value.to(device=ref.device, dtype=ref.dtype)
        return checked


class TaskStepLimit(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The wrapper ``gym.make("CSTWM-Track-v0")`` puts around the task (in place of ManiSkill's
    time limit): it hands ``gym.make``'s ``max_episode_steps`` to the task.

    ``gym.make`` takes ``max_episode_steps`` for itself and applies gymnasium's ``TimeLimit``
    with it just before the registered wrappers; this wrapper finds that ``TimeLimit``, removes
    it and sets the task's :attr:`TaskConfig.max_episode_steps` (checked there), so the task
    generates its episodes for that many steps and truncates them itself. The value also goes
    into the task's ``spec.kwargs``, so ``gym.make(env.spec)`` rebuilds the same task. Otherwise
    the wrapper passes everything through (``truncated`` is the task's).

    Args:
        env: the env ``gym.make`` built (the task under gymnasium's wrappers).

    Raises:
        ValueError: the step limit is refused by :class:`TaskConfig` (the env is closed).
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        limit, parent, inner = None, None, env
        while isinstance(inner, gym.Wrapper):
            if isinstance(inner, gym.wrappers.TimeLimit):
                limit = inner._max_episode_steps
                if parent is None:
                    env = inner.env
                else:
                    parent.env = inner.env
                break
            parent, inner = inner, inner.env
        gym.Wrapper.__init__(self, env)
        if limit is not None:
            task = env.unwrapped
            try:
                task._set_max_episode_steps(limit)
            except Exception:
                env.close()
                raise
            if task.spec is not None:
                task.spec = replace(task.spec, kwargs={**task.spec.kwargs, "max_episode_steps": limit})


# gym.make applies the registered wrappers after its TimeLimit: the task's in place of ManiSkill's
# (which would override the task's truncation, and by default never truncates).
gym.registry[ENV_ID] = replace(gym.registry[ENV_ID], max_episode_steps=None, additional_wrappers=(
    WrapperSpec("TaskStepLimit", f"{TaskStepLimit.__module__}:{TaskStepLimit.__name__}", {}),))
