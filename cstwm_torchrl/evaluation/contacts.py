"""What cut the robot's moves: the contacts of recorded benchmark episodes, by what the robot met.

A record's log flags every step whose move was cut (``contact``) but not by what. The episode is a
function of its seeds and the actions, so its planar world (no rendering) is replayed here from the actions
the record kept (a planner's states file or its trace, exact; a trace written before traces kept them exact,
rounded to 1e-4) and each cut move is told apart:

- ``static``: no person's disc within ``touch`` metres of the robot's (a wall or furniture);
- ``person in view``: the nearest distractor was in the camera's field of view and within ``view_range``
  at that step (line of sight is not checked);
- ``person seen <= W s``: it was in view at some step of the last W seconds (``windows``), not at this one;
- ``person not seen``: it was in none of the last ``max(windows)`` seconds' views.

Each cut move also keeps where it went: the commanded translation's angle off the camera's axis (beyond
half the field of view the robot moved where it did not look) and speed, the robot-target distance, and, from a
planner's states file, the target's range as the planner estimated it from its detection (its target belief's
distance where the states keep the belief, else r = k / sqrt(H_area),
:data:`~cstwm_torchrl.planning.objective.RANGE_CONSTANT`).

In slide mode the target blocks nothing, so a person is a distractor; people wait when the robot is in their
way, so a contact with one is the robot's move. The replay is checked against the record: its contact flags
and robot-target distances must equal the log's, or the episode is refused.

Example:
    >>> from cstwm_torchrl.evaluation.contacts import contact_table, recorded_contacts
    >>> print(contact_table(recorded_contacts("results/benchmark_evt_reid", ["pid"])))
"""
from __future__ import annotations

import math
import os
from collections import Counter
from pathlib import Path

import numpy as np

from cstwm_envs import TaskConfig
from cstwm_envs.robot import RobotConfig
from cstwm_envs.task import generate_episode
from cstwm_envs.world import HUMAN_RADIUS
from cstwm_torchrl.evaluation.records import SETTINGS_BEFORE_THEY_WERE_KEPT, config_labels
from cstwm_torchrl.files import load_tensors, read_json
from cstwm_torchrl.planning.belief import BELIEF_FIELDS
from cstwm_torchrl.planning.objective import RANGE_CONSTANT

WINDOWS = (1.0, 4.0)  # s: how long before a contact the person may have been seen


def contact_kinds(windows: tuple[float, ...] = WINDOWS) -> tuple[str, ...]:
    """The kinds a cut move is told apart into, in table order."""
    return ("static", "person in view", *(f"person seen <= {w:g} s" for w in windows), "person not seen")


