"""Logged tracking data sets: TorchRL collection into memory-mapped replay-buffer storage.

A data set is a directory::

    manifest.json        what was collected (settings, planned and committed episode
                         seeds, rows per shard, dropped counts, code version)
    shards/run_000/      a ``LazyMemmapStorage`` directory (TensorDict memmap layout:
    shards/run_001/ ...  ``meta.json`` + one ``.memmap`` file per key), one per collection run

:func:`collect` runs TorchRL's ``Collector`` (one worker) or ``MultiSyncCollector``
(spawned workers, each visiting its own list of episode seeds), or with ``backend="ray"`` the
same workers as Ray actors (``Collector(..., backend="ray")``, :mod:`cstwm_torchrl.cluster`),
with any policy module
(the logging :class:`~cstwm_torchrl.ExpertActor` by default) and receives *whole
episodes only* (``trajs_per_batch``). Each episode is filtered, written to the run's
``TensorDictReplayBuffer`` over ``LazyMemmapStorage``, and only then recorded in the
manifest, which is replaced atomically. A killed collection therefore loses at most the
episodes in flight; rows written past the manifest's count are ignored on reopening,
and a new run (``collect`` again with the same directory) collects the planned seeds
that were not committed, into a new shard.

One writer at a time: ``collect`` and :func:`write_latents` hold the data set's
:class:`~cstwm_torchrl.files.WriterLock`, so a second collection into the same directory is
refused with the holder's pid and command. Every reader checks the manifest against the
shards on disk (:func:`check_manifest`: its fields, its row counts, each shard's episode ids,
seeds and steps), so a manifest that was edited, replaced or cut short is refused with the
path and the mismatch, never trusted and never overwritten. How a collection runs (``workers``,
``threads``, ``backend``) does not change its data, so a rerun may change it: a set begun on one
machine can be finished on a Ray cluster, and the other way round.

Rows (one per executed step t; the next observation is the next row of the same
segment, so ``("next", ...)`` entries are not stored):

=====================  ===============  ==============================================
key                    shape, dtype     meaning
=====================  ===============  ==============================================
``rgb``                [S, S, 3] uint8  the view x_t
``pose``               [3] float32      odometry before the action
``prev_action``        [3] float32      a_{t-1} (executed)
``action``             [3] float32      a_t, the executed action
``evidence_any``       [2] float32      label H_t = (H_vis, H_area), any humanoid
``box_any``            [4] float32      its box
``evidence_target``    [2] float32      label from the target's pixels only
``box_target``         [4] float32      its box
``distance``           [1] float32      robot-target distance (privileged)
``in_range``           [1] bool         training-only label: 1 m <= distance <= 3 m
``contact``            [1] bool         the move of step t was blocked (collision)
``clearance``          [1] float32      the robot disc's clearance at x_t, m (privileged, training-only
                                        label: :meth:`cstwm_envs.world.PlanarWorld.clearance`)
``exploring``          [1] bool         the logging expert's command of step t was an exploration
                                        burst's or walk's (drawn independently of the target)
``done``,              [1] bool         the episode ended with step t (as TorchRL's
``terminated``,                         ``("next", ...)`` flags)
``truncated``
``episode_id``         int64            index of the episode in the manifest
``segment_id``         int64            contiguous run of kept rows (trajectory key)
``step``               int64            t within the episode
``episode_seed``,      int64            the episode and its scene
``scene_seed``
``family``, ``split``, int64            codes into ``FAMILIES``, ``SPLIT_NAMES``,
``protocol``                            ``PROTOCOLS``
=====================  ===============  ==============================================

Filtering (paper App. C): a row whose executed action was limited by the platform
(``action_limited``, |a|_inf > v_max, |omega| > omega_max or a change > delta_max) is
dropped, and the episode's rows around it become separate segments, so that
sub-trajectories sampled with ``SliceSampler(traj_key="segment_id")`` never contain it
nor cross episodes. Whole-episode collection leaves no reset fragments; an episode of
a seed that was not planned (workers go on past their lists) is discarded. Both counts
go to the manifest.
"""

from __future__ import annotations

import contextlib
import functools
import os
import subprocess
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer, TensorStorage
from torchrl.envs import StepCounter, TransformedEnv
from tqdm import tqdm

from cstwm_envs import FAMILIES, PROTOCOLS, SPLITS, TaskConfig
from cstwm_envs.evidence import VISIBILITY_THRESHOLD
from cstwm_envs.policies import ExplorationNoise
from cstwm_envs.robot import RobotConfig, compose_pose, relative_pose
from cstwm_envs.task import check_action, generate_episode
from cstwm_envs.world import HUMAN_RADIUS
from cstwm_torchrl.cluster import check_backend, ray_runtime
from cstwm_torchrl.data.expert import ExpertActor
from cstwm_torchrl.data.tracking_env import make_env
from cstwm_torchrl.files import WriterLock, atomic_directory, read_json, write_json
from cstwm_torchrl.world_model.latent_head import FREE_SPACE_RANGE, FREE_SPACE_RAYS

FORMAT = 1
SPLIT_NAMES = tuple(sorted(SPLITS))
# observation keys of step t stored as they are (the labels of x_t come with it: TorchRL puts the
# info of the step that produced x_t beside it)
OBSERVATION_KEYS = ("rgb", "pose", "prev_action", "evidence_any", "box_any", "evidence_target", "box_target")
RANGE = (1.0, 3.0)  # the in-range distance band (m) of the training-only distance label
# labels computed from the geometry after a collection (labels/NAME/), and the CLI command that writes each
ADDED_LABELS = {"clearance": "clearance-labels", "free_space": "free-space-labels",
                "people_space": "people-space-labels", "target_distance": "target-distance-labels"}
# settings of how a collection runs, not of what it collects: a rerun may change them
RUN_SETTINGS = ("workers", "threads", "backend")
# What every data set was collected with before its manifest kept the setting (CollectionConfig.of_manifest)
SETTINGS_BEFORE_THEY_WERE_KEPT = {"contact": "stop", "raw_bursts": False, "walk_prob": 0.0}


