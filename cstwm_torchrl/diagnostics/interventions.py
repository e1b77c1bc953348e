"""Paired interventions: saved simulator states, the same candidate action sequences executed from each.

The paper's offline diagnostics (App. C "Metrics") compare every model on identical
interventions: K states saved from held-out episodes and, from each, C = 32 candidate
action sequences executed in the simulator (the state restored bit-exactly before each,
:meth:`cstwm_envs.TrackingEnv.set_state_dict`), so the simulated outcome of a candidate is
its interventional outcome from that state. :func:`collect_interventions` makes that
bank once and caches it on disk; every model is then imagined on the same bank.

States: the noise-free expert runs each held-out episode; from step ``first_step`` on,
every ``stride`` steps its state is saved (up to ``states_per_episode``).

Candidates (:func:`candidate_actions`, 32 per state, all executable: each is passed
through the platform's rate limiter from the state's previous action, so the simulator
executes exactly what the models are given):

* 1: the behaviour policy's own continuation (the expert run on from the state);
* 20: constant commands, turn rate omega in {-1, -0.5, 0, 0.5, 1} rad/s x forward speed
  vx in {-0.3, 0, 0.4, 0.8} m/s (turning toward, away and still);
* 2: sideways, vy = +-0.5 m/s;
* 9: smooth random sequences (a new uniform command in the velocity box every 5 steps).

Per state the bank stores (``state_XXXX.safetensors``, one file per state, each written atomically,
so a killed collection resumes from the states it finished; ``config.json`` records what the bank was
made with, and a resume with other settings is refused naming them): the start ``rgb`` [S, S, 3], ``latent`` [C, h, w] (the codec's),
``evidence`` [2] (the detector's reading H_0), ``evidence_label`` [2] (segmentation,
privileged), ``pose`` [3], ``prev_action`` [3]; and per candidate ``actions`` [32, T, 3],
the simulated ``sim_latent`` [32, T, C, h, w], ``sim_evidence`` [32, T, 2] (the detector
on the simulated frames), ``sim_evidence_label`` [32, T, 2], ``sim_pose`` [32, T, 3] and
``sim_contact`` [32, T] (the move was blocked).

Example:
    >>> config = InterventionConfig(family="hall", episodes=2, states_per_episode=2, horizon=10)
    >>> bank = collect_interventions("results/interventions_hall", config, detector, codec)
    >>> bank["sim_evidence"].shape           # [K, 32, T, 2]
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from tqdm import tqdm

import cstwm_envs
from cstwm_envs import TaskConfig
from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.files import WriterLock, load_tensors, read_json, save_tensors, write_json
from cstwm_torchrl.options import differences

CANDIDATES = 32
HELD_OUT_SPLITS = ("val", "test")  # the splits interventions come from, the default first
TURN_RATES = (-1.0, -0.5, 0.0, 0.5, 1.0)
FORWARD_SPEEDS = (-0.3, 0.0, 0.4, 0.8)
SIDEWAYS_SPEED = 0.5
RANDOM_HOLD_STEPS = 5
# robot-motion-only commands (vx, vy, omega) of collect_held_still: turning either way in place, forward, back, sideways
HELD_STILL_COMMANDS = ((0.0, 0.0, -1.0), (0.0, 0.0, -0.5), (0.0, 0.0, 0.5), (0.0, 0.0, 1.0), (0.4, 0.0, 0.0),
                       (-0.3, 0.0, 0.0), (0.0, -SIDEWAYS_SPEED, 0.0), (0.0, SIDEWAYS_SPEED, 0.0))


@dataclass(frozen=True)
class InterventionConfig:
    """Where the saved states come from and how far candidates run.

    Args:
        family, split, protocol: the held-out episodes (``val`` or ``test``).
        episodes: episodes (seeds ``seed_start ..``) to save states from.
        states_per_episode: states saved per episode (fewer if the episode ends first).
        first_step, stride: the first saved step and the steps between saved states.
        horizon: T, steps every candidate is executed (and imagined) for.
        image_size, num_distractors, max_episode_steps: task options.
        seed_start: first episode seed; seed: seed of the random candidates.
    """

    family: str = TaskConfig.scene_family
    split: str = HELD_OUT_SPLITS[0]
    protocol: str = TaskConfig.protocol
    episodes: int = 4
    states_per_episode: int = 4
    first_step: int = 10
    stride: int = 25
    horizon: int = 40
    image_size: int = TaskConfig.image_size
    num_distractors: int = TaskConfig.num_distractors
    max_episode_steps: int = TaskConfig.max_episode_steps
    seed_start: int = 0
    seed: int = 0

    def __post_init__(self):
        self.task_config()  # raises on bad task options (checked where they are defined)
        if self.split not in HELD_OUT_SPLITS:
            raise ValueError(f"interventions come from held-out scenes: split must be one of {HELD_OUT_SPLITS}, "
                             f"got {self.split!r}")
        for name in ("episodes", "states_per_episode", "stride", "horizon"):
            if getattr(self, name) < 1:
                raise ValueError(f"InterventionConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("first_step", "seed_start", "seed"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"InterventionConfig.{name} must be an integer >= 0, got {getattr(self, name)!r}")
        last = self.last_saved_step()
        if last + self.horizon > self.max_episode_steps:
            raise ValueError(
                f"InterventionConfig: the last saved state (step {last} = first_step {self.first_step} + "
                f"(states_per_episode {self.states_per_episode} - 1) x stride {self.stride}) plus the horizon "
                f"({self.horizon}) is step {last + self.horizon}, past the episode's end (max_episode_steps "
                f"{self.max_episode_steps}): save fewer or earlier states, or use a shorter horizon")

    def last_saved_step(self) -> int:
        """The step of an episode's last saved state."""
        return self.first_step + (self.states_per_episode - 1) * self.stride

    def task_config(self) -> TaskConfig:
        """The options of the task the states are saved from."""
        return TaskConfig(self.family, self.split, self.protocol, self.image_size, self.num_distractors,
                          self.max_episode_steps)

    def to_dict(self) -> dict:
        return asdict(self)