def episode_contacts(record: dict, actions: np.ndarray, config: dict, robot: RobotConfig = RobotConfig(),
                     touch: float = 0.05, view_range: float = 2.0, windows: tuple[float, ...] = WINDOWS,
                     tolerance: float = 1e-4) -> list[dict]:
    """The cut moves of one recorded episode, replayed in its planar world.

    Args:
        record: the episode record (``family``, ``split``, ``protocol``, ``seed``, ``scene_seed``, ``log``).
        actions: [L, 3] the actions the policy sent (the states file's ``action``), L = the record's steps.
        config: the benchmark's ``config.json`` (``num_distractors``, ``max_steps``, ``contact``).
        robot: the platform.
        touch: metres between the robot's disc and a person's within which a cut move is that person's.
        view_range: metres within which a person in the field of view counts as seen.
        windows: seconds (increasing) before the contact in which the person may have been seen.
        tolerance: metres the replay's robot-target distance may differ from the log's (the record's trace
            rounds its actions to 1e-4, which a replay from them accumulates).

    Returns:
        one ``{"step", "kind", "distance", "off_axis", "speed", "target_distance"}`` per cut move: the step index,
        one of :func:`contact_kinds`, the gap (m) between the robot's disc and the nearest distractor's (inf
        without distractors), the commanded translation's angle off the camera's axis (degrees in [0, 180]; 0
        without translation) and speed (m/s), and the robot-target distance (m) after the step.

    Raises:
        ValueError: ``actions`` is not [L, 3], or the replay's contact flags or robot-target distances differ
            from the log's (the record is not the replay of these actions).
    """
    log = record["log"]
    steps = len(log["contact"])
    actions = np.asarray(actions, dtype=np.float64)
    if actions.shape != (steps, 3):
        raise ValueError(f"actions must be [{steps}, 3] (the record's steps), got {actions.shape}")
    if list(windows) != sorted(windows) or not windows or windows[0] <= 0:
        raise ValueError(f"windows must be increasing seconds > 0, got {windows!r}")
    task = TaskConfig(scene_family=record["family"], split=record["split"], protocol=record["protocol"],
                      num_distractors=config["num_distractors"], max_episode_steps=config["max_steps"],
                      contact={**SETTINGS_BEFORE_THEY_WERE_KEPT, **config}["contact"])
    _, scene, spec = generate_episode(task, robot, record["seed"], record["scene_seed"])
    world = spec.world(scene, robot)
    world.contact_mode = task.contact
    back = [round(w / robot.dt) for w in windows]
    in_view, cuts = [], []
    for t, action in enumerate(actions):
        world.step(action)
        offset = world.human_positions() - world.robot_pose[:2]
        gap = np.linalg.norm(offset, axis=1)
        distance = float(gap[0])
        if world.contact != bool(log["contact"][t]) or abs(distance - log["distance"][t]) > tolerance:
            raise ValueError(f"{record['family']}-{record['split']}-{record['protocol']} seed {record['seed']}: the "
                             f"replay departs from the record at step {t} (contact {world.contact} vs "
                             f"{log['contact'][t]}, distance {distance:.4f} vs {log['distance'][t]:.4f} m)")
        bearing = np.abs(np.remainder(np.arctan2(offset[:, 1], offset[:, 0]) - world.robot_pose[2] + np.pi,
                                      2 * np.pi) - np.pi)
        in_view.append((gap < view_range) & (bearing <= robot.fov / 2))
        if not world.contact:
            continue
        nearest = 1 + int(np.argmin(gap[1:])) if len(gap) > 1 else None
        person_gap = math.inf if nearest is None else float(gap[nearest] - HUMAN_RADIUS - robot.radius)
        if person_gap > touch:
            kind = "static"
        elif in_view[-1][nearest]:
            kind = "person in view"
        else:
            kind = next((f"person seen <= {w:g} s" for w, b in zip(windows, back)
                         if any(v[nearest] for v in in_view[-1 - b:])), "person not seen")
        off_axis = math.degrees(abs(math.atan2(action[1], action[0]))) if action[:2].any() else 0.0
        cuts.append({"step": t, "kind": kind, "distance": person_gap, "off_axis": off_axis,
                     "speed": float(np.hypot(action[0], action[1])), "target_distance": distance})
    return cuts


def read_states(path: Path) -> dict | None:
    """The planner's states file beside the record ``path`` (its per-step ``action``, ``evidence``, ...), None
    without one."""
    states = path.with_suffix(".states.safetensors")
    return load_tensors(states) if states.exists() else None


def recorded_actions(record: dict, states: dict | None) -> tuple[np.ndarray, float] | None:
    """(the actions [L, 3], the replay's distance tolerance in metres) of the episode ``record`` with its
    :func:`read_states`: from the states, else from its trace, both exact (1e-4 m); from a trace rounded to 1e-4
    (written before traces kept the commands exact), 1 cm, since the rounding accumulates; None without either."""
    if states is not None:
        return states["action"].double().numpy(), 1e-4
    trace = record.get("trace", {})
    if "action" not in trace:
        return None
    actions = np.asarray(trace["action"], dtype=np.float64)
    rounded = np.array_equal(actions, np.round(actions, 4))  # also true of an exact trace of round commands: harmless
    return actions, 0.01 if rounded else 1e-4


def estimated_ranges(states: dict | None) -> np.ndarray | None:
    """[L] the target's range (m) a planner estimated from each step's detection (nan without one), from an
    episode's :func:`read_states`: the distance from the pose to its target belief's point at the steps the
    belief saw the target, where the states keep the belief; else r = k / sqrt(H_area) of the evidence (what
    every belief estimated before its range could read the feet); None without states that keep the evidence."""
    if states is not None and "target_belief" in states:
        belief, pose = states["target_belief"].double().numpy(), states["pose"].double().numpy()
        seen = belief[:, BELIEF_FIELDS.index("seen")] > 0
        return np.where(seen, np.linalg.norm(belief[:, :2] - pose[:, :2], axis=-1), np.nan)
    evidence = None if states is None else states.get("evidence")
    if evidence is None:
        return None
    area = evidence[:, 1].double().numpy()
    with np.errstate(divide="ignore"):
        return np.where(area > 0, RANGE_CONSTANT / np.sqrt(area), np.nan)


