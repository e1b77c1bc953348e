"""Embodied visual tracking metrics computed from a logged episode.

Everything here works on plain arrays (an :class:`EpisodeLog`), so any logged
episode can be scored without the simulator. The env imports
:func:`lost_counter_exceeded` to decide its own "lost" termination, so the
termination and the metric agree by construction.

Conventions
-----------
* One episode has ``L`` control steps, ``t = 0..L-1``; every logged value is
  measured *after* the action of step ``t``. All per-step arrays have shape ``[L]``.
* Two notions of "the target is in the image" are used, on purpose:

  - ``visible_t``  = ``min_pixel_fraction <= target_pixel_fraction_t <= max_pixel_fraction``
    (EVT-Bench: enough pixels, but not a target filling the image). Used by
    following, F, TR, SR and ES.
  - ``seen_t`` = ``target_pixel_fraction_t >= min_pixel_fraction`` (no upper bound).
    Used by the loss / re-acquisition logic: a target that fills the image is
    too close, but it is not *lost*.

* Distance comparisons: ``following`` uses ``distance <= follow_max_distance``;
  the range is the closed interval ``[range_min, range_max]``; distance collision
  is strict ``distance < collision_distance``; "beyond lost_distance" is strict
  ``distance > lost_distance``.

Per-episode metric keys returned by :func:`episode_metrics`::

    SR, TR, CR, CR_contact, CR_any, contact_rate, F, DRS, ES,
    Re-acq, TTR, Post-F, Rec-ES, length, lost, collision

CR is EVT-Bench's (the robot came within 0.5 m of the target), CR_contact flags an episode with
any blocked move, contact_rate is the share of its steps with a blocked move (in the task's
``contact="slide"`` semantics an episode goes on after a contact, so it can have many).

Undefined values are ``NaN`` (e.g. recovery metrics of an episode without any
loss event or protocol window); :func:`aggregate` ignores them.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, fields
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
from scipy import stats

__all__ = [
    "METRIC_NAMES",
    "RECOVERY_METRIC_NAMES",
    "TERMINATIONS",
    "MetricThresholds",
    "EpisodeLog",
    "is_visible",
    "is_seen",
    "in_range",
    "is_following",
    "lost_counter_exceeded",
    "check_termination",
    "find_loss_events",
    "find_reacquisition",
    "evt_success",
    "evt_tracking_rate",
    "distance_collision",
    "contact_collision",
    "contact_rate",
    "following_rate",
    "distance_in_range_rate",
    "episode_success",
    "recovery_metrics",
    "episode_metrics",
    "aggregate",
    "markdown_table",
    "table",
]

TERMINATIONS = ("collision", "lost", "step_limit")
RECOVERY_METRIC_NAMES = ("Re-acq", "TTR", "Post-F", "Rec-ES")
METRIC_NAMES = (
    "SR",
    "TR",
    "CR",
    "CR_contact",
    "CR_any",
    "contact_rate",
    "F",
    "DRS",
    "ES",
    *RECOVERY_METRIC_NAMES,
    "length",
    "lost",
    "collision",
)


# --------------------------------------------------------------------------- #
# Thresholds
# --------------------------------------------------------------------------- #
@dataclass(frozen=True)
class MetricThresholds:
    """All thresholds used by the metrics (distances in metres, fractions of the image).

    Attributes:
        follow_max_distance: EVT-Bench following needs ``distance <= 3 m``.
        range_min, range_max: the following range ``[1, 3] m`` (DRS, F, SR with a finished target).
        min_pixel_fraction: target visible needs ``fraction >= 0.0098``
            (EVT-Bench: > 3000 target pixels of a 640x480 image, ~0.98 %).
        max_pixel_fraction: ... and ``fraction <= 0.30`` of the image.
        collision_distance: EVT-Bench CR: the robot-target distance was ever ``< 0.5 m``.
        lost_distance, lost_steps: "lost" termination: more than ``lost_steps`` (20)
            consecutive steps with ``distance > lost_distance`` (4 m).
        loss_min_steps: a loss event is ``>= 3`` consecutive steps with the target not seen.
        reacquire_steps: re-acquired = target seen for ``2`` consecutive steps.
        es_min_following: episode success needs ``F >= 0.5``.
    """

    follow_max_distance: float = 3.0
    range_min: float = 1.0
    range_max: float = 3.0
    min_pixel_fraction: float = 0.0098
    max_pixel_fraction: float = 0.30
    collision_distance: float = 0.5
    lost_distance: float = 4.0
    lost_steps: int = 20
    loss_min_steps: int = 3
    reacquire_steps: int = 2
    es_min_following: float = 0.5

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type in ("int", int):
                if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                    raise ValueError(f"MetricThresholds.{f.name} must be an int, got {value!r}")
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                    raise ValueError(f"MetricThresholds.{f.name} must be a number, got {value!r}")
                if not math.isfinite(float(value)):
                    raise ValueError(f"MetricThresholds.{f.name} must be finite, got {value!r}")
        if self.follow_max_distance <= 0:
            raise ValueError(f"MetricThresholds.follow_max_distance must be > 0, got {self.follow_max_distance}")
        if not 0 <= self.range_min < self.range_max:
            raise ValueError(
                f"MetricThresholds needs 0 <= range_min < range_max, got range_min={self.range_min}, "
                f"range_max={self.range_max}"
            )
        if not 0 <= self.min_pixel_fraction < self.max_pixel_fraction <= 1:
            raise ValueError(
                "MetricThresholds needs 0 <= min_pixel_fraction < max_pixel_fraction <= 1, got "
                f"min_pixel_fraction={self.min_pixel_fraction}, max_pixel_fraction={self.max_pixel_fraction}"
            )
        if self.collision_distance < 0:
            raise ValueError(f"MetricThresholds.collision_distance must be >= 0, got {self.collision_distance}")
        if self.lost_distance <= 0:
            raise ValueError(f"MetricThresholds.lost_distance must be > 0, got {self.lost_distance}")
        if self.lost_steps < 0:
            raise ValueError(f"MetricThresholds.lost_steps must be >= 0, got {self.lost_steps}")
        if self.loss_min_steps < 1:
            raise ValueError(f"MetricThresholds.loss_min_steps must be >= 1, got {self.loss_min_steps}")
        if self.reacquire_steps < 1:
            raise ValueError(f"MetricThresholds.reacquire_steps must be >= 1, got {self.reacquire_steps}")
        if not 0 <= self.es_min_following <= 1:
            raise ValueError(f"MetricThresholds.es_min_following must be in [0, 1], got {self.es_min_following}")


# --------------------------------------------------------------------------- #
# Input validation helpers
# --------------------------------------------------------------------------- #
def _float_array(name: str, value: Any, *, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """1-D finite float64 array, optionally bounded to ``[lo, hi]``; ValueError naming ``name``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be numeric: {err}") from None
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D of shape [L], got shape {arr.shape}")
    if np.isnan(arr).any():
        raise ValueError(f"{name} contains NaN (first at step {int(np.flatnonzero(np.isnan(arr))[0])})")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains inf (first at step {int(np.flatnonzero(~np.isfinite(arr))[0])})")
    if lo is not None and (arr < lo).any():
        raise ValueError(f"{name} must be >= {lo}, got {arr.min()} at step {int(arr.argmin())}")
    if hi is not None and (arr > hi).any():
        raise ValueError(f"{name} must be <= {hi}, got {arr.max()} at step {int(arr.argmax())}")
    return arr