@dataclass
class CollectionConfig:
    """What to collect; validated on construction.

    Args:
        family: scene family (``apartment`` / ``hall``).
        split: ``train`` / ``val`` / ``test`` (scene-disjoint seed ranges).
        protocol: one of ``PROTOCOLS``.
        episodes: number of episodes; seeds ``seed_start .. seed_start + episodes - 1``.
        seed_start: first episode seed.
        workers: simulator processes (1: ``Collector`` in this process; more:
            ``MultiSyncCollector`` with spawned workers; with ``backend="ray"``: Ray actors).
        threads: torch threads of each simulator process (1: on a small machine more threads
            per process only contend with the other processes and the renderer); a Ray actor
            reserves as many CPUs.
        backend: ``process`` (this machine) or ``ray`` (the workers as Ray actors on the cluster
            :func:`~cstwm_torchrl.cluster.ray_runtime` connects to; the episodes come back to this
            process, the one writer).
        noise_std, burst_prob: exploration noise of the logging expert (task options
            ``expert_noise_std`` / ``expert_burst_prob``).
        raw_bursts: the expert's bursts run past its keep-away and braking rules, into walls,
            furniture and people (task option ``expert_raw_bursts``): near-contact views for the
            clearance head; collect them under ``contact="slide"``.
        walk_prob: per-step probability of a random-walk segment of the logging expert (task option
            ``expert_walk_prob``): actions drawn independently of the target, to break the confounding
            of action and next evidence (:func:`action_evidence_correlation` measures it).
        image_size, num_distractors, max_episode_steps, contact: task options (``contact``: the episode
            semantics the data set is collected under, recorded in its settings).
    """

    family: str = TaskConfig.scene_family
    split: str = TaskConfig.split
    protocol: str = TaskConfig.protocol
    episodes: int = 10
    seed_start: int = 0
    workers: int = 1
    threads: int = 1
    backend: str = "process"
    noise_std: float = 0.2
    burst_prob: float = 0.05
    raw_bursts: bool = False
    walk_prob: float = 0.0
    image_size: int = TaskConfig.image_size
    num_distractors: int = TaskConfig.num_distractors
    max_episode_steps: int = TaskConfig.max_episode_steps
    contact: str = TaskConfig.contact

    def __post_init__(self):
        self.task_config()  # raises on bad task options (checked where they are defined)
        for name in ("episodes", "workers", "threads"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {getattr(self, name)!r}")
        if not (isinstance(self.seed_start, int) and self.seed_start >= 0):
            raise ValueError(f"seed_start must be an integer >= 0, got {self.seed_start!r}")
        if self.workers > self.episodes:
            raise ValueError(f"workers ({self.workers}) must not exceed episodes ({self.episodes})")
        check_backend(self.backend)
        ExplorationNoise(RobotConfig().action_high, self.noise_std, self.burst_prob, raw_bursts=self.raw_bursts,
                         walk_prob=self.walk_prob)  # raises on bad noise settings (checked where they are defined)

    @classmethod
    def of_manifest(cls, settings: dict) -> "CollectionConfig":
        """The config a manifest's ``settings`` describe; a setting the manifest predates has the value
        every collection had before it was kept (:data:`SETTINGS_BEFORE_THEY_WERE_KEPT`), not today's default."""
        return cls(**{**SETTINGS_BEFORE_THEY_WERE_KEPT, **settings})

    def task_config(self) -> TaskConfig:
        """The options of the task the episodes run on."""
        return TaskConfig(self.family, self.split, self.protocol, self.image_size, self.num_distractors,
                          self.max_episode_steps, self.contact)

    @property
    def seeds(self) -> list[int]:
        return list(range(self.seed_start, self.seed_start + self.episodes))

    def data_settings(self) -> dict:
        """The settings that decide the data (all but :data:`RUN_SETTINGS`)."""
        return {k: v for k, v in asdict(self).items() if k not in RUN_SETTINGS}


def code_version() -> str:
    """``git describe --always --dirty`` of this checkout ("unknown" outside git), for manifests and provenance."""
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty"], cwd=Path(__file__).parent,
                              capture_output=True, text=True, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _worker_env(config: CollectionConfig, seeds: list[int]):
    torch.set_num_threads(config.threads)  # in a spawned worker: this process's own setting
    env = make_env(config=config.task_config(), episode_seeds=seeds, expert_noise_std=config.noise_std,
                   expert_burst_prob=config.burst_prob, expert_raw_bursts=config.raw_bursts,
                   expert_walk_prob=config.walk_prob)
    return TransformedEnv(env, StepCounter())  # the step index of each row


def provenance(script: str, argv, args, **record) -> dict:
    """What a training recipe records beside its weights: the command that reproduces them (``script``
    and its arguments, ``sys.argv[1:]`` when ``argv`` is None), the code version, the settings (the
    parsed ``args``, paths as strings) and ``record`` (data descriptions, figures, times).
    """
    arguments = sys.argv[1:] if argv is None else list(argv)
    settings = {k: (str(v) if isinstance(v, Path) else [str(x) for x in v] if isinstance(v, list) else v)
                for k, v in vars(args).items()}
    return {"command": " ".join(["python", script, *arguments]), "code_version": code_version(),
            "settings": settings, **record}


def trained_families(checkpoint: str | os.PathLike) -> list[str] | None:
    """The scene families a checkpoint was trained on, from the ``provenance.json`` beside it (in the
    directory or, for a recipe's ``OUT/best``, in its parent); None if no provenance names its data.

    Example:
        >>> trained_families("cstwm_torchrl/checkpoints/cstwm_cpu")
        ['apartment', 'hall']
    """
    directory = Path(checkpoint)
    for file in (directory / "provenance.json", directory.parent / "provenance.json"):
        if file.exists():
            data = read_json(file).get("train_data")
            if isinstance(data, list) and data:
                return sorted({d["settings"]["family"] for d in data})
            return None
    return None


# the manifest's fields and their JSON types (check_manifest)
MANIFEST_FIELDS = {"format": int, "settings": dict, "planned_seeds": list, "shards": list, "episodes": list,
                   "rows": int, "segments": int, "dropped": dict}
SHARD_FIELDS = {"dir": str, "rows": int}
EPISODE_FIELDS = {"episode_id": int, "episode_seed": int, "scene_seed": int, "shard": str, "steps": int, "rows": int}


def read_manifest(path: str | os.PathLike) -> dict | None:
    """The checked manifest of the data set ``path`` (:func:`check_manifest`), or None if it has none."""
    file = Path(path) / "manifest.json"
    if not file.exists():
        return None
    manifest = read_json(file)
    check_manifest(path, manifest)
    return manifest


def _fields(where: str, record, fields: dict) -> None:
    if not isinstance(record, dict):
        raise ValueError(f"{where} must be an object, got {type(record).__name__}")
    wrong = [f"{k} ({'missing' if k not in record else type(record[k]).__name__}, not {t.__name__})"
             for k, t in fields.items() if not isinstance(record.get(k), t) or isinstance(record.get(k), bool)]
    if wrong:
        raise ValueError(f"{where}: {', '.join(wrong)}")


def check_manifest(path: str | os.PathLike, manifest) -> None:
    """Raise ValueError, naming the manifest and the mismatch, unless ``manifest`` is a well-formed
    manifest of the data set directory ``path`` that agrees with the shards on disk.

    Checked: every field and its type; the settings make a valid :class:`CollectionConfig` whose
    seeds are the planned ones; episode ids count up from 0, each seed planned and committed once;
    the rows per episode add up to each shard's and the data set's; and each shard on disk holds at
    least its committed rows, whose ``episode_id``, ``episode_seed`` and ``step`` columns are those
    of the committed episodes (rows the manifest claims but no episode wrote are zeros and fail this).
    """
    path = Path(path)
    where = path / "manifest.json"

    def refuse(problem: str):
        raise ValueError(f"{where} does not match the data set: {problem}; it was edited, replaced or damaged "
                         "(restore it, or collect into a new directory)")

    try:
        _fields("the manifest", manifest, MANIFEST_FIELDS)
        for i, shard in enumerate(manifest["shards"]):
            _fields(f"shards[{i}]", shard, SHARD_FIELDS)
        for i, episode in enumerate(manifest["episodes"]):
            _fields(f"episodes[{i}]", episode, EPISODE_FIELDS)
    except ValueError as error:
        refuse(str(error))
    if manifest["format"] != FORMAT:
        refuse(f"format {manifest['format']} is not {FORMAT}")
    try:
        config = CollectionConfig.of_manifest(manifest["settings"])
    except (TypeError, ValueError) as error:
        refuse(f"its settings are not a CollectionConfig ({error})")
    if manifest["planned_seeds"] != config.seeds:
        refuse(f"planned_seeds {manifest['planned_seeds'][:5]}... are not the seeds of its settings")
    episodes, shards = manifest["episodes"], {s["dir"]: s for s in manifest["shards"]}
    if [e["episode_id"] for e in episodes] != list(range(len(episodes))):
        refuse("episode ids do not count up from 0")
    seeds = [e["episode_seed"] for e in episodes]
    if len(set(seeds)) != len(seeds) or not set(seeds) <= set(config.seeds):
        refuse("an episode seed is committed twice or was not planned")
    unknown = sorted({e["shard"] for e in episodes} - set(shards))
    if unknown or len(shards) != len(manifest["shards"]):
        refuse(f"episodes name shards it does not list ({unknown})" if unknown else "a shard is listed twice")
    for name, shard in shards.items():
        rows = sum(e["rows"] for e in episodes if e["shard"] == name)
        if rows != shard["rows"]:
            refuse(f"shard {name} lists {shard['rows']} rows, its episodes {rows}")
    if sum(s["rows"] for s in shards.values()) != manifest["rows"]:
        refuse(f"rows {manifest['rows']} is not the sum of its shards' rows")
    for name, shard in shards.items():
        if not shard["rows"]:
            continue
        directory = path / "shards" / name
        if not directory.is_dir():
            refuse(f"shard {name} is missing ({directory})")
        stored = load_memmap(directory)
        if len(stored) < shard["rows"]:
            refuse(f"shard {name} holds {len(stored)} rows, the manifest commits {shard['rows']}")
        mine = [e for e in episodes if e["shard"] == name]
        counts = torch.tensor([e["rows"] for e in mine])
        expected = {"episode_id": torch.tensor([e["episode_id"] for e in mine]),
                    "episode_seed": torch.tensor([e["episode_seed"] for e in mine])}
        for key, values in expected.items():
            if not torch.equal(stored[key][: shard["rows"]].reshape(-1), values.repeat_interleave(counts)):
                refuse(f"the {key} column of shard {name} is not that of its committed episodes")
        steps = stored["step"][: shard["rows"]].reshape(-1)
        same_episode = stored["episode_id"][1: shard["rows"]].reshape(-1) == stored["episode_id"][: shard["rows"] - 1].reshape(-1)
        if bool((same_episode & (steps[1:] <= steps[:-1])).any()):
            refuse(f"the step column of shard {name} does not increase within an episode")


def load_memmap(path: Path) -> TensorDict:
    """A memory-mapped TensorDict written by this module, read without unpickling anything.

    Raises:
        ValueError: the directory holds a pickled (non-tensor) field, which loading would execute.
    """
    try:
        return TensorDict.load_memmap(path, allow_pickle=False)
    except RuntimeError as error:
        if "pickle" not in str(error).lower():
            raise
        raise ValueError(f"{path} holds a pickled field, which this library never writes and does not load "
                         "(unpickling runs code): the data set is not one of ours or was tampered with") from None


def episode_rows(episode: TensorDict, config: CollectionConfig, episode_id: int, first_segment: int
                 ) -> tuple[TensorDict, int, int]:
    """The stored rows of one whole episode [T] from a collector (see the module table).

    Returns (rows [K], rows dropped for limited actions, number of segments).
    """
    n = episode.shape[0]
    limited = episode["next", "action_limited"].reshape(n)
    keep = ~limited
    # a new segment starts at every kept row that follows a dropped one
    starts = keep & torch.cat([torch.ones(1, dtype=torch.bool), ~keep[:-1]])
    segment = first_segment + torch.cumsum(starts.long(), 0) - 1
    distance = episode["distance"].reshape(n, 1)
    codes = {"family": FAMILIES.index(config.family), "split": SPLIT_NAMES.index(config.split),
             "protocol": PROTOCOLS.index(config.protocol)}
    rows = TensorDict({
        **{k: episode[k] for k in OBSERVATION_KEYS},
        "action": episode["next", "prev_action"],   # what the platform executed at step t
        "distance": distance,
        "in_range": (distance >= RANGE[0]) & (distance <= RANGE[1]),
        "contact": episode["next", "contact"].reshape(n, 1),
        "clearance": episode["clearance"].reshape(n, 1),
        "exploring": episode["exploring"].reshape(n, 1),
        "done": episode["next", "done"].reshape(n, 1),
        "terminated": episode["next", "terminated"].reshape(n, 1),
        "truncated": episode["next", "truncated"].reshape(n, 1),
        "episode_id": torch.full((n,), episode_id, dtype=torch.int64),
        "segment_id": segment,
        "step": episode["step_count"].reshape(n).long(),
        "episode_seed": episode["episode_seed"].reshape(n).long(),
        "scene_seed": episode["scene_seed"].reshape(n).long(),
        **{k: torch.full((n,), v, dtype=torch.int64) for k, v in codes.items()},
    }, batch_size=[n])
    return rows[keep], int(limited.sum()), int(starts.sum())


def collect(path: str | os.PathLike, config: CollectionConfig, policy=None, progress: bool = True,
            max_new_episodes: int | None = None) -> dict:
    """Collect (or finish collecting) the data set of ``config`` into ``path``.

    Args:
        path: the data set directory (created if needed). If it holds a manifest of the
            same settings (but :data:`RUN_SETTINGS`), the planned seeds it has not committed
            are collected into a new shard; other settings, or a manifest that does not match
            the shards (:func:`check_manifest`), raise ``ValueError``; another process
            collecting into it raises :class:`~cstwm_torchrl.files.WriterBusyError`.
        config: what to collect.
        policy: a TensorDict module writing ``action`` (default: the logging expert with
            ``config``'s noise).
        progress: show a tqdm bar with transitions/s.
        max_new_episodes: stop after committing this many episodes (None: all planned).

    Returns:
        The manifest (also in ``path/manifest.json``).

    Example:
        >>> manifest = collect("data/hall_val", CollectionConfig("hall", "val", episodes=4, workers=2))
        >>> manifest["rows"], manifest["dropped"]
    """
    with WriterLock(path, "data set"):
        threads = torch.get_num_threads()
        torch.set_num_threads(config.threads)  # the one-worker collector steps the env in this process
        try:
            return _collect(Path(path), config, policy, progress, max_new_episodes)
        finally:
            torch.set_num_threads(threads)


def _collect(path: Path, config: CollectionConfig, policy, progress: bool, max_new_episodes: int | None) -> dict:
    manifest = read_manifest(path) or {"format": FORMAT, "what": "CST-WM logged tracking data (cstwm_torchrl.data.datasets)",
                                       "settings": asdict(config), "planned_seeds": config.seeds, "shards": [],
                                       "episodes": [], "rows": 0, "segments": 0,
                                       "dropped": {"action_limited": 0, "unplanned_episodes": 0}}
    theirs, ours = CollectionConfig.of_manifest(manifest["settings"]).data_settings(), config.data_settings()
    if theirs != ours:
        changed = ", ".join(f"{k}: {theirs[k]!r} -> {ours[k]!r}" for k in ours if theirs[k] != ours[k])
        raise ValueError(f"{path} holds a data set with other settings ({changed}); collect into another directory")
    done = {e["episode_seed"] for e in manifest["episodes"]}
    todo = [s for s in config.seeds if s not in done]
    if max_new_episodes is not None:
        todo = todo[:max_new_episodes]
    if not todo:
        return manifest
    # a shard directory the manifest does not list holds only rows a killed run never committed
    shard = f"run_{len(manifest['shards']):03d}"
    workers = min(config.workers, len(todo))
    manifest["shards"].append({"dir": shard, "rows": 0, "code_version": code_version(),
                               "policy": "expert" if policy is None else type(policy).__name__,
                               "workers": workers, "threads": config.threads, "backend": config.backend})
    policy = policy if policy is not None else ExpertActor(RobotConfig())
    env_fns = [functools.partial(_worker_env, config, todo[i::workers]) for i in range(workers)]
    frames = config.max_episode_steps
    with contextlib.ExitStack() as runtime:
        if config.backend == "ray":
            runtime.enter_context(ray_runtime())
            runtime.enter_context(warnings.catch_warnings())  # the policy travels whole: there are no weights to sync
            warnings.filterwarnings("ignore", message="RayCollector iteration started before weight synchronization")
            # RayCollector counts frames_per_batch per episode and stops at total_frames (-1 would stop at
            # once): a bound no collection reaches; the loop below stops when the planned seeds are in
            collector = Collector(env_fns, policy, backend="ray", sync=False, frames_per_batch=frames,
                                  total_frames=frames * 2**40, trajs_per_batch=1,
                                  backend_options={"remote_configs": {"num_cpus": config.threads},
                                                   "collector_kwargs": {"traj_format": "cat"}})
        elif workers == 1:
            collector = Collector(env_fns[0], policy, frames_per_batch=frames, total_frames=-1, trajs_per_batch=1,
                                  traj_format="cat")
        else:
            collector = MultiSyncCollector(env_fns, policy, frames_per_batch=frames * workers, total_frames=-1,
                                           trajs_per_batch=1, traj_format="cat")
        _commit_episodes(path, config, manifest, collector, shard, todo, progress)
    return manifest


def _commit_episodes(path: Path, config: CollectionConfig, manifest: dict, collector, shard: str, todo: list[int],
                     progress: bool) -> None:
    """Write each planned episode ``collector`` yields into the shard, then commit it in the manifest."""
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(
        len(todo) * config.max_episode_steps, scratch_dir=path / "shards" / shard, existsok=True))
    wanted, bar, start = set(todo), tqdm(total=len(todo), unit="episode", disable=not progress), time.time()
    try:
        for episode in collector:
            seed = int(episode["episode_seed"].reshape(-1)[0])
            if seed not in wanted:
                manifest["dropped"]["unplanned_episodes"] += 1
                continue
            wanted.discard(seed)
            episode_id = len(manifest["episodes"])
            rows, dropped, segments = episode_rows(episode.cpu(), config, episode_id, manifest["segments"])
            if len(rows):
                buffer.extend(rows)
            manifest["episodes"].append({"episode_id": episode_id, "episode_seed": seed, "shard": shard,
                                         "scene_seed": int(episode["scene_seed"].reshape(-1)[0]),
                                         "steps": int(episode.shape[0]), "rows": len(rows),
                                         "dropped_action_limited": dropped})
            manifest["rows"] += len(rows)
            manifest["segments"] += segments
            manifest["shards"][-1]["rows"] += len(rows)
            manifest["dropped"]["action_limited"] += dropped
            write_json(path / "manifest.json", manifest)   # atomic: the episode is committed from here on
            bar.update(1)
            bar.set_postfix(transitions_per_s=f"{manifest['shards'][-1]['rows'] / (time.time() - start):.1f}")
            if not wanted:
                break
    finally:
        bar.close()
        collector.shutdown()


