"""Run N tracking episodes of a policy and write metrics, a table and videos.

Usage (from the repository root):

    python recipes/run_episodes.py --policy expert --family apartment --split val \
        --protocol standard --episodes 10 --out results/expert_val

One policy on one cell; ``recipes/benchmark.py`` runs many methods and cells with the same
episode loop (:func:`cstwm_torchrl.evaluation.run_episode`) and policies
(:func:`cstwm_torchrl.evaluation.build_method`). Writes ``OUT/episodes.json`` (per-episode
metrics and settings), ``OUT/summary.json`` (means with 95% bootstrap intervals), ``OUT/summary.md`` (the table) and
``OUT/videos/seed_XXXX.mp4`` (egocentric view | top-down map | evidence).
Episode seeds are ``--seed-start .. --seed-start + episodes - 1``; with the default
start 0 on val/test, episode i uses scene i of the split (see ``cstwm_envs.scenes``).
The PID tracker and the MPC planner read the learned RGB detector by default
(``--detector``), so nothing privileged is read at test time; ``--detector segmentation``
gives the GT-box reference.

CST-WM (``--policy mpc``): the MPC policy of :mod:`cstwm_torchrl.planning.mpc` (detector, VAE,
CEM planner on the world model) on the shipped ``cpu`` checkpoint or on ``--world-model``, e.g.

    python recipes/run_episodes.py --policy mpc --world-model runs/cpu_full/best --budget cpu \
        --family apartment --split val --protocol long_occlusion --episodes 5 --out results/mpc_val

``--policy sim-cem`` is the same planner with the simulator as its world model (privileged,
:mod:`cstwm_torchrl.planning.simulator_cem`): the ceiling of planning on this objective.
A planner's samples pass through the platform's rate limiter before they are scored
(``--rate-limit project``, the default); ``--rate-limit penalise`` scores them as drawn, with
the paper's A_valid penalty.

Its videos show the imagined evidence of the chosen sequence beside the view. The
objective's reference scale alpha defaults to the task's (``--target-scale``, see
:data:`cstwm_torchrl.planning.objective.TASK_TARGET_SCALE`), not the paper's 0.5.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from tqdm import tqdm

import cstwm_envs
from cstwm_envs import metrics
from cstwm_torchrl.data.tracking_env import make_env, task_of
from cstwm_torchrl.evaluation import MethodSpec, build_method, run_episode
from cstwm_torchrl.planning.cem import RATE_LIMITS

TABLE_METRICS = ["SR", "TR", "CR", "CR_contact", "F", "DRS", "ES", "Re-acq", "TTR", "Post-F", "Rec-ES"]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default="expert", choices=["expert", "pid", "random", "bc", "mpc", "sim-cem"])
    p.add_argument("--family", default="apartment", choices=list(cstwm_envs.FAMILIES))
    p.add_argument("--split", default="val", choices=list(cstwm_envs.SPLITS))
    p.add_argument("--protocol", default="standard", choices=list(cstwm_envs.PROTOCOLS))
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--num-distractors", type=int, default=2)
    p.add_argument("--videos", type=int, default=None, help="videos for the first K episodes (default: all)")
    p.add_argument("--noise-std", type=float, default=0.0, help="expert only: OU exploration noise")
    p.add_argument("--burst-prob", type=float, default=0.0, help="expert only: random-burst probability")
    p.add_argument("--detector", default="learned",
                   help="pid and mpc: evidence detector, 'learned' (the shipped RGB CNN, default), 'segmentation' "
                        "(privileged labels), a CNN checkpoint directory or 'grounding-dino:PATH'")
    p.add_argument("--world-model", type=Path,
                   help="mpc only: transition checkpoint directory (default: the shipped cpu CST-WM)")
    p.add_argument("--budget", default="cpu", help="mpc and sim-cem: planner budget (paper, fast, robot, cpu)")
    p.add_argument("--target-scale", type=float, default=None,
                   help="mpc only: alpha, the reference sqrt(H_area) of the objective (default: the task's)")
    p.add_argument("--covariance", default="diagonal", choices=["diagonal", "full"],
                   help="mpc and sim-cem: CEM covariance")
    p.add_argument("--rate-limit", default=RATE_LIMITS[0], choices=list(RATE_LIMITS),
                   help="mpc and sim-cem: project samples through the platform's rate limiter before scoring "
                        "(default) or penalise those that break delta_max (the paper's A_valid term)")
    p.add_argument("--seed", type=int, default=0, help="mpc and sim-cem: planner and imagination seed")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be >= 1")
    if args.policy != "mpc" and args.world_model is not None:
        p.error("--world-model applies to --policy mpc only")
    plans = args.policy in ("mpc", "sim-cem")
    if not plans and (args.budget != "cpu" or args.rate_limit != RATE_LIMITS[0]):
        p.error("--budget and --rate-limit apply to the planners (mpc, sim-cem) only")

    seeds = list(range(args.seed_start, args.seed_start + args.episodes))
    env = make_env(args.family, args.split, args.protocol, image_size=args.image_size,
                   num_distractors=args.num_distractors, max_episode_steps=args.max_steps, episode_seeds=seeds,
                   expert_noise_std=args.noise_std, expert_burst_prob=args.burst_prob)
    if plans:
        spec = (MethodSpec("sim-cem", budget=args.budget) if args.policy == "sim-cem" else
                MethodSpec("cst-wm" if args.world_model is None else args.world_model.name.replace(" ", "_"),
                           None if args.world_model is None else str(args.world_model), args.budget))
        policy = build_method(spec, task_of(env).robot_config, args.detector, args.seed,
                              target_scale=args.target_scale, covariance=args.covariance, rate_limit=args.rate_limit)
    else:
        policy = build_method(MethodSpec(args.policy), task_of(env).robot_config, args.detector)
    (args.out / "videos").mkdir(parents=True, exist_ok=True)
    videos = args.episodes if args.videos is None else args.videos
    records, start = [], time.time()
    bar = tqdm(seeds, desc=f"{args.policy}/{args.protocol}", unit="ep")
    for i, seed in enumerate(bar):
        video = args.out / "videos" / f"seed_{seed:04d}.mp4" if i < videos else None
        record = run_episode(env, policy, args.max_steps, video, caption=args.policy)
        record.pop("states", None)  # a planner's per-step inputs: the benchmark keeps them, this table does not
        records.append(record)
        bar.set_postfix(TR=f"{record['metrics']['TR']:.2f}", end=record["terminated_by"])
    env.close()
    summary = metrics.aggregate([r["metrics"] for r in records])
    method = f"{args.policy} [{args.detector} detector]" if args.policy in ("pid", "mpc") else args.policy
    if args.policy == "mpc":
        method = f"CST-WM {spec.name} [{args.budget} budget, {args.rate_limit} rate limit, {args.detector} detector]"
    elif args.policy == "sim-cem":
        method = f"CEM on the simulator [{args.budget} budget, {args.rate_limit} rate limit, {args.detector} detector]"
    name = f"{method} ({args.family}/{args.split}/{args.protocol})"
    table = metrics.markdown_table({name: summary}, TABLE_METRICS)
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    (args.out / "episodes.json").write_text(json.dumps({"settings": settings, "episodes": records}, indent=1))
    (args.out / "summary.json").write_text(json.dumps({"settings": settings, "summary": summary,
                                                       "wall_time_s": time.time() - start}, indent=1))
    (args.out / "summary.md").write_text(f"# {name}\n\n{args.episodes} episodes, seeds {args.seed_start}.."
                                         f"{args.seed_start + args.episodes - 1}; mean [95% bootstrap CI]\n\n{table}\n")
    print(table)
    return summary


if __name__ == "__main__":
    main()
