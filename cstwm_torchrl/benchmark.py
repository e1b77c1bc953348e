"""The closed-loop benchmark: methods x protocols x scene families x episode seeds, one runner.

Every method is a TorchRL policy module (:func:`build_method`), evaluated by
:func:`run_episode` on the TorchRL env of :func:`~cstwm_torchrl.make_env` with
``env.rollout(..., break_when_any_done=True)``, the evaluation loop TorchRL's own trainers
use. A ``Collector`` is not used here: it keeps stepping into the next episode after a
``done`` within its batch, and on the planner (about a second per step on 2 cores) those
discarded frames cost more than the episodes kept.

Methods (:class:`MethodSpec`, written ``name[=checkpoint[+latent_head]][@budget]``):

==================  ===========================================================================
``cst-wm``          CST-WM + CEM (:class:`~cstwm_torchrl.mpc.MPCPolicy`), the shipped ``cpu`` checkpoint
``NAME=DIR``        the same planner on another transition checkpoint (NWM, an ablation, a seed)
``NAME=DIR+HEAD``   the same, the imagined evidence read by a separately trained latent head
``sim-cem``         the same CEM and objective on the simulator itself (privileged: the planners' ceiling,
                    :mod:`~cstwm_torchrl.simulator_planner`)
``pid``             the PID tracker on the learned detector (:class:`~cstwm_envs.policies.PIDPolicy`)
``bc``              the behaviour-cloned reactive CNN (:mod:`cstwm_torchrl.reactive`)
``expert``          the privileged expert (upper bound; reads the simulator state)
``random``          uniform actions in the velocity box (lower bound)
==================  ===========================================================================

``@budget`` picks the planner budget of a planner (default ``cpu``), e.g.
``cst-wm@robot``; the budgets of one transition give the re-acquisition-against-compute curve,
compared on the recovery episodes every budget ran (:func:`compute_curves`). Labels
``NAME.seedK`` are training seeds of ``NAME``: the report adds their spread on the episodes
every seed ran (:func:`seed_spread`). Each record names the scene families its learned part
was trained on (:func:`method_train_families`), so a checkpoint trained on one family and
run on the other is reported as transfer (the paper's EVT-Bench -> Habitat column).

Each record also names the weights it came from (:func:`method_weights`: a digest per checkpoint
the method loads), and ``config.json`` keeps them per label: a checkpoint retrained at the same path
is refused under a label that has episodes of the old weights, instead of pooling with them.

Layout of a benchmark directory (resumable: an episode whose record exists is not rerun)::

    OUT/config.json                                      the BenchmarkConfig, the weights of each label
    OUT/episodes/METHOD/FAMILY-SPLIT-PROTOCOL/seed_0003.json   one record per episode
    OUT/episodes/METHOD/FAMILY-SPLIT-PROTOCOL/seed_0003.states.safetensors   a planner's inputs per step
    OUT/videos/METHOD/FAMILY-SPLIT-PROTOCOL/seed_0000.mp4      the first ``videos`` of a cell
    OUT/report.json, OUT/report.md, OUT/*.png            :func:`write_report`

Example:
    >>> config = BenchmarkConfig(methods=["pid", "random"], protocols=["standard"], families=["hall"],
    ...                          split="val", episodes=2, max_steps=40)
    >>> run_benchmark(config, "results/bench_smoke")
    >>> report = write_report("results/bench_smoke")
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from tqdm import tqdm

import cstwm_envs
from cstwm_envs import metrics

SHIPPED_WORLD_MODEL = Path(__file__).parent / "checkpoints" / "cstwm_cpu"
BUILTIN_METHODS = ("cst-wm", "sim-cem", "pid", "bc", "expert", "random")
RECOVERY_PROTOCOLS = ("short_occlusion", "long_occlusion", "out_of_view", "distractor_crossing")
# Columns of the tables; which paper table each one mirrors is said in the report.
MAIN_METRICS = ("SR", "TR", "CR_any", "F", "DRS", "ES")
RECOVERY_METRICS = ("Re-acq", "TTR", "Post-F", "Rec-ES")
ABLATION_METRICS = ("F", "DRS", "CR_any", "Re-acq")
SPREAD_METRICS = ("TR", "F", "CR_any", "Re-acq")
# settings added to BenchmarkConfig after directories were written without them: what those directories ran
SETTINGS_BEFORE_THEY_WERE_KEPT = {"rate_limit": "penalise"}
RATE_LIMIT_WORDS = {"project": "through the platform's rate limiter before scoring",
                    "penalise": "scored as drawn, with the A_valid penalty for breaking the rate limit"}
SEED_SUFFIX = ".seed"  # "cst-wm.seed1=DIR": another training seed of cst-wm (the report's spread over seeds)


@dataclass(frozen=True)
class MethodSpec:
    """One method of the benchmark, parsed from ``name[=checkpoint[+latent_head]][@budget]``.

    Args:
        name: a built-in method (:data:`BUILTIN_METHODS`) or, with ``checkpoint``, any
            label of a world-model method (letters, digits, ``-``, ``_``, ``.``).
        checkpoint: a transition checkpoint directory (planned with CEM like ``cst-wm``).
        budget: the planner budget of a world-model method (``cpu``, ``robot``, ``fast``, ``paper``).
        latent_head: a :class:`~cstwm_torchrl.latent_head.LatentEvidenceHead` directory: the planner
            reads the evidence of the imagined futures with it from the imagined latents
            (:class:`~cstwm_torchrl.world_model_env.LatentHeadEvidence`) instead of with the
            transition's own head. Such a method needs a name of its own (not a built-in one),
            so its records never mix with those of the same transition read by its head.

    Example:
        >>> MethodSpec.parse("nwm=runs/cpu_nwm/best@robot")
        MethodSpec(name='nwm', checkpoint='runs/cpu_nwm/best', budget='robot', latent_head=None)
        >>> MethodSpec.parse("cst-wm-lh=cstwm_torchrl/checkpoints/cstwm_cpu+runs/latent_head").latent_head
        'runs/latent_head'
    """

    name: str
    checkpoint: str | None = None
    budget: str = "cpu"
    latent_head: str | None = None

    def __post_init__(self):
        if not re.fullmatch(r"[A-Za-z0-9._-]+", self.name):
            raise ValueError(f"method name {self.name!r}: use letters, digits, '-', '_' or '.'")
        if self.latent_head is not None and (self.checkpoint is None or self.name in BUILTIN_METHODS):
            raise ValueError(f"a latent-head read-out is written NAME=CHECKPOINT+HEAD with a name of its own "
                             f"(not one of {list(BUILTIN_METHODS)}), got {str(self)!r}")
        if self.checkpoint is None and self.name not in BUILTIN_METHODS:
            raise ValueError(f"unknown method {self.name!r}: choose one of {list(BUILTIN_METHODS)} "
                             f"or give a world-model checkpoint as NAME=DIR")
        if self.checkpoint is not None and self.name in BUILTIN_METHODS and self.name != "cst-wm":
            raise ValueError(f"{self.name!r} is a built-in method without a checkpoint; name the world model otherwise")
        if self.budget != "cpu" and not self.plans:
            raise ValueError(f"method {self.name!r} does not plan; '@{self.budget}' applies to planners only")
        from cstwm_torchrl.planner import PlannerBudget

        PlannerBudget.preset(self.budget)  # an unknown budget fails here, before any episode runs

    @classmethod
    def parse(cls, text: str) -> "MethodSpec":
        rest, _, budget = text.partition("@")
        name, equals, checkpoint = rest.partition("=")
        if equals:
            checkpoint, plus, latent_head = checkpoint.partition("+")
        else:  # "name+head": no checkpoint, refused with its reason below
            name, plus, latent_head = name.partition("+")
        if plus and not latent_head:
            raise ValueError(f"{text!r}: '+' must be followed by a latent-head directory")
        return cls(name, checkpoint or None, budget or "cpu", latent_head or None)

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
    def label(self) -> str:
        """The directory and table name: ``name``, plus ``@budget`` for a non-default budget."""
        return self.name if self.budget == "cpu" else f"{self.name}@{self.budget}"

    @property
    def denoising_passes(self) -> int:
        """M T S of the budget; 0 for a method that does not plan (a deterministic checkpoint runs M T:
        the records take :attr:`~cstwm_torchrl.planner.CEMPlanner.denoising_passes` of the built planner)."""
        from cstwm_torchrl.planner import PlannerBudget

        return PlannerBudget.preset(self.budget).denoising_passes if self.is_world_model else 0

    def __str__(self) -> str:
        text = self.name if self.checkpoint is None else f"{self.name}={self.checkpoint}"
        text += "" if self.latent_head is None else f"+{self.latent_head}"
        return text if self.budget == "cpu" else f"{text}@{self.budget}"


@dataclass
class BenchmarkConfig:
    """What the benchmark runs: every method on every (family, protocol) cell, the same episodes.

    Episode ``seed`` of a val/test split is scene ``seed`` of that split (see
    :mod:`cstwm_envs.scenes`), so every method sees the same scenes, humanoid paths and events.

    Args:
        methods: method specs (strings ``name[=checkpoint[+latent_head]][@budget]`` or :class:`MethodSpec`).
        protocols: of :data:`cstwm_envs.PROTOCOLS`.
        families: scene families (of :data:`cstwm_envs.FAMILIES`).
        split: the held-out split the episodes come from (``test`` for reported numbers).
        episodes: episodes per cell, seeds ``seed_start .. seed_start + episodes - 1``.
        seed_start: first episode seed.
        max_steps: episode length limit (the task's truncation).
        videos: mp4s written for the first ``videos`` episodes of each cell.
        detector: the evidence detector of the PID tracker and the planners (``learned``:
            the shipped RGB CNN; ``segmentation``: the privileged reference).
        planner_seed: seeds the planner and the imagined noise of world-model methods.
        rate_limit: how every planner treats the smoothness limit delta_max of its samples
            (:class:`~cstwm_torchrl.planner.CEMPlanner`): ``project`` (default: samples pass through
            the platform's rate limiter before scoring) or ``penalise`` (scored as drawn, the paper's
            A_valid penalty charges them; the setting of ``results/benchmark``).
        image_size, num_distractors: task options.
    """

    methods: list = field(default_factory=lambda: ["cst-wm", "pid"])
    protocols: list = field(default_factory=lambda: ["standard", "long_occlusion"])
    families: list = field(default_factory=lambda: ["apartment", "hall"])
    split: str = "test"
    episodes: int = 5
    seed_start: int = 0
    max_steps: int = 200
    videos: int = 1
    detector: str = "learned"
    planner_seed: int = 0
    rate_limit: str = "project"
    image_size: int = 64
    num_distractors: int = 2

    def __post_init__(self):
        self.methods = [m if isinstance(m, MethodSpec) else MethodSpec.parse(str(m)) for m in self.methods]
        labels = [m.label for m in self.methods]
        if not labels or len(set(labels)) != len(labels):
            raise ValueError(f"methods must be a non-empty list of distinct labels, got {labels}")
        for name, values, allowed in (("protocols", self.protocols, cstwm_envs.PROTOCOLS),
                                      ("families", self.families, cstwm_envs.FAMILIES)):
            bad = [v for v in values if v not in allowed]
            if not values or bad or len(set(values)) != len(values):
                raise ValueError(f"{name} must be distinct values of {list(allowed)}, got {list(values)}")
        if self.split not in cstwm_envs.SPLITS:
            raise ValueError(f"split must be one of {list(cstwm_envs.SPLITS)}, got {self.split!r}")
        for name in ("episodes", "max_steps"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        from cstwm_torchrl.planner import RATE_LIMITS

        if self.rate_limit not in RATE_LIMITS:
            raise ValueError(f"rate_limit must be one of {list(RATE_LIMITS)}, got {self.rate_limit!r}")
        if self.seed_start < 0 or self.videos < 0:
            raise ValueError(f"seed_start and videos must be >= 0, got {self.seed_start}, {self.videos}")

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed_start, self.seed_start + self.episodes))

    def to_dict(self) -> dict:
        out = asdict(self)
        out["methods"] = [str(m) for m in self.methods]
        return out


def cell_name(family: str, split: str, protocol: str) -> str:
    return f"{family}-{split}-{protocol}"


def episode_path(out: Path, method: str, family: str, split: str, protocol: str, seed: int) -> Path:
    return Path(out) / "episodes" / method / cell_name(family, split, protocol) / f"seed_{seed:04d}.json"


def build_method(spec: MethodSpec, robot, detector: str = "learned", planner_seed: int = 0,
                 target_scale: float | None = None, **planner_kwargs):
    """The TorchRL policy module of a method (each but the expert has ``reset(seed)``).

    Args:
        spec: the method.
        robot: the platform (:class:`~cstwm_envs.robot.RobotConfig` of the env).
        detector: evidence detector of the PID tracker and of the planners.
        planner_seed: seeds a planner's candidates and imagined noise.
        target_scale: a planner's alpha (default: the task's,
            :data:`~cstwm_torchrl.reward.TASK_TARGET_SCALE`).
        **planner_kwargs: further :class:`~cstwm_torchrl.planner.CEMPlanner` options (``covariance=``).
    """
    from cstwm_torchrl.policies import ActPolicyModule, ExpertActor

    if spec.plans:
        from cstwm_torchrl.mpc import MPCPolicy
        from cstwm_torchrl.reward import TASK_TARGET_SCALE, RewardConfig

        reward = RewardConfig(target_scale=TASK_TARGET_SCALE if target_scale is None else target_scale)
        if spec.is_world_model:
            return MPCPolicy.from_checkpoint(spec.transition, spec.budget, detector, seed=planner_seed, reward=reward,
                                             latent_head=spec.latent_head, **planner_kwargs)
        if robot is None:
            raise ValueError("sim-cem plans on the task's platform: pass its RobotConfig as robot")
        return MPCPolicy.on_simulator(robot, spec.budget, detector, seed=planner_seed, reward=reward, **planner_kwargs)
    if planner_kwargs or target_scale is not None:
        given = sorted(planner_kwargs) + (["target_scale"] if target_scale is not None else [])
        raise ValueError(f"{spec.name} does not plan; the planner options {given} do not apply")
    if spec.name == "expert":
        return ExpertActor(robot)
    if spec.name == "bc":
        from cstwm_torchrl.reactive import ReactivePolicy

        return ReactivePolicy.load()  # the shipped checkpoint
    from cstwm_envs.policies import make_policy

    kwargs = {}
    if spec.name == "pid" and detector != "segmentation":
        from cstwm_torchrl.evidence import load_detector

        kwargs["detector"] = load_detector(detector).read_frame
    return ActPolicyModule(make_policy(spec.name, robot, **kwargs))


def method_checkpoints(spec: MethodSpec, detector: str = "learned") -> dict[str, Path]:
    """The checkpoints a method loads, by role: ``transition``, ``codec``, ``detector`` and
    ``latent_head`` of a world-model method, ``policy`` of ``bc``, ``detector`` of ``pid``, ``codec``
    and ``detector`` of ``sim-cem``; none
    for the expert, random and the privileged ``segmentation`` detector."""
    from cstwm_torchrl.codec import SHIPPED_CODEC
    from cstwm_torchrl.evidence import detector_checkpoint

    detector_path = detector_checkpoint(detector)
    parts: dict[str, Path | None] = {}
    if spec.is_world_model:
        parts = {"transition": spec.transition,
                 "codec": SHIPPED_CODEC, "detector": detector_path,
                 "latent_head": None if spec.latent_head is None else Path(spec.latent_head)}
    elif spec.name == "bc":
        from cstwm_torchrl.reactive import SHIPPED_POLICY

        parts = {"policy": SHIPPED_POLICY}
    elif spec.name == "pid":
        parts = {"detector": detector_path}
    elif spec.name == "sim-cem":
        parts = {"codec": SHIPPED_CODEC, "detector": detector_path}
    return {role: path for role, path in parts.items() if path is not None}


def method_weights(spec: MethodSpec, detector: str = "learned") -> dict[str, str]:
    """``{role: checkpoint_digest}`` of :func:`method_checkpoints`: which weights a record came from."""
    from cstwm_torchrl.checkpoint import checkpoint_digest

    return {role: checkpoint_digest(path) for role, path in method_checkpoints(spec, detector).items()}


def method_train_families(spec: MethodSpec, detector: str = "learned") -> list[str] | None:
    """The scene families the learned part of a method was trained on (from its checkpoint's
    provenance): the transition of a world-model method (and its latent-head read-out, if any: the
    union), the CNN of ``bc``, the detector of ``pid``; None for the expert, random, and a learned
    part without provenance.

    The VAE and the detector that a world-model method reads through are the shipped ones, trained
    on both families; they stand in for the paper's pretrained SD-VAE and GroundingDINO, which saw
    neither benchmark, so only the transition and its evidence head are on one family in transfer.
    """
    from cstwm_torchrl.data import trained_families

    parts = method_checkpoints(spec, detector)
    if detector.startswith("grounding-dino:"):  # a pretrained detector: no provenance of ours
        parts.pop("detector", None)
    roles = ("transition", "latent_head") if spec.is_world_model else ("policy", "detector")
    families: set[str] = set()
    for role in roles:
        if role in parts:
            found = trained_families(parts[role])
            if found is None:
                return None
            families |= set(found)
    return sorted(families) if families else None


def _item(value) -> float | bool:
    return value.reshape(-1)[0].item()


STATE_KEYS = ("latent", "evidence", "pose", "prev_action", "action")  # what a planner saw and chose, per step


def run_episode(env, policy, max_steps: int, video_path: str | os.PathLike | None = None,
                caption: str = "") -> dict:
    """One episode of ``policy`` on ``env`` from its next scheduled reset; returns its record.

    Args:
        env: a :func:`~cstwm_torchrl.make_env` env (``batch_size=()``); its next reset
            (``episode_seeds``) decides the episode.
        policy: a TensorDict module writing ``action``; ``reset(seed)`` is called first if it
            has one. A ``plan_evidence`` attribute (the planner's) is drawn in the video. A
            ``planner`` with ``attach(task)`` (``sim-cem``'s) is handed the episode's task after the reset.
        max_steps: step limit of the rollout (the task truncates at its own limit first).
        video_path: an mp4 of view | top-down map | evidence (| plan) if given.
        caption: prefix of the video caption.

    Returns:
        ``{"seed", "scene_seed", "protocol", "events", "terminated_by", "steps", "wall_s",
        "action_limited_rate", "metrics", "log"}`` (JSON-ready), and for a planner (a policy
        that writes ``latent``) ``"states"``: {key: tensor [L, ...]} of :data:`STATE_KEYS`, the
        start state Z, H, x, a_prev and the chosen action of every step (the closed-loop input
        of the diagnostics' per-episode |dE/da|).
    """
    task = env._env.task  # the ManiSkill task under UnbatchedTrackingEnv (its state, for the video)
    start = time.perf_counter()
    td = env.reset()
    planner = getattr(policy, "planner", None)
    if hasattr(planner, "attach"):  # sim-cem plans on this episode's simulator
        planner.attach(task)
    seed = int(_item(td["episode_seed"]))
    if hasattr(policy, "reset"):
        policy.reset(seed)
    writer = trail = None

    def callback(_env, _td):  # after each step: the next frame of the video (if one is written)
        trail.append(task.world.robot_pose[:2].copy())
        writer.write(frame(len(trail) - 1))

    if video_path is not None:
        from cstwm_envs.visualize import VideoWriter, frame_for_env

        show_plan = hasattr(policy, "plan_evidence")
        writer = VideoWriter(video_path, fps=int(round(1.0 / task.robot_config.dt)))
        trail = [task.world.robot_pose[:2].copy()]

        def frame(t):
            return frame_for_env(task, np.array(trail), caption=f"{caption} seed {seed} t={t}", show_plan=show_plan,
                                 plan_evidence=getattr(policy, "plan_evidence", None))

        writer.write(frame(0))
    try:
        with torch.no_grad():
            rollout = env.rollout(max_steps, policy, tensordict=td, auto_reset=False, break_when_any_done=True,
                                  callback=callback if writer is not None else None)
        if writer is not None and len(trail) <= rollout.shape[0]:  # rollout() skips its callback on the last step
            callback(env, None)
    finally:
        if writer is not None:
            writer.close()
    nxt = rollout["next"]
    keys = ("distance", "target_pixel_fraction", "contact", "target_finished")
    columns = {k: nxt[k].reshape(-1).tolist() for k in keys}
    steps = [{k: columns[k][t] for k in keys} for t in range(rollout.shape[0])]
    contact, lost = bool(_item(nxt["contact"][-1])), bool(_item(nxt["lost"][-1]))
    ended_by = "collision" if contact else ("lost" if lost else "step_limit")
    spec = task.spec_episode
    log = metrics.EpisodeLog.from_steps(steps, terminated_by=ended_by, reference_length=task.max_episode_steps,
                                        event_windows=list(spec.events))
    return {"seed": seed, "scene_seed": int(spec.scene_seed), "protocol": spec.protocol,
            "events": [list(e) for e in spec.events], "terminated_by": ended_by, "steps": len(steps),
            "wall_s": time.perf_counter() - start,
            "action_limited_rate": float(nxt["action_limited"].float().mean()),
            "metrics": metrics.episode_metrics(log), "log": log.to_dict(),
            **({"states": {k: rollout[k].detach().cpu().contiguous() for k in STATE_KEYS}}
               if "latent" in rollout.keys() else {})}


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")  # per process: several may write one directory
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)  # a killed run never leaves a half-written record that resume would trust


def _update_config(out: Path, config: BenchmarkConfig, weights: dict[str, dict[str, str]]) -> None:
    """Merge ``config`` and the methods' ``weights`` into ``out/config.json`` under an exclusive lock, so
    that processes started together on other methods or families of one directory all land in it."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".config.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        _write_json(out / "config.json", _merged_config(out, config, weights))


def run_benchmark(config: BenchmarkConfig, out: str | os.PathLike, progress: bool = True) -> dict:
    """Run every pending episode of ``config`` into ``out`` (finished episodes are skipped).

    A directory holds one benchmark: rerunning with another config raises unless only
    ``methods``, ``protocols``, ``families`` or ``episodes`` grew (then the new episodes run).
    It also raises if a method label was run before with other weights (:func:`method_weights`:
    a retrained checkpoint at the same path), since its new episodes would pool with the old.

    Returns:
        ``{"ran": n, "skipped": n, "seconds": s}``.
    """
    from cstwm_torchrl.envs import make_env

    out = Path(out)
    pending = {}
    for method in config.methods:
        for family in config.families:
            for protocol in config.protocols:
                seeds = [s for s in config.seeds
                         if not episode_path(out, method.label, family, config.split, protocol, s).exists()]
                if seeds:
                    pending[method, family, protocol] = seeds
    # Only a method with episodes to run needs its checkpoints (a finished one may be reported without them).
    weights = {m.label: method_weights(m, config.detector) for m in config.methods if any(k[0] == m for k in pending)}
    _update_config(out, config, weights)
    total = sum(map(len, pending.values()))
    skipped = len(config.methods) * len(config.families) * len(config.protocols) * config.episodes - total
    bar = tqdm(total=total, desc="benchmark", unit="ep", disable=not progress)
    start, policies = time.perf_counter(), {}
    train_families = {m.label: method_train_families(m, config.detector) for m in config.methods}
    for (method, family, protocol), seeds in pending.items():
        env = make_env(family, config.split, protocol, image_size=config.image_size,
                       num_distractors=config.num_distractors, max_episode_steps=config.max_steps,
                       episode_seeds=seeds)
        if method.label not in policies:  # one policy object per method (loading a planner takes seconds)
            options = {"rate_limit": config.rate_limit} if method.plans else {}
            policies = {method.label: build_method(method, env._env.task.robot_config, config.detector,
                                                   config.planner_seed, **options)}
        policy = policies[method.label]
        cell = cell_name(family, config.split, protocol)
        for seed in seeds:
            bar.set_description(f"{method.label} {cell} seed {seed}")
            video = (out / "videos" / method.label / cell / f"seed_{seed:04d}.mp4"
                     if seed < config.seed_start + config.videos else None)
            record = run_episode(env, policy, config.max_steps, video, caption=f"{method.label} {cell}")
            if record["seed"] != seed:
                raise RuntimeError(f"the env reset to episode {record['seed']}, expected {seed}")
            passes = policy.planner.denoising_passes if method.is_world_model else 0  # M T (S): a deterministic model has S = 1
            record.update(method=str(method), label=method.label, family=family, split=config.split,
                          denoising_passes=passes, train_families=train_families[method.label],
                          weights=weights[method.label])
            path = episode_path(out, method.label, family, config.split, protocol, seed)
            states = record.pop("states", None)
            if states is not None:  # before the record: a record on disk means the episode is complete
                path.parent.mkdir(parents=True, exist_ok=True)
                save_file(states, path.with_suffix(".states.safetensors"))
            _write_json(path, record)
            bar.update(1)
            bar.set_postfix(TR=f"{record['metrics']['TR']:.2f}", end=record["terminated_by"])
        env.close()
    bar.close()
    return {"ran": total, "skipped": skipped, "seconds": time.perf_counter() - start}


def _merged_config(out: Path, config: BenchmarkConfig, weights: dict[str, dict[str, str]]) -> dict:
    """The directory's config after this run: the union of the methods, protocols and families run
    so far, the most episodes, and ``weights`` (``{label: method_weights}``) of every label run;
    raises if a fixed setting differs, or a label names another checkpoint or other weights."""
    path, new = out / "config.json", dict(config.to_dict(), weights=weights)
    if not path.exists():
        return new
    old = json.loads(path.read_text())
    fixed = [k for k in new if k not in ("methods", "protocols", "families", "episodes", "videos", "weights")]
    old = {**SETTINGS_BEFORE_THEY_WERE_KEPT, **old}
    changed = [k for k in fixed if old.get(k) != new[k]]
    if changed:
        raise ValueError(f"{out} holds a benchmark with other settings "
                         f"({', '.join(f'{k}: {old.get(k)!r} -> {new[k]!r}' for k in changed)}); "
                         "use another directory")
    ours = {MethodSpec.parse(m).label: m for m in new["methods"]}
    theirs = {MethodSpec.parse(m).label: m for m in old["methods"]}
    clash = [label for label in ours if label in theirs and ours[label] != theirs[label]]
    if clash:
        raise ValueError(f"{out}: method label(s) {clash} were run as {[theirs[c] for c in clash]}, "
                         "another checkpoint or budget; give the new one another name")
    _check_weights(out, old.get("weights", {}), weights)
    unchecked = [label for label in weights if label not in old.get("weights", {})
                 and any((out / "episodes" / label).glob("*/seed_*.json"))]
    if unchecked:  # records written before digests were kept: new episodes could pool with other weights
        raise ValueError(f"{out}: the records of {unchecked} name no weights, so new episodes cannot be checked "
                         "against them; delete episodes/LABEL to rerun it, or give the method another label")
    merged = dict(new, episodes=max(old["episodes"], new["episodes"]), weights={**old.get("weights", {}), **weights})
    for key in ("methods", "protocols", "families"):
        merged[key] = old[key] + [v for v in new[key] if v not in old[key]]
    return merged


def _check_weights(where, old: dict[str, dict[str, str]], new: dict[str, dict[str, str]]) -> None:
    """Raise if a label of both ``{label: method_weights}`` maps names other weights in ``new``."""
    for label in sorted(set(old) & set(new)):
        changed = [f"{role} {old[label].get(role)} -> {new[label].get(role)}"
                   for role in sorted(set(old[label]) | set(new[label])) if old[label].get(role) != new[label].get(role)]
        if changed:
            raise ValueError(f"{where}: method {label!r} was run with other weights ({', '.join(changed)}); "
                             f"give the new weights another label, or delete episodes/{label} to rerun it")


def load_records(out: str | os.PathLike) -> list[dict]:
    """Every episode record under ``out/episodes`` (sorted by method, cell, seed).

    Raises:
        ValueError: two records of one label name other weights (their ``weights``, see
            :func:`method_weights`; records written before digests were kept have none, and pass).
    """
    records = [json.loads(p.read_text()) for p in sorted((Path(out) / "episodes").glob("*/*/seed_*.json"))]
    first: dict[str, dict] = {}
    for r in records:
        if "weights" in r:
            seen = first.setdefault(r["label"], r)
            if r["weights"] != seen["weights"]:
                where = [f"{cell_name(x['family'], x['split'], x['protocol'])} seed {x['seed']}" for x in (seen, r)]
                raise ValueError(f"{out}: the records of {r['label']!r} come from other weights ({where[0]}: "
                                 f"{seen['weights']}, {where[1]}: {r['weights']}); delete the stale ones and rerun")
    return records


def load_episode_states(out: str | os.PathLike, label: str) -> list[tuple[dict, dict[str, torch.Tensor]]]:
    """(record, states) of every episode of planner ``label`` under ``out`` that saved its states
    (see :func:`run_episode`); safetensors only, nothing is unpickled."""
    from safetensors.torch import load_file

    pairs = []
    for path in sorted((Path(out) / "episodes" / label).glob("*/seed_*.json")):
        states = path.with_suffix(".states.safetensors")
        if states.exists():
            pairs.append((json.loads(path.read_text()), load_file(states)))
    return pairs


def summarise(records: list[dict], n_resamples: int = 1000) -> dict:
    """Aggregate episode records per method and cell, and per method over the recovery protocols.

    Returns:
        ``{label: {"method", "denoising_passes", "train_families", "cells": {cell: {"episodes",
        "wall_s_per_step", "metrics": aggregate}}, "recovery": aggregate over all recovery-protocol
        episodes, "recovery_by_family": {family: aggregate over its recovery-protocol episodes},
        "all": aggregate over all its episodes, "terminated_by": {ending: count}, "wall_s_per_step"}}``;
        aggregates are :func:`cstwm_envs.metrics.aggregate` (mean, 95% bootstrap interval, count);
        ``train_families`` is None where the records do not say (the expert, random, older records).
    """
    grouped: dict = {}
    for r in records:
        grouped.setdefault(r["label"], {}).setdefault(cell_name(r["family"], r["split"], r["protocol"]), []).append(r)
    out = {}
    for label, cells in grouped.items():
        first = next(iter(cells.values()))[0]
        entry = {"method": first["method"], "denoising_passes": first["denoising_passes"],
                 "train_families": first.get("train_families"), "cells": {}}
        recovery, by_family = [], {}
        for cell, rs in sorted(cells.items()):
            entry["cells"][cell] = {
                "episodes": len(rs), "seeds": [r["seed"] for r in rs], **_endings_and_wall_time(rs),
                "metrics": metrics.aggregate([r["metrics"] for r in rs], n_resamples=n_resamples)}
            for r in rs:
                if r["protocol"] in RECOVERY_PROTOCOLS:
                    recovery.append(r["metrics"])
                    by_family.setdefault(r["family"], []).append(r["metrics"])
        every = [r for rs in cells.values() for r in rs]
        entry["all"] = metrics.aggregate([r["metrics"] for r in every], n_resamples=n_resamples)
        entry.update(_endings_and_wall_time(every))
        entry["recovery"] = metrics.aggregate(recovery, n_resamples=n_resamples) if recovery else None
        entry["recovery_by_family"] = {f: metrics.aggregate(ms, n_resamples=n_resamples)
                                       for f, ms in sorted(by_family.items())}
        out[label] = entry
    return out


def _endings_and_wall_time(records: list[dict]) -> dict:
    """How the episodes of ``records`` ended (counts) and their wall time per step (resets included)."""
    return {"wall_s_per_step": sum(r["wall_s"] for r in records) / max(1, sum(r["steps"] for r in records)),
            "terminated_by": {k: sum(r["terminated_by"] == k for r in records) for k in ("collision", "lost", "step_limit")}}


def _cell(agg: dict | None, metric: str, precision: int = 2) -> str:
    if agg is None or metric not in agg or agg[metric]["count"] == 0:
        return "n/a"
    a = agg[metric]
    return f"{a['mean']:.{precision}f} [{a['lo']:.{precision}f}, {a['hi']:.{precision}f}]"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def report_markdown(summary: dict, config: dict, spread: dict | None = None, curves: dict | None = None,
                    paired: dict | None = None) -> str:
    """The report's tables (mean [95% bootstrap CI] over episodes; ``n`` = episodes), with the spread
    over training seeds of :func:`seed_spread`, the budgets of :func:`compute_curves` and the
    differences of :func:`paired_with_reference` where given."""
    labels = list(summary)
    families = config["families"]
    split = config["split"]
    rate_limit = {**SETTINGS_BEFORE_THEY_WERE_KEPT, **config}["rate_limit"]
    parts = [f"# Closed-loop benchmark ({split} split)\n",
             f"Methods: {', '.join(config['methods'])}. Episode seeds {config['seed_start']}.."
             f"{config['seed_start'] + config['episodes'] - 1} per cell, max {config['max_steps']} steps, "
             f"{config['detector']} detector, planners' samples {RATE_LIMIT_WORDS[rate_limit]}. "
             "Cells: mean [95% bootstrap interval over episodes]. "
             "CR_any: the episode came within 0.5 m of the target or a move was blocked. "
             "The paper's numbers are not reproduced here; the tables only mirror its layouts.\n"]
    parts += _headline_section(summary, families, split)
    if "standard" in config["protocols"]:
        parts.append("## Standard tracking (layout of the paper's tab:main_quantitative)\n")
        for family in families:
            cell = cell_name(family, split, "standard")
            rows = [[label, str(summary[label]["cells"].get(cell, {}).get("episodes", 0))]
                    + [_cell(summary[label]["cells"].get(cell, {}).get("metrics"), m) for m in MAIN_METRICS]
                    for label in labels]
            parts += [f"### {family}\n", _table(["Method", "n", *MAIN_METRICS], rows), ""]
    recovery = [p for p in config["protocols"] if p in RECOVERY_PROTOCOLS]
    if recovery:
        parts.append("## Recovery after target loss (layout of the paper's tab:reacquisition)\n")
        for family in families:
            first, second = RECOVERY_METRICS[:2], RECOVERY_METRICS[2:]  # (Re-acq, TTR), (Post-F, Rec-ES)
            header = ["Method"] + [f"{p} {m}" for p in recovery for m in ("n", *first)]
            rows, rows2 = [], []
            for label in labels:
                cells = [summary[label]["cells"].get(cell_name(family, split, p), {}) for p in recovery]
                rows.append([label] + [x for c in cells for x in
                                       (str(c.get("metrics", {}).get("Re-acq", {}).get("count", 0)),
                                        _cell(c.get("metrics"), "Re-acq"), _cell(c.get("metrics"), "TTR", 1))])
                rows2.append([label] + [_cell(c.get("metrics"), m) for c in cells for m in second])
            header2 = ["Method"] + [f"{p} {m}" for p in recovery for m in second]
            parts += [f"### {family}\n", "n = episodes with a loss event (Re-acq is defined only there).\n",
                      _table(header, rows), "", _table(header2, rows2), ""]
    parts.append("## All protocols pooled per method (layout of the paper's tab:extra_ablation_breakdown)\n")
    rows = []
    for label in labels:
        pooled = _pooled_means(summary[label])
        rows.append([label, str(summary[label]["denoising_passes"])]
                    + ["n/a" if np.isnan(pooled[m]) else f"{pooled[m]:.2f}" for m in ABLATION_METRICS[:3]]
                    + [_cell(summary[label]["recovery"], "Re-acq")])
    parts += ["F, DRS, CR_any: the mean of the per-cell means; Re-acq: over all recovery-protocol episodes.\n",
              _table(["Method", "passes/step", *ABLATION_METRICS], rows), ""]
    parts += _transfer_section(summary, families, split)
    if spread:
        parts.append("## Spread over training seeds\n")
        rows = []
        for group, g in spread.items():
            for label, values in g["per_seed"].items():
                rows.append([label, str(g["episodes"])] + [_number(values[m]) for m in SPREAD_METRICS[:-1]]
                            + [f"{_number(values['Re-acq'])} (n={g['loss_episodes'][label]})"])
            rows.append([f"**{group}: mean ± std over {len(g['per_seed'])} seeds**", str(g["episodes"])]
                        + [f"{g['mean'][m]:.2f} ± {g['std'][m]:.2f}" if not np.isnan(g["mean"][m]) else "n/a"
                           for m in SPREAD_METRICS])
        parts += [f"Methods named NAME{SEED_SUFFIX}K are training seeds of NAME. Only the episodes that every seed "
                  "of a group ran (the same cells and episode seeds; n) are compared. Per seed: TR, F and CR_any as the "
                  "mean of the cell means, Re-acq over the recovery-protocol episodes with a loss event; then the "
                  "mean ± population standard deviation over the seeds.\n",
                  _table(["Method", "n", *SPREAD_METRICS], rows), ""]
    if curves:
        parts.append("## Re-acquisition against planning compute (the data of the paper's fig:runtime_pareto)\n")
        rows = [[q["label"], str(q["denoising_passes"]), str(q["sample_passes"]), f"{q['wall_s_per_step']:.3f}",
                 str(c["episodes"]),
                 f"{_cell(q, 'Re-acq')} (n={q['Re-acq']['count']})"] for c in curves.values() for q in c["points"]]
        parts += ["One transition planned with other budgets (NAME@BUDGET), compared on the recovery-protocol "
                  "episodes that every budget of it ran (n episodes; Re-acq's n: those with a loss event). Wall time "
                  "per step as measured, on a shared machine.\n",
                  _table(["Method", "passes/step (M T S)", "x candidates (M T S N)", "wall s/step", "episodes",
                          "Re-acq"], rows), ""]
    if paired:
        parts.append(f"## Paired with {PAIRED_REFERENCE} on the same episodes\n")
        rows = []
        for label, p in paired.items():
            rows.append([label, str(p["episodes"])] + [
                f"{_cell(p['metrics'], m)} (n={p['metrics'][m]['count']}; {p['better'][m]} / {p['worse'][m]})"
                if p["metrics"] else "n/a" for m in PAIRED_METRICS])
        parts += [f"Per-episode difference method minus {PAIRED_REFERENCE} on the episodes both ran, mean [95% "
                  "bootstrap interval]; n = episodes where the metric is defined for both (Re-acq: a loss event "
                  "in both), then how many of them the method scored higher / lower.\n",
                  _table(["Method", "common episodes", *(f"{m} difference" for m in PAIRED_METRICS)], rows), ""]
    parts.append("## Episode endings and compute\n")
    rows = []
    for label in labels:
        for cell, c in summary[label]["cells"].items():
            t = c["terminated_by"]
            rows.append([label, cell, str(c["episodes"]), str(t["collision"]), str(t["lost"]), str(t["step_limit"]),
                         f"{c['wall_s_per_step']:.3f}"])
    parts += [_table(["Method", "cell", "episodes", "collision", "lost", "step limit", "wall s/step"], rows), ""]
    return "\n".join(parts)


TRANSFER_METRICS = ("TR", "F", "DRS", "CR_any", "ES")


def _headline_section(summary: dict, families: list[str], split: str) -> list[str]:
    """One row per method: TR on the standard protocol per family, F there (the mean of the family
    means), CR_any over all its episodes, Re-acq over its recovery episodes, how its episodes ended
    and the wall time per step (the README's table)."""
    header = (["Method"] + [f"TR, {f} standard" for f in families]
              + ["F, standard (mean of families)", "CR_any (episodes)", "Re-acq, recovery (n)",
                 "endings: collision / lost / step limit", "wall s/step"])
    rows = []
    for label, e in summary.items():
        standard = [e["cells"].get(cell_name(f, split, "standard"), {}).get("metrics") for f in families]
        f_means = [m["F"]["mean"] for m in standard if m and m["F"]["count"] > 0]
        rec = e["recovery"]
        t = e["terminated_by"]
        rows.append([label] + [_cell(m, "TR") for m in standard]
                    + [f"{np.mean(f_means):.2f}" if f_means else "n/a",
                       f"{e['all']['CR_any']['mean']:.2f} ({e['all']['CR_any']['count']})",
                       f"{_cell(rec, 'Re-acq')} (n={rec['Re-acq']['count'] if rec else 0})",
                       f"{t['collision']} / {t['lost']} / {t['step_limit']}", f"{e['wall_s_per_step']:.2f}"])
    return ["## Headline per method\n", "TR: mean [95% bootstrap interval] over the standard-protocol episodes "
            "of a family; Re-acq over the recovery-protocol episodes that had a loss event.\n",
            _table(header, rows), ""]


def _transfer_section(summary: dict, families: list[str], split: str) -> list[str]:
    """The transfer table: for every family that some method was not trained on, the standard-protocol
    metrics and the recovery Re-acq there of every method with known training families, in-family
    and transfer side by side (empty if every method was trained on every family it ran on)."""
    parts = []
    for family in families:
        cell = cell_name(family, split, "standard")
        ran = {label: e for label, e in summary.items() if e["train_families"] is not None
               and (cell in e["cells"] or family in e["recovery_by_family"])}
        if not any(family not in e["train_families"] for e in ran.values()):
            continue
        if not parts:
            parts = ["## Transfer to an unseen scene family (the transfer column of the paper's tab:main_quantitative)\n",
                     "Trained on: the families of the learned part's training data (the transition for a planner; "
                     "its VAE and detector are the shipped ones, trained on both families, standing in for the "
                     "paper's pretrained SD-VAE and GroundingDINO). Metrics on the standard protocol; Re-acq over "
                     "this family's recovery-protocol episodes.\n"]
        rows = []
        for label, e in ran.items():
            c = e["cells"].get(cell, {})
            rows.append([label, ", ".join(e["train_families"]),
                         "in-family" if family in e["train_families"] else "transfer", str(c.get("episodes", 0))]
                        + [_cell(c.get("metrics"), m) for m in TRANSFER_METRICS]
                        + [_cell(e["recovery_by_family"].get(family), "Re-acq")])
        parts += [f"### tested on {family}\n",
                  _table(["Method", "trained on", "setting", "n", *TRANSFER_METRICS, "Re-acq"], rows), ""]
    return parts


def _groups_of(labels: list[str], key) -> dict[str, list[str]]:
    """``labels`` grouped by ``key(label)``, only the groups of two or more."""
    groups: dict[str, list[str]] = {}
    for label in labels:
        groups.setdefault(key(label), []).append(label)
    return {g: m for g, m in groups.items() if len(m) > 1}


def seed_groups(labels: list[str]) -> dict[str, list[str]]:
    """Labels that are training seeds of one method: ``NAME`` and ``NAME.seedK`` form group ``NAME``
    (only groups of two or more are returned)."""
    def key(label):
        name, at, budget = label.partition("@")
        return name.split(SEED_SUFFIX)[0] + at + budget

    return _groups_of(labels, key)


def budget_groups(labels: list[str]) -> dict[str, list[str]]:
    """Labels that plan one transition with other budgets: ``NAME`` and ``NAME@BUDGET`` form group
    ``NAME`` (only groups of two or more are returned)."""
    return _groups_of(labels, lambda label: label.partition("@")[0])


def _common_episodes(records: list[dict], members: list[str]) -> list[list[dict]]:
    """Per label of ``members``, its records of the episodes (cell, episode seed) that every member ran,
    in one order; empty lists if there is none."""
    by_label: dict[str, dict] = {m: {} for m in members}
    for r in records:
        if r["label"] in by_label:
            by_label[r["label"]][cell_name(r["family"], r["split"], r["protocol"]), r["seed"]] = r
    common = sorted(set.intersection(*(set(episodes) for episodes in by_label.values())))
    return [[by_label[m][k] for k in common] for m in members]


PAIRED_METRICS = ("TR", "F", "Re-acq")
PAIRED_REFERENCE = "pid"  # the report pairs every other method with the deployable non-learned tracker


def paired_differences(records: list[dict], reference: list[dict], names: tuple[str, ...] = PAIRED_METRICS,
                       n_resamples: int = 1000) -> dict:
    """One method minus another on the episodes both ran: the sensitive comparison on identical episodes.

    Args:
        records: the records of one method (any directories; only cell and episode seed are matched).
        reference: the records of the method it is compared with.
        names: the metrics to difference.
        n_resamples: bootstrap resamples of the interval.

    Returns:
        ``{"episodes": n common episodes, "metrics": {name: {"mean", "lo", "hi", "count"}} of the
        per-episode differences (:func:`cstwm_envs.metrics.aggregate`: a metric undefined in either
        episode, Re-acq without a loss event, is left out, so ``count`` may be below ``episodes``),
        "better": {name: episodes where the method scored higher}, "worse": {name: ... lower}}``.

    Example:
        >>> records = load_records("results/benchmark_projected")
        >>> mine = [r for r in records if r["label"] == "cst-wm"]
        >>> old = [r for r in load_records("results/benchmark") if r["label"] == "cst-wm"]
        >>> paired_differences(mine, old)["metrics"]["TR"]      # the mean difference and its interval
    """
    for name, rs in (("records", records), ("reference", reference)):
        labels = sorted({r["label"] for r in rs})
        if len(labels) > 1:  # two methods' records of one episode would overwrite each other
            raise ValueError(f"{name} must hold the records of one method, got labels {labels}")

    def by_episode(rs):
        return {(cell_name(r["family"], r["split"], r["protocol"]), r["seed"]): r["metrics"] for r in rs}

    ours, theirs = by_episode(records), by_episode(reference)
    common = sorted(set(ours) & set(theirs))
    differences = [{m: ours[k][m] - theirs[k][m] for m in names} for k in common]
    return {"episodes": len(common),
            "metrics": metrics.aggregate(differences, n_resamples=n_resamples) if common else {},
            "better": {m: sum(d[m] > 0 for d in differences) for m in names},
            "worse": {m: sum(d[m] < 0 for d in differences) for m in names}}


def paired_with_reference(records: list[dict], reference: str = PAIRED_REFERENCE) -> dict:
    """:func:`paired_differences` of every label of ``records`` against the label ``reference``
    (``{label: ...}``; empty if the reference has no records)."""
    labels = list(dict.fromkeys(r["label"] for r in records))
    if reference not in labels:
        return {}
    theirs = [r for r in records if r["label"] == reference]
    return {label: paired_differences([r for r in records if r["label"] == label], theirs)
            for label in labels if label != reference}


def _pooled_means(entry: dict, names: tuple[str, ...] = ABLATION_METRICS) -> dict[str, float]:
    """A method's pooled values: each metric but Re-acq as the mean of its cell means, Re-acq over its
    recovery episodes."""
    out = {}
    for metric in names:
        if metric == "Re-acq":
            rec = entry["recovery"]
            out[metric] = rec[metric]["mean"] if rec and rec[metric]["count"] > 0 else float("nan")
            continue
        means = [c["metrics"][metric]["mean"] for c in entry["cells"].values() if c["metrics"][metric]["count"] > 0]
        out[metric] = float(np.mean(means)) if means else float("nan")
    return out


def seed_spread(records: list[dict]) -> dict:
    """The spread over training seeds of every group of :func:`seed_groups`, on the episodes that all
    of its seeds ran (the same cell and episode seed), so that a seed with fewer episodes does not
    move the comparison.

    Returns:
        ``{group: {"members": [label], "episodes": n common, "per_seed": {label: {metric: value}},
        "loss_episodes": {label: episodes with a loss event (Re-acq's n)}, "mean": {metric: value},
        "std": {metric: value}}}`` over :data:`SPREAD_METRICS`; a
        metric no seed defines is NaN, and a group with no common episode is left out.
    """
    out = {}
    for group, members in seed_groups(sorted({r["label"] for r in records})).items():
        common = _common_episodes(records, members)
        if not common[0]:
            continue
        per_seed, loss_episodes = {}, {}
        for m, rs in zip(members, common):
            entry = summarise(rs, n_resamples=1)[m]
            per_seed[m] = _pooled_means(entry, SPREAD_METRICS)
            loss_episodes[m] = entry["recovery"]["Re-acq"]["count"] if entry["recovery"] else 0
        stats = {}
        for name, fn in (("mean", np.mean), ("std", np.std)):
            stats[name] = {}
            for metric in SPREAD_METRICS:
                values = [v[metric] for v in per_seed.values() if not np.isnan(v[metric])]
                stats[name][metric] = float(fn(values)) if values else float("nan")
        out[group] = {"members": members, "episodes": len(common[0]), "per_seed": per_seed,
                      "loss_episodes": loss_episodes, **stats}
    return out


def sample_passes(label: str, denoising_passes: int) -> int:
    """Denoising passes per planning step times the candidates of the label's budget (M T S N): the
    paper's compute axis in units of one candidate's pass (``NAME@BUDGET``; ``cpu`` without one)."""
    from cstwm_torchrl.planner import PlannerBudget

    return denoising_passes * PlannerBudget.preset(label.partition("@")[2] or "cpu").candidates


def compute_curves(records: list[dict], n_resamples: int = 1000) -> dict:
    """Re-acquisition against planning compute (the paper's fig:runtime_pareto): for every group of
    :func:`budget_groups`, Re-acq of each budget on the recovery-protocol episodes that every budget
    of the group ran, so that the budgets are compared on the same episodes.

    Returns:
        ``{group: {"episodes": n common recovery episodes, "points": [{"label", "denoising_passes",
        "sample_passes" (:func:`sample_passes`), "wall_s_per_step", "Re-acq": aggregate (its count:
        episodes with a loss event)}] in order of sample passes}}``; a group with no common recovery
        episode is left out.
    """
    recovery = [r for r in records if r["protocol"] in RECOVERY_PROTOCOLS]
    out = {}
    for group, members in budget_groups(sorted({r["label"] for r in recovery})).items():
        common = _common_episodes(recovery, members)
        if not common[0]:
            continue
        points = []
        for m, rs in zip(members, common):
            entry = summarise(rs, n_resamples=n_resamples)[m]
            points.append({"label": m, "denoising_passes": entry["denoising_passes"],
                           "sample_passes": sample_passes(m, entry["denoising_passes"]),
                           "wall_s_per_step": entry["wall_s_per_step"], "Re-acq": entry["recovery"]["Re-acq"]})
        out[group] = {"episodes": len(common[0]), "points": sorted(points, key=lambda q: q["sample_passes"])}
    return out


def _number(value: float) -> str:
    return "n/a" if np.isnan(value) else f"{value:.2f}"


def plot_report(summary: dict, config: dict, out: Path, curves: dict | None = None) -> list[Path]:
    """Metric bars with 95% intervals per cell, and Re-acq against candidate passes per planning step
    (M T S N, :func:`sample_passes`):
    a line per group of :func:`compute_curves` (its budgets on their common episodes), a point for
    every other planner (on all its recovery episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, written = list(summary), []
    cells = sorted({c for s in summary.values() for c in s["cells"]})
    for metric in ("TR", "F", "CR_any", "Re-acq"):
        fig, ax = plt.subplots(figsize=(min(16.0, max(6.0, 0.25 * len(cells) * len(labels) + 2)), 3.5))
        width = 0.8 / len(labels)
        for i, label in enumerate(labels):
            aggs = [summary[label]["cells"].get(c, {}).get("metrics", {}).get(metric) for c in cells]
            mean = np.array([a["mean"] if a and a["count"] else np.nan for a in aggs])
            lo = np.array([a["lo"] if a and a["count"] else np.nan for a in aggs])
            hi = np.array([a["hi"] if a and a["count"] else np.nan for a in aggs])
            x = np.arange(len(cells)) + (i - (len(labels) - 1) / 2) * width
            ax.bar(x, mean, width, label=label, yerr=np.nan_to_num(np.stack([mean - lo, hi - mean])), capsize=2)
        ax.set_xticks(np.arange(len(cells)), [c.replace(f"-{config['split']}-", "\n") for c in cells], fontsize=7)
        ax.set_ylabel(metric)
        ax.legend(fontsize=7, ncol=min(4, len(labels)))
        ax.set_title(f"{metric}, mean and 95% bootstrap interval over episodes")
        fig.tight_layout()
        path = out / f"bars_{metric}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    curves = curves or {}
    on_curves = {q["label"] for c in curves.values() for q in c["points"]}
    planners = [label for label in labels if summary[label]["denoising_passes"] > 0 and summary[label]["recovery"]
                and summary[label]["recovery"]["Re-acq"]["count"] > 0 and label not in on_curves]
    if planners or curves:
        fig, ax = plt.subplots(figsize=(7.5, 3.5))
        for group, c in curves.items():
            points = [q for q in c["points"] if q["Re-acq"]["count"] > 0]
            if not points:  # no budget lost the target on the common episodes
                continue
            mean = np.array([q["Re-acq"]["mean"] for q in points])
            errors = np.stack([mean - [q["Re-acq"]["lo"] for q in points], [q["Re-acq"]["hi"] for q in points] - mean])
            ax.errorbar([q["sample_passes"] for q in points], mean, yerr=errors, fmt="o-", capsize=3,
                        label=f"{group} budgets ({c['episodes']} common episodes)")
        for label in planners:
            s = summary[label]
            a = s["recovery"]["Re-acq"]
            ax.errorbar([sample_passes(label, s["denoising_passes"])], [a["mean"]],
                        yerr=[[a["mean"] - a["lo"]], [a["hi"] - a["mean"]]],
                        fmt="o", capsize=3, label=label)
        ax.set_xlabel("candidate denoising passes per planning step (M T S N)")
        ax.set_ylabel("Re-acq (recovery protocols)")
        ax.set_title("Re-acquisition against planning compute")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # beside the axes: points overlap
        fig.tight_layout()
        path = out / "reacq_vs_compute.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def write_report(out: str | os.PathLike, plots: bool = True) -> dict:
    """Summarise the records under ``out`` into ``report.json``, ``report.md`` (and plots); returns the summary."""
    out = Path(out)
    config = json.loads((out / "config.json").read_text())
    records = load_records(out)
    if not records:
        raise FileNotFoundError(f"no episode records under {out / 'episodes'}; run the benchmark first")
    summary = summarise(records)
    order = [MethodSpec.parse(m).label for m in config["methods"]]  # rows in the order the methods were given
    summary = dict(sorted(summary.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))
    # The tables show every family and protocol that has records (a grown directory keeps older cells).
    config["families"] = [f for f in cstwm_envs.FAMILIES if any(r["family"] == f for r in records)]
    config["protocols"] = [p for p in cstwm_envs.PROTOCOLS if any(r["protocol"] == p for r in records)]
    spread, curves, paired = seed_spread(records), compute_curves(records), paired_with_reference(records)
    _write_json(out / "report.json", {"config": config, "summary": summary, "seed_spread": spread,
                                      "compute_curves": curves, "paired_with_reference": paired})
    (out / "report.md").write_text(report_markdown(summary, config, spread, curves, paired))
    if plots:
        plot_report(summary, config, out, curves)
    return summary