def open_dataset(path: str | os.PathLike, slice_len: int | None = None, batch_size: int | None = None
                 ) -> tuple[TensorDictReplayBuffer, dict]:
    """The committed rows of a data set as a replay buffer, and its manifest.

    The shards' memmaps are read with :func:`load_memmap` (a pickled field is refused) and cut to
    the committed row counts; the rows are concatenated in memory.

    Args:
        path: the data set directory.
        slice_len: if given, sample sub-trajectories of this length with ``SliceSampler``
            over ``segment_id`` (they never cross an episode or a dropped row).
        batch_size: default sample size (rows; a multiple of ``slice_len`` with slices).
    """
    path = Path(path)
    manifest = read_manifest(path)
    if manifest is None:
        raise FileNotFoundError(f"{path} has no manifest.json: not a data set")
    shards = [s for s in manifest["shards"] if s["rows"]]
    parts = [load_memmap(path / "shards" / s["dir"])[: s["rows"]] for s in shards]
    if not parts:
        raise ValueError(f"{path} holds no committed rows")
    for shard, part in zip(shards, parts):
        if set(part.keys()) != set(parts[0].keys()):
            raise ValueError(f"{path}: shards {shards[0]['dir']} and {shard['dir']} differ in columns "
                             f"{sorted(set(part.keys()) ^ set(parts[0].keys()))}: the data set was resumed by another "
                             "version of this library; collect into a new directory")
    rows = torch.cat([p.to_tensordict() for p in parts])
    for name, command in ADDED_LABELS.items():  # labels added later (add_clearance_labels, add_free_space_labels)
        labels = path / "labels" / f"{name}.json"
        if name in rows.keys() or not labels.is_file():
            continue
        covered = read_json(labels).get("rows")
        if covered != len(rows):
            raise ValueError(f"{labels} covers {covered} rows but the data set has {len(rows)}: "
                             f"run `cstwm {command} {path}` again")
        rows[name] = load_memmap(path / "labels" / name)[name].clone()
    sampler = SliceSampler(slice_len=slice_len, traj_key="segment_id") if slice_len else None
    kwargs = {"sampler": sampler} if sampler is not None else {}
    return TensorDictReplayBuffer(storage=TensorStorage(rows), batch_size=batch_size, **kwargs), manifest


