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
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cstwm_envs import metrics
from cstwm_envs.visualize import VideoWriter, frame_for_env
from cstwm_torchrl.cluster import check_backend, ray_runtime
from cstwm_torchrl.data.tracking_env import make_env, task_of
from cstwm_torchrl.evaluation.config import BenchmarkConfig
from cstwm_torchrl.evaluation.methods import MethodSpec, build_method, method_train_families, method_weights
from cstwm_torchrl.evaluation.records import cell_dir, cell_name, episode_path, update_config
from cstwm_torchrl.files import WriterLock, save_tensors, write_bytes, write_json
from cstwm_torchrl.planning.world_model_env import STATE_KEYS


def _item(value) -> float | bool:
    return value.reshape(-1)[0].item()


RECORDED_KEYS = (*STATE_KEYS, "action")  # what a planner saw and chose, per step
# and, where its policy writes them, the detection's box and the target belief (where the planner put the target)
RECORDED_IF_WRITTEN = ("evidence_box", "target_belief")
# the record's trace (JSON, every method): where the robot went and what it commanded, where the target was,
# and a planner's detector readings, so that a committed record can be analysed without its states file
TRACE_AFTER_STEP = ("pose", "bearing", "clearance")   # after step t, like the log's distance
TRACE_AT_STEP = ("action", "evidence", "evidence_box")  # the command of step t, the readings it was chosen on
TRACE_DECIMALS = 4
# kept exact (the float32 values): the episode is a function of its seeds and the commands, so a replay from them
# (cstwm_torchrl.evaluation.contacts) retraces the record; rounded commands drift over 200 steps
TRACE_EXACT = ("action",)


def episode_trace(rollout) -> dict[str, list]:
    """The trace of a rollout [L]: ``{key: [L] or [L][width] list}`` of :data:`TRACE_AFTER_STEP` (``pose``
    [3], the odometry; ``bearing`` [1], rad: with the log's ``distance``, the target in the robot frame;
    ``clearance`` [1], m) of ``rollout["next"]`` and of those :data:`TRACE_AT_STEP` the rollout has (``action``
    [3]; a planner's ``evidence`` [2] and ``evidence_box`` [4], its detector's reading of the view before the
    step), rounded to :data:`TRACE_DECIMALS` decimals but the :data:`TRACE_EXACT` ones."""
    columns = {**{k: rollout["next", k] for k in TRACE_AFTER_STEP},
               **{k: rollout[k] for k in TRACE_AT_STEP if k in rollout.keys()}}
    trace = {}
    for key, value in columns.items():
        value = value.detach().cpu().double().numpy().reshape(rollout.shape[0], -1)
        value = value if key in TRACE_EXACT else np.round(value, TRACE_DECIMALS)
        trace[key] = (value[:, 0] if value.shape[1] == 1 else value).tolist()
    return trace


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
        "action_limited_rate", "metrics", "log", "trace"}`` (JSON-ready; ``trace``: :func:`episode_trace`),
        and for a planner (a policy
        that writes ``latent``) ``"states"``: {key: tensor [L, ...]} of :data:`RECORDED_KEYS`, the
        start state Z, H, x, a_prev and the chosen action of every step (the closed-loop input
        of the diagnostics' per-episode |dE/da|), and those of :data:`RECORDED_IF_WRITTEN` its policy wrote.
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
            "metrics": metrics.episode_metrics(log), "log": log.to_dict(), "trace": episode_trace(rollout),
            **({"states": {k: rollout[k].detach().cpu().contiguous() for k in RECORDED_KEYS
                           + tuple(k for k in RECORDED_IF_WRITTEN if k in rollout.keys())}}
               if "latent" in rollout.keys() else {})}


