"""What a closed-loop benchmark runs: :class:`BenchmarkConfig`, validated once."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cstwm_envs
from cstwm_torchrl.evaluation.methods import MethodSpec
from cstwm_torchrl.planning.cem import RATE_LIMITS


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
            (:class:`~cstwm_torchrl.planning.cem.CEMPlanner`): ``project`` (default: samples pass through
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