def slice_buffer(rows: TensorDict, slice_len: int, slices: int) -> TensorDictReplayBuffer:
    """A replay buffer over ``rows`` (e.g. from :func:`read_rows`) whose samples are ``slices`` runs of
    ``slice_len`` consecutive rows, never across segments (``SliceSampler`` on ``segment_id``): a
    sample is [slices * slice_len] rows, ``.reshape(slices, slice_len)`` gives the runs."""
    return TensorDictReplayBuffer(storage=TensorStorage(rows), batch_size=slice_len * slices,
                                  sampler=SliceSampler(slice_len=slice_len, traj_key="segment_id"))


def read_rows(paths, keys, latents: str | None = None) -> tuple[TensorDict, list[dict]]:
    """The committed rows of several data sets, concatenated, with only ``keys``; and per data set a
    short description (path, settings, rows, code versions) for provenance files.

    Within each data set the rows come in episode-seed order (each episode's rows in step order):
    a collection's workers commit episodes in the order they finish, which differs between runs,
    so the storage order alone would make the same training seed draw other rows from the same
    data. ``segment_id`` and ``episode_id`` (when asked for) are renumbered in that order and
    offset per data set, so that they stay unique in the concatenation (a ``SliceSampler`` over it
    never joins two data sets).

    Args:
        paths: data set directories.
        keys: row keys to keep.
        latents: also attach the ``latent`` rows written by :func:`write_latents` under this name.

    Example:
        >>> rows, sources = read_rows(["data/apartment/train", "data/hall/train"], ["rgb", "evidence_any"])
    """
    if "latent" in keys and latents is None:
        raise ValueError("the 'latent' key needs latents=NAME (the name given to write_latents)")
    parts, sources, offsets = [], [], {"segment_id": 0, "episode_id": 0}
    for path in paths:
        buffer, manifest = open_dataset(path)
        stored = buffer[:]
        # stable sort: an episode's rows (and its segments) keep their stored step order
        order = torch.argsort(stored["episode_seed"], stable=True)
        rows = stored.select(*(k for k in keys if k != "latent"))[order]
        for key in offsets:
            if key in rows.keys():
                # consecutive ids in the new order: each id's rows are contiguous, so this keeps the grouping
                renumbered = torch.unique_consecutive(rows[key], return_inverse=True)[1]
                rows[key] = renumbered + offsets[key]
        offsets["segment_id"] += manifest["segments"]
        offsets["episode_id"] += len(manifest["episodes"])
        if latents is not None:
            rows["latent"] = read_latents(path, latents, manifest["rows"])[order]
        parts.append(rows)
        sources.append({"path": str(path), "settings": manifest["settings"], "rows": manifest["rows"],
                        "code_version": sorted({s["code_version"] for s in manifest["shards"]})})
    return torch.cat(parts), sources


