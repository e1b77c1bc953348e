"""What a closed-loop benchmark runs: :class:`BenchmarkConfig`, and its named presets.

The task options are checked by :class:`cstwm_envs.TaskConfig` and the planner options by
:class:`~cstwm_torchrl.planning.cem.PlannerConfig`, where their defaults are defined; the presets
(:data:`PRESETS`) are the one home of the ``quick``, ``demo`` and ``full`` settings.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

import cstwm_envs
from cstwm_envs import TaskConfig
from cstwm_torchrl.evaluation.methods import MethodArg, MethodSpec
from cstwm_torchrl.planning.cem import DEFAULT_BUDGET, RATE_LIMITS, PlannerConfig
from cstwm_torchrl.world_model.diffusion import PRECISIONS


@dataclass
class BenchmarkConfig:
    """What the benchmark runs: every method on every (family, protocol) cell, the same episodes.

    Episode ``seed`` of a val/test split is scene ``seed`` of that split (see
    :mod:`cstwm_envs.scenes`), so every method sees the same scenes, humanoid paths and events.

    Args:
        methods: the methods (:class:`MethodSpec`; strings ``name[.seedK][=checkpoint[+latent_head]][@budget][:objective]``
            are parsed).
        protocols: of :data:`cstwm_envs.PROTOCOLS`.
        families: scene families (of :data:`cstwm_envs.FAMILIES`).
        split: the held-out split the episodes come from (``test`` for reported numbers).
        episodes: episodes per cell, seeds ``seed_start .. seed_start + episodes - 1``.
        seed_start: first episode seed.
        max_steps: the episodes' step limit (the task's ``max_episode_steps``: the protocol places its
            events within it, and TR is measured over it).
        videos: mp4s written for the first ``videos`` episodes of each cell.
        detector: the evidence detector of the PID tracker and the planners (``learned``:
            the shipped RGB CNN; ``learned-track``: the shipped tracking detector, which keeps to the
            person it followed; ``learned-reid``: the shipped re-identifying detector, which reads the target's
            description from the first view; ``segmentation``: the privileged reference).
        planner_seed: seeds the planner and the imagined noise of world-model methods.
        rate_limit: how every planner treats the smoothness limit delta_max of its samples
            (:class:`~cstwm_torchrl.planning.cem.TrackingCEMPlanner`): ``project`` (default: samples pass through
            the platform's rate limiter before scoring) or ``penalise`` (scored as drawn, the paper's
            A_valid penalty charges them; the setting of ``results/benchmark``).
        precision, compile: how world-model planners run their passes (:class:`~cstwm_torchrl.planning.cem.PlannerConfig`:
            ``bfloat16`` autocast, ``torch.compile``); ``float32`` and eager by default.
        image_size, num_distractors: task options (:class:`cstwm_envs.TaskConfig`).
        contact: the episode semantics (:class:`cstwm_envs.TaskConfig`): ``slide`` (the default,
            EVT-Bench's: the robot slides along, the episode ends within 0.5 m of the target;
            ``results/benchmark_evt``) or ``stop`` (a blocked move ends the episode; ``results/benchmark``
            and ``results/benchmark_projected``). A results directory holds one.
    """

    methods: list[MethodArg] = field(default_factory=lambda: [MethodSpec("cst-wm"), MethodSpec("pid")])
    protocols: list[Literal[cstwm_envs.PROTOCOLS]] = field(default_factory=lambda: ["standard", "long_occlusion"])
    families: list[Literal[cstwm_envs.FAMILIES]] = field(default_factory=lambda: list(cstwm_envs.FAMILIES))
    split: Literal[tuple(cstwm_envs.SPLITS)] = "test"
    episodes: int = 5
    seed_start: int = 0
    max_steps: int = TaskConfig.max_episode_steps
    videos: int = 1
    detector: str = "learned"
    planner_seed: int = 0
    rate_limit: Literal[RATE_LIMITS] = PlannerConfig.rate_limit
    precision: Literal[PRECISIONS] = PlannerConfig.precision
    compile: bool = PlannerConfig.compile
    image_size: int = TaskConfig.image_size
    num_distractors: int = TaskConfig.num_distractors
    contact: Literal[cstwm_envs.CONTACT_MODES] = TaskConfig.contact

    def __post_init__(self):
        self.methods = [m if isinstance(m, MethodSpec) else MethodSpec.parse(str(m)) for m in self.methods]
        labels = [m.label for m in self.methods]
        if not labels or len(set(labels)) != len(labels):
            raise ValueError(f"methods must be a non-empty list of distinct labels, got {labels}")
        for name, values in (("protocols", self.protocols), ("families", self.families)):
            if not values or len(set(values)) != len(values):
                raise ValueError(f"{name} must be a non-empty list of distinct values, got {list(values)}")
        for family in self.families:  # every cell's task options, checked where they are defined
            for protocol in self.protocols:
                try:
                    self.task_config(family, protocol)
                except ValueError as error:
                    raise ValueError(f"families x protocols, cell ({family!r}, {protocol!r}): {error}") from None
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            raise ValueError(f"episodes must be an integer >= 1, got {self.episodes!r}")
        for name in ("seed_start", "videos", "planner_seed"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be an integer >= 0, got {getattr(self, name)!r}")
        self.planner_config()  # raises on a bad rate limit

    def task_config(self, family: str, protocol: str) -> TaskConfig:
        """The task options of the cell (``family``, ``protocol``)."""
        return TaskConfig(family, self.split, protocol, self.image_size, self.num_distractors, self.max_steps,
                          self.contact)

    def planner_config(self, method: MethodSpec | None = None) -> PlannerConfig:
        """How the planners plan: the rate limit, seed, precision and compilation of this benchmark, the budget
        of ``method``."""
        return PlannerConfig(DEFAULT_BUDGET if method is None else method.budget, rate_limit=self.rate_limit,
                             seed=self.planner_seed, precision=self.precision, compile=self.compile)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed_start, self.seed_start + self.episodes))

    def to_dict(self) -> dict:
        out = asdict(self)
        out["methods"] = [str(m) for m in self.methods]
        return out


# The named benchmarks (recipes/benchmark.py --preset NAME; options given with it replace its values)
PRESETS = {
    # 20 steps: the shortest episode a recovery protocol's event fits in (distractor_crossing's)
    "quick": BenchmarkConfig(protocols=["standard", "distractor_crossing"], families=["hall"], split="val", episodes=1,
                             max_steps=20),
    # 2 episodes: under the slide semantics a planner's episode runs its 200 steps (about 30 minutes in all)
    "demo": BenchmarkConfig(protocols=["standard", "long_occlusion"], families=["apartment"], split="test",
                            episodes=2),
    "full": BenchmarkConfig(methods=[MethodSpec(m) for m in ("cst-wm", "pid", "bc", "expert", "random")],
                            protocols=list(cstwm_envs.PROTOCOLS), families=list(cstwm_envs.FAMILIES), split="test",
                            episodes=5),
}
