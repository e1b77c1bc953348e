"""Debug and paper videos of tracking episodes: top-down maps, evidence bars, composed frames, mp4.

Everything here is plain numpy + OpenCV on ``uint8`` RGB images (``[H, W, 3]``); nothing needs
the simulator except :func:`frame_for_env`, which only reads attributes of a live
:class:`~cstwm_envs.task.TrackingEnv`.

A full frame (:func:`compose_frame`) is, left to right::

    egocentric view (nearest-neighbour upscaled, detector box drawn) | top-down map | evidence bars

with an optional one-line caption strip on top.

* :func:`draw_topdown` renders the floor plan of a :class:`~cstwm_envs.scenes.Scene` with the
  episode's occluders, the humans' planned paths, the humans, the robot and its field of view.
  :class:`MapTransform` is the world-to-pixel mapping it uses (metres, y up -> pixels, rows down).
* :func:`draw_evidence_panel` shows the detector reading H = (H_vis, sqrt(H_area)) as two bars.
* :func:`draw_plan_panel` shows a planner's imagined evidence over its horizon.
* :func:`overlay_box` draws a normalised (x0, y0, x1, y1) box on an image.
* :class:`VideoWriter` writes frames to an mp4 (fourcc ``mp4v``).

Example:
    >>> with VideoWriter("episode.mp4", fps=5) as video:      # doctest: +SKIP
    ...     for _ in range(steps):
    ...         env.step(action)
    ...         video.write(frame_for_env(env, caption="standard seed 0"))
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from cstwm_envs.evidence import VISIBILITY_THRESHOLD
from cstwm_envs.geometry import Box, Cylinder
from cstwm_envs.protocols import EpisodeSpec, HumanTrack
from cstwm_envs.robot import RobotConfig
from cstwm_envs.scenes import Prop, Scene
from cstwm_envs.world import HUMAN_RADIUS

__all__ = [
    "BACKGROUND_RGB",
    "CAPTION_HEIGHT",
    "FOV_ALPHA",
    "FOV_RANGE",
    "FOV_RGB",
    "LOW_FURNITURE_HEIGHT",
    "MapTransform",
    "OCCLUDER_RGB",
    "ROBOT_RGB",
    "VideoWriter",
    "WALL_RGB",
    "compose_frame",
    "draw_evidence_panel",
    "draw_topdown",
    "floor_color",
    "frame_for_env",
    "overlay_box",
    "prop_color",
    "upscale_nearest",
]

# ---------------------------------------------------------------------------------------- colours
BACKGROUND_RGB = (235, 235, 235)      # outside the walkable bounds
WALL_RGB = (70, 70, 76)               # walls are drawn dark grey whatever their scene colour
OCCLUDER_RGB = (150, 60, 190)         # per-episode occluders (the long occlusion's loop block): purple
ROBOT_RGB = (0, 200, 255)             # robot disc
TRAIL_RGB = (0, 110, 190)             # past robot positions
FOV_RGB = (255, 210, 0)               # field-of-view wedge, blended with FOV_ALPHA
FOV_ALPHA = 0.35
FOV_RANGE = 4.0                       # metres drawn of the field of view
TARGET_RING_RGB = (20, 20, 20)        # ring that marks the target
OUTLINE_RGB = (30, 30, 30)            # thin outlines of discs, heading tick
LOW_FURNITURE_HEIGHT = 1.0            # props lower than this (m) are darkened (they do not occlude)
LOW_FURNITURE_SHADE = 0.6
FLOOR_LIGHTEN = 0.5                   # floor = floor_rgb blended this much towards white

# ---------------------------------------------------------------------------------------- layout
CAPTION_HEIGHT = 16                   # pixels of the caption strip of compose_frame
_SHIFT = 4                            # fractional bits of the sub-pixel coordinates given to cv2
_ONE = 1 << _SHIFT
_ARC_POINTS = 32                      # polygon vertices along the FOV arc

# evidence panel
_PANEL_BG = (24, 24, 28)
_BAR_TRACK = (62, 62, 68)
_VIS_RGB = (80, 200, 120)
_AREA_RGB = (240, 160, 60)
_TARGET_MARK_RGB = (255, 255, 255)
_THRESHOLD_RGB = (230, 40, 40)
_LABEL_RGB = (220, 220, 220)
_BOX_RGB = (255, 255, 0)


def _rgb255(rgb: Sequence[float]) -> tuple[int, int, int]:
    """A colour in [0, 1] floats -> a tuple of three ints in [0, 255]."""
    values = np.clip(np.asarray(rgb, dtype=np.float64)[:3], 0.0, 1.0)
    return tuple(int(round(255 * v)) for v in values)


def _lighter(rgb: Sequence[int], amount: float) -> tuple[int, int, int]:
    """Blend an int colour ``amount`` (0..1) of the way towards white."""
    return tuple(int(round(c + (255 - c) * amount)) for c in rgb)


def _darker(rgb: Sequence[int], factor: float) -> tuple[int, int, int]:
    return tuple(int(round(c * factor)) for c in rgb)


def prop_color(prop: Prop) -> tuple[int, int, int]:
    """Fill colour (uint8 RGB) of an obstacle on the top-down map.

    Walls are :data:`WALL_RGB`; other props use their own colour, darkened by
    ``LOW_FURNITURE_SHADE`` when lower than :data:`LOW_FURNITURE_HEIGHT` (low furniture blocks
    motion but not the view).
    """
    if prop.kind == "wall":
        return WALL_RGB
    rgb = _rgb255(prop.rgb)
    if prop.shape.height < LOW_FURNITURE_HEIGHT:
        rgb = _darker(rgb, LOW_FURNITURE_SHADE)
    return rgb


def floor_color(scene: Scene) -> tuple[int, int, int]:
    """Colour (uint8 RGB) of the walkable floor on the top-down map: the scene's floor, lightened."""
    return _lighter(_rgb255(scene.floor_rgb), FLOOR_LIGHTEN)