def _bool_array(name: str, value: Any) -> np.ndarray:
    """1-D bool array; accepts bools or 0/1 numbers, anything else is a ValueError naming ``name``."""
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be boolean: {err}") from None
    if raw.ndim != 1:
        raise ValueError(f"{name} must be 1-D of shape [L], got shape {raw.shape}")
    if raw.dtype == np.bool_:
        return raw.copy()
    if raw.size == 0:
        return raw.astype(np.bool_)
    if raw.dtype.kind not in "iuf":
        raise ValueError(f"{name} must be boolean (or 0/1), got dtype {raw.dtype}")
    if np.isnan(raw.astype(np.float64)).any():
        raise ValueError(f"{name} contains NaN")
    if not np.isin(raw, (0, 1)).all():
        raise ValueError(f"{name} must be boolean (or 0/1), got values {np.unique(raw)[:5].tolist()}")
    return raw.astype(np.bool_)


def _same_length(**arrays: np.ndarray) -> int:
    lengths = {name: len(a) for name, a in arrays.items()}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"per-step arrays must have the same length L, got {lengths}")
    return next(iter(lengths.values()))


def _fraction(count: int, total: int) -> float:
    return float(count) / float(total) if total > 0 else float("nan")


# --------------------------------------------------------------------------- #
# Episode log
# --------------------------------------------------------------------------- #
@dataclass
class EpisodeLog:
    """One episode, per control step ``t = 0..L-1``, each value measured after the step's action.

    Attributes:
        distance: ``[L]`` float, robot-target distance (m), finite and >= 0.
        target_pixel_fraction: ``[L]`` float in ``[0, 1]``, visible target pixels / image pixels
            (the target only, never distractors).
        contact: ``[L]`` bool, the robot's move was blocked by an obstacle or a human.
        target_finished: ``[L]`` bool, the target has reached the end of its path.
        terminated_by: one of ``"collision"``, ``"lost"``, ``"step_limit"``.
        reference_length: the episode's nominal length (>= 1); the EVT-Bench TR denominator is
            ``max(L, reference_length)``.
        event_windows: protocol events ``(name, start_step, end_step)``, end inclusive,
            ``0 <= start <= end``. Only the first window is used by the recovery metrics.

    Arrays are converted (copied) to numpy on construction and validated; any problem raises
    ``ValueError`` naming the field.
    """

    distance: np.ndarray
    target_pixel_fraction: np.ndarray
    contact: np.ndarray
    target_finished: np.ndarray
    terminated_by: str
    reference_length: int
    event_windows: list[tuple[str, int, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.distance = _float_array("distance", self.distance, lo=0.0)
        self.target_pixel_fraction = _float_array("target_pixel_fraction", self.target_pixel_fraction, lo=0.0, hi=1.0)
        self.contact = _bool_array("contact", self.contact)
        self.target_finished = _bool_array("target_finished", self.target_finished)
        length = _same_length(
            distance=self.distance,
            target_pixel_fraction=self.target_pixel_fraction,
            contact=self.contact,
            target_finished=self.target_finished,
        )
        if length < 1:
            raise ValueError("distance: an episode needs at least one step (L >= 1), got L = 0")
        if self.terminated_by not in TERMINATIONS:
            raise ValueError(f"terminated_by must be one of {TERMINATIONS}, got {self.terminated_by!r}")
        if isinstance(self.reference_length, bool) or not isinstance(self.reference_length, (int, np.integer)):
            raise ValueError(f"reference_length must be an int, got {self.reference_length!r}")
        if self.reference_length < 1:
            raise ValueError(f"reference_length must be >= 1, got {self.reference_length}")
        self.reference_length = int(self.reference_length)
        self.event_windows = [self._check_window(i, w) for i, w in enumerate(self.event_windows)]

    @staticmethod
    def _check_window(i: int, window: Any) -> tuple[str, int, int]:
        if not isinstance(window, (tuple, list)) or len(window) != 3:
            raise ValueError(f"event_windows[{i}] must be (name, start_step, end_step), got {window!r}")
        name, start, end = window
        if not isinstance(name, str):
            raise ValueError(f"event_windows[{i}] name must be a str, got {name!r}")
        for label, v in (("start_step", start), ("end_step", end)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"event_windows[{i}] {label} must be an int, got {v!r}")
        if not 0 <= start <= end:
            raise ValueError(f"event_windows[{i}] needs 0 <= start_step <= end_step, got ({start}, {end})")
        return (name, int(start), int(end))

    @property
    def length(self) -> int:
        """``L``, the number of executed steps."""
        return int(self.distance.shape[0])

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (lists, bools, floats, str, int)."""
        return {
            "distance": self.distance.tolist(),
            "target_pixel_fraction": self.target_pixel_fraction.tolist(),
            "contact": self.contact.tolist(),
            "target_finished": self.target_finished.tolist(),
            "terminated_by": self.terminated_by,
            "reference_length": self.reference_length,
            "event_windows": [list(w) for w in self.event_windows],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "EpisodeLog":
        """Inverse of :meth:`to_dict` (also accepts the dict after a JSON round trip)."""
        required = ("distance", "target_pixel_fraction", "contact", "target_finished", "terminated_by", "reference_length")
        missing = [k for k in required if k not in data]
        if missing:
            raise ValueError(f"EpisodeLog.from_dict: missing fields {missing}")
        return cls(
            distance=data["distance"],
            target_pixel_fraction=data["target_pixel_fraction"],
            contact=data["contact"],
            target_finished=data["target_finished"],
            terminated_by=data["terminated_by"],
            reference_length=data["reference_length"],
            event_windows=[tuple(w) for w in data.get("event_windows", [])],
        )

    @classmethod
    def from_steps(
        cls,
        steps: Sequence[Mapping[str, Any]],
        terminated_by: str,
        reference_length: int,
        event_windows: Iterable[tuple[str, int, int]] = (),
    ) -> "EpisodeLog":
        """Build a log from per-step info dicts with keys ``distance``, ``target_pixel_fraction``,
        ``contact`` and ``target_finished`` (scalars: python, numpy or 0-d tensors)."""
        keys = ("distance", "target_pixel_fraction", "contact", "target_finished")
        columns: dict[str, list] = {k: [] for k in keys}
        for t, info in enumerate(steps):
            for k in keys:
                if k not in info:
                    raise ValueError(f"{k}: missing from the info dict of step {t}")
                v = info[k]
                v = v.item() if hasattr(v, "item") else v
                columns[k].append(v)
        return cls(
            distance=columns["distance"],
            target_pixel_fraction=columns["target_pixel_fraction"],
            contact=columns["contact"],
            target_finished=columns["target_finished"],
            terminated_by=terminated_by,
            reference_length=reference_length,
            event_windows=list(event_windows),
        )


# --------------------------------------------------------------------------- #
# Per-step predicates (array level)
# --------------------------------------------------------------------------- #
def is_visible(pixel_fraction: np.ndarray, thresholds: MetricThresholds = MetricThresholds()) -> np.ndarray:
    """``visible_t = min_pixel_fraction <= pixel_fraction_t <= max_pixel_fraction``.

    Shapes: ``pixel_fraction [L]`` -> ``bool [L]``.
    """
    frac = _float_array("target_pixel_fraction", pixel_fraction, lo=0.0, hi=1.0)
    return (frac >= thresholds.min_pixel_fraction) & (frac <= thresholds.max_pixel_fraction)


def is_seen(pixel_fraction: np.ndarray, thresholds: MetricThresholds = MetricThresholds()) -> np.ndarray:
    """``seen_t = pixel_fraction_t >= min_pixel_fraction`` (no upper bound).

    Used by loss events and re-acquisition: a target filling the image is too close, not lost.
    Shapes: ``pixel_fraction [L]`` -> ``bool [L]``.
    """
    frac = _float_array("target_pixel_fraction", pixel_fraction, lo=0.0, hi=1.0)
    return frac >= thresholds.min_pixel_fraction


def in_range(distance: np.ndarray, thresholds: MetricThresholds = MetricThresholds()) -> np.ndarray:
    """``range_min <= distance_t <= range_max`` (closed interval). Shapes: ``[L]`` -> ``bool [L]``."""
    d = _float_array("distance", distance, lo=0.0)
    return (d >= thresholds.range_min) & (d <= thresholds.range_max)


def is_following(
    distance: np.ndarray, pixel_fraction: np.ndarray, thresholds: MetricThresholds = MetricThresholds()
) -> np.ndarray:
    """EVT-Bench following:
    ``following_t = distance_t <= follow_max_distance AND
    min_pixel_fraction <= pixel_fraction_t <= max_pixel_fraction``.

    Shapes: ``distance [L]``, ``pixel_fraction [L]`` -> ``bool [L]``.
    """
    d = _float_array("distance", distance, lo=0.0)
    frac = _float_array("target_pixel_fraction", pixel_fraction, lo=0.0, hi=1.0)
    _same_length(distance=d, target_pixel_fraction=frac)
    return (d <= thresholds.follow_max_distance) & is_visible(frac, thresholds)


def lost_counter_exceeded(distance: np.ndarray, thresholds: MetricThresholds = MetricThresholds()) -> int | None:
    """First step at which the "lost" termination fires, or ``None``.

    Definition: the termination fires when the target has been beyond ``lost_distance``
    (strictly, ``distance_t > lost_distance``) for *more than* ``lost_steps`` consecutive steps,
    i.e. at the ``(lost_steps + 1)``-th consecutive such step. With the defaults (4 m, 20 steps)
    and ``distance > 4`` from step 0 on, it fires at step 20 (the 21st step beyond 4 m).
    The counter resets to 0 on any step with ``distance <= lost_distance``.

    The env calls this on its distance history to terminate, so it always agrees with the metric.
    Shapes: ``distance [L]`` -> step index in ``[0, L)`` or ``None``.
    """
    d = _float_array("distance", distance, lo=0.0)
    run = 0
    for t, beyond in enumerate(d > thresholds.lost_distance):
        run = run + 1 if beyond else 0
        if run > thresholds.lost_steps:
            return t
    return None


def check_termination(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> None:
    """Raise ``ValueError`` if ``log.terminated_by`` disagrees with the lost counter.

    * the counter fires before the last step -> the env should have terminated there;
    * ``terminated_by == "lost"`` but the counter does not fire at the last step.

    A counter firing at the last step with another reason (a simultaneous collision, or the
    step limit) is accepted: the priority of simultaneous terminations is the env's choice.
    """
    fired = lost_counter_exceeded(log.distance, thresholds)
    last = log.length - 1
    if fired is not None and fired < last:
        raise ValueError(
            f"terminated_by: the lost counter fires at step {fired} but the episode runs to step {last}"
        )
    if log.terminated_by == "lost" and fired != last:
        raise ValueError(f"terminated_by: 'lost' but the lost counter fires at {fired}, not at the last step {last}")


# --------------------------------------------------------------------------- #
# Loss events and re-acquisition
# --------------------------------------------------------------------------- #
def find_loss_events(
    pixel_fraction: np.ndarray, thresholds: MetricThresholds = MetricThresholds()
) -> list[tuple[int, int]]:
    """All loss events as ``(onset, end)`` step indices, end inclusive.

    Definition: a loss event is a maximal run of ``>= loss_min_steps`` (3) consecutive steps with
    the target not seen (``pixel_fraction < min_pixel_fraction``) that is preceded by at least one
    seen step; equivalently, the run does not start at ``t = 0`` (a target that was never seen is
    not something the tracker lost). A run of 2 steps is not an event. A run reaching the episode
    end is an event (not re-acquired). Shapes: ``pixel_fraction [L]`` -> list of ``(int, int)``.
    """
    unseen = ~is_seen(pixel_fraction, thresholds)
    events: list[tuple[int, int]] = []
    t, n = 0, len(unseen)
    while t < n:
        if not unseen[t]:
            t += 1
            continue
        start = t
        while t < n and unseen[t]:
            t += 1
        if start > 0 and t - start >= thresholds.loss_min_steps:
            events.append((start, t - 1))
    return events


def find_reacquisition(
    pixel_fraction: np.ndarray, onset: int, thresholds: MetricThresholds = MetricThresholds()
) -> int | None:
    """First step ``r > onset`` that starts a run of ``reacquire_steps`` (2) consecutive seen steps
    (``pixel_fraction >= min_pixel_fraction``) completed before the episode ends, else ``None``.

    Scored on the target's own pixels, so looking at a distractor does not count; a single seen
    blip followed by an unseen step does not count either.
    """
    seen = is_seen(pixel_fraction, thresholds)
    k = thresholds.reacquire_steps
    run = 0
    for t in range(onset + 1, len(seen)):
        run = run + 1 if seen[t] else 0
        if run >= k:
            return t - k + 1
    return None


# --------------------------------------------------------------------------- #
# Episode metrics
# --------------------------------------------------------------------------- #
def _following(log: EpisodeLog, thresholds: MetricThresholds) -> np.ndarray:
    return is_following(log.distance, log.target_pixel_fraction, thresholds)


def _ended_by_failure(log: EpisodeLog) -> bool:
    return log.terminated_by in ("collision", "lost")


def evt_success(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """EVT-Bench SR (0/1): the episode did not end by ``collision`` or ``lost``, and at the last
    step ``L-1`` the robot is following (``distance <= 3 m`` and target pixel fraction in
    ``[0.0098, 0.30]``); if the target had finished its path (``target_finished[L-1]``), also
    ``range_min <= distance[L-1] <= range_max`` (``[1, 3] m``)."""
    if _ended_by_failure(log):
        return 0.0
    if not _following(log, thresholds)[-1]:
        return 0.0
    if log.target_finished[-1] and not in_range(log.distance, thresholds)[-1]:
        return 0.0
    return 1.0


def evt_tracking_rate(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """EVT-Bench TR = ``sum_t following_t / max(L, reference_length)``; an episode cut short
    (collision, lost) is penalised by the nominal length."""
    return float(_following(log, thresholds).sum()) / float(max(log.length, log.reference_length))


def distance_collision(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """EVT-Bench CR (0/1, distance based) = 1 if ``min_t distance_t < collision_distance``
    (0.5 m, strict: exactly 0.5 m is not a collision) else 0."""
    return float(log.distance.min() < thresholds.collision_distance)


def contact_collision(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """CR_contact (0/1) = 1 if the robot's move was ever blocked (``any(contact)``) else 0."""
    return float(log.contact.any())


def contact_rate(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """Contact rate = ``mean_t contact_t``: the share of the executed steps whose move was blocked
    (the contact steps / ``L``). 0 or ``1 / L`` in the task's ``contact="stop"`` semantics, where the
    first contact ends the episode."""
    return float(log.contact.mean())


def following_rate(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds(), start: int = 0) -> float:
    """Habitat-style F = ``mean_t [visible_t AND range_min <= distance_t <= range_max]`` over the
    executed steps ``t = start..L-1`` (``visible_t``: pixel fraction in ``[0.0098, 0.30]``, range
    ``[1, 3] m``). ``NaN`` if ``start >= L``."""
    ok = is_visible(log.target_pixel_fraction, thresholds) & in_range(log.distance, thresholds)
    ok = ok[start:]
    return _fraction(int(ok.sum()), len(ok))


def distance_in_range_rate(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """DRS = ``mean_t [range_min <= distance_t <= range_max]`` over the executed steps (``[1, 3] m``)."""
    return float(in_range(log.distance, thresholds).mean())


def episode_success(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> float:
    """ES (0/1) = 1 iff all of: the episode did not end by ``collision`` or ``lost``; no contact at
    any step; no distance collision (``min distance >= 0.5 m``); ``F >= es_min_following`` (0.5);
    and following at the last step (EVT-Bench following: ``distance <= 3 m``, pixels in band)."""
    ok = (
        not _ended_by_failure(log)
        and contact_collision(log, thresholds) == 0.0
        and distance_collision(log, thresholds) == 0.0
        and following_rate(log, thresholds) >= thresholds.es_min_following
        and bool(_following(log, thresholds)[-1])
    )
    return float(ok)


def recovery_metrics(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> dict[str, float]:
    """Recovery metrics ``Re-acq``, ``TTR``, ``Post-F``, ``Rec-ES`` of one episode.

    Which loss event is scored (its onset ``o`` = first unseen step, see :func:`find_loss_events`):

    * With protocol ``event_windows``: the first loss event whose run overlaps
      ``[window_start - 2, window_end]`` of the *first* window (a run starting in that interval,
      or one that started earlier and is still going on at ``window_start - 2``).
      If there is none, the robot never lost the target through the event; the protocol's
      challenge was met, so ``Re-acq = 1``, ``TTR = 0``, ``Post-F = F`` over steps
      ``window_start..L-1`` and ``Rec-ES = ES``.
      If the episode ended before the window started (``window_start >= L``) the challenge
      was never posed: all four are ``NaN``.
    * Without windows: the first loss event; no loss event -> all four are ``NaN``.

    Definitions, given the onset ``o``:

    * ``Re-acq`` (0/1) = 1 if after ``o`` the target is seen (its own pixels,
      fraction >= 0.0098) for ``reacquire_steps`` (2) consecutive steps before the episode ends.
    * ``TTR`` = ``r - o`` where ``r`` is the first step of that re-acquiring run; ``NaN`` if not
      re-acquired, so the aggregate TTR is a mean over re-acquired episodes only.
    * ``Post-F`` = F over steps ``r..L-1``; 0 if not re-acquired.
    * ``Rec-ES`` = ``Re-acq AND ES``.
    """
    nan = float("nan")
    undefined = {name: nan for name in RECOVERY_METRIC_NAMES}
    events = find_loss_events(log.target_pixel_fraction, thresholds)
    es = episode_success(log, thresholds)

    if log.event_windows:
        _, w_start, w_end = log.event_windows[0]
        if w_start >= log.length:
            return undefined
        lo = w_start - 2
        chosen = [e for e in events if e[0] <= w_end and e[1] >= lo]
        if not chosen:
            return {"Re-acq": 1.0, "TTR": 0.0, "Post-F": following_rate(log, thresholds, start=w_start), "Rec-ES": es}
        onset = chosen[0][0]
    else:
        if not events:
            return undefined
        onset = events[0][0]

    r = find_reacquisition(log.target_pixel_fraction, onset, thresholds)
    if r is None:
        return {"Re-acq": 0.0, "TTR": nan, "Post-F": 0.0, "Rec-ES": 0.0}
    return {"Re-acq": 1.0, "TTR": float(r - onset), "Post-F": following_rate(log, thresholds, start=r), "Rec-ES": es}


def episode_metrics(log: EpisodeLog, thresholds: MetricThresholds = MetricThresholds()) -> dict[str, float]:
    """All per-episode metrics (keys: :data:`METRIC_NAMES`), as floats; undefined ones are ``NaN``.

    ``CR_any = max(CR, CR_contact)``; ``contact_rate`` = contact steps / ``L``; ``length = L``;
    ``lost`` / ``collision`` = 1 if the episode was terminated by that reason.
    """
    cr = distance_collision(log, thresholds)
    cr_contact = contact_collision(log, thresholds)
    out = {
        "SR": evt_success(log, thresholds),
        "TR": evt_tracking_rate(log, thresholds),
        "CR": cr,
        "CR_contact": cr_contact,
        "CR_any": max(cr, cr_contact),
        "contact_rate": contact_rate(log, thresholds),
        "F": following_rate(log, thresholds),
        "DRS": distance_in_range_rate(log, thresholds),
        "ES": episode_success(log, thresholds),
    }
    out.update(recovery_metrics(log, thresholds))
    out["length"] = float(log.length)
    out["lost"] = float(log.terminated_by == "lost")
    out["collision"] = float(log.terminated_by == "collision")
    return {k: out[k] for k in METRIC_NAMES}


# --------------------------------------------------------------------------- #
# Aggregation over episodes
# --------------------------------------------------------------------------- #
def aggregate(
    episodes: Sequence[Mapping[str, float]],
    n_resamples: int = 1000,
    seed: int = 0,
    confidence: float = 0.95,
) -> dict[str, dict[str, float]]:
    """Mean, percentile-bootstrap interval and count of every metric over episodes.

    For each metric, NaN values (undefined for that episode) are dropped first; ``count`` is the
    number of remaining episodes. The interval resamples those ``count`` values with replacement
    ``n_resamples`` times (``np.random.default_rng(seed)``, a fresh generator per metric so one
    metric's interval does not depend on the others) and takes the ``(1-confidence)/2`` and
    ``(1+confidence)/2`` percentiles of the resampled means. Constant data gives the degenerate
    interval ``[mean, mean]``; ``count == 0`` gives NaN mean and interval.

    Args:
        episodes: per-episode metric dicts (e.g. from :func:`episode_metrics`), all with the same keys.
    Returns:
        ``{metric: {"mean", "lo", "hi", "count"}}``.
    """
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, (int, np.integer)) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    episodes = list(episodes)
    if not episodes:
        return {}
    keys = list(episodes[0].keys())
    for i, ep in enumerate(episodes):
        if set(ep.keys()) != set(keys):
            raise ValueError(
                f"episodes[{i}] has metrics {sorted(ep.keys())}, expected the same keys as episodes[0]: {sorted(keys)}"
            )
    result: dict[str, dict[str, float]] = {}
    for key in keys:
        try:
            values = np.array([ep[key] for ep in episodes], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"metric {key!r} has non-numeric values") from None
        result[key] = mean_interval(values, n_resamples, seed, confidence)
    return result


def mean_interval(values, n_resamples: int = 1000, seed: int = 0, confidence: float = 0.95) -> dict[str, float]:
    """Mean, percentile-bootstrap interval and count of ``values`` [N] (NaN values dropped first).

    The interval is scipy's percentile bootstrap (:func:`scipy.stats.bootstrap`, ``method="percentile"``):
    the ``count`` remaining values resampled with replacement ``n_resamples`` times
    (``np.random.default_rng(seed)``), the ``(1-confidence)/2`` and ``(1+confidence)/2`` percentiles
    of the resampled means. Constant data gives ``[mean, mean]``; no values give NaN.

    Returns:
        ``{"mean", "lo", "hi", "count"}``.
    """
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    values = values[~np.isnan(values)]
    n = len(values)
    if n == 0:
        return {"mean": float("nan"), "lo": float("nan"), "hi": float("nan"), "count": 0}
    mean = float(values.mean())
    if np.all(values == values[0]):  # scipy warns on a degenerate distribution; its interval is [mean, mean]
        return {"mean": mean, "lo": mean, "hi": mean, "count": n}
    with warnings.catch_warnings():
        # scipy also returns the resamples' standard error, undefined (a RuntimeWarning) for one resample
        warnings.simplefilter("ignore" if n_resamples < 2 else "default", RuntimeWarning)
        interval = stats.bootstrap((values,), np.mean, n_resamples=n_resamples, confidence_level=confidence,
                                   method="percentile", rng=np.random.default_rng(seed)).confidence_interval
    return {"mean": mean, "lo": float(interval.low), "hi": float(interval.high), "count": n}


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A markdown table of ``header`` and ``rows`` (cells already formatted; one line per row, no
    trailing newline). The one table writer of the project's reports."""
    header = list(header)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for i, row in enumerate(rows):
        if len(row) != len(header):
            raise ValueError(f"row {i} has {len(row)} cells, the header {len(header)}")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def markdown_table(
    aggregates: Mapping[str, Mapping[str, Mapping[str, float]]],
    metrics: Sequence[str],
    precision: int = 3,
) -> str:
    """Markdown table: one row per method / run name, one column per metric, cells ``mean [lo, hi]``.

    Args:
        aggregates: ``{run_name: aggregate(...)}``.
        metrics: column order; every run must have every metric (else ValueError).
        precision: decimals. A metric with ``count == 0`` renders as ``n/a``.
    """
    metrics = list(metrics)
    if not metrics:
        raise ValueError("metrics must name at least one metric")
    rows = []
    for run, agg in aggregates.items():
        cells = []
        for m in metrics:
            if m not in agg:
                raise ValueError(f"aggregates[{run!r}] has no metric {m!r}")
            s = agg[m]
            if s.get("count", 0) == 0 or math.isnan(s["mean"]):
                cells.append("n/a")
            else:
                cells.append(f"{s['mean']:.{precision}f} [{s['lo']:.{precision}f}, {s['hi']:.{precision}f}]")
        rows.append([run, *cells])
    return table(["method", *metrics], rows) + "\n"
