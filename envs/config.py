"""The task's options and input checks, without the simulator: :class:`TaskConfig`, :func:`check_seed`,
:func:`check_action` (:mod:`cstwm_envs.task` re-exports them; this module imports neither SAPIEN nor
ManiSkill, so the world model and the planner run where the simulator is not installed)."""

from __future__ import annotations

import math
import operator
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
import torch

from cstwm_envs.protocols import PROTOCOLS
from cstwm_envs.scenes import FAMILIES, SPLITS
from cstwm_envs.world import CONTACT_MODES

ENV_ID = "CSTWM-Track-v0"

SEED_MAX = 2**32 - 1  # ManiSkill seeds numpy's RandomState with the episode seed: it takes [0, 2**32 - 1]
ACTION_FORMAT = "float [3] or [1, 3] (vx, vy, omega)"


def check_seed(value, name: str = "seed") -> int:
    """``value`` as a seed (episode or scene): a non-negative integer up to :data:`SEED_MAX`.

    Python and numpy integers (and integer 0-d tensors) are seeds, and so is a float with an
    integral value (``3.0``); nothing else is.

    Args:
        value: the seed.
        name: what the seed is, for the error message.

    Raises:
        TypeError: ``value`` is not a number (a string, None, ...) or is a bool.
        ValueError: negative, above :data:`SEED_MAX`, or a float with a fractional part (or not finite).

    Example:
        >>> check_seed(np.int64(7))
        7
        >>> check_seed(-1)
        Traceback (most recent call last):
        ValueError: seed must be an integer in [0, 2**32 - 1], got -1
    """
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, torch.Tensor) and value.dtype == torch.bool):
        raise TypeError(f"{name} must be a non-negative integer, got the bool {value!r}")
    if isinstance(value, (float, np.floating)):
        if not (math.isfinite(value) and float(value).is_integer()):
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        value = int(value)
    try:
        seed = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be a non-negative integer, got {type(value).__name__} {value!r}") from None
    if not 0 <= seed <= SEED_MAX:
        raise ValueError(f"{name} must be an integer in [0, 2**32 - 1], got {seed}")
    return seed


def check_action(action) -> np.ndarray:
    """``action`` as the float64 command [3] (vx, vy, omega) that the task executes.

    Args:
        action: real numbers (float or integer dtype: numpy, a torch tensor or a list) of shape
            [3] or [1, 3].

    Raises:
        TypeError: a non-real dtype (complex, bool, string, object).
        ValueError: None, another shape, or a NaN / infinite component.

    Example:
        >>> check_action(np.array([[0.5, 0.0, 0.1]], dtype=np.float32)).shape
        (3,)
        >>> check_action(np.array([1 + 1j, 0, 0]))
        Traceback (most recent call last):
        TypeError: action must be real numbers, float [3] or [1, 3] (vx, vy, omega); got dtype complex128
    """
    if action is None:
        raise ValueError(f"CSTWM-Track-v0 needs an action, {ACTION_FORMAT}; got None")
    if isinstance(action, torch.Tensor):
        if action.dtype.is_complex or action.dtype == torch.bool:
            raise TypeError(f"action must be real numbers, {ACTION_FORMAT}; got dtype {action.dtype}")
        a = action.detach().to(device="cpu", dtype=torch.float64).numpy()
    else:
        try:
            a = np.asarray(action)
        except (TypeError, ValueError):  # e.g. a ragged list
            raise ValueError(f"action must be {ACTION_FORMAT}, got {action!r} (not an array)") from None
        if a.dtype.kind not in "iuf":
            raise TypeError(f"action must be real numbers, {ACTION_FORMAT}; got dtype {a.dtype}")
        a = a.astype(np.float64)
    if a.shape == (1, 3):
        a = a[0]
    if a.shape != (3,):
        raise ValueError(f"action must have shape [3] or [1, 3] = (vx, vy, omega), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, {ACTION_FORMAT}; got {a}")
    return a


@dataclass(frozen=True)
class TaskConfig:
    """The options of one tracking task: the single definition of their defaults and checks.

    Collection, the paired interventions and the benchmark hold these options and validate
    them here; :class:`TrackingEnv` takes them as keyword options (or ``config=``).

    Args:
        scene_family: ``"apartment"`` or ``"hall"``.
        split: ``"train"``, ``"val"`` or ``"test"`` (scene-disjoint seed ranges).
        protocol: one of :data:`~cstwm_envs.protocols.PROTOCOLS`.
        image_size: side of the square RGB view in pixels, 16-1024 (the ``cpu`` preset's 64;
            the paper uses 224).
        num_distractors: other humanoids, 0-3 (``distractor_crossing`` needs at least one).
        max_episode_steps: step limit (truncation), at least 10.
        contact: what a blocked move does, one of :data:`~cstwm_envs.world.CONTACT_MODES`:
            ``"slide"`` (default; EVT-Bench's semantics: the part of the translation along the
            obstacle or person is executed, the episode goes on, and it ends as "collision" when the
            robot comes within 0.5 m of the target) or ``"stop"`` (the strict setting, and that of
            the results committed before slide existed: the translation is not executed, the rotation
            is, and the episode ends, "collision"). ``info["contact"]`` flags every blocked move in
            both. The episodes themselves (scene, paths, events) do not depend on it.

    Example:
        >>> TaskConfig(scene_family="hall", protocol="long_occlusion").image_size
        64
        >>> TaskConfig(num_distractors=0, protocol="distractor_crossing")
        Traceback (most recent call last):
        ValueError: protocol 'distractor_crossing' needs num_distractors >= 1
    """

    scene_family: str = "apartment"
    split: str = "train"
    protocol: str = "standard"
    image_size: int = 64
    num_distractors: int = 2
    max_episode_steps: int = 200
    contact: str = "slide"

    def __post_init__(self):
        if self.scene_family not in FAMILIES:
            raise ValueError(f"scene_family must be one of {FAMILIES}, got {self.scene_family!r}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {sorted(SPLITS)}, got {self.split!r}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {self.protocol!r}")
        if not (isinstance(self.image_size, int) and 16 <= self.image_size <= 1024):
            raise ValueError(f"image_size must be an int in [16, 1024], got {self.image_size!r}")
        if not (isinstance(self.num_distractors, int) and 0 <= self.num_distractors <= 3):
            raise ValueError(f"num_distractors must be an int in [0, 3], got {self.num_distractors!r}")
        if self.protocol == "distractor_crossing" and self.num_distractors < 1:
            raise ValueError("protocol 'distractor_crossing' needs num_distractors >= 1")
        if not (isinstance(self.max_episode_steps, int) and self.max_episode_steps >= 10):
            raise ValueError(f"max_episode_steps must be an int >= 10, got {self.max_episode_steps!r}")
        if not (isinstance(self.contact, str) and self.contact in CONTACT_MODES):
            raise ValueError(f"contact must be one of {CONTACT_MODES}, got {self.contact!r}")

    @classmethod
    def pop_from(cls, options: dict, config: "TaskConfig | None" = None) -> "TaskConfig":
        """``config`` (default: the defaults) with the task options that ``options`` names, which are
        removed from ``options`` (the rest are the caller's own).

        Raises:
            TypeError: ``config`` is neither None nor a :class:`TaskConfig`.
            ValueError: an option's value (the checks of :class:`TaskConfig`).
        """
        if config is not None and not isinstance(config, cls):
            raise TypeError(f"config must be a TaskConfig (or None), got {type(config).__name__}")
        given = {f.name: options.pop(f.name) for f in fields(cls) if f.name in options}
        return replace(config or cls(), **given)

    def to_dict(self) -> dict:
        return asdict(self)