# ---------------------------------------------------------------------------------------- mapping
@dataclass(frozen=True)
class MapTransform:
    """World metres (x right, y up) -> pixel coordinates (column right, row down) of a square map.

    The scene bounds grown by ``margin`` metres on every side are scaled uniformly to fit the
    ``size`` x ``size`` image and centred; rows are flipped so that +y points up.

    Attributes:
        size: side of the square image, pixels.
        scale: pixels per metre.
        x_min, y_max: world coordinates mapped to pixel column 0 / row 0 (before centring).
        col_offset, row_offset: centring offsets, pixels.
    """

    size: int
    scale: float
    x_min: float
    y_max: float
    col_offset: float
    row_offset: float

    @classmethod
    def fit(cls, bounds: Sequence[float], size: int, margin: float = 0.5) -> "MapTransform":
        """The transform that fits ``bounds`` = (xmin, ymin, xmax, ymax) plus ``margin`` into ``size``."""
        x0, y0, x1, y1 = (float(v) for v in bounds)
        x0, y0, x1, y1 = x0 - margin, y0 - margin, x1 + margin, y1 + margin
        width, height = x1 - x0, y1 - y0
        scale = (size - 1) / max(width, height)
        return cls(size=int(size), scale=scale, x_min=x0, y_max=y1,
                   col_offset=0.5 * ((size - 1) - width * scale), row_offset=0.5 * ((size - 1) - height * scale))

    def to_pixel(self, xy) -> np.ndarray:
        """Points [..., 2] (x, y) metres -> float64 [..., 2] (column, row); pixel centres are integers."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (xy[..., 0] - self.x_min) * self.scale + self.col_offset
        row = (self.y_max - xy[..., 1]) * self.scale + self.row_offset
        return np.stack([col, row], axis=-1)

    def to_index(self, xy) -> np.ndarray:
        """Points [..., 2] metres -> int64 [..., 2] (row, column) indices of the pixels holding them."""
        pix = np.rint(self.to_pixel(xy)).astype(np.int64)
        return pix[..., ::-1]

    def fixed(self, xy) -> np.ndarray:
        """Points [..., 2] metres -> int32 [..., 2] fixed-point pixel coordinates for cv2 (``shift`` bits)."""
        return np.rint(self.to_pixel(xy) * _ONE).astype(np.int32)

    def length(self, metres: float) -> int:
        """A length in metres -> fixed-point pixels (at least one pixel)."""
        return max(_ONE, int(round(metres * self.scale * _ONE)))


# ---------------------------------------------------------------------------------------- top-down map
def _box_corners(box: Box) -> np.ndarray:
    """Footprint corners [4, 2] (counter-clockwise) of an oriented box, metres."""
    hx, hy = box.half_size
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(box.center)


def _draw_shape(image: np.ndarray, tf: MapTransform, shape: Box | Cylinder, rgb) -> None:
    """Fill a box or cylinder footprint with ``rgb`` and outline it a little darker."""
    edge = _darker(rgb, 0.6)
    if isinstance(shape, Box):
        corners = tf.fixed(_box_corners(shape))
        cv2.fillPoly(image, [corners], rgb, cv2.LINE_AA, _SHIFT)
        cv2.polylines(image, [corners], True, edge, 1, cv2.LINE_AA, _SHIFT)
    else:
        centre = tuple(int(v) for v in tf.fixed(shape.center))
        radius = tf.length(shape.radius)
        cv2.circle(image, centre, radius, rgb, -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(image, centre, radius, edge, 1, cv2.LINE_AA, _SHIFT)


def _draw_polyline(image: np.ndarray, tf: MapTransform, points, rgb, thickness: int = 1) -> None:
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(points) >= 2:
        cv2.polylines(image, [tf.fixed(points)], False, rgb, thickness, cv2.LINE_AA, _SHIFT)


def _fov_polygon(pose: np.ndarray, fov: float, reach: float) -> np.ndarray:
    """Wedge [_ARC_POINTS + 1, 2] (metres): the robot position then the arc at ``reach``."""
    angles = pose[2] + np.linspace(-fov / 2, fov / 2, _ARC_POINTS)
    arc = pose[:2] + reach * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    return np.concatenate([pose[None, :2], arc])


def _blend_polygon(image: np.ndarray, polygon_fixed: np.ndarray, rgb, alpha: float) -> None:
    """Alpha-blend ``rgb`` into ``image`` (in place) inside a fixed-point polygon."""
    mask = np.zeros(image.shape[:2], dtype=np.uint8)
    cv2.fillPoly(mask, [polygon_fixed], 255, cv2.LINE_8, _SHIFT)
    inside = mask > 0
    blended = (1.0 - alpha) * image[inside].astype(np.float64) + alpha * np.asarray(rgb, dtype=np.float64)
    image[inside] = np.clip(np.rint(blended), 0, 255).astype(np.uint8)


def _human_state(track: HumanTrack, step: int) -> tuple[np.ndarray, float]:
    t = int(np.clip(step, 0, len(track.xy) - 1))
    return np.asarray(track.xy[t], dtype=np.float64), float(track.yaw[t])


def draw_topdown(scene: Scene, spec: EpisodeSpec, robot_pose, step: int, robot: RobotConfig, size: int = 256,
                 trail=None, margin: float = 0.5) -> np.ndarray:
    """Top-down map of an episode at one step.

    Drawn in this order (later on top): background, walkable floor (``scene.bounds``), the
    robot's field-of-view wedge (``robot.fov`` wide, :data:`FOV_RANGE` deep, alpha-blended),
    the robot trail, the humans' planned paths (target in its shirt colour, distractors lighter),
    the scene's obstacles (:func:`prop_color`), the episode's occluders (:data:`OCCLUDER_RGB`),
    the distractors (discs of radius ``HUMAN_RADIUS`` in their shirt colours), the target (disc,
    heading tick, outline ring) and the robot (disc of ``robot.radius`` in :data:`ROBOT_RGB`).
    The mapping is :meth:`MapTransform.fit` ``(scene.bounds, size, margin)``: y up, no text.

    Args:
        scene: the floor plan.
        spec: the episode (human tracks, occluders).
        robot_pose: world pose [3] (x, y, yaw) of the robot.
        step: control step; the humans are drawn at ``track.xy[step]`` (clamped to the track).
        robot: the robot config (``fov``, ``radius``).
        size: side of the square output, pixels (>= 32).
        trail: past robot positions [N, 2] (metres), drawn as a polyline, or None.
        margin: metres of border around the bounds (the outer walls lie just outside them).

    Returns:
        uint8 [size, size, 3] RGB image.

    Raises:
        ValueError: on a bad ``size``, ``robot_pose`` or ``trail``.
    """
    if not (isinstance(size, (int, np.integer)) and size >= 32):
        raise ValueError(f"size must be an int >= 32, got {size!r}")
    pose = np.asarray(robot_pose, dtype=np.float64).reshape(-1)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"robot_pose must be a finite [3] (x, y, yaw), got {robot_pose!r}")
    if trail is not None:
        trail = np.asarray(trail, dtype=np.float64)
        if trail.ndim != 2 or trail.shape[1] != 2:
            raise ValueError(f"trail must have shape [N, 2], got {trail.shape}")
    size = int(size)
    tf = MapTransform.fit(scene.bounds, size, margin)
    image = np.empty((size, size, 3), dtype=np.uint8)
    image[:] = BACKGROUND_RGB

    x0, y0, x1, y1 = scene.bounds
    floor = tf.fixed(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]))
    cv2.fillPoly(image, [floor], floor_color(scene), cv2.LINE_8, _SHIFT)

    _blend_polygon(image, tf.fixed(_fov_polygon(pose, robot.fov, FOV_RANGE)), FOV_RGB, FOV_ALPHA)

    if trail is not None:
        _draw_polyline(image, tf, trail, TRAIL_RGB, 1)
    for track in spec.distractors:
        _draw_polyline(image, tf, track.path, _lighter(_rgb255(track.shirt_rgb), 0.55), 1)
    _draw_polyline(image, tf, spec.target.path, _rgb255(spec.target.shirt_rgb), 1)

    for prop in scene.props:
        _draw_shape(image, tf, prop.shape, prop_color(prop))
    for box in spec.occluders.values():
        _draw_shape(image, tf, box, OCCLUDER_RGB)

    human_radius = tf.length(HUMAN_RADIUS)
    for track in spec.distractors:
        xy, _ = _human_state(track, step)
        centre = tuple(int(v) for v in tf.fixed(xy))
        cv2.circle(image, centre, human_radius, _rgb255(track.shirt_rgb), -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(image, centre, human_radius, OUTLINE_RGB, 1, cv2.LINE_AA, _SHIFT)

    xy, yaw = _human_state(spec.target, step)
    centre = tuple(int(v) for v in tf.fixed(xy))
    cv2.circle(image, centre, human_radius, _rgb255(spec.target.shirt_rgb), -1, cv2.LINE_AA, _SHIFT)
    tip = xy + 1.8 * HUMAN_RADIUS * np.array([math.cos(yaw), math.sin(yaw)])
    cv2.line(image, centre, tuple(int(v) for v in tf.fixed(tip)), OUTLINE_RGB, 2, cv2.LINE_AA, _SHIFT)
    cv2.circle(image, centre, human_radius + 3 * _ONE, TARGET_RING_RGB, 2, cv2.LINE_AA, _SHIFT)

    centre = tuple(int(v) for v in tf.fixed(pose[:2]))
    robot_radius = tf.length(robot.radius)
    cv2.circle(image, centre, robot_radius, ROBOT_RGB, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(image, centre, robot_radius, OUTLINE_RGB, 1, cv2.LINE_AA, _SHIFT)
    return image


# ---------------------------------------------------------------------------------------- evidence
def _fit_text_scale(text: str, max_width: int, font=cv2.FONT_HERSHEY_PLAIN, start: float = 0.8) -> float:
    scale = start
    while scale > 0.3 and cv2.getTextSize(text, font, scale, 1)[0][0] > max_width:
        scale -= 0.05
    return scale


def _unit(value) -> float:
    value = float(value)
    return float(np.clip(value, 0.0, 1.0)) if math.isfinite(value) else 0.0


def draw_evidence_panel(evidence_any, box_any, evidence_target, height: int, width: int = 64) -> np.ndarray:
    """Two vertical bars of the detector reading, for one frame.

    Left bar ``vis``: H_vis of the top "humanoid" box (any humanoid), with a red horizontal line
    at the visibility threshold (:data:`~cstwm_envs.evidence.VISIBILITY_THRESHOLD` = 0.35).
    Right bar ``area``: sqrt(H_area) of that box. Thin white marker lines across each bar show
    the target-only values. The bars are empty and their tracks dimmed when no box is reported
    (``box_any[0] < 0``).

    Args:
        evidence_any: (H_vis, H_area) [2] of any humanoid, both in [0, 1].
        box_any: (x0, y0, x1, y1) [4] of that box, ``-1`` entries when none.
        evidence_target: (H_vis, H_area) [2] of the target only, or None (no markers).
        height: panel height in pixels (>= 32).
        width: panel width in pixels (>= 24).

    Returns:
        uint8 [height, width, 3] RGB image.

    Raises:
        ValueError: on too small a panel or evidence of the wrong shape.
    """
    if not (isinstance(height, (int, np.integer)) and height >= 32):
        raise ValueError(f"height must be an int >= 32, got {height!r}")
    if not (isinstance(width, (int, np.integer)) and width >= 24):
        raise ValueError(f"width must be an int >= 24, got {width!r}")
    evidence_any = np.asarray(evidence_any, dtype=np.float64).reshape(-1)
    if evidence_any.shape != (2,):
        raise ValueError(f"evidence_any must have shape [2], got {evidence_any.shape}")
    if evidence_target is not None:
        evidence_target = np.asarray(evidence_target, dtype=np.float64).reshape(-1)
        if evidence_target.shape != (2,):
            raise ValueError(f"evidence_target must have shape [2], got {evidence_target.shape}")
    has_box = box_any is not None and float(np.asarray(box_any, dtype=np.float64).reshape(-1)[0]) >= 0.0
    height, width = int(height), int(width)

    panel = np.empty((height, width, 3), dtype=np.uint8)
    panel[:] = _PANEL_BG
    label_height = 14
    top, bottom = 4, height - label_height - 2          # bar rows [top, bottom]
    gap = 4
    bar_width = (width - 3 * gap) // 2
    columns = [(gap, gap + bar_width - 1), (2 * gap + bar_width, 2 * gap + 2 * bar_width - 1)]

    def row_of(value: float) -> int:
        return int(round(bottom - _unit(value) * (bottom - top)))

    values = [evidence_any[0], math.sqrt(_unit(evidence_any[1]))]
    target_values = None
    if evidence_target is not None:
        target_values = [evidence_target[0], math.sqrt(_unit(evidence_target[1]))]
    track_rgb = _BAR_TRACK if has_box else _darker(_BAR_TRACK, 0.7)
    for i, ((c0, c1), rgb, label) in enumerate(zip(columns, (_VIS_RGB, _AREA_RGB), ("vis", "area"))):
        cv2.rectangle(panel, (c0, top), (c1, bottom), track_rgb, -1)
        if has_box and _unit(values[i]) > 0:
            cv2.rectangle(panel, (c0, row_of(values[i])), (c1, bottom), rgb, -1)
        if target_values is not None:
            r = row_of(target_values[i])
            cv2.line(panel, (max(0, c0 - 1), r), (min(width - 1, c1 + 1), r), _TARGET_MARK_RGB, 1)
        scale = _fit_text_scale(label, c1 - c0 + gap)
        (text_w, text_h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_PLAIN, scale, 1)
        origin = ((c0 + c1 + 1 - text_w) // 2, height - (label_height - text_h) // 2 - 1)
        cv2.putText(panel, label, origin, cv2.FONT_HERSHEY_PLAIN, scale, _LABEL_RGB, 1, cv2.LINE_AA)
    r = row_of(VISIBILITY_THRESHOLD)
    c0, c1 = columns[0]
    cv2.line(panel, (max(0, c0 - 2), r), (min(width - 1, c1 + 2), r), _THRESHOLD_RGB, 1)
    return panel


def draw_plan_panel(plan_evidence, height: int, width: int = 96) -> np.ndarray:
    """The planner's expectation: the imagined evidence of its chosen sequence, one column per step.

    Top half ``plan vis``: H_vis at imagined steps 1..T (red line at the visibility threshold);
    bottom half ``plan area``: sqrt(H_area). Drawn beside the view so a video shows what the
    planner expected when it chose the action.

    Args:
        plan_evidence: (H_vis, H_area) per imagined step, [T, 2] in [0, 1]; None draws the empty
            tracks (no plan yet, e.g. the first frame of an episode).
        height: panel height in pixels (>= 48).
        width: panel width in pixels (>= 2 T + 8).

    Returns:
        uint8 [height, width, 3] RGB image.
    """
    plan = np.zeros((1, 2)) if plan_evidence is None else np.asarray(plan_evidence, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 2 or plan.shape[0] < 1:
        raise ValueError(f"plan_evidence must have shape [T, 2], got {plan.shape}")
    steps = plan.shape[0]
    if not (isinstance(height, (int, np.integer)) and height >= 48):
        raise ValueError(f"height must be an int >= 48, got {height!r}")
    if not (isinstance(width, (int, np.integer)) and width >= 2 * steps + 8):
        raise ValueError(f"width must be an int >= 2 T + 8 = {2 * steps + 8}, got {width!r}")
    height, width = int(height), int(width)
    panel = np.empty((height, width, 3), dtype=np.uint8)
    panel[:] = _PANEL_BG
    label_height, gap = 12, 4
    half = height // 2
    column = (width - 2 * gap) / steps
    for row, (values, rgb, label) in enumerate(((plan[:, 0], _VIS_RGB, "plan vis"),
                                                (np.sqrt(np.clip(plan[:, 1], 0, 1)), _AREA_RGB, "plan area"))):
        top, bottom = row * half + 3, row * half + half - label_height - 2
        cv2.rectangle(panel, (gap, top), (width - gap - 1, bottom), _BAR_TRACK, -1)
        for t, value in enumerate(values if plan_evidence is not None else []):
            c0 = int(round(gap + t * column)) + 1
            c1 = max(c0, int(round(gap + (t + 1) * column)) - 1)
            if _unit(value) > 0:
                r = int(round(bottom - _unit(value) * (bottom - top)))
                cv2.rectangle(panel, (c0, r), (c1, bottom), rgb, -1)
        if row == 0:
            r = int(round(bottom - VISIBILITY_THRESHOLD * (bottom - top)))
            cv2.line(panel, (gap - 2, r), (width - gap + 1, r), _THRESHOLD_RGB, 1)
        scale = _fit_text_scale(label, width - 2 * gap)
        (text_w, text_h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_PLAIN, scale, 1)
        origin = ((width - text_w) // 2, row * half + half - (label_height - text_h) // 2 - 1)
        cv2.putText(panel, label, origin, cv2.FONT_HERSHEY_PLAIN, scale, _LABEL_RGB, 1, cv2.LINE_AA)
    return panel


# ---------------------------------------------------------------------------------------- images
def _check_image(image, name: str) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or min(image.shape[:2]) < 1:
        raise ValueError(f"{name} must be a uint8 [H, W, 3] image, got {image.dtype} {image.shape}")
    return image


def overlay_box(rgb, box, color: Sequence[int] = _BOX_RGB, thickness: int = 1) -> np.ndarray:
    """A copy of ``rgb`` with a normalised box outlined.

    Args:
        rgb: uint8 [H, W, 3] image.
        box: (x0, y0, x1, y1) [4] in [0, 1] image coordinates (x right, y down; x1, y1 exclusive,
            as :func:`~cstwm_envs.evidence.read_evidence` gives); nothing is drawn when None or
            ``box[0] < 0``.
        color: RGB of the outline.
        thickness: line width, pixels.

    Returns:
        uint8 [H, W, 3] copy.
    """
    out = _check_image(rgb, "rgb").copy()
    if box is None:
        return out
    box = np.asarray(box, dtype=np.float64).reshape(-1)
    if box.shape != (4,):
        raise ValueError(f"box must have shape [4] (x0, y0, x1, y1), got {box.shape}")
    if not np.all(np.isfinite(box)) or box[0] < 0:
        return out
    h, w = out.shape[:2]
    c0 = int(np.clip(math.floor(box[0] * w), 0, w - 1))
    r0 = int(np.clip(math.floor(box[1] * h), 0, h - 1))
    c1 = int(np.clip(math.ceil(box[2] * w) - 1, c0, w - 1))
    r1 = int(np.clip(math.ceil(box[3] * h) - 1, r0, h - 1))
    cv2.rectangle(out, (c0, r0), (c1, r1), tuple(int(c) for c in color), int(thickness))
    return out


def upscale_nearest(rgb, height: int) -> np.ndarray:
    """Nearest-neighbour resize of ``rgb`` [h, w, 3] to [height, round(w * height / h), 3] (aspect kept)."""
    rgb = _check_image(rgb, "rgb")
    h, w = rgb.shape[:2]
    if h == height:
        return rgb.copy()
    new_w = max(1, int(round(w * height / h)))
    return cv2.resize(rgb, (new_w, int(height)), interpolation=cv2.INTER_NEAREST)


def _pad_to_height(image: np.ndarray, height: int) -> np.ndarray:
    if image.shape[0] == height:
        return image
    pad = np.zeros((height - image.shape[0], image.shape[1], 3), dtype=np.uint8)
    pad[:] = _PANEL_BG
    return np.concatenate([image, pad], axis=0)


def compose_frame(rgb, topdown, panel, scale: int | None = None, caption: str | None = None) -> np.ndarray:
    """Side-by-side frame: egocentric view | top-down map | evidence panel, optional caption on top.

    Args:
        rgb: egocentric view, uint8 [h, w, 3].
        topdown: top-down map, uint8 [Ht, Wt, 3].
        panel: evidence panel, uint8 [Hp, Wp, 3].
        scale: integer nearest-neighbour magnification of the egocentric view; None (default)
            resizes it (nearest neighbour) to the map's height ``Ht``, aspect kept.
        caption: text of a one-line strip of :data:`CAPTION_HEIGHT` pixels on top, or None.

    Returns:
        uint8 [H, W, 3] with ``W = we + Wt + Wp`` (``we`` the egocentric view's width after
        scaling) and ``H = max(he, Ht, Hp) + (CAPTION_HEIGHT if caption else 0)``; shorter parts
        are padded at the bottom with the panel background.

    Raises:
        ValueError: on an image that is not uint8 [H, W, 3] or a ``scale`` < 1.
    """
    rgb = _check_image(rgb, "rgb")
    topdown = _check_image(topdown, "topdown")
    panel = _check_image(panel, "panel")
    if scale is None:
        ego = upscale_nearest(rgb, topdown.shape[0])
    else:
        if not (isinstance(scale, (int, np.integer)) and scale >= 1):
            raise ValueError(f"scale must be an int >= 1 or None, got {scale!r}")
        ego = np.repeat(np.repeat(rgb, int(scale), axis=0), int(scale), axis=1)
    height = max(ego.shape[0], topdown.shape[0], panel.shape[0])
    frame = np.concatenate([_pad_to_height(p, height) for p in (ego, topdown, panel)], axis=1)
    if caption:
        strip = np.zeros((CAPTION_HEIGHT, frame.shape[1], 3), dtype=np.uint8)
        strip[:] = _PANEL_BG
        cv2.putText(strip, str(caption).splitlines()[0], (4, CAPTION_HEIGHT - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    _LABEL_RGB, 1, cv2.LINE_AA)
        frame = np.concatenate([strip, frame], axis=0)
    return np.ascontiguousarray(frame)


# ---------------------------------------------------------------------------------------- video
class VideoWriter:
    """mp4 writer (OpenCV, fourcc ``mp4v``) of uint8 RGB frames; a context manager.

    The frame size is fixed by the first frame. The encoder needs even sizes, so a frame with an
    odd height or width is padded by one black row / column (the file then holds the padded
    size). Nothing is written (and no file created) until the first frame; the parent folder is
    created if missing. Frames go to a temporary file beside ``path`` that becomes ``path`` on
    ``close``, so a killed run never leaves a truncated video under the final name.

    Args:
        path: output file (``.mp4``).
        fps: frames per second (> 0).

    Example:
        >>> with VideoWriter("/tmp/x.mp4", fps=5) as video:    # doctest: +SKIP
        ...     video.write(np.zeros((64, 96, 3), np.uint8))
    """

    def __init__(self, path: str | os.PathLike, fps: float = 5):
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be a finite number > 0, got {fps!r}")
        self.path = os.fspath(path)
        stem, suffix = os.path.splitext(os.path.basename(self.path))
        self._partial = os.path.join(os.path.dirname(self.path), f".{stem}.{os.getpid()}.tmp{suffix}")
        self.fps = fps
        self.frame_size: tuple[int, int] | None = None     # (height, width) of the frames given
        self.frames_written = 0
        self._writer: cv2.VideoWriter | None = None
        self._closed = False

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, frame_rgb) -> None:
        """Append one uint8 [H, W, 3] RGB frame.

        Raises:
            ValueError: on a frame that is not uint8 [H, W, 3] or whose size differs from the first.
            RuntimeError: when the writer is closed or OpenCV cannot open the file.
        """
        if self._closed:
            raise RuntimeError(f"VideoWriter({self.path!r}) is closed")
        frame = _check_image(frame_rgb, "frame_rgb")
        if self.frame_size is None:
            self._open(frame.shape[:2])
        elif frame.shape[:2] != self.frame_size:
            raise ValueError(f"frame size {frame.shape[:2]} differs from the video's {self.frame_size} "
                             "(fixed by the first frame)")
        h, w = frame.shape[:2]
        if h % 2 or w % 2:
            frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)))
        self._writer.write(np.ascontiguousarray(frame[..., ::-1]))
        self.frames_written += 1

    def _open(self, size: tuple[int, int]) -> None:
        parent = os.path.dirname(os.path.abspath(self.path))
        os.makedirs(parent, exist_ok=True)
        h, w = size
        even = (w + w % 2, h + h % 2)
        writer = cv2.VideoWriter(self._partial, cv2.VideoWriter.fourcc(*"mp4v"), self.fps, even)
        if not writer.isOpened():
            raise RuntimeError(f"OpenCV could not open {self.path!r} for writing (fourcc mp4v)")
        self._writer, self.frame_size = writer, (int(h), int(w))

    def close(self) -> None:
        """Finish the file and move it to ``path`` (idempotent)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
            os.replace(self._partial, self.path)
        self._closed = True