def write_latents(path: str | os.PathLike, codec, name: str, batch_size: int = 256, progress: bool = True,
                  fingerprint: str | None = None, force: bool = False) -> dict:
    """Encode every committed row's view once with ``codec`` (a :class:`~cstwm_torchrl.world_model.codec.LatentCodec`)
    into ``path/latents/NAME/`` (a TensorDict memmap with ``latent`` [N, C, h, w] float32) and
    ``path/latents/NAME.json`` (rows, shape, the codec's config, ``fingerprint``). Returns that JSON record.

    With ``fingerprint`` (a digest of the codec's weights and config, e.g.
    :func:`~cstwm_torchrl.world_model.codec.codec_fingerprint`), latents already written under the same
    fingerprint for every committed row are kept as they are (their record is returned, with
    ``"skipped": True``) unless ``force``; new rows or another codec re-encode the whole data set.
    """
    path = Path(path)
    with WriterLock(path, "data set"):
        return _write_latents(path, codec, name, batch_size, progress, fingerprint, force)


def _write_latents(path: Path, codec, name: str, batch_size: int, progress: bool, fingerprint: str | None,
                   force: bool) -> dict:
    target, record_path = path / "latents" / name, path / "latents" / f"{name}.json"
    if fingerprint is not None and not force and record_path.exists():
        old, manifest = read_json(record_path), read_manifest(path)
        if old.get("fingerprint") == fingerprint and manifest is not None and old.get("rows") == manifest["rows"]:
            return dict(old, skipped=True)
    buffer, manifest = open_dataset(path)
    rgb = buffer[:]["rgb"]
    chunks = []
    with torch.no_grad():
        for i in tqdm(range(0, len(rgb), batch_size), desc=f"latents {path}", disable=not progress, unit="batch"):
            chunks.append(codec.encode(rgb[i:i + batch_size]).float().cpu())
    latent = torch.cat(chunks)
    # the JSON record is written last: latents without one (or of another row count) are never read
    record_path.unlink(missing_ok=True)
    with atomic_directory(target) as tmp:
        TensorDict({"latent": latent}, batch_size=[len(latent)]).memmap(tmp)
    record = {"rows": int(len(latent)), "shape": list(latent.shape[1:]), "codec": asdict(codec.config),
              "fingerprint": fingerprint, "code_version": code_version()}
    write_json(record_path, record)
    return record


