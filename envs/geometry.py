"""Exact 2D floor-plan geometry: obstacle distances, collisions, line of sight and path planning.

Every scene of the tracking benchmark is a walkable rectangle (``bounds``) filled with vertical
primitives: oriented boxes (walls, shelves, furniture) and cylinders (pillars, plants, round tables),
each with a height. All the reasoning the environment needs about the floor plan happens in the
``(x, y)`` plane, in metres:

* :meth:`ObstacleMap.signed_distance` / :meth:`ObstacleMap.collides` for the robot and human discs, and
  :meth:`ObstacleMap.signed_distance_gradient` for the contact normal of a sliding robot,
* :meth:`ObstacleMap.line_of_sight` for occlusions (obstacles lower than an eye line are ignored),
* :meth:`ObstacleMap.plan_path` (A* on an inflated occupancy grid, then shortcut smoothing) for the
  walking humans, and :func:`point_along_path` / :func:`resample_path` to move them by distance.

The queries are vectorised over points and obstacles at once (numpy broadcasting, processed in
chunks of at most ``_CHUNK_ELEMENTS`` point-obstacle pairs to bound memory) and fully deterministic.
"""
from __future__ import annotations

import heapq
import itertools
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

__all__ = [
    "Box",
    "Cylinder",
    "ObstacleMap",
    "path_length",
    "point_along_path",
    "resample_path",
]

# Point-obstacle pairs evaluated per chunk in the batched queries (bounds temporary memory).
_CHUNK_ELEMENTS = 1 << 20
# Segment direction components at or below this are treated as exactly parallel to a box slab.
_PARALLEL_EPS = 1e-12
# Segment clearance checks sample every ``resolution / _SAMPLES_PER_CELL`` metres (<= resolution / 2).
_SAMPLES_PER_CELL = 4
# Grid cells, around a path's start or goal, that may connect it to the planning grid: +- this many.
_ATTACH_WINDOW = 2
# Candidate points drawn per batch by :meth:`ObstacleMap.sample_free_point`.
_SAMPLE_BATCH = 64
# The 8-connected grid moves (row step along y, column step along x). The first four are the
# "canonical" directions; entry ``k + 4`` is the reverse of entry ``k``.
_GRID_MOVES = ((0, 1), (1, 0), (1, 1), (1, -1), (0, -1), (-1, 0), (-1, -1), (-1, 1))


# --------------------------------------------------------------------------------------------------
# input validation
# --------------------------------------------------------------------------------------------------
def _finite_float(value, name: str) -> float:
    if isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a real number, got {value!r}")
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a real number, got {value!r}") from err
    if not math.isfinite(out):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return out


def _positive_float(value, name: str) -> float:
    out = _finite_float(value, name)
    if out <= 0.0:
        raise ValueError(f"{name} must be > 0, got {out}")
    return out


def _non_negative_float(value, name: str) -> float:
    out = _finite_float(value, name)
    if out < 0.0:
        raise ValueError(f"{name} must be >= 0, got {out}")
    return out


def _as_array(value, name: str, expected: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a real array of shape {expected}") from err


def _check_finite(array: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must contain only finite values")


def _as_pair(value, name: str) -> tuple[float, float]:
    """A finite 2-vector as a tuple of Python floats."""
    array = _as_array(value, name, "[2]")
    if array.shape != (2,):
        raise ValueError(f"{name} must have shape [2], got shape {array.shape}")
    _check_finite(array, name)
    return float(array[0]), float(array[1])


def _as_points(points, name: str) -> np.ndarray:
    """A finite float64 array of shape [..., 2]."""
    array = _as_array(points, name, "[..., 2]")
    if array.ndim == 0 or array.shape[-1] != 2:
        raise ValueError(f"{name} must have shape [..., 2], got shape {array.shape}")
    _check_finite(array, name)
    return array


def _as_point(point, name: str) -> np.ndarray:
    """A finite float64 array of shape [2] (a copy)."""
    return np.array(_as_pair(point, name), dtype=np.float64)


def _as_polyline(waypoints) -> np.ndarray:
    """A finite float64 array of shape [K, 2] with K >= 1."""
    array = _as_array(waypoints, "waypoints", "[K, 2]")
    if array.ndim != 2 or array.shape[1] != 2 or array.shape[0] < 1:
        raise ValueError(f"waypoints must have shape [K, 2] with K >= 1, got shape {array.shape}")
    _check_finite(array, "waypoints")
    return array


# --------------------------------------------------------------------------------------------------
# primitives
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Box:
    """Oriented rectangle footprint extruded to a height (walls, shelves, furniture).

    Args:
        center: ``(x, y)`` of the footprint centre, metres.
        half_size: half extents along the box's own x and y axes, metres, both > 0.
        yaw: rotation of the box about z (counter-clockwise from the world x axis), radians.
        height: extrusion height above the floor, metres, > 0.

    Raises:
        ValueError: on non-finite values, non-positive half sizes or a non-positive height.
    """

    center: tuple[float, float]
    half_size: tuple[float, float]
    yaw: float = 0.0
    height: float = 1.0

    def __post_init__(self) -> None:
        center = _as_pair(self.center, "Box.center")
        half_size = _as_pair(self.half_size, "Box.half_size")
        if min(half_size) <= 0.0:
            raise ValueError(f"Box.half_size must be > 0 along both axes, got {half_size}")
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "half_size", half_size)
        object.__setattr__(self, "yaw", _finite_float(self.yaw, "Box.yaw"))
        object.__setattr__(self, "height", _positive_float(self.height, "Box.height"))


@dataclass(frozen=True)
class Cylinder:
    """Vertical cylinder footprint (pillars, round tables).

    Args:
        center: ``(x, y)`` of the disc centre, metres.
        radius: disc radius, metres, > 0.
        height: height above the floor, metres, > 0.

    Raises:
        ValueError: on non-finite values or a non-positive radius or height.
    """

    center: tuple[float, float]
    radius: float
    height: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _as_pair(self.center, "Cylinder.center"))
        object.__setattr__(self, "radius", _positive_float(self.radius, "Cylinder.radius"))
        object.__setattr__(self, "height", _positive_float(self.height, "Cylinder.height"))