def labels_with_actions(out: str | os.PathLike) -> list[str]:
    """The method labels of ``out``'s ``config.json`` with an episode that kept its actions, in its order."""
    episodes = Path(out) / "episodes"
    return [label for label in config_labels(read_json(Path(out) / "config.json"))
            if any(recorded_actions(read_json(p), read_states(p)) is not None
                   for p in (episodes / label).glob("*/seed_*.json"))]


def recorded_contacts(out: str | os.PathLike, labels: list[str], robot: RobotConfig = RobotConfig(),
                      **options) -> dict[str, dict]:
    """Per method label, its cut moves by kind over its episodes under ``out`` that kept their actions.

    Args:
        out: a benchmark results directory (``config.json``, ``episodes/``).
        labels: method labels (directories of ``out/episodes``).
        robot: the platform.
        **options: :func:`episode_contacts`'s ``touch``, ``view_range``, ``windows``.

    Returns:
        ``{label: {"episodes", "with_contact", "steps", "contact_steps", "outside_view", "kinds": {kind: count},
        "skipped", "moves"}}`` over the episodes whose actions were kept (:func:`recorded_actions`); ``skipped``
        counts the others (records written before traces were kept, with no states). ``outside_view`` counts the
        cut moves whose commanded translation pointed outside the camera's field of view; ``moves`` lists every
        cut move, :func:`episode_contacts`' entries with the episode's ``cell`` and ``seed`` and the planner's
        ``estimated_range`` of the target (m; None without a states file or a detection). A label with none is
        refused.
    """
    config = read_json(Path(out) / "config.json")
    kinds = contact_kinds(options.get("windows", WINDOWS))
    table = {}
    for label in labels:
        counts, episodes, with_contact, steps, skipped, moves = Counter(), 0, 0, 0, 0, []
        for path in sorted((Path(out) / "episodes" / label).glob("*/seed_*.json")):
            record = read_json(path)
            states = read_states(path)
            kept = recorded_actions(record, states)
            if kept is None:
                skipped += 1
                continue
            cuts = episode_contacts(record, kept[0], config, robot, tolerance=kept[1], **options)
            ranges = estimated_ranges(states)
            for cut in cuts:
                estimate = None if ranges is None or np.isnan(ranges[cut["step"]]) else float(ranges[cut["step"]])
                moves.append({"cell": path.parent.name, "seed": record["seed"], **cut, "estimated_range": estimate})
            counts.update(c["kind"] for c in cuts)
            episodes, with_contact = episodes + 1, with_contact + bool(cuts)
            steps += len(record["log"]["contact"])
        if not episodes:
            raise ValueError(f"{out}: no episode of {label!r} kept its actions (a states file or a trace)")
        outside = sum(m["off_axis"] > math.degrees(robot.fov / 2) for m in moves)
        table[label] = {"episodes": episodes, "with_contact": with_contact, "steps": steps,
                        "contact_steps": sum(counts.values()), "outside_view": outside,
                        "kinds": {k: counts.get(k, 0) for k in kinds}, "skipped": skipped, "moves": moves}
    return table


def contact_table(contacts: dict[str, dict]) -> str:
    """A markdown table of :func:`recorded_contacts`' counts."""
    kinds = list(next(iter(contacts.values()))["kinds"]) if contacts else list(contact_kinds())
    lines = ["| Method | episodes (without actions) | with contact | contact steps / steps | moving outside the view | "
             + " | ".join(kinds) + " |", "|---|---|---|---|---|" + "---|" * len(kinds)]
    for label, c in contacts.items():
        lines.append(f"| {label} | {c['episodes']} ({c['skipped']}) | {c['with_contact']} | {c['contact_steps']} / "
                     f"{c['steps']} | {c['outside_view']} | " + " | ".join(str(c["kinds"][k]) for k in kinds) + " |")
    return "\n".join(lines)


def moves_table(contacts: dict[str, dict]) -> str:
    """A markdown table of every cut move of :func:`recorded_contacts`, per method."""
    lines = ["| Method | episode | step | kind | off axis (deg) | speed (m/s) | target (m) | estimated range (m) |",
             "|---|---|---|---|---|---|---|---|"]
    for label, c in contacts.items():
        for m in c["moves"]:
            estimate = "" if m["estimated_range"] is None else f"{m['estimated_range']:.2f}"
            lines.append(f"| {label} | {m['cell']} {m['seed']} | {m['step']} | {m['kind']} | {m['off_axis']:.0f} | "
                         f"{m['speed']:.2f} | {m['target_distance']:.2f} | {estimate} |")
    return "\n".join(lines)
