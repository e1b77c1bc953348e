"""Run N tracking episodes of one method and write metrics, a table and videos.

Usage (from the repository root):

    python recipes/run_episodes.py --method expert --family apartment --split val \
        --protocol standard --episodes 10 --out results/expert_val
    python recipes/run_episodes.py --method cst-wm --family apartment --split val --protocol long_occlusion \
        --episodes 5 --out results/cstwm_val                     # the shipped CST-WM at the cpu budget
    python recipes/run_episodes.py --method nwm=runs/cpu_nwm/best@robot ...   # any transition, any budget
    python recipes/run_episodes.py --help                        # every option, with its default

One method on one cell; ``recipes/benchmark.py`` runs many methods and cells with the same
episode loop (:func:`cstwm_torchrl.evaluation.run_episode`), the same methods (written as there:
``cst-wm``, ``sim-cem``, ``pid``, ``bc``, ``expert``, ``random`` or ``NAME=DIR[+HEAD][@BUDGET][:OBJECTIVE]``,
:class:`~cstwm_torchrl.evaluation.methods.MethodSpec`) and the same policies
(:func:`cstwm_torchrl.evaluation.build_method`). Writes ``OUT/episodes.json`` (per-episode
metrics and settings), ``OUT/summary.json`` (means with 95% bootstrap intervals), ``OUT/summary.md``
(the table) and ``OUT/videos/seed_XXXX.mp4`` (egocentric view | top-down map | evidence, and a
planner's imagined evidence). Episode seeds are ``--seed-start .. --seed-start + episodes - 1``;
with the default start 0 on val/test, episode i uses scene i of the split (see ``cstwm_envs.scenes``).

The PID tracker and the planners read the learned RGB detector by default (``--detector``), so
nothing privileged is read at test time; ``--detector segmentation`` gives the GT-box reference.
``sim-cem`` is CEM with the simulator as its world model (privileged,
:mod:`cstwm_torchrl.planning.simulator_cem`): the ceiling of planning on this objective. A planner's
samples pass through the platform's rate limiter before they are scored (``--rate-limit project``,
the default); ``--rate-limit penalise`` scores them as drawn, with the paper's A_valid penalty. The
objective's reference scale alpha defaults to the task's (``--target-scale``, see
:data:`cstwm_torchrl.planning.objective.TASK_TARGET_SCALE`), not the paper's 0.5.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import tyro
from tqdm import tqdm

import cstwm_envs
from cstwm_envs import TaskConfig, metrics
from cstwm_torchrl.data.tracking_env import make_env, task_of
from cstwm_torchrl.evaluation import MethodSpec, build_method, run_episode
from cstwm_torchrl.evaluation.methods import MethodArg
from cstwm_torchrl.files import write_json, write_text
from cstwm_torchrl.options import check_options
from cstwm_torchrl.planning.cem import RATE_LIMITS, PlannerConfig

TABLE_METRICS = ["SR", "TR", "CR", "CR_contact", "F", "DRS", "ES", "Re-acq", "TTR", "Post-F", "Rec-ES"]


@dataclass
class Args:
    """Episodes of one method on one cell (recipes/run_episodes.py)."""

    out: Path
    """The output directory."""
    method: MethodArg = MethodSpec("expert")
    """The method, written as the benchmark's (name[.seedK][=DIR[+HEAD]][@BUDGET][:OBJECTIVE])."""
    family: Literal[cstwm_envs.FAMILIES] = TaskConfig.scene_family
    split: Literal[tuple(cstwm_envs.SPLITS)] = "val"
    protocol: Literal[cstwm_envs.PROTOCOLS] = TaskConfig.protocol
    episodes: int = 5
    seed_start: int = 0
    max_steps: int = TaskConfig.max_episode_steps
    """The episodes' step limit (the task's max_episode_steps)."""
    image_size: int = TaskConfig.image_size
    num_distractors: int = TaskConfig.num_distractors
    contact: Literal[cstwm_envs.CONTACT_MODES] = TaskConfig.contact
    """The episode semantics: a blocked move ends the episode (stop) or slides along (slide, EVT-Bench's)."""
    videos: int | None = None
    """Videos of the first K episodes (default: all)."""
    noise_std: float = 0.0
    """expert only: OU exploration noise of its command."""
    burst_prob: float = 0.0
    """expert only: random-burst probability."""
    detector: str = "learned"
    """pid and the planners: 'learned' (the shipped RGB CNN), 'segmentation' (privileged labels), a CNN
    checkpoint directory or 'grounding-dino:PATH'."""
    target_scale: float | None = None
    """Planners: alpha, the reference sqrt(H_area) of the objective (default: the task's)."""
    covariance: Literal["diagonal", "full"] = PlannerConfig.covariance
    """Planners: the CEM covariance."""
    rate_limit: Literal[RATE_LIMITS] = PlannerConfig.rate_limit
    """Planners: project samples through the platform's rate limiter before scoring, or penalise those that
    break delta_max (the paper's A_valid term)."""
    seed: int = PlannerConfig.seed
    """Planners: the planner's and the imagination's seed."""

    def __post_init__(self):
        TaskConfig(self.family, self.split, self.protocol, self.image_size, self.num_distractors, self.max_steps,
                   self.contact)
        check_options(self, at_least_one=("episodes",), seeds=("seed_start",))
        planner_options = {"covariance": self.covariance, "rate_limit": self.rate_limit, "seed": self.seed,
                           "target_scale": self.target_scale}
        given = [k for k, v in planner_options.items() if v != getattr(Args, k)]
        if not self.method.plans and given:
            raise ValueError(f"{given} apply to the planners (cst-wm, sim-cem, NAME=DIR) only")

    @property
    def planner(self) -> PlannerConfig | None:
        """The planner's config (its budget is the method's); None for a method that does not plan."""
        if not self.method.plans:
            return None
        return PlannerConfig(self.method.budget, rate_limit=self.rate_limit, covariance=self.covariance, seed=self.seed)


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    env = make_env(args.family, args.split, args.protocol, image_size=args.image_size,
                   num_distractors=args.num_distractors, max_episode_steps=args.max_steps, contact=args.contact,
                   episode_seeds=seeds, expert_noise_std=args.noise_std, expert_burst_prob=args.burst_prob)
    policy = build_method(args.method, task_of(env).robot_config, args.detector, args.planner, args.target_scale)
    (args.out / "videos").mkdir(parents=True, exist_ok=True)
    videos = args.episodes if args.videos is None else args.videos
    records, start = [], time.time()
    bar = tqdm(seeds, desc=f"{args.method.label}/{args.protocol}", unit="ep")
    for i, seed in enumerate(bar):
        video = args.out / "videos" / f"seed_{seed:04d}.mp4" if i < videos else None
        record = run_episode(env, policy, args.max_steps, video, caption=args.method.label)
        record.pop("states", None)  # a planner's per-step inputs: the benchmark keeps them, this table does not
        records.append(record)
        bar.set_postfix(TR=f"{record['metrics']['TR']:.2f}", end=record["terminated_by"])
    env.close()
    summary = metrics.aggregate([r["metrics"] for r in records])
    method = args.method.label
    if args.method.name == "sim-cem":
        method = f"CEM on the simulator [{args.method.budget} budget, {args.rate_limit} rate limit, {args.detector} detector]"
    elif args.method.is_world_model:
        method = (f"CST-WM planner on {args.method.label} [{args.method.budget} budget, {args.rate_limit} rate limit, "
                  f"{args.detector} detector]")
    elif args.method.name == "pid":
        method = f"pid [{args.detector} detector]"
    name = f"{method} ({args.family}/{args.split}/{args.protocol})"
    table = metrics.markdown_table({name: summary}, TABLE_METRICS)
    settings = {k: (str(v) if isinstance(v, (Path, MethodSpec)) else v) for k, v in asdict(args).items()}
    settings["method"] = str(args.method)
    write_json(args.out / "episodes.json", {"settings": settings, "episodes": records})
    write_json(args.out / "summary.json", {"settings": settings, "summary": summary, "wall_time_s": time.time() - start})
    write_text(args.out / "summary.md", f"# {name}\n\n{args.episodes} episodes, seeds {args.seed_start}.."
                                        f"{args.seed_start + args.episodes - 1}; mean [95% bootstrap CI]\n\n{table}\n")
    print(table)
    return summary


if __name__ == "__main__":
    main()