def executable(robot: RobotConfig, prev_action: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """``commands`` [T, 3] as the platform executes them from ``prev_action`` [3]: each step through the
    rate limiter from the step before (float64 [T, 3]), so the simulator runs exactly what a model is given."""
    previous, executed = np.asarray(prev_action, dtype=np.float64), []
    for a in commands:
        previous = robot.saturate(a, previous)[0]
        executed.append(previous)
    return np.stack(executed)


def candidate_actions(robot: RobotConfig, prev_action: np.ndarray, horizon: int, behaviour: np.ndarray,
                      rng: np.random.Generator) -> np.ndarray:
    """The 32 candidate sequences of one state (see the module docstring), executable from ``prev_action``.

    Args:
        robot: the platform (velocity box, rate limit delta_max).
        prev_action: [3] the state's previous executed action.
        horizon: T.
        behaviour: [T, 3] the behaviour policy's continuation (already executed, so valid).
        rng: draws the random candidates.

    Returns:
        [32, T, 3] float32: every step within the box and within delta_max of the step before.
    """
    if behaviour.shape != (horizon, 3):
        raise ValueError(f"behaviour must be [T={horizon}, 3], got {behaviour.shape}")
    commands = [np.tile([vx, 0.0, w], (horizon, 1)) for w in TURN_RATES for vx in FORWARD_SPEEDS]
    commands += [np.tile([0.0, vy, 0.0], (horizon, 1)) for vy in (-SIDEWAYS_SPEED, SIDEWAYS_SPEED)]
    high = robot.action_high.astype(np.float64)
    while len(commands) < CANDIDATES - 1:
        holds = rng.uniform(-high, high, size=(-(-horizon // RANDOM_HOLD_STEPS), 3))
        commands.append(np.repeat(holds, RANDOM_HOLD_STEPS, axis=0)[:horizon])
    sequences = [np.asarray(behaviour, dtype=np.float64)] + [executable(robot, prev_action, c) for c in commands]
    return np.stack(sequences).astype(np.float32)


def _numpy(value) -> np.ndarray:
    """A task output (a torch tensor on any device, or an array) as numpy."""
    return np.asarray(value.cpu() if isinstance(value, torch.Tensor) else value)


def _frame(obs) -> np.ndarray:
    return _numpy(obs["rgb"])[0]


def _run(env, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Execute ``actions`` [T, 3] from the env's current state: frames, labels, poses, contacts, humans."""
    frames, labels, poses, contacts, humans = [], [], [], [], []
    for a in actions:
        obs, _, _, _, info = env.step(a)
        frames.append(_frame(obs))
        labels.append(_numpy(info["evidence_any"]).reshape(2))
        poses.append(_numpy(obs["pose"]).reshape(3))
        contacts.append(bool(_numpy(info["contact"]).reshape(-1)[0]))
        humans.append(env.unwrapped.human_positions())
    return {"rgb": np.stack(frames), "label": np.stack(labels), "pose": np.stack(poses), "contact": np.array(contacts),
            "humans": np.stack(humans)}


@torch.no_grad()
def _encode(frames: np.ndarray, detector, codec, batch: int = 256) -> tuple[torch.Tensor, torch.Tensor]:
    images = torch.as_tensor(frames)
    evidence, latents = [], []
    for i in range(0, len(images), batch):
        evidence.append(detector.detect(images[i:i + batch])[0])
        latents.append(codec.encode(images[i:i + batch]))
    return torch.cat(evidence).float(), torch.cat(latents).float()


def _open_cache(out: Path, meta: dict) -> None:
    """Make ``out`` the cache directory of ``meta`` (``config.json``, written atomically on first use); a
    cache made with another ``meta`` is refused, naming each differing field (old -> new). Call it holding
    the directory's :class:`~cstwm_torchrl.files.WriterLock`: it also clears the temporary files a killed
    writer left."""
    meta = json.loads(json.dumps(meta))  # compared as JSON reads it back (tuples as lists)
    for stale in out.glob(".*.tmp"):  # a killed writer's unfinished file (this process holds the lock)
        stale.unlink(missing_ok=True)
    if (out / "config.json").exists():
        saved = read_json(out / "config.json")
        if saved != meta:
            raise ValueError(f"{out} holds a bank made with other settings ({'; '.join(differences(saved, meta))}); "
                             "use another directory, or the settings it was made with")
    else:
        write_json(out / "config.json", meta)


def _check_done(out: Path, prefix: str) -> None:
    """Check every state file already in ``out`` before any is computed: each bank file is written atomically,
    so it exists whole or not at all, and a damaged one (from outside) is an error naming it, rather than a
    state to skip, or to stack, crashing later."""
    for file in sorted(out.glob(f"{prefix}_*.safetensors")):
        _header(file)


def _header(file: Path) -> dict[str, tuple[str, tuple[int, ...]]]:
    """``{key: (dtype, shape)}`` of the safetensors file ``file``, read from its header (which safetensors
    checks against the file's size: a truncated file is an error naming it)."""
    try:
        with safe_open(str(file), "pt") as stream:
            return {key: (stream.get_slice(key).get_dtype(), tuple(stream.get_slice(key).get_shape()))
                    for key in stream.keys()}
    except (SafetensorError, OSError) as error:
        raise ValueError(f"{file} is truncated or not a safetensors file ({error}): the bank was damaged after it "
                         "was written; delete that file to compute its state again") from None


def _saved_states(c: InterventionConfig, done, progress: bool, desc: str):
    """Run the noise-free expert through the held-out episodes and yield ``(index, env, expert, obs, info)``
    at each saved step whose ``done(index)`` is False. State ``index`` is slot i of episode e, ``(e - seed_start) *
    states_per_episode + i``, so an episode that ends early leaves a gap rather than renumbering the rest.
    The consumer may step the env, but must restore the yielded state (``get_state_dict``) before it returns."""
    import gymnasium as gym

    from cstwm_envs.policies import make_policy

    # the task's own step limit is max_episode_steps, which the episode generator also depends on (so these
    # are the episodes the committed results were made from); InterventionConfig checks that every
    # candidate's run ends within it
    env = gym.make(cstwm_envs.ENV_ID, scene_family=c.family, split=c.split, protocol=c.protocol,
                   image_size=c.image_size, num_distractors=c.num_distractors,
                   max_episode_steps=c.max_episode_steps)
    expert = make_policy("expert", env.unwrapped.robot_config)
    saves = [c.first_step + i * c.stride for i in range(c.states_per_episode)]
    try:
        for e, episode in enumerate(tqdm(range(c.seed_start, c.seed_start + c.episodes), desc=desc, unit="ep",
                                         disable=not progress)):
            slots = [e * c.states_per_episode + i for i in range(len(saves))]
            if all(done(i) for i in slots):
                continue
            obs, info = env.reset(seed=episode)
            expert.reset(episode)
            for step in range(saves[-1] + 1):
                if step in saves and not done(slots[saves.index(step)]):
                    yield slots[saves.index(step)], env, expert, obs, info
                obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
                if bool(np.asarray(terminated).any()) or bool(np.asarray(truncated).any()):
                    break
    finally:
        env.close()


def collect_interventions(out: str | os.PathLike, config: InterventionConfig, detector, codec,
                          progress: bool = True, made_with: dict | None = None) -> dict[str, torch.Tensor]:
    """Make (or finish) the bank of paired interventions in ``out`` and return it stacked over states.

    Args:
        out: cache directory (``config.json`` + one ``state_XXXX.safetensors`` per state, each written
            atomically: a killed collection resumes from the states it finished, and its bank is the
            same as an uninterrupted one's).
        config: where states come from and the horizon.
        detector: an :class:`~cstwm_torchrl.data.detectors.ImageEvidenceDetector` (H_0 and the simulated readings).
        codec: the :class:`~cstwm_torchrl.world_model.codec.LatentCodec` of the models under test.
        progress: show a progress bar over episodes.
        made_with: what else the bank depends on (JSON; e.g. the detector's and the codec's weight digests),
            recorded in ``config.json`` beside ``config`` so that a bank made with other ones is refused.

    Returns:
        The bank, every key with a leading state dimension K (see the module docstring).

    Raises:
        ValueError: when ``out`` holds a bank made with another configuration (each differing field
            named, old -> new) or a damaged state file (named).
        cstwm_torchrl.files.WriterBusyError: another process is writing ``out``.
    """
    out = Path(out)
    meta = {"config": config.to_dict(), "candidates": CANDIDATES, **({} if made_with is None else {"made_with": made_with})}
    with WriterLock(out, "intervention bank"):
        _open_cache(out, meta)
        _check_done(out, "state")

        def file(index):
            return out / f"state_{index:04d}.safetensors"

        for index, env, expert, obs, info in _saved_states(config, lambda i: file(i).exists(), progress, "interventions"):
            rng = np.random.default_rng([config.seed, index])  # per state: a resumed bank is the same
            _save_state(file(index), env, obs, info, expert, config, rng, detector, codec)
        return load_interventions(out)


def _save_state(file: Path, env, obs, info, expert, c: InterventionConfig, rng, detector, codec) -> None:
    task = env.unwrapped
    state = task.get_state_dict()
    start_rgb = _frame(obs)
    prev_action, pose = _numpy(obs["prev_action"]).reshape(3), _numpy(obs["pose"]).reshape(3)
    # the behaviour policy's continuation, then the same state again for every candidate
    behaviour, o, i = [], obs, info
    for _ in range(c.horizon):
        behaviour.append(expert.act(o, i))
        o, _, _, _, i = env.step(behaviour[-1])
    task.set_state_dict(state)
    actions = candidate_actions(task.robot_config, prev_action, c.horizon, np.stack(behaviour), rng)
    runs = []
    for sequence in actions:
        task.set_state_dict(state)
        runs.append(_run(env, sequence))
    task.set_state_dict(state)
    frames = np.concatenate([start_rgb[None]] + [r["rgb"] for r in runs])
    evidence, latents = _encode(frames, detector, codec)
    k, t = len(runs), c.horizon
    tensors = {
        "rgb": torch.as_tensor(start_rgb), "latent": latents[0], "evidence": evidence[0],
        "evidence_label": torch.as_tensor(_numpy(info["evidence_any"]).reshape(2), dtype=torch.float32),
        "pose": torch.as_tensor(pose, dtype=torch.float32), "prev_action": torch.as_tensor(prev_action, dtype=torch.float32),
        "actions": torch.as_tensor(actions),
        "sim_latent": latents[1:].reshape(k, t, *latents.shape[1:]),
        "sim_evidence": evidence[1:].reshape(k, t, 2),
        "sim_evidence_label": torch.as_tensor(np.stack([r["label"] for r in runs]), dtype=torch.float32),
        "sim_pose": torch.as_tensor(np.stack([r["pose"] for r in runs]), dtype=torch.float32),
        "sim_contact": torch.as_tensor(np.stack([r["contact"] for r in runs])),
    }
    save_tensors(tensors, file)


def collect_held_still(out: str | os.PathLike, config: InterventionConfig, detector, codec, steps: int = 10,
                       progress: bool = True, made_with: dict | None = None) -> dict[str, torch.Tensor]:
    """Robot-motion-only runs from the same saved states as :func:`collect_interventions`: every human held
    still (:meth:`cstwm_envs.TrackingEnv.hold_humans`) while the robot executes each of the M =
    ``len(HELD_STILL_COMMANDS)`` constant commands (turning either way in place, forward, back, sideways;
    rate-limited from the state's previous action) for ``steps`` steps.

    Per state (``held_XXXX.safetensors`` in ``out``, written atomically, resumable), with index 0 the saved state itself and j
    the state after j steps: ``actions`` [M, T, 3] (executed), ``latent`` [M, T+1, C, h, w] (the codec's),
    ``evidence`` [M, T+1, 2] (the detector's reading), ``pose`` [M, T+1, 3], ``humans`` [M, T+1, N, 2]
    (world positions, constant along each run).

    Args:
        out: cache directory.
        config: where states come from (its ``horizon`` is not used).
        detector, codec, made_with: as for :func:`collect_interventions`.
        steps: T, steps per command.
        progress: show a progress bar over episodes.

    Returns:
        The runs, every key with a leading state dimension K.

    Raises:
        ValueError, cstwm_torchrl.files.WriterBusyError: as :func:`collect_interventions`.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    out = Path(out)
    meta = {"config": config.to_dict(), "steps": steps, "commands": HELD_STILL_COMMANDS,
            **({} if made_with is None else {"made_with": made_with})}
    with WriterLock(out, "held-still bank"):
        _open_cache(out, meta)
        _check_done(out, "held")
        return _collect_held_still(out, config, detector, codec, steps, progress)


def _collect_held_still(out: Path, config: InterventionConfig, detector, codec, steps: int, progress: bool
                        ) -> dict[str, torch.Tensor]:
    def file(index):
        return out / f"held_{index:04d}.safetensors"

    for index, env, _, obs, info in _saved_states(config, lambda i: file(i).exists(), progress, "held still"):
        task = env.unwrapped
        state = task.get_state_dict()
        prev_action, pose = _numpy(obs["prev_action"]).reshape(3), _numpy(obs["pose"]).reshape(3)
        actions = np.stack([executable(task.robot_config, prev_action, np.tile(c, (steps, 1)))
                            for c in HELD_STILL_COMMANDS]).astype(np.float32)
        task.hold_humans(True)
        try:
            runs = []
            for sequence in actions:
                task.set_state_dict(state)
                runs.append(_run(env, sequence))
        finally:
            task.hold_humans(False)
            task.set_state_dict(state)
        frames = np.concatenate([np.concatenate([_frame(obs)[None], r["rgb"]]) for r in runs])
        evidence, latents = _encode(frames, detector, codec)
        m = len(runs)
        humans = np.stack([np.concatenate([task.human_positions()[None], r["humans"]]) for r in runs])
        poses = np.stack([np.concatenate([pose[None], r["pose"]]) for r in runs])
        tensors = {"actions": torch.as_tensor(actions), "latent": latents.reshape(m, steps + 1, *latents.shape[1:]),
                   "evidence": evidence.reshape(m, steps + 1, 2), "pose": torch.as_tensor(poses, dtype=torch.float32),
                   "humans": torch.as_tensor(humans, dtype=torch.float32)}
        save_tensors(tensors, file(index))
    return load_interventions(out, "held")


def load_interventions(path: str | os.PathLike, prefix: str = "state") -> dict[str, torch.Tensor]:
    """The bank in ``path`` stacked over its states (``PREFIX_XXXX.safetensors``: ``state`` for
    :func:`collect_interventions`, ``held`` for :func:`collect_held_still`; nothing is unpickled).

    Raises:
        FileNotFoundError: no state files. ValueError: a file is truncated or damaged, or holds other keys,
            dtypes or shapes than the first (each named).
    """
    files = sorted(Path(path).glob(f"{prefix}_*.safetensors"))
    if not files:
        raise FileNotFoundError(f"{path} holds no saved states (run collect_interventions first)")
    layout = _header(files[0])
    for f in files[1:]:  # from the headers, before any data is read
        other = _header(f)
        if other != layout:
            problems = [f"{key} is missing" for key in sorted(set(layout) - set(other))]
            problems += [f"{key} is not in {files[0].name}" for key in sorted(set(other) - set(layout))]
            problems += [f"{key} is {other[key][0]} {list(other[key][1])}, not {layout[key][0]} {list(layout[key][1])}"
                         for key in sorted(set(layout) & set(other)) if other[key] != layout[key]]
            raise ValueError(f"{f} does not hold what {files[0].name} holds ({'; '.join(problems)}): the bank's "
                             "files come from different settings or versions; make the bank again in a new directory")
    states = [load_tensors(f) for f in files]
    return {key: torch.stack([s[key] for s in states]) for key in layout}