# --------------------------------------------------------------------------------------------------
# batched kernels (points [n, 2] against obstacles [m])
# --------------------------------------------------------------------------------------------------
def _to_box_frame(vectors: np.ndarray, cos_yaw: np.ndarray, sin_yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate world vectors [n, m, 2] (or [n, 1, 2]) by ``-yaw`` of each box -> (x [n, m], y [n, m])."""
    local_x = cos_yaw * vectors[..., 0] + sin_yaw * vectors[..., 1]
    local_y = -sin_yaw * vectors[..., 0] + cos_yaw * vectors[..., 1]
    return local_x, local_y


def _box_sdf(points, centers, cos_yaw, sin_yaw, half_sizes) -> np.ndarray:
    """Exact signed distance from points [n, 2] to oriented rectangles [m] -> [n, m].

    The standard box SDF in each box frame: with ``q = |p_local| - half_size``, the distance is
    ``|max(q, 0)| + min(max(q_x, q_y), 0)`` (negative inside).
    """
    local_x, local_y = _to_box_frame(points[:, None, :] - centers[None], cos_yaw, sin_yaw)
    excess_x = np.abs(local_x) - half_sizes[:, 0]
    excess_y = np.abs(local_y) - half_sizes[:, 1]
    outside = np.hypot(np.maximum(excess_x, 0.0), np.maximum(excess_y, 0.0))
    inside = np.minimum(np.maximum(excess_x, excess_y), 0.0)
    return outside + inside


def _box_sdf_gradient(points, centers, cos_yaw, sin_yaw, half_sizes) -> np.ndarray:
    """Unit gradient of :func:`_box_sdf` (world frame), points [n, 2] against rectangles [m] -> [n, m, 2].

    Outside a box: the direction from its nearest boundary point, ``(sign(x) max(q_x, 0), sign(y)
    max(q_y, 0)) / |.|`` in the box frame; inside: the outward normal of the nearest face (the axis of
    the larger ``q``, ``x`` on a tie). ``sign(0) = +1``.
    """
    local_x, local_y = _to_box_frame(points[:, None, :] - centers[None], cos_yaw, sin_yaw)
    sign_x = np.where(local_x >= 0.0, 1.0, -1.0)
    sign_y = np.where(local_y >= 0.0, 1.0, -1.0)
    excess_x = np.abs(local_x) - half_sizes[:, 0]
    excess_y = np.abs(local_y) - half_sizes[:, 1]
    out_x, out_y = np.maximum(excess_x, 0.0), np.maximum(excess_y, 0.0)
    outside = np.hypot(out_x, out_y)
    is_outside = outside > 0.0
    safe = np.where(is_outside, outside, 1.0)
    x_face = excess_x >= excess_y
    grad_x = np.where(is_outside, sign_x * out_x / safe, np.where(x_face, sign_x, 0.0))
    grad_y = np.where(is_outside, sign_y * out_y / safe, np.where(x_face, 0.0, sign_y))
    # back to the world frame: rotate by +yaw
    return np.stack([cos_yaw * grad_x - sin_yaw * grad_y, sin_yaw * grad_x + cos_yaw * grad_y], axis=-1)


def _disc_sdf(points, centers, radii) -> np.ndarray:
    """Exact signed distance from points [n, 2] to discs [m] -> [n, m]."""
    offset = points[:, None, :] - centers[None]
    return np.hypot(offset[..., 0], offset[..., 1]) - radii


def _segments_hit_boxes(starts, deltas, centers, cos_yaw, sin_yaw, half_sizes) -> np.ndarray:
    """Whether segments ``starts + t * deltas, t in (0, 1)`` [n] pass through box interiors [m] -> [n, m].

    Slab test in each box frame: the parameter interval inside the box is the intersection of the
    two slab intervals; a hit is a non-empty (positive length) overlap with ``(0, 1)``. A segment
    direction parallel to a slab is inside that slab iff ``|s| < half_size`` (strict, so a segment
    sliding along a face, or touching a corner, does not count as crossing).
    """
    start_x, start_y = _to_box_frame(starts[:, None, :] - centers[None], cos_yaw, sin_yaw)
    delta_x, delta_y = _to_box_frame(deltas[:, None, :], cos_yaw, sin_yaw)
    t_enter = np.zeros(start_x.shape)
    t_exit = np.ones(start_x.shape)
    for start, delta, half in ((start_x, delta_x, half_sizes[:, 0]), (start_y, delta_y, half_sizes[:, 1])):
        parallel = np.abs(delta) <= _PARALLEL_EPS
        safe_delta = np.where(parallel, 1.0, delta)
        t_low = (-half - start) / safe_delta
        t_high = (half - start) / safe_delta
        inside_slab = np.abs(start) < half
        t_near = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t_low, t_high))
        t_far = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t_low, t_high))
        t_enter = np.maximum(t_enter, t_near)
        t_exit = np.minimum(t_exit, t_far)
    return t_enter < t_exit


def _segments_hit_discs(starts, deltas, centers, radii) -> np.ndarray:
    """Whether segments ``starts + t * deltas, t in (0, 1)`` [n] pass through disc interiors [m] -> [n, m].

    Solves ``|s + t d - c|^2 = r^2``; a hit is a positive-length overlap of the root interval with
    ``(0, 1)`` (tangent segments do not count). A zero-length segment hits iff it is strictly inside.
    """
    offset = starts[:, None, :] - centers[None]
    squared_length = np.sum(deltas * deltas, axis=-1)[:, None]
    half_b = np.sum(offset * deltas[:, None, :], axis=-1)
    c = np.sum(offset * offset, axis=-1) - radii**2
    discriminant = half_b * half_b - squared_length * c
    degenerate = squared_length <= _PARALLEL_EPS**2
    safe_length = np.where(degenerate, 1.0, squared_length)
    root = np.sqrt(np.maximum(discriminant, 0.0))
    t_low = (-half_b - root) / safe_length
    t_high = (-half_b + root) / safe_length
    crossing = (discriminant > 0.0) & (np.maximum(t_low, 0.0) < np.minimum(t_high, 1.0))
    return np.where(degenerate, c < 0.0, crossing)


def _chunk_size(num_obstacles: int) -> int:
    return max(1, _CHUNK_ELEMENTS // max(1, num_obstacles))


def _shifted(array: np.ndarray, row_step: int, col_step: int) -> np.ndarray:
    """``out[i, j] = array[i + row_step, j + col_step]`` where in range, else False; array bool [H, W]."""
    return _shifted_values(array, row_step, col_step, fill=False)


def _shifted_values(array: np.ndarray, row_step: int, col_step: int, fill=-np.inf) -> np.ndarray:
    """``out[i, j] = array[i + row_step, j + col_step]`` where in range, else ``fill``; array [H, W]."""
    rows, cols = array.shape
    out = np.full_like(array, fill)
    out[max(0, -row_step) : rows - max(0, row_step), max(0, -col_step) : cols - max(0, col_step)] = array[
        max(0, row_step) : rows - max(0, -row_step), max(0, col_step) : cols - max(0, -col_step)
    ]
    return out


# --------------------------------------------------------------------------------------------------
# obstacle map
# --------------------------------------------------------------------------------------------------
class ObstacleMap:
    """All static obstacles of a scene, stored as stacked arrays for batched queries.

    Args:
        boxes: sequence of :class:`Box`.
        cylinders: sequence of :class:`Cylinder`.
        bounds: ``(xmin, ymin, xmax, ymax)`` of the walkable area, metres (required); everything
            outside it is treated as occupied, i.e. its edges act as walls in
            :meth:`signed_distance`, :meth:`collides` and the planner. The bounds do not occlude in
            :meth:`line_of_sight` (a segment between two points inside a rectangle stays inside).

    Raises:
        TypeError: on an obstacle of the wrong type.
        ValueError: on missing, non-finite or empty bounds.
    """

    def __init__(
        self,
        boxes: Sequence[Box] = (),
        cylinders: Sequence[Cylinder] = (),
        bounds: Sequence[float] | None = None,
    ) -> None:
        boxes = tuple(boxes)
        cylinders = tuple(cylinders)
        for box in boxes:
            if not isinstance(box, Box):
                raise TypeError(f"boxes must contain only Box instances, got {type(box).__name__}")
        for cylinder in cylinders:
            if not isinstance(cylinder, Cylinder):
                raise TypeError(f"cylinders must contain only Cylinder instances, got {type(cylinder).__name__}")
        if bounds is None:
            raise ValueError("bounds (xmin, ymin, xmax, ymax) is required")
        bounds_array = _as_array(bounds, "bounds", "[4]")
        if bounds_array.shape != (4,):
            raise ValueError(f"bounds must have shape [4] (xmin, ymin, xmax, ymax), got shape {bounds_array.shape}")
        _check_finite(bounds_array, "bounds")
        xmin, ymin, xmax, ymax = (float(v) for v in bounds_array)
        if not (xmax > xmin and ymax > ymin):
            raise ValueError(f"bounds must satisfy xmin < xmax and ymin < ymax, got {(xmin, ymin, xmax, ymax)}")

        self._boxes = boxes
        self._cylinders = cylinders
        self._bounds = (xmin, ymin, xmax, ymax)

        yaws = np.array([box.yaw for box in boxes], dtype=np.float64)
        self._box_centers = np.array([box.center for box in boxes], dtype=np.float64).reshape(-1, 2)
        self._box_half_sizes = np.array([box.half_size for box in boxes], dtype=np.float64).reshape(-1, 2)
        self._box_cos = np.cos(yaws)
        self._box_sin = np.sin(yaws)
        self._box_heights = np.array([box.height for box in boxes], dtype=np.float64)
        self._cylinder_centers = np.array([c.center for c in cylinders], dtype=np.float64).reshape(-1, 2)
        self._cylinder_radii = np.array([c.radius for c in cylinders], dtype=np.float64)
        self._cylinder_heights = np.array([c.height for c in cylinders], dtype=np.float64)
        # The bounds rectangle as a box; the free side of its boundary is its inside.
        self._bounds_center = np.array([[(xmin + xmax) / 2, (ymin + ymax) / 2]])
        self._bounds_half_size = np.array([[(xmax - xmin) / 2, (ymax - ymin) / 2]])

    @property
    def boxes(self) -> tuple[Box, ...]:
        return self._boxes

    @property
    def cylinders(self) -> tuple[Cylinder, ...]:
        return self._cylinders

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return self._bounds

    def __repr__(self) -> str:
        return f"{type(self).__name__}(boxes={len(self._boxes)}, cylinders={len(self._cylinders)}, bounds={self._bounds})"

    # ---------------------------------------------------------------------------------------- distance
    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance from each point to the nearest obstacle footprint, negative inside.

        The bounds rectangle's edges count as walls (the outside of the bounds is an obstacle), so
        with no obstacles this is the distance to the bounds (negative outside them). The value is
        the minimum of the exact per-obstacle SDFs (standard box SDF in each box frame, disc SDF),
        hence exact everywhere outside the obstacles; inside overlapping obstacles it is the most
        negative of the individual penetration depths.

        Args:
            points: query points, shape [..., 2], metres.

        Returns:
            Signed distances, shape [...], float64.

        Raises:
            ValueError: when ``points`` is not a finite array of shape [..., 2].
        """
        points = _as_points(points, "points")
        flat = points.reshape(-1, 2)
        out = np.empty(flat.shape[0])
        chunk = _chunk_size(len(self._boxes) + len(self._cylinders) + 1)
        for first in range(0, flat.shape[0], chunk):
            out[first : first + chunk] = self._signed_distance_flat(flat[first : first + chunk])
        return out.reshape(points.shape[:-1])

    def _signed_distance_flat(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of points [n, 2] -> [n] (no validation, no chunking)."""
        one = np.ones(1)
        distance = -_box_sdf(points, self._bounds_center, one, 0.0 * one, self._bounds_half_size)[:, 0]
        if self._boxes:
            box_distance = _box_sdf(points, self._box_centers, self._box_cos, self._box_sin, self._box_half_sizes)
            distance = np.minimum(distance, box_distance.min(axis=1))
        if self._cylinders:
            disc_distance = _disc_sdf(points, self._cylinder_centers, self._cylinder_radii)
            distance = np.minimum(distance, disc_distance.min(axis=1))
        return distance

    def signed_distance_gradient(self, points: np.ndarray) -> np.ndarray:
        """Unit gradient of :meth:`signed_distance` at each point: the direction in which the distance
        to the nearest obstacle grows fastest (the contact normal, pointing away from that obstacle).

        Exact (analytic) gradient of the obstacle attaining the minimum in :meth:`signed_distance`;
        ties go to the first in the order bounds, boxes, cylinders (deterministic). Per obstacle:

        * a box, outside it: ``R(yaw) (sign(x) max(q_x, 0), sign(y) max(q_y, 0)) / |.|`` with ``q`` the
          box-frame excess of :func:`_box_sdf` (the direction from the nearest boundary point); inside it:
          the outward normal of the nearest face (``x`` when ``q_x >= q_y``);
        * a cylinder: ``(p - c) / |p - c|``;
        * the bounds (their outside is occupied): the inward normal of the nearest edge (the negated box
          gradient).

        Where the gradient is not defined (a disc's centre, a point equidistant from two faces, the
        ridge between two obstacles) this returns one of the one-sided gradients, always unit length;
        ``sign(0)`` counts as ``+1``.

        Args:
            points: query points, shape [..., 2], metres.

        Returns:
            Unit vectors, shape [..., 2], float64.

        Raises:
            ValueError: when ``points`` is not a finite array of shape [..., 2].

        Example:
            >>> walls = ObstacleMap(boxes=[Box((0.0, 0.0), (1.0, 1.0))], bounds=(-5, -5, 5, 5))
            >>> walls.signed_distance_gradient([[2.0, 0.5], [4.5, 0.0]]).tolist()
            [[1.0, 0.0], [-1.0, 0.0]]
        """
        points = _as_points(points, "points")
        flat = points.reshape(-1, 2)
        out = np.empty(flat.shape)
        chunk = _chunk_size(len(self._boxes) + len(self._cylinders) + 1)
        for first in range(0, flat.shape[0], chunk):
            out[first : first + chunk] = self._gradient_flat(flat[first : first + chunk])
        return out.reshape(points.shape)

    def _gradient_flat(self, points: np.ndarray) -> np.ndarray:
        """:meth:`signed_distance_gradient` of points [n, 2] -> [n, 2] (no validation, no chunking)."""
        one = np.ones(1)
        distances = [-_box_sdf(points, self._bounds_center, one, 0.0 * one, self._bounds_half_size)]
        gradients = [-_box_sdf_gradient(points, self._bounds_center, one, 0.0 * one, self._bounds_half_size)]
        if self._boxes:
            distances.append(_box_sdf(points, self._box_centers, self._box_cos, self._box_sin, self._box_half_sizes))
            gradients.append(_box_sdf_gradient(points, self._box_centers, self._box_cos, self._box_sin,
                                               self._box_half_sizes))
        if self._cylinders:
            offset = points[:, None, :] - self._cylinder_centers[None]
            norm = np.hypot(offset[..., 0], offset[..., 1])
            distances.append(norm - self._cylinder_radii)
            safe = np.where(norm > 0.0, norm, 1.0)[..., None]
            gradients.append(np.where((norm > 0.0)[..., None], offset / safe, np.array([1.0, 0.0])))
        distance = np.concatenate(distances, axis=1)     # [n, 1 + boxes + cylinders]
        gradient = np.concatenate(gradients, axis=1)     # [n, 1 + boxes + cylinders, 2]
        nearest = np.argmin(distance, axis=1)            # first minimum: bounds, boxes, cylinders
        return gradient[np.arange(points.shape[0]), nearest] + 0.0  # + 0.0: no negative zeros

    def collides(self, points: np.ndarray, radius: float) -> np.ndarray:
        """Whether a disc of ``radius`` centred at each point overlaps an obstacle or leaves the bounds.

        Args:
            points: disc centres, shape [..., 2], metres.
            radius: disc radius, metres, >= 0.

        Returns:
            Bool array [...], True where ``signed_distance(points) < radius`` (a disc exactly touching
            an obstacle does not collide).

        Raises:
            ValueError: on a negative or non-finite radius or a bad ``points`` shape.
        """
        radius = _non_negative_float(radius, "radius")
        return self.signed_distance(points) < radius

    def ray_distance(self, origins: np.ndarray, headings: np.ndarray, max_range: float,
                     tolerance: float = 1e-4, max_iterations: int = 256) -> np.ndarray:
        """Distance from each origin along its heading to the first obstacle footprint (the bounds' edges
        included, heights ignored: what blocks the robot's disc), capped at ``max_range``.

        Sphere tracing on :meth:`signed_distance`: each step advances by the distance to the nearest
        obstacle, which never crosses a footprint, until it is within ``tolerance`` (the returned
        distance is short of the surface by at most that). An origin inside an obstacle gives 0.

        Args:
            origins: ray starts, shape [..., 2], metres.
            headings: ray directions (rad, world frame), shape broadcastable with ``origins[..., 0]``.
            max_range: the cap, metres (> 0).
            tolerance, max_iterations: the stopping distance and the step budget (a ray grazing a
                face takes the most steps; one that runs out is returned where it stopped).

        Returns:
            Distances, float64, the broadcast shape of ``origins[..., 0]`` and ``headings``.

        Example:
            >>> room = ObstacleMap(boxes=[Box((2.0, 0.0), (0.5, 0.5))], bounds=(-3, -3, 3, 3))
            >>> room.ray_distance([[0.0, 0.0]] * 3, [0.0, math.pi, math.pi / 2], max_range=10.0).round(3).tolist()
            [1.5, 3.0, 3.0]
        """
        origins = _as_points(origins, "origins")
        headings = np.asarray(headings, dtype=np.float64)
        max_range = _positive_float(max_range, "max_range")
        try:
            shape = np.broadcast_shapes(origins.shape[:-1], headings.shape)
        except ValueError as err:
            raise ValueError(f"headings {headings.shape} must broadcast with origins {origins.shape[:-1]}") from err
        _check_finite(headings, "headings")
        start = np.broadcast_to(origins, (*shape, 2)).reshape(-1, 2)
        heading = np.broadcast_to(headings, shape).reshape(-1)
        direction = np.stack([np.cos(heading), np.sin(heading)], 1)
        travelled = np.zeros(len(start))
        active = self.signed_distance(start) > 0.0
        for _ in range(max_iterations):
            if not active.any():
                break
            step = self.signed_distance(start[active] + travelled[active, None] * direction[active])
            travelled[active] = np.minimum(travelled[active] + np.maximum(step, 0.0), max_range)
            active[active] = (step > tolerance) & (travelled[active] < max_range)
        return travelled.reshape(shape)

    # ------------------------------------------------------------------------------------- visibility
    def line_of_sight(self, start: np.ndarray, end: np.ndarray, min_height: float = 0.0) -> np.ndarray:
        """Whether the open segment ``start -> end`` crosses no obstacle taller than ``min_height``.

        Obstacles with ``height <= min_height`` (low furniture below an eye line) never occlude. A
        segment is blocked when a positive-length part of it lies inside an obstacle footprint
        (exact slab test in each box frame, exact quadratic test per disc). Touching an obstacle
        only at an endpoint, at a corner, tangentially, or sliding along a face does not block.

        Args:
            start: segment starts, shape [..., 2], metres.
            end: segment ends, shape [..., 2], broadcastable with ``start``.
            min_height: obstacles must be strictly taller than this to occlude, metres.

        Returns:
            Bool array with the broadcast batch shape of ``start`` and ``end``; True = visible.

        Raises:
            ValueError: on bad shapes, non-broadcastable inputs or a non-finite ``min_height``.
        """
        start = _as_points(start, "start")
        end = _as_points(end, "end")
        min_height = _finite_float(min_height, "min_height")
        try:
            start, end = np.broadcast_arrays(start, end)
        except ValueError as err:
            raise ValueError(f"start {start.shape} and end {end.shape} must be broadcastable, both [..., 2]") from err
        batch_shape = start.shape[:-1]
        starts = start.reshape(-1, 2)
        deltas = (end - start).reshape(-1, 2)
        visible = np.ones(starts.shape[0], dtype=bool)

        tall_boxes = self._box_heights > min_height
        tall_cylinders = self._cylinder_heights > min_height
        box_args = (
            self._box_centers[tall_boxes],
            self._box_cos[tall_boxes],
            self._box_sin[tall_boxes],
            self._box_half_sizes[tall_boxes],
        )
        cylinder_args = (self._cylinder_centers[tall_cylinders], self._cylinder_radii[tall_cylinders])
        chunk = _chunk_size(int(tall_boxes.sum()) + int(tall_cylinders.sum()))
        for first in range(0, starts.shape[0], chunk):
            part = slice(first, first + chunk)
            blocked = np.zeros(starts[part].shape[0], dtype=bool)
            if tall_boxes.any():
                blocked |= _segments_hit_boxes(starts[part], deltas[part], *box_args).any(axis=1)
            if tall_cylinders.any():
                blocked |= _segments_hit_discs(starts[part], deltas[part], *cylinder_args).any(axis=1)
            visible[part] = ~blocked
        return visible.reshape(batch_shape)

    # ------------------------------------------------------------------------------------------- grid
    def _cell_centers(self, resolution: float) -> np.ndarray:
        """Centres [H, W, 2] of the cells covering the bounds; cell (i, j) = origin + (j + .5, i + .5) * res."""
        xmin, ymin, xmax, ymax = self._bounds
        num_cols = max(1, math.ceil((xmax - xmin) / resolution - 1e-9))
        num_rows = max(1, math.ceil((ymax - ymin) / resolution - 1e-9))
        xs = xmin + (np.arange(num_cols) + 0.5) * resolution
        ys = ymin + (np.arange(num_rows) + 0.5) * resolution
        grid_x, grid_y = np.meshgrid(xs, ys, indexing="xy")
        return np.stack([grid_x, grid_y], axis=-1)

    def occupancy_grid(self, resolution: float, inflate: float) -> tuple[np.ndarray, np.ndarray]:
        """Rasterise the bounds into blocked / free cells.

        The grid has ``W = ceil((xmax - xmin) / resolution)`` columns along x and
        ``H = ceil((ymax - ymin) / resolution)`` rows along y; cell (i, j) has centre
        ``origin + (j + 0.5, i + 0.5) * resolution`` with ``origin = (xmin, ymin)``, and is blocked
        when ``signed_distance(centre) < inflate``. When a side is not a multiple of the resolution,
        the last row / column reaches past the bounds (its centres may then lie outside: blocked).

        Args:
            resolution: cell size, metres, > 0.
            inflate: clearance a cell centre needs to be free, metres, >= 0.

        Returns:
            ``(grid, origin_xy)``: grid bool [H, W] (True = blocked) and origin float64 [2].

        Raises:
            ValueError: on a non-positive resolution or a negative inflate.
        """
        resolution = _positive_float(resolution, "resolution")
        inflate = _non_negative_float(inflate, "inflate")
        grid = self.signed_distance(self._cell_centers(resolution)) < inflate
        origin = np.array(self._bounds[:2], dtype=np.float64)
        return grid, origin

    # --------------------------------------------------------------------------------------- planning
    def _segments_clear(self, starts: np.ndarray, ends: np.ndarray, clearance: float, spacing: float) -> np.ndarray:
        """Whether segments [n] keep ``signed_distance >= clearance`` at samples at most ``spacing`` apart.

        Args:
            starts: segment starts, shape [n, 2].
            ends: segment ends, shape [n, 2].
            clearance: required signed distance at every sample, metres.
            spacing: maximal distance between consecutive samples (both endpoints included), metres.

        Returns:
            Bool array [n].
        """
        if starts.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        deltas = ends - starts
        lengths = np.hypot(deltas[:, 0], deltas[:, 1])
        intervals = np.maximum(np.ceil(lengths / spacing), 1).astype(np.int64)
        counts = intervals + 1
        offsets = np.concatenate([[0], np.cumsum(counts)[:-1]])
        segment = np.repeat(np.arange(starts.shape[0]), counts)
        step = np.arange(int(counts.sum())) - offsets[segment]
        fraction = step / intervals[segment]
        samples = starts[segment] + fraction[:, None] * deltas[segment]
        return np.minimum.reduceat(self.signed_distance(samples), offsets) >= clearance

    def _grid_edges(self, center_distance: np.ndarray, centers: np.ndarray, resolution: float, clearance: float) -> np.ndarray:
        """Valid 8-connected moves of the planning grid.

        A move is valid when both cells are free (``center_distance >= clearance``) and its interior
        samples (spacing <= ``resolution / _SAMPLES_PER_CELL``, the same rule as the shortcut check)
        keep ``clearance``. The samples are only evaluated for moves near the inflated obstacles: as
        the signed distance is 1-Lipschitz, a move of length L whose two end cells both have
        ``center_distance >= clearance + L / 2`` is clear everywhere.

        Args:
            center_distance: signed distance of the cell centres, [H, W].
            centers: cell centres [H, W, 2].
            resolution: cell size, metres.
            clearance: required signed distance along a move, metres.

        Returns:
            Bool [8, H, W]: entry ``[k, i, j]`` says whether the move ``_GRID_MOVES[k]`` from (i, j) is valid.
        """
        free = center_distance >= clearance
        edges = np.zeros((len(_GRID_MOVES),) + free.shape, dtype=bool)
        for k, (row_step, col_step) in enumerate(_GRID_MOVES[:4]):
            move_length = math.hypot(row_step, col_step) * resolution
            end_distance = np.minimum(center_distance, _shifted_values(center_distance, row_step, col_step))
            valid = end_distance >= clearance + move_length / 2  # clear by the Lipschitz bound
            uncertain = (end_distance >= clearance) & ~valid
            intervals = math.ceil(math.hypot(row_step, col_step) * _SAMPLES_PER_CELL - 1e-9)
            fractions = np.arange(1, intervals) / intervals
            step = np.array([col_step, row_step], dtype=np.float64) * resolution
            samples = centers[uncertain][:, None, :] + fractions[None, :, None] * step
            valid[uncertain] = np.all(self.signed_distance(samples) >= clearance, axis=1)
            edges[k] = valid
            # Reverse move from (i, j) to (i - row_step, j - col_step) is the forward move from there.
            edges[k + 4] = _shifted(valid, -row_step, -col_step)
        return edges

    def _attach(self, point, free, centers, resolution, clearance, spacing) -> tuple[np.ndarray, np.ndarray]:
        """Free cells near ``point`` reachable by a clear straight segment -> (flat ids [n], costs [n])."""
        num_rows, num_cols = free.shape
        xmin, ymin = self._bounds[:2]
        row = int(np.clip(math.floor((point[1] - ymin) / resolution), 0, num_rows - 1))
        col = int(np.clip(math.floor((point[0] - xmin) / resolution), 0, num_cols - 1))
        rows = np.arange(max(0, row - _ATTACH_WINDOW), min(num_rows, row + _ATTACH_WINDOW + 1))
        cols = np.arange(max(0, col - _ATTACH_WINDOW), min(num_cols, col + _ATTACH_WINDOW + 1))
        window_rows, window_cols = np.meshgrid(rows, cols, indexing="ij")
        window_rows, window_cols = window_rows.ravel(), window_cols.ravel()
        is_free = free[window_rows, window_cols]
        window_rows, window_cols = window_rows[is_free], window_cols[is_free]
        targets = centers[window_rows, window_cols]
        clear = self._segments_clear(np.broadcast_to(point, targets.shape), targets, clearance, spacing)
        ids = (window_rows * num_cols + window_cols)[clear]
        costs = np.hypot(*(targets[clear] - point).T)
        return ids, costs

    def _shortcut(self, waypoints: np.ndarray, clearance: float, spacing: float) -> np.ndarray:
        """Greedy shortcut smoothing of a polyline [K, 2] -> [K', 2] (first and last points kept).

        From the current anchor, jump to the farthest later waypoint whose straight segment keeps
        ``clearance`` (sampled at ``spacing``); the next waypoint is kept when no jump is clear.
        """
        kept = [0]
        anchor = 0
        last = waypoints.shape[0] - 1
        while anchor < last:
            later = np.arange(anchor + 1, last + 1)
            anchors = np.broadcast_to(waypoints[anchor], (later.size, 2))
            clear = later[self._segments_clear(anchors, waypoints[later], clearance, spacing)]
            anchor = int(clear[-1]) if clear.size else anchor + 1
            kept.append(anchor)
        return waypoints[kept]

    def plan_path(self, start, goal, inflate: float, resolution: float = 0.1) -> np.ndarray | None:
        """Shortest collision-free path for a disc of radius ``inflate`` from ``start`` to ``goal``.

        1. Both ends need ``signed_distance >= inflate``; a clear straight segment is returned as is.
        2. A* (8-connected, Euclidean move costs and heuristic, ``heapq``) on
           ``occupancy_grid(resolution, inflate)``; a move is allowed only when its interior samples
           keep the clearance too (no corner cutting). ``start`` / ``goal`` connect to the free cells
           within ``_ATTACH_WINDOW`` cells whose straight connection is clear, with the exact
           connection lengths as costs.
        3. Greedy shortcut smoothing: from each kept waypoint, jump to the farthest later waypoint
           whose straight segment keeps ``signed_distance >= inflate`` at samples spaced
           ``resolution / 4`` apart (<= resolution / 2).

        Every segment of the result satisfies the same sampled clearance check; between samples the
        clearance can dip below ``inflate`` only by a second-order amount (sub-millimetre for the
        default resolution).

        Args:
            start: start position, shape [2], metres.
            goal: goal position, shape [2], metres.
            inflate: disc radius (required clearance), metres, >= 0.
            resolution: planning grid cell size, metres, > 0.

        Returns:
            Waypoints float64 [K, 2], K >= 2, with ``path[0] == start`` and ``path[-1] == goal``
            exactly, or None when either end is blocked or no path exists on the grid.

        Raises:
            ValueError: on bad shapes, a negative inflate or a non-positive resolution.
        """
        start = _as_point(start, "start")
        goal = _as_point(goal, "goal")
        inflate = _non_negative_float(inflate, "inflate")
        resolution = _positive_float(resolution, "resolution")
        spacing = resolution / _SAMPLES_PER_CELL

        if np.any(self.signed_distance(np.stack([start, goal])) < inflate):
            return None
        if self._segments_clear(start[None], goal[None], inflate, spacing)[0]:
            return np.stack([start, goal])

        centers = self._cell_centers(resolution)
        center_distance = self.signed_distance(centers)
        free = center_distance >= inflate
        edges = self._grid_edges(center_distance, centers, resolution, inflate)
        start_ids, start_costs = self._attach(start, free, centers, resolution, inflate, spacing)
        goal_ids, goal_costs = self._attach(goal, free, centers, resolution, inflate, spacing)
        if start_ids.size == 0 or goal_ids.size == 0:
            return None
        cells = _astar(edges, centers, start_ids, start_costs, goal_ids, goal_costs, goal, resolution)
        if cells is None:
            return None
        waypoints = np.concatenate([start[None], centers.reshape(-1, 2)[cells], goal[None]])
        return self._shortcut(waypoints, inflate, spacing)

    def sample_free_point(self, rng: np.random.Generator, clearance: float, max_tries: int = 1000) -> np.ndarray:
        """A uniformly random point in the bounds whose ``signed_distance >= clearance``.

        Rejection sampling in batches of ``_SAMPLE_BATCH`` uniform candidates (at most ``max_tries``
        in total); deterministic for a given generator state.

        Args:
            rng: numpy random generator (advanced in place).
            clearance: required signed distance, metres, >= 0.
            max_tries: maximal number of candidates, >= 1.

        Returns:
            A point float64 [2].

        Raises:
            RuntimeError: when no candidate out of ``max_tries`` is clear.
            ValueError: on a negative clearance or a non-positive ``max_tries``.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        clearance = _non_negative_float(clearance, "clearance")
        if isinstance(max_tries, bool) or not isinstance(max_tries, (int, np.integer)) or max_tries < 1:
            raise ValueError(f"max_tries must be an int >= 1, got {max_tries!r}")
        low = np.array(self._bounds[:2])
        high = np.array(self._bounds[2:])
        tried = 0
        while tried < max_tries:
            batch = min(_SAMPLE_BATCH, int(max_tries) - tried)
            candidates = rng.uniform(low, high, size=(batch, 2))
            clear = self.signed_distance(candidates) >= clearance
            if clear.any():
                return candidates[int(np.argmax(clear))].copy()
            tried += batch
        raise RuntimeError(f"no point with clearance >= {clearance} m found in {max_tries} tries within bounds {self._bounds}")


def _astar(edges, centers, start_ids, start_costs, goal_ids, goal_costs, goal, resolution) -> list[int] | None:
    """A* over the 8-connected grid from several seeded start cells to a virtual goal node.

    Args:
        edges: valid moves, bool [8, H, W] (see :meth:`ObstacleMap._grid_edges`).
        centers: cell centres [H, W, 2].
        start_ids: flat ids [n] of the cells attached to the start; start_costs [n]: their path costs.
        goal_ids: flat ids [m] of the cells attached to the goal; goal_costs [m]: the remaining costs.
        goal: goal position [2] (Euclidean heuristic, admissible and consistent).
        resolution: cell size, metres.

    Returns:
        Flat cell ids from the start side to the goal side, or None when the goal is unreachable.
    """
    num_rows, num_cols = edges.shape[1:]
    num_cells = num_rows * num_cols
    flat_centers = centers.reshape(-1, 2)
    heuristic = np.hypot(flat_centers[:, 0] - goal[0], flat_centers[:, 1] - goal[1]).tolist() + [0.0]
    moves = [(row_step * num_cols + col_step, resolution * math.hypot(row_step, col_step)) for row_step, col_step in _GRID_MOVES]
    allowed = edges.reshape(len(_GRID_MOVES), -1).tolist()
    target = num_cells  # virtual goal node
    cost_to_come = [math.inf] * (num_cells + 1)
    parent = [-1] * (num_cells + 1)
    closed = bytearray(num_cells + 1)
    remaining = dict(zip(goal_ids.tolist(), goal_costs.tolist()))
    order = itertools.count()  # deterministic tie-breaking
    heap: list[tuple[float, int, int]] = []
    for cell, cost in zip(start_ids.tolist(), start_costs.tolist()):
        if cost < cost_to_come[cell]:
            cost_to_come[cell] = cost
            heapq.heappush(heap, (cost + heuristic[cell], next(order), cell))

    while heap:
        _, _, node = heapq.heappop(heap)
        if closed[node]:
            continue
        closed[node] = 1
        if node == target:
            path = []
            node = parent[target]
            while node != -1:
                path.append(node)
                node = parent[node]
            return path[::-1]
        base = cost_to_come[node]
        if node in remaining:
            cost = base + remaining[node]
            if cost < cost_to_come[target]:
                cost_to_come[target] = cost
                parent[target] = node
                heapq.heappush(heap, (cost, next(order), target))
        for k, (step, move_cost) in enumerate(moves):
            if not allowed[k][node]:
                continue
            neighbor = node + step
            cost = base + move_cost
            if not closed[neighbor] and cost < cost_to_come[neighbor]:
                cost_to_come[neighbor] = cost
                parent[neighbor] = node
                heapq.heappush(heap, (cost + heuristic[neighbor], next(order), neighbor))
    return None


# --------------------------------------------------------------------------------------------------
# polylines
# --------------------------------------------------------------------------------------------------
def path_length(waypoints: np.ndarray) -> float:
    """Total arc length of a polyline.

    Args:
        waypoints: polyline vertices, shape [K, 2], K >= 1.

    Returns:
        Sum of the segment lengths, metres (0.0 for a single point).
    """
    waypoints = _as_polyline(waypoints)
    segments = np.diff(waypoints, axis=0)
    return float(np.sum(np.hypot(segments[:, 0], segments[:, 1])))


def point_along_path(waypoints: np.ndarray, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """Position and heading at arc length ``s`` along a polyline (used to walk humans by distance).

    ``s`` is clamped to ``[0, path_length(waypoints)]``: negative values give the first point and
    values beyond the length give the last point, each with the heading of the first / last
    segment. At a vertex the heading is that of the segment leaving it (the last segment at the
    end). Zero-length segments are skipped; a path of zero length gives heading 0.

    Args:
        waypoints: polyline vertices, shape [K, 2], K >= 1.
        s: arc lengths, scalar or any shape [...], metres.

    Returns:
        ``(position, heading)``: positions float64 [..., 2] and yaw angles float64 [...] in
        ``(-pi, pi]`` (``atan2`` of the segment direction).

    Raises:
        ValueError: on a bad ``waypoints`` shape or a non-finite ``s``.
    """
    waypoints = _as_polyline(waypoints)
    s = np.asarray(s, dtype=np.float64)
    _check_finite(s, "s")
    segments = np.diff(waypoints, axis=0)
    lengths = np.hypot(segments[:, 0], segments[:, 1])
    nonzero = lengths > 0.0
    if not nonzero.any():
        return np.broadcast_to(waypoints[0], s.shape + (2,)).copy(), np.zeros(s.shape)
    segment_starts = waypoints[:-1][nonzero]
    segments = segments[nonzero]
    lengths = lengths[nonzero]
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    total = cumulative[-1]
    clamped = np.clip(s, 0.0, total)
    index = np.clip(np.searchsorted(cumulative, clamped, side="right") - 1, 0, lengths.size - 1)
    fraction = (clamped - cumulative[index]) / lengths[index]
    position = segment_starts[index] + fraction[..., None] * segments[index]
    position = np.where((clamped >= total)[..., None], waypoints[-1], position)
    heading = np.arctan2(segments[index, 1], segments[index, 0])
    return position, heading


def resample_path(waypoints: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline at evenly spaced arc lengths.

    Uses ``n = max(1, ceil(length / spacing))`` equal intervals, so consecutive points are
    ``length / n <= spacing`` apart along the path (the chord is shorter across a corner).

    Args:
        waypoints: polyline vertices, shape [K, 2], K >= 1.
        spacing: maximal arc-length spacing, metres, > 0.

    Returns:
        Points float64 [n + 1, 2] with the first and last waypoints kept exactly (a copy of the
        single point, [1, 2], when K == 1).

    Raises:
        ValueError: on a bad ``waypoints`` shape or a non-positive spacing.
    """
    waypoints = _as_polyline(waypoints)
    spacing = _positive_float(spacing, "spacing")
    if waypoints.shape[0] == 1:
        return waypoints.copy()
    total = path_length(waypoints)
    intervals = max(1, math.ceil(total / spacing - 1e-9))
    points, _ = point_along_path(waypoints, np.linspace(0.0, total, intervals + 1))
    points[0] = waypoints[0]
    points[-1] = waypoints[-1]
    return points