# ---------------------------------------------------------------------------------------- env
def frame_for_env(env, trail=None, caption: str | None = None, size: int = 256,
                  panel_width: int = 64, show_plan: bool = False, plan_evidence=None) -> np.ndarray:
    """The full frame of a :class:`~cstwm_envs.task.TrackingEnv`'s current step.

    Reads from ``env.unwrapped``: ``_rgb`` (the last view, [1, S, S, 3]), ``_last_reading`` (the
    evidence dict of :func:`~cstwm_envs.evidence.read_evidence`; index 0 = target), ``layout``,
    ``spec_episode``, ``world`` (its ``robot_pose`` and ``step_count``) and ``robot_config``. The egocentric view is
    upscaled to ``size`` rows and the top "humanoid" box (``box_any``) drawn on it.

    Args:
        env: the environment (possibly wrapped).
        trail: past robot world positions [N, 2], or None.
        caption: caption strip text, or None.
        size: side of the top-down map and height of the frame body, pixels.
        panel_width: width of the evidence panel, pixels.
        show_plan: draw a planner's imagined evidence right of the evidence panel
            (:func:`draw_plan_panel`).
        plan_evidence: that evidence [T, 2] (H_vis, H_area), or None (no plan yet).

    Returns:
        uint8 [size (+ CAPTION_HEIGHT), W, 3] RGB frame (see :func:`compose_frame`).
    """
    base = env.unwrapped
    rgb = base._rgb[0]
    rgb = rgb.detach().cpu().numpy() if hasattr(rgb, "detach") else np.asarray(rgb)
    rgb = np.ascontiguousarray(rgb.astype(np.uint8))
    reading = base._last_reading
    ego = overlay_box(upscale_nearest(rgb, size), reading["box_any"], thickness=2)
    topdown = draw_topdown(base.layout, base.spec_episode, base.world.robot_pose, base.world.step_count, base.robot_config,
                           size=size, trail=trail)
    panel = draw_evidence_panel(reading["evidence_any"], reading["box_any"], np.asarray(reading["evidence"])[0],
                                height=size, width=panel_width)
    if show_plan:
        panel = np.concatenate([panel, draw_plan_panel(plan_evidence, height=size)], axis=1)
    return compose_frame(ego, topdown, panel, caption=caption)
