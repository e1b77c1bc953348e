"""The closed-loop runner: every pending episode of a :class:`~cstwm_torchrl.evaluation.config.BenchmarkConfig`.

Every method is a TorchRL policy module (:func:`~cstwm_torchrl.evaluation.methods.build_method`),
evaluated by :func:`run_episode` on the TorchRL env of :func:`~cstwm_torchrl.data.tracking_env.make_env`
with ``env.rollout(..., break_when_any_done=True)``, the evaluation loop TorchRL's own trainers use. A
``Collector`` is not used here: it keeps stepping into the next episode after a ``done`` within its
batch, and on the planner (about a second per step on 2 cores) those discarded frames cost more than
the episodes kept.
"""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cstwm_envs import metrics
from cstwm_envs.visualize import VideoWriter, frame_for_env
from cstwm_torchrl.data.tracking_env import make_env, task_of
from cstwm_torchrl.evaluation.config import BenchmarkConfig
from cstwm_torchrl.evaluation.methods import build_method, method_train_families, method_weights
from cstwm_torchrl.evaluation.records import cell_dir, cell_name, episode_path, update_config
from cstwm_torchrl.files import WriterLock, save_tensors, write_json
from cstwm_torchrl.planning.world_model_env import STATE_KEYS


def _item(value) -> float | bool:
    return value.reshape(-1)[0].item()


RECORDED_KEYS = (*STATE_KEYS, "action")  # what a planner saw and chose, per step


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
        that writes ``latent``) ``"states"``: {key: tensor [L, ...]} of :data:`RECORDED_KEYS`, the
        start state Z, H, x, a_prev and the chosen action of every step (the closed-loop input
        of the diagnostics' per-episode |dE/da|).
    """
    task = task_of(env)  # the ManiSkill task under UnbatchedTrackingEnv (its state, for the video)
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
    # the task's collision rule: a blocked move with contact="stop", within 0.5 m of the target with "slide"
    collision, lost = bool(_item(nxt["ended_by_collision"][-1])), bool(_item(nxt["lost"][-1]))
    ended_by = "collision" if collision else ("lost" if lost else "step_limit")
    spec = task.spec_episode
    log = metrics.EpisodeLog.from_steps(steps, terminated_by=ended_by, reference_length=task.max_episode_steps,
                                        event_windows=list(spec.events))
    return {"seed": seed, "scene_seed": int(spec.scene_seed), "protocol": spec.protocol,
            "events": [list(e) for e in spec.events], "terminated_by": ended_by, "steps": len(steps),
            "wall_s": time.perf_counter() - start,
            "action_limited_rate": float(nxt["action_limited"].float().mean()),
            "metrics": metrics.episode_metrics(log), "log": log.to_dict(),
            **({"states": {k: rollout[k].detach().cpu().contiguous() for k in RECORDED_KEYS}}
               if "latent" in rollout.keys() else {})}


def run_benchmark(config: BenchmarkConfig, out: str | os.PathLike, progress: bool = True, threads: int = 1) -> dict:
    """Run every pending episode of ``config`` into ``out`` (finished episodes are skipped).

    A directory holds one benchmark: rerunning with another config raises unless only
    ``methods``, ``protocols``, ``families`` or ``episodes`` grew (then the new episodes run).
    It also raises if a method label was run before with other weights (:func:`method_weights`:
    a retrained checkpoint at the same path), since its new episodes would pool with the old.
    Processes may share ``out`` on other methods or cells; one whose pending cells another process
    is running raises :class:`~cstwm_torchrl.files.WriterBusyError` naming it, before it runs anything.

    Args:
        config: what to run.
        out: the results directory.
        progress: show a progress bar.
        threads: torch threads while it runs (restored after; recorded in each record). One per
            process: on a small machine more only contend with the renderer and other processes.

    Returns:
        ``{"ran": n, "skipped": n, "seconds": s}``.
    """
    if not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    out = Path(out)
    with contextlib.ExitStack() as locks:
        cells = [(m, f, p) for m in config.methods for f in config.families for p in config.protocols]
        for method, family, protocol in cells:  # every cell this run may write, or none
            if not all(episode_path(out, method.label, family, config.split, protocol, s).exists() for s in config.seeds):
                locks.enter_context(WriterLock(cell_dir(out, method.label, family, config.split, protocol),
                                               f"benchmark cell {method.label} {cell_name(family, config.split, protocol)}"))
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            return _run_pending(config, out, progress, threads)
        finally:
            torch.set_num_threads(before)


def _run_pending(config: BenchmarkConfig, out: Path, progress: bool, threads: int) -> dict:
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
    update_config(out, config, weights)
    total = sum(map(len, pending.values()))
    skipped = len(config.methods) * len(config.families) * len(config.protocols) * config.episodes - total
    bar = tqdm(total=total, desc="benchmark", unit="ep", disable=not progress)
    start, policies = time.perf_counter(), {}
    train_families = {m.label: method_train_families(m, config.detector) for m in config.methods}
    for (method, family, protocol), seeds in pending.items():
        env = make_env(config=config.task_config(family, protocol), episode_seeds=seeds)
        if method.label not in policies:  # one policy object per method (loading a planner takes seconds)
            planner = config.planner_config(method) if method.plans else None
            policies = {method.label: build_method(method, task_of(env).robot_config, config.detector, planner)}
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
            record.update(method=str(method), label=method.label, method_spec=method.to_dict(), family=family,
                          split=config.split,
                          denoising_passes=passes, train_families=train_families[method.label],
                          weights=weights[method.label], threads=threads)
            path = episode_path(out, method.label, family, config.split, protocol, seed)
            states = record.pop("states", None)
            if states is not None:  # before the record: a record on disk means the episode is complete
                save_tensors(states, path.with_suffix(".states.safetensors"))
            write_json(path, record)
            bar.update(1)
            bar.set_postfix(TR=f"{record['metrics']['TR']:.2f}", end=record["terminated_by"])
        env.close()
    bar.close()
    return {"ran": total, "skipped": skipped, "seconds": time.perf_counter() - start}