def run_benchmark(config: BenchmarkConfig, out: str | os.PathLike, progress: bool = True, threads: int = 1,
                  backend: str = "process", workers: int = 1) -> dict:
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
        threads: torch threads of each process that runs episodes (restored after; recorded in each
            record). One per process: on a small machine more only contend with the renderer and
            other processes.
        backend: ``process`` (the episodes run one after another in this process) or ``ray``: ``workers``
            Ray actors (:mod:`cstwm_torchrl.cluster`; each reserves ``threads`` CPUs) run one episode at
            a time each and send the record back; this process stays the one writer of ``out``, so its
            locks hold for the whole cluster. A worker whose checkpoints differ from this process's
            (:func:`method_weights`) is refused.
        workers: Ray actors (1 with ``backend="process"``).

    Returns:
        ``{"ran": n, "skipped": n, "seconds": s}``.

    Example:
        >>> run_benchmark(BenchmarkConfig(methods=["pid"], split="val", episodes=4), "results/bench_ray",
        ...               backend="ray", workers=4)
    """
    if not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    check_backend(backend)
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if backend == "process" and workers != 1:
        raise ValueError(f"workers={workers} needs backend='ray' (a local Ray instance when RAY_ADDRESS is unset)")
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
            return _run_pending(config, out, progress, threads, backend, workers)
        finally:
            torch.set_num_threads(before)


class EpisodeRunner:
    """The episodes of one benchmark config, as records: the one code path of both backends (in this
    process, and inside each Ray actor). Keeps the policy of the last method it ran (loading a planner
    takes seconds), so a run is fastest when the episodes of a method come together.

    Args:
        config: the benchmark.
        threads: torch threads of this process (recorded in each record).
    """

    def __init__(self, config: BenchmarkConfig, threads: int = 1):
        self.config, self.threads, self.policies = config, threads, {}

    def episodes(self, method: MethodSpec, family: str, protocol: str, seeds: list[int],
                 video_dir: Path | None = None) -> Iterator[dict]:
        """The records of ``method`` on the episodes ``seeds`` of a cell, in order, on one env; the mp4s of
        the config's first ``videos`` episodes go to ``video_dir`` (none when it is None)."""
        config = self.config
        env = make_env(config=config.task_config(family, protocol), episode_seeds=seeds)
        try:
            if method.label not in self.policies:
                planner = config.planner_config(method) if method.plans else None
                self.policies = {method.label: build_method(method, task_of(env).robot_config, config.detector, planner)}
            policy = self.policies[method.label]
            cell = cell_name(family, config.split, protocol)
            for seed in seeds:
                video = (video_dir / f"seed_{seed:04d}.mp4"
                         if video_dir is not None and seed < config.seed_start + config.videos else None)
                record = run_episode(env, policy, config.max_steps, video, caption=f"{method.label} {cell}")
                if record["seed"] != seed:
                    raise RuntimeError(f"the env reset to episode {record['seed']}, expected {seed}")
                passes = policy.planner.denoising_passes if method.is_world_model else 0  # M T (S): a deterministic model has S = 1
                record.update(method=str(method), label=method.label, method_spec=method.to_dict(), family=family,
                              split=config.split, denoising_passes=passes,
                              train_families=method_train_families(method, config.detector),
                              weights=method_weights(method, config.detector), threads=self.threads)
                yield record
        finally:
            env.close()


class _RayEpisodeWorker:
    """A Ray actor of :class:`EpisodeRunner`: one episode per call, its mp4 sent back as bytes."""

    def __init__(self, config: BenchmarkConfig, threads: int):
        torch.set_num_threads(threads)  # this actor's own process
        self.runner = EpisodeRunner(config, threads)

    def run(self, method: MethodSpec, family: str, protocol: str, seed: int) -> tuple[dict, bytes | None]:
        with tempfile.TemporaryDirectory() as tmp:
            [record] = self.runner.episodes(method, family, protocol, [seed], Path(tmp))  # run through: the env closes
            video = Path(tmp) / f"seed_{seed:04d}.mp4"
            return record, (video.read_bytes() if video.exists() else None)


def _commit(out: Path, config: BenchmarkConfig, record: dict, weights: dict) -> None:
    """Write one finished episode's record (and its planner states) into ``out``."""
    if record["weights"] != weights[record["label"]]:
        raise RuntimeError(f"{record['label']}: a worker ran other weights ({record['weights']}) than this process "
                           f"has ({weights[record['label']]}); install the same checkpoints on every node")
    path = episode_path(out, record["label"], record["family"], config.split, record["protocol"], record["seed"])
    states = record.pop("states", None)
    if states is not None:  # before the record: a record on disk means the episode is complete
        save_tensors(states, path.with_suffix(".states.safetensors"))
    write_json(path, record)


def _run_pending(config: BenchmarkConfig, out: Path, progress: bool, threads: int, backend: str, workers: int) -> dict:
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
    start = time.perf_counter()

    def done(record: dict) -> None:
        _commit(out, config, record, weights)
        bar.update(1)
        bar.set_postfix(TR=f"{record['metrics']['TR']:.2f}", end=record["terminated_by"])

    if backend == "process":
        runner = EpisodeRunner(config, threads)
        for (method, family, protocol), seeds in pending.items():
            bar.set_description(f"{method.label} {cell_name(family, config.split, protocol)}")
            video_dir = out / "videos" / method.label / cell_name(family, config.split, protocol)
            for record in runner.episodes(method, family, protocol, seeds, video_dir):
                done(record)
    elif total:
        with ray_runtime() as ray:
            from ray.util import ActorPool

            actor = ray.remote(num_cpus=threads)(_RayEpisodeWorker)
            pool = ActorPool([actor.remote(config, threads) for _ in range(min(workers, total))])
            tasks = [(m, f, p, s) for (m, f, p), seeds in pending.items() for s in seeds]
            for record, video in pool.map_unordered(lambda a, task: a.run.remote(*task), tasks):
                if video is not None:
                    cell = cell_name(record["family"], config.split, record["protocol"])
                    write_bytes(out / "videos" / record["label"] / cell / f"seed_{record['seed']:04d}.mp4", video)
                done(record)
    bar.close()
    return {"ran": total, "skipped": skipped, "seconds": time.perf_counter() - start}