def replay_episode(config: CollectionConfig, episode_seed: int, scene_seed: int, steps: int,
                   robot: RobotConfig = RobotConfig()) -> dict:
    """A logged episode replayed in the planar world, without rendering: the noisy expert's command is a
    function of the world's state and its seeded noise, so the replay retraces the collection.

    Returns, at each step t before its action: ``clearance`` [steps], ``pose`` [steps, 3] (the odometry),
    ``world_pose`` [steps, 3] and ``humans`` [steps, N, 2] (the humans' world positions, target first); and
    ``obstacles``, the episode's :class:`~cstwm_envs.geometry.ObstacleMap`.
    """
    task = config.task_config()
    _, layout, spec = generate_episode(task, robot, episode_seed, scene_seed)
    world = spec.world(layout, robot, config.noise_std, config.burst_prob, config.raw_bursts, config.walk_prob)
    world.contact_mode = task.contact
    clearance, pose = np.zeros(steps), np.zeros((steps, 3), np.float32)
    world_pose, humans = np.zeros((steps, 3)), np.zeros((steps, len(world.paths), 2))
    for t in range(steps):
        clearance[t], pose[t] = world.clearance(), relative_pose(spec.robot_start, world.robot_pose)
        world_pose[t], humans[t] = world.robot_pose, world.human_positions()
        # the expert's command reaches the task as float32 (info["expert_action"]), as in the collection
        world.step(check_action(np.asarray(world.expert_action(), dtype=np.float32)))
    return {"clearance": clearance, "pose": pose, "world_pose": world_pose, "humans": humans,
            "obstacles": world.obstacles}


def _replayed_episodes(path: Path, rows: TensorDict, manifest: dict, tolerance: float, what: str, progress: bool,
                       robot: RobotConfig = RobotConfig()):
    """Per logged episode of a data set with rows: (the rows' index [n], their steps [n], its
    :func:`replay_episode`, how far the replay departs from the rows' odometry), each replay within ``tolerance``
    (m, rad) of it.

    Raises:
        ValueError: a replay departs from its logged episode (nothing should be written then).
    """
    config = CollectionConfig.of_manifest(manifest["settings"])
    for episode in tqdm(manifest["episodes"], desc=f"{what} {path}", disable=not progress, unit="episode"):
        index = torch.nonzero(rows["episode_id"] == episode["episode_id"]).reshape(-1)
        if not len(index):
            continue
        replay = replay_episode(config, episode["episode_seed"], episode["scene_seed"], episode["steps"], robot)
        step = rows["step"][index]
        departure = float((torch.as_tensor(replay["pose"])[step] - rows["pose"][index]).abs().max())
        if not departure <= tolerance:
            raise ValueError(f"{path}: the replay of episode seed {episode['episode_seed']} departs from its logged "
                             f"odometry by {departure:.3g} (more than {tolerance}): the data set was collected by "
                             "another version of the task; nothing was written")
        yield index, step, replay, departure


def _write_added_label(path: Path, name: str, label: torch.Tensor, record: dict) -> dict:
    """``label`` [N, ...] as ``path/labels/NAME/`` (a TensorDict memmap in the rows' order) and its record
    ``path/labels/NAME.json`` (with ``rows`` and the code version), written last, atomically."""
    record_path = path / "labels" / f"{name}.json"
    record_path.unlink(missing_ok=True)  # the record goes last: labels without it are never read
    with atomic_directory(path / "labels" / name) as tmp:
        TensorDict({name: label}, batch_size=[len(label)]).memmap(tmp)
    record = {"rows": len(label), **record, "code_version": code_version()}
    write_json(record_path, record)
    return record


def add_clearance_labels(path: str | os.PathLike, progress: bool = True, tolerance: float = 1e-4) -> dict:
    """The ``clearance`` label of every committed row of a data set collected before rows kept it, from the
    scene geometry (:func:`replay_episode`), written to ``path/labels/clearance/`` (a TensorDict memmap,
    ``clearance`` [N, 1] in the rows' order) and ``path/labels/clearance.json``; :func:`open_dataset` then
    reads it as the rows' column. Each replay must retrace its episode's logged odometry to within
    ``tolerance`` (m, rad), or nothing is written. Returns the JSON record.

    Raises:
        ValueError: the rows already have the label, or a replay departs from its logged episode.
    """
    path = Path(path)
    with WriterLock(path, "data set"):
        buffer, manifest = open_dataset(path)
        rows = buffer[:]
        if "clearance" in rows.keys():
            raise ValueError(f"{path} already has the clearance label")
        label, error = torch.zeros(len(rows), 1), 0.0
        for index, step, replay, departure in _replayed_episodes(path, rows, manifest, tolerance, "clearance",
                                                                 progress):
            label[index, 0] = torch.as_tensor(replay["clearance"], dtype=torch.float32)[step]
            error = max(error, departure)
        return _write_added_label(path, "clearance", label, {"max_odometry_departure": error})


