"""Throughput benchmark of ``CSTWM-Track-v0`` (one CPU simulator per process).

Measures, in one run, and writes a JSON report (machine info included):

1. steps/s of one process at ``image_size`` 64 and 224, with 2 distractors and with
   none (the G1 target only), stepping a fixed smooth action; an episode that ends
   is reset (reset time is counted apart from step time); median per-step ms; 10
   warm-up steps first.
2. reset time: 5 resets on seeds that change the scene (seeds 0..4 on ``val``, each a
   ManiSkill reconfiguration) and 5 resets that keep the scene (seeds 20, 40, ... on
   ``val`` map to the scene of seed 0, as scene = ``SPLITS[split][seed % 20]``).
3. the speed-up of a 2-worker ``torchrl.envs.ParallelEnv`` (spawn) over a single
   :func:`cstwm_torchrl.make_env`, both doing ``rollout(N, break_when_any_done=False)``
   with a random policy (steps/s count env steps summed over workers).
4. steps/s at 64 px against the aim of 60 steps/s (reported, not asserted).

Usage::

    python benchmarks/bench_env.py [--steps 200] [--quick] [--out benchmarks/results/bench_env.json]
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = REPO / "benchmarks" / "results" / "bench_env.json"
AIM_64PX_STEPS_PER_S = 60.0
SMOOTH_ACTION = (0.3, 0.0, 0.2)
WARMUP_STEPS = 10


def make_worker_env(**kwargs):
    """Module-level env factory (picklable with ``functools.partial`` under spawn)."""
    from cstwm_torchrl import make_env

    return make_env(**kwargs)


# ---------------------------------------------------------------------------- helpers
def _ms(seconds: float) -> float:
    return round(1000.0 * seconds, 3)


def _stats_ms(times: list[float]) -> dict:
    if not times:
        return {"n": 0, "mean_ms": None, "max_ms": None, "median_ms": None}
    return {"n": len(times), "mean_ms": _ms(statistics.fmean(times)), "max_ms": _ms(max(times)),
            "median_ms": _ms(statistics.median(times))}


def machine_info() -> dict:
    """The machine and the versions of what the measurements ran on (a package that is not installed, e.g. the
    simulator on a GPU node that only plans, is named so)."""
    from importlib import metadata

    import torch

    def version(package: str) -> str:
        try:
            return metadata.version(package)
        except metadata.PackageNotFoundError:
            return "not installed"

    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        affinity = None
    return {
        "cpu_count": os.cpu_count(),
        "cpu_affinity_count": affinity,
        "platform": platform.platform(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "torch_num_threads": torch.get_num_threads(),
        "cuda_available": torch.cuda.is_available(),
        "gpu": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        **{name: version(package) for name, package in (("mani_skill", "mani_skill"), ("sapien", "sapien"),
                                                        ("torchrl", "torchrl"), ("tensordict", "tensordict"),
                                                        ("gymnasium", "gymnasium"), ("numpy", "numpy"))},
    }


def _loadavg():
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def _make_task(**kwargs):
    import gymnasium as gym

    import cstwm_envs

    return gym.make(cstwm_envs.ENV_ID, **kwargs)


# ---------------------------------------------------------------------------- 1. steps/s
def bench_steps(image_size: int, num_distractors: int, steps: int, split: str = "train") -> dict:
    """Steps/s of one process with a fixed smooth action; resets timed apart."""
    import numpy as np

    t0 = time.perf_counter()
    env = _make_task(split=split, image_size=image_size, num_distractors=num_distractors)
    construct_s = time.perf_counter() - t0
    action = np.asarray(SMOOTH_ACTION, dtype=np.float32)
    seed = 0
    reset_times: list[float] = []
    try:
        t0 = time.perf_counter()
        env.reset(seed=seed)
        first_reset_s = time.perf_counter() - t0

        def step_once(record: list[float] | None):
            nonlocal seed
            t = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            dt = time.perf_counter() - t
            if record is not None:
                record.append(dt)
            if bool(terminated[0]) or bool(truncated[0]):
                seed += 1
                t = time.perf_counter()
                env.reset(seed=seed)
                if record is not None:
                    reset_times.append(time.perf_counter() - t)

        for _ in range(WARMUP_STEPS):
            step_once(None)
        step_times: list[float] = []
        t_wall = time.perf_counter()
        for _ in range(steps):
            step_once(step_times)
        wall_s = time.perf_counter() - t_wall
    finally:
        env.close()
    step_s = sum(step_times)
    return {
        "image_size": image_size,
        "num_distractors": num_distractors,
        "split": split,
        "steps": steps,
        "construct_s": round(construct_s, 3),
        "first_reset_s": round(first_reset_s, 3),
        "steps_per_s": round(steps / step_s, 2),
        "steps_per_s_incl_resets": round(steps / wall_s, 2),
        "median_step_ms": _ms(statistics.median(step_times)),
        "mean_step_ms": _ms(statistics.fmean(step_times)),
        "p90_step_ms": _ms(sorted(step_times)[int(0.9 * (len(step_times) - 1))]),
        "max_step_ms": _ms(max(step_times)),
        "episode_resets": _stats_ms(reset_times),
    }


# ---------------------------------------------------------------------------- 2. reset time
def bench_resets(image_size: int = 64, num_distractors: int = 2) -> dict:
    """Reset time on scene-changing seeds (reconfiguration) and on same-scene seeds."""
    from cstwm_envs.scenes import scene_seed_for

    env = _make_task(split="val", image_size=image_size, num_distractors=num_distractors)
    task = env.unwrapped

    def timed_resets(seeds):
        rows = []
        for s in seeds:
            before = task._scene_seed
            t = time.perf_counter()
            env.reset(seed=s)
            dt = time.perf_counter() - t
            rows.append({"seed": s, "scene_seed": int(task._scene_seed), "expected_scene_seed":
                         scene_seed_for("val", s), "scene_changed": int(task._scene_seed) != int(before),
                         "ms": _ms(dt)})
        return rows

    try:
        # Start from scene 5 so that seed 0 (scene 1000) changes the scene too.
        env.reset(seed=5)
        new_scene = timed_resets([0, 1, 2, 3, 4])
        env.reset(seed=0)  # back on scene 1000 (untimed)
        same_scene = timed_resets([20, 40, 60, 80, 100])
    finally:
        env.close()

    def summary(rows):
        ms = [r["ms"] for r in rows]
        return {"mean_ms": round(statistics.fmean(ms), 3), "max_ms": round(max(ms), 3),
                "n_scene_changed": sum(r["scene_changed"] for r in rows), "resets": rows}

    return {"image_size": image_size, "num_distractors": num_distractors, "split": "val",
            "new_scene": summary(new_scene), "same_scene": summary(same_scene)}


# ---------------------------------------------------------------------------- 3. ParallelEnv
def _timed_reset_and_rollout(env, steps: int):
    """(reset seconds rounded to ms, rollout seconds, rollout) of one reset then ``steps`` steps."""
    t0 = time.perf_counter()
    td0 = env.reset()
    reset_s = round(time.perf_counter() - t0, 3)
    t0 = time.perf_counter()
    td = env.rollout(steps, break_when_any_done=False, auto_reset=False, tensordict=td0)
    return reset_s, time.perf_counter() - t0, td


def _count_dones(td) -> int:
    done = td.get(("next", "done"))
    return int(done.sum().item())


def bench_parallel(steps: int, num_workers: int = 2, image_size: int = 64) -> dict:
    """2-worker ParallelEnv (spawn) versus one make_env, random policy, N rollout steps."""
    import torch
    from torchrl.envs import ParallelEnv

    factory = functools.partial(make_worker_env, image_size=image_size)
    out: dict = {"image_size": image_size, "num_workers": num_workers, "rollout_steps": steps,
                 "policy": "random (action_spec.rand)", "torch_threads_before": torch.get_num_threads()}

    # Single env baseline.
    t0 = time.perf_counter()
    env = factory()
    out["single_construct_s"] = round(time.perf_counter() - t0, 3)
    try:
        env.set_seed(0)
        env.rollout(WARMUP_STEPS, break_when_any_done=False)
        out["single_reset_s"], single_s, td = _timed_reset_and_rollout(env, steps)
        out["single_episode_ends"] = _count_dones(td)
    finally:
        env.close()
    single_sps = steps / single_s

    # ParallelEnv.
    t0 = time.perf_counter()
    penv = ParallelEnv(num_workers, factory, mp_start_method="spawn")
    try:
        penv.set_seed(0)
        penv.rollout(WARMUP_STEPS, break_when_any_done=False)  # starts the workers
        out["parallel_construct_and_warmup_s"] = round(time.perf_counter() - t0, 3)
        out["parallel_reset_s"], parallel_s, td = _timed_reset_and_rollout(penv, steps)
        out["parallel_episode_ends"] = _count_dones(td)
        assert td.batch_size[:2] == torch.Size([num_workers, steps]), td.batch_size
    finally:
        penv.close()
    parallel_sps = num_workers * steps / parallel_s
    out.update({
        "torch_threads_after": torch.get_num_threads(),
        "single_steps_per_s": round(single_sps, 2),
        "single_rollout_s": round(single_s, 3),
        "parallel_total_env_steps": num_workers * steps,
        "parallel_steps_per_s": round(parallel_sps, 2),
        "parallel_rollout_s": round(parallel_s, 3),
        "speedup": round(parallel_sps / single_sps, 3),
        "note": "rollout time includes auto-resets of episodes that end inside it (same for both)",
    })
    return out


# ---------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON report path")
    parser.add_argument("--steps", type=int, default=200, help="timed steps per measurement")
    parser.add_argument("--quick", action="store_true", help="40 steps per measurement")
    args = parser.parse_args(argv)
    steps = 40 if args.quick else args.steps
    if steps < 1:
        parser.error("--steps must be >= 1")
    args.out.parent.mkdir(parents=True, exist_ok=True)

    t_start = time.perf_counter()
    report: dict = {"benchmark": "bench_env", "steps": steps, "quick": bool(args.quick),
                    "warmup_steps": WARMUP_STEPS, "smooth_action": list(SMOOTH_ACTION),
                    "machine": machine_info(), "loadavg_start": _loadavg()}

    def save():
        from cstwm_torchrl.files import write_json  # atomic: a killed run leaves the last whole report

        write_json(args.out, report)

    print(f"[bench_env] steps={steps} out={args.out}", flush=True)
    report["single_process"] = []
    for nd in (2, 0):
        for size in (64, 224):
            print(f"[bench_env] steps/s image_size={size} num_distractors={nd} ...", flush=True)
            report["single_process"].append(bench_steps(size, nd, steps))
            save()
    print("[bench_env] reset times ...", flush=True)
    report["reset"] = bench_resets()
    save()
    print("[bench_env] ParallelEnv(2) vs single env ...", flush=True)
    report["parallel"] = bench_parallel(steps)

    sps64 = next(r["steps_per_s"] for r in report["single_process"]
                 if r["image_size"] == 64 and r["num_distractors"] == 2)
    report["aim"] = {"aim_64px_steps_per_s": AIM_64PX_STEPS_PER_S, "steps_per_s_64px": sps64,
                     "ratio_to_aim": round(sps64 / AIM_64PX_STEPS_PER_S, 3),
                     "meets_aim": bool(sps64 >= AIM_64PX_STEPS_PER_S),
                     "measured_on": "image_size=64, num_distractors=2, one process"}
    report["loadavg_end"] = _loadavg()
    report["total_s"] = round(time.perf_counter() - t_start, 1)
    save()

    m = report["machine"]
    print("\n== bench_env summary ==")
    print(f"machine: {m['cpu_count']} CPUs, {m['platform']}, torch {m['torch']}, mani_skill {m['mani_skill']}, "
          f"sapien {m['sapien']}; load avg start {report['loadavg_start']} end {report['loadavg_end']}")
    for r in report["single_process"]:
        print(f"  {r['image_size']:>3} px, {r['num_distractors']} distractors: {r['steps_per_s']:7.2f} steps/s "
              f"(median {r['median_step_ms']:.1f} ms/step; incl. resets {r['steps_per_s_incl_resets']:.2f}; "
              f"{r['episode_resets']['n']} resets)")
    rs = report["reset"]
    print(f"  reset, new scene : mean {rs['new_scene']['mean_ms']:.0f} ms, max {rs['new_scene']['max_ms']:.0f} ms "
          f"({rs['new_scene']['n_scene_changed']}/5 changed scene)")
    print(f"  reset, same scene: mean {rs['same_scene']['mean_ms']:.0f} ms, max {rs['same_scene']['max_ms']:.0f} ms "
          f"({rs['same_scene']['n_scene_changed']}/5 changed scene)")
    p = report["parallel"]
    print(f"  ParallelEnv(2): {p['parallel_steps_per_s']:.2f} steps/s vs single {p['single_steps_per_s']:.2f} "
          f"-> speed-up x{p['speedup']:.2f}")
    a = report["aim"]
    print(f"  64 px vs aim {a['aim_64px_steps_per_s']:.0f} steps/s: {a['steps_per_s_64px']:.2f} "
          f"(ratio {a['ratio_to_aim']:.2f}, meets_aim={a['meets_aim']})")
    print(f"wrote {args.out} in {report['total_s']} s")
    return report


if __name__ == "__main__":
    main()
