"""The camera robot: a kinematic planar rig with limits, and its odometry.

State x = (px, py, yaw) in the world (or odometry) frame; action a = (vx, vy, omega) in
the robot frame (paper Sec. 3.1: v in R^2, omega in R). One control period dt integrates
the action exactly for constant body velocities (a unicycle arc with lateral slip), so
odometry from executed actions reproduces the true pose.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class RobotConfig:
    """Platform limits and camera of the tracking robot (one validated place for them).

    Args:
        v_max: bound on |vx| and |vy| (m/s), the paper's ||v||_inf <= v_max.
        omega_max: bound on |omega| (rad/s).
        delta_max: bound on ||a_t - a_{t-1}||_inf per control step (same units as a).
        dt: control period (s).
        radius: collision disc radius (m).
        camera_height: camera height above the floor (m).
        camera_pitch: downward tilt of the camera (rad), so feet at 1 m stay in view.
        fov: field of view of the square camera (rad), horizontal = vertical.

    Example:
        >>> cfg = RobotConfig(v_max=1.2)
        >>> cfg.action_low
        array([-1.2, -1.2, -1.2], dtype=float32)
    """

    v_max: float = 1.2
    omega_max: float = 1.2
    delta_max: float = 0.5
    dt: float = 0.2
    radius: float = 0.25
    camera_height: float = 1.2
    camera_pitch: float = 0.15
    fov: float = math.radians(90.0)

    def __post_init__(self):
        for name in ("v_max", "omega_max", "delta_max", "dt", "radius", "camera_height"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"RobotConfig.{name} must be a finite positive number, got {value!r}")
        if not 0 < self.fov < math.pi:
            raise ValueError(f"RobotConfig.fov must lie in (0, pi) radians, got {self.fov!r}")
        if not -0.8 < self.camera_pitch < 0.8:
            raise ValueError(f"RobotConfig.camera_pitch must lie in (-0.8, 0.8) rad, got {self.camera_pitch!r}")

    def column_bearings(self, count: int) -> np.ndarray:
        """Bearings [count] (rad, robot frame, counter-clockwise positive) of the centres of ``count``
        equal vertical strips of the camera image, from its left edge to its right (pinhole camera:
        the strip centre at image x in (-1, 1) looks along ``atan(-x tan(fov / 2))``).

        Example:
            >>> np.degrees(RobotConfig().column_bearings(2)).round(1).tolist()
            [26.6, -26.6]
        """
        if not (isinstance(count, int) and count >= 1):
            raise ValueError(f"count must be a positive int, got {count!r}")
        x = -1.0 + (2 * np.arange(count) + 1) / count
        return np.arctan(-x * math.tan(self.fov / 2))

    @property
    def action_low(self) -> np.ndarray:
        return -self.action_high

    @property
    def action_high(self) -> np.ndarray:
        return np.array([self.v_max, self.v_max, self.omega_max], dtype=np.float32)

    def to_dict(self) -> dict:
        return asdict(self)

    def saturate(self, action: np.ndarray, prev_action: np.ndarray) -> tuple[np.ndarray, bool]:
        """What the platform executes for a commanded action.

        The command is limited to the velocity box and to a change of at most delta_max
        per component from the previously executed action (a rate limiter, as on real
        bases). Returns the executed action [3] and whether anything was limited, so the
        caller can flag it (the data pipeline drops such transitions, paper App. C).

        Raises:
            ValueError: when ``action`` is not shape [3] or not finite.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (3,):
            raise ValueError(f"action must have shape [3] = (vx, vy, omega), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action}")
        high = self.action_high.astype(np.float64)
        limited = np.clip(action, -high, high)
        limited = np.clip(limited, prev_action - self.delta_max, prev_action + self.delta_max)
        limited = np.clip(limited, -high, high)
        changed = bool(np.any(np.abs(limited - action) > 1e-6))
        return limited, changed


def _array_module(*values):
    """torch when any value is a tensor (the world model's kinematics, batched and differentiable), else numpy."""
    return torch if any(isinstance(v, torch.Tensor) for v in values) else np


def integrate_pose(pose, action, dt: float):
    """x_{l+1} = f_x(x_l, a_l): exact integration of constant body velocities over dt.

    Works on numpy arrays (float64) and on torch tensors (their dtype and device; used by
    the world model and the planner), with any leading batch shape.

    Args:
        pose: [..., 3] (px, py, yaw).
        action: [..., 3] (vx, vy, omega) in the robot frame.
        dt: period in seconds.

    Returns:
        [..., 3] next pose, yaw wrapped to (-pi, pi].
    """
    xp = _array_module(pose, action)
    if xp is np:
        pose, action = np.asarray(pose, dtype=np.float64), np.asarray(action, dtype=np.float64)
    else:
        reference = pose if isinstance(pose, torch.Tensor) else action
        pose, action = (torch.as_tensor(v, dtype=reference.dtype, device=reference.device) for v in (pose, action))
    if pose.shape[-1] != 3 or action.shape[-1] != 3:
        raise ValueError(f"pose and action must end in 3, got {tuple(pose.shape)} and {tuple(action.shape)}")
    yaw, vx, vy, w = pose[..., 2], action[..., 0], action[..., 1], action[..., 2]
    dyaw = w * dt
    small = xp.abs(dyaw) < 1e-9
    safe = xp.where(small, 1.0, dyaw)
    w_safe = xp.where(small, 1.0, w)
    # body-frame displacement of an arc: integral of R(w t) v dt
    a = xp.where(small, dt, xp.sin(safe) / w_safe)
    b = xp.where(small, 0.0, (1.0 - xp.cos(safe)) / w_safe)
    dx_body = a * vx - b * vy
    dy_body = b * vx + a * vy
    c, s = xp.cos(yaw), xp.sin(yaw)
    return xp.stack([pose[..., 0] + c * dx_body - s * dy_body, pose[..., 1] + s * dx_body + c * dy_body,
                     wrap_angle(yaw + dyaw)], -1)


def wrap_angle(angle):
    """Wrap radians to (-pi, pi] (numpy arrays or torch tensors)."""
    if not isinstance(angle, torch.Tensor):
        angle = np.asarray(angle)
    return -((-angle + np.pi) % (2 * np.pi) - np.pi)


def compose_pose(origin: np.ndarray, relative: np.ndarray) -> np.ndarray:
    """The world pose [..., 3] of a pose ``relative`` [..., 3] given in the frame of ``origin`` [..., 3]: the
    inverse of :func:`relative_pose` (odometry back to the world)."""
    origin = np.asarray(origin, dtype=np.float64)
    relative = np.asarray(relative, dtype=np.float64)
    c, s = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    x, y = relative[..., 0], relative[..., 1]
    return np.stack([origin[..., 0] + c * x - s * y, origin[..., 1] + s * x + c * y,
                     wrap_angle(origin[..., 2] + relative[..., 2])], axis=-1)


def relative_pose(origin: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Pose [..., 3] expressed in the frame of ``origin`` [..., 3] (odometry from the episode start)."""
    origin = np.asarray(origin, dtype=np.float64)
    pose = np.asarray(pose, dtype=np.float64)
    c, s = np.cos(origin[..., 2]), np.sin(origin[..., 2])
    dx, dy = pose[..., 0] - origin[..., 0], pose[..., 1] - origin[..., 1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose[..., 2] - origin[..., 2])], axis=-1)