def free_space(obstacles, robot: RobotConfig, pose: np.ndarray, rays: int = FREE_SPACE_RAYS,
               max_range: float = FREE_SPACE_RANGE) -> np.ndarray:
    """The free space in view: for world poses [N, 3], the distance [N, rays] (m) from the robot's centre
    along each of the image's ``rays`` column bearings (:meth:`~cstwm_envs.robot.RobotConfig.column_bearings`,
    left to right) to the first static obstacle (:meth:`~cstwm_envs.geometry.ObstacleMap.ray_distance`; people
    are not obstacles here, they move), capped at ``max_range``."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.ndim != 2 or pose.shape[1] != 3:
        raise ValueError(f"pose must be [N, 3] world poses, got {pose.shape}")
    headings = pose[:, 2:3] + robot.column_bearings(rays)[None]
    return obstacles.ray_distance(pose[:, None, :2], headings, max_range)


def people_space(obstacles, robot: RobotConfig, pose: np.ndarray, humans: np.ndarray, rays: int = FREE_SPACE_RAYS,
                 max_range: float = FREE_SPACE_RANGE) -> np.ndarray:
    """The people in view: for world poses [N, 3] and the humans' world positions [N, H, 2] (discs of
    ``HUMAN_RADIUS``, the target among them), the distance [N, rays] (m) from the robot's centre along each
    image column's bearing (as :func:`free_space`'s) to the first person's disc, capped at ``max_range``
    (0 for a column whose ray starts inside a disc). A person behind the column's first static obstacle is
    out of view: the column reads ``max_range`` there."""
    pose, humans = np.asarray(pose, dtype=np.float64), np.asarray(humans, dtype=np.float64)
    if pose.ndim != 2 or pose.shape[1] != 3 or humans.ndim != 3 or humans.shape[::2] != (len(pose), 2):
        raise ValueError(f"pose must be [N, 3] world poses and humans [N, H, 2] positions, got {pose.shape} "
                         f"and {humans.shape}")
    headings = pose[:, 2:3] + robot.column_bearings(rays)[None]              # [N, R]
    direction = np.stack([np.cos(headings), np.sin(headings)], -1)          # [N, R, 2]
    offset = humans[:, None] - pose[:, None, None, :2]                       # [N, 1, H, 2]
    along = (offset * direction[:, :, None]).sum(-1)                         # [N, R, H]
    miss = (offset ** 2).sum(-1) - along ** 2                                # squared distance of a centre to the ray
    hit = along - np.sqrt(np.clip(HUMAN_RADIUS ** 2 - miss, 0, None))      # where the ray enters the disc
    inside = (offset ** 2).sum(-1) <= HUMAN_RADIUS ** 2
    distance = np.where(inside, 0.0, np.where((miss <= HUMAN_RADIUS ** 2) & (hit >= 0), hit, np.inf)).min(-1)
    wall = obstacles.ray_distance(pose[:, None, :2], headings, max_range)
    return np.where(distance <= wall, np.minimum(distance, max_range), max_range)


def add_people_space_labels(path: str | os.PathLike, rays: int = FREE_SPACE_RAYS, max_range: float = FREE_SPACE_RANGE,
                            progress: bool = True, tolerance: float = 0.01, robot: RobotConfig = RobotConfig()) -> dict:
    """The ``people_space`` label [N, rays] (:func:`people_space`) of every committed row of a data set, from a
    replay of each episode (:func:`replay_episode`: the humans yield to the robot, so where they stood depends on
    the robot's path, which the replay retraces to within ``tolerance`` m, or nothing is written; a slide's
    first-contact search can part from the logged path by a fraction of a millimetre, which moves no person's
    label, so the default is 1 cm rather than the clearance labels' 0.1 mm), written to
    ``path/labels/people_space/`` and ``path/labels/people_space.json`` (with ``rays`` and ``max_range``);
    :func:`open_dataset` then reads it as the rows' column; rerunning it replaces it. Labels of the people in
    view for a :class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead` of ``label="people_space"``, from
    the geometry at training time only. Returns the JSON record.

    Raises:
        ValueError: a replay departs from its logged episode.
    """
    return _add_replayed_label(path, "people_space", rays, lambda replay, step: people_space(
        replay["obstacles"], robot, replay["world_pose"][step], replay["humans"][step], rays, max_range),
        {"rays": rays, "max_range": max_range}, progress, tolerance, robot)


def add_target_distance_labels(path: str | os.PathLike, progress: bool = True, tolerance: float = 0.01,
                               robot: RobotConfig = RobotConfig()) -> dict:
    """The ``target_distance`` label [N, 1] of every committed row of a data set: the distance (m) from the robot's
    centre to the target's at that row, from a replay of each episode (:func:`replay_episode`, retracing the logged
    odometry to within ``tolerance`` m as :func:`add_people_space_labels` does, or nothing is written), written to
    ``path/labels/target_distance/`` and ``path/labels/target_distance.json``; :func:`open_dataset` then reads it as
    the rows' column; rerunning it replaces it. The reference of a range estimate's error (``recipes/eval_detector.py
    --ranges``), from the geometry at evaluation or training time only. Returns the JSON record.

    Raises:
        ValueError: a replay departs from its logged episode.
    """
    return _add_replayed_label(path, "target_distance", 1, lambda replay, step: np.linalg.norm(
        replay["humans"][step, 0] - replay["world_pose"][step, :2], axis=-1)[:, None], {}, progress, tolerance, robot)


def _add_replayed_label(path, name: str, width: int, label_of, record: dict, progress: bool, tolerance: float,
                        robot: RobotConfig) -> dict:
    """Label every committed row of the data set ``path`` from a replay of its episodes: ``label_of(replay, steps)``
    -> [n, width] for an episode's :func:`replay_episode` and its rows' steps [n]; written as ``name`` with
    ``record`` and the largest odometry departure (:func:`_write_added_label`)."""
    path = Path(path)
    with WriterLock(path, "data set"):
        buffer, manifest = open_dataset(path)
        rows = buffer[:]
        label, error = torch.zeros(len(rows), width), 0.0
        for index, step, replay, departure in _replayed_episodes(path, rows, manifest, tolerance,
                                                                 name.replace("_", " "), progress, robot):
            label[index] = torch.as_tensor(label_of(replay, step.numpy()), dtype=torch.float32)
            error = max(error, departure)
        return _write_added_label(path, name, label, {**record, "max_odometry_departure": error})


def add_free_space_labels(path: str | os.PathLike, rays: int = FREE_SPACE_RAYS, max_range: float = FREE_SPACE_RANGE,
                          progress: bool = True, robot: RobotConfig = RobotConfig()) -> dict:
    """The ``free_space`` label [N, rays] (:func:`free_space`) of every committed row of a data set, from its
    episodes' scene geometry and the rows' logged odometry (no replay: the odometry is relative to the episode's
    start pose, which the episode's seed gives), written to ``path/labels/free_space/`` and
    ``path/labels/free_space.json`` (with ``rays`` and ``max_range``); :func:`open_dataset` then reads it as the
    rows' column. Labels of the image's free space for :class:`~cstwm_torchrl.world_model.latent_head.FreeSpaceHead`,
    from the geometry at training time only. Every logged position must be clear of the episode's obstacles (the
    task never leaves the robot's disc in one), or nothing is written. Returns the JSON record.

    Raises:
        ValueError: a row's position is inside an obstacle of its episode as this version generates it.
    """
    path = Path(path)
    with WriterLock(path, "data set"):
        buffer, manifest = open_dataset(path)
        rows = buffer[:]
        task = CollectionConfig.of_manifest(manifest["settings"]).task_config()
        label = torch.zeros(len(rows), rays)
        for episode in tqdm(manifest["episodes"], desc=f"free space {path}", disable=not progress, unit="episode"):
            index = torch.nonzero(rows["episode_id"] == episode["episode_id"]).reshape(-1)
            if not len(index):
                continue
            _, layout, spec = generate_episode(task, robot, episode["episode_seed"], episode["scene_seed"])
            obstacles = spec.obstacle_map(layout)
            world = compose_pose(spec.robot_start, rows["pose"][index].double().numpy())
            overlap = robot.radius - float(obstacles.signed_distance(world[:, :2]).min())
            if overlap > 1e-3:
                raise ValueError(f"{path}: episode seed {episode['episode_seed']} puts the robot {overlap:.3g} m into "
                                 "an obstacle: the data set was collected by another version of the task; nothing "
                                 "was written")
            label[index] = torch.as_tensor(free_space(obstacles, robot, world, rays, max_range), dtype=torch.float32)
        return _write_added_label(path, "free_space", label, {"rays": rays, "max_range": max_range})


def read_latents(path: str | os.PathLike, name: str, rows: int) -> torch.Tensor:
    """The ``latent`` rows [rows, C, h, w] written by :func:`write_latents`, or a clear error."""
    path = Path(path)
    record_path = path / "latents" / f"{name}.json"
    if not record_path.is_file():
        raise FileNotFoundError(f"{path} has no latents named {name!r}: run recipes/encode_latents.py first")
    record = read_json(record_path)
    if record.get("rows") != rows:
        raise ValueError(f"{path}: latents {name!r} cover {record.get('rows')} rows but the data set has {rows} "
                         f"(episodes were added): run recipes/encode_latents.py again")
    latent = load_memmap(path / "latents" / name)["latent"]
    if list(latent.shape) != [rows, *record.get("shape", [])]:
        raise ValueError(f"{path / 'latents' / name} holds latents {list(latent.shape)}, its record {record_path} "
                         f"says [{rows}, {', '.join(map(str, record.get('shape', [])))}]: encode them again")
    return latent.clone()


def action_evidence_correlation(rows: TensorDict) -> dict:
    """Pearson correlation of the executed action a_t with the target's next evidence, over the consecutive
    row pairs (t, t+1) of each segment: the confounding of logged data that the paper's mask is built
    against (the expert turns toward the target and slows near it, so a_t and H_{t+1} share a cause).

    Args:
        rows: data-set rows [N] in their stored order (``action`` [N, 3], ``evidence_target`` [N, 2],
            ``box_target`` [N, 4], ``segment_id`` [N]).

    Returns ``{component: {"vis": r, "area": r, "offset": r}}`` for ``vx``, ``vy``, ``omega``, where vis and
    area are H_{t+1} and offset is the next box's horizontal centre minus 0.5 (pairs where the target has a
    box at t+1); ``max_abs`` is the largest |r| and ``pairs`` the number of pairs. A correlation of a
    constant column is None.

    Example:
        >>> rows, _ = read_rows(["data/evt/hall/train"], ["action", "evidence_target", "box_target", "segment_id"])
        >>> action_evidence_correlation(rows)["omega"]["offset"]
    """
    same = rows["segment_id"][1:] == rows["segment_id"][:-1]
    action = rows["action"][:-1][same].double()
    evidence = rows["evidence_target"][1:][same].double()
    box = rows["box_target"][1:][same].double()
    boxed = box[:, 0] >= 0
    offset = (box[:, 0] + box[:, 2]) / 2 - 0.5

    def pearson(x, y):
        if len(x) < 2 or x.std() == 0 or y.std() == 0:
            return None
        return float(torch.corrcoef(torch.stack([x, y]))[0, 1])

    table = {name: {"vis": pearson(action[:, i], evidence[:, 0]), "area": pearson(action[:, i], evidence[:, 1]),
                    "offset": pearson(action[boxed, i], offset[boxed])}
             for i, name in enumerate(("vx", "vy", "omega"))}
    values = [abs(r) for cells in table.values() for r in cells.values() if r is not None]
    return {**table, "max_abs": max(values) if values else None, "pairs": int(same.sum())}


def summarise(path: str | os.PathLike) -> dict:
    """Counts and distributions of a data set: rows, episodes, scenes, the fraction of rows with the
    target visible (label H_vis >= the visibility threshold), in-range, contact and near (clearance < 0.3 m;
    None for a data set without the clearance label) fractions, the fraction of rows whose command was an
    exploration burst's or walk's (None for a data set that predates the ``exploring`` column), a
    10-bin histogram of each action component over its limits, and :func:`action_evidence_correlation`.

    Example:
        >>> print(json.dumps(summarise("data/apartment/train"), indent=1))
    """
    buffer, manifest = open_dataset(path)
    rows = buffer[:]
    high = torch.as_tensor(RobotConfig().action_high, dtype=torch.float32)
    action = rows["action"]
    histograms = {name: torch.histc(action[:, i], bins=10, min=-float(high[i]), max=float(high[i])).long().tolist()
                  for i, name in enumerate(("vx", "vy", "omega"))}
    return {
        "settings": manifest["settings"], "rows": manifest["rows"], "episodes": len(manifest["episodes"]),
        "scenes": sorted({e["scene_seed"] for e in manifest["episodes"]}),
        "segments": manifest["segments"], "dropped": manifest["dropped"],
        "visible_fraction": float((rows["evidence_target"][:, 0] >= VISIBILITY_THRESHOLD).float().mean()),
        "any_humanoid_visible_fraction": float((rows["evidence_any"][:, 0] >= VISIBILITY_THRESHOLD).float().mean()),
        "in_range_fraction": float(rows["in_range"].float().mean()),
        "contact_fraction": float(rows["contact"].float().mean()),
        # rows within the tracking objective's clearance margin (0.3 m) of an obstacle or person
        "near_fraction": float((rows["clearance"] < 0.3).float().mean()) if "clearance" in rows.keys() else None,
        "exploring_fraction": float(rows["exploring"].float().mean()) if "exploring" in rows.keys() else None,
        "action_histograms": histograms,
        "action_evidence_correlation": action_evidence_correlation(rows),
    }
