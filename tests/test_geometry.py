"""Tests of cstwm_envs.geometry: exact distances, line of sight, planning and polylines."""
import math

import numpy as np
import pytest

from cstwm_envs.geometry import (
    Box,
    Cylinder,
    ObstacleMap,
    path_length,
    point_along_path,
    resample_path,
)

FAR_BOUNDS = (-100.0, -100.0, 100.0, 100.0)
SQRT2 = math.sqrt(2.0)


def _polygon_signed_distance(points, corners):
    """Reference SDF of a convex polygon [4, 2] (counter-clockwise) via point-to-edge distances."""
    start = corners[None]
    edge = np.roll(corners, -1, axis=0)[None] - start
    offset = points[:, None, :] - start
    t = np.clip(np.sum(offset * edge, -1) / np.sum(edge * edge, -1), 0.0, 1.0)
    distance = np.linalg.norm(offset - t[..., None] * edge, axis=-1).min(axis=1)
    inside = np.all(edge[..., 0] * offset[..., 1] - edge[..., 1] * offset[..., 0] > 0, axis=1)
    return np.where(inside, -distance, distance)


# ------------------------------------------------------------------------------------------ primitives
@pytest.mark.parametrize(
    "make",
    [
        lambda: Box((0, 0), (-1, 1)),
        lambda: Box((0, 0), (1, 0)),
        lambda: Box((0, 0), (1, 1), height=0.0),
        lambda: Box((0, float("nan")), (1, 1)),
        lambda: Box((0, 0), (1, 1), yaw=float("inf")),
        lambda: Box((0, 0, 0), (1, 1)),
        lambda: Cylinder((0, 0), -0.5),
        lambda: Cylinder((0, 0), 0.5, height=-1.0),
    ],
)
def test_primitives_reject_bad_values(make):
    with pytest.raises(ValueError):
        make()


def test_obstacle_map_rejects_bad_bounds_and_types():
    with pytest.raises(ValueError, match="bounds"):
        ObstacleMap()
    with pytest.raises(ValueError, match="xmin < xmax"):
        ObstacleMap(bounds=(1, 0, 0, 1))
    with pytest.raises(TypeError):
        ObstacleMap(boxes=[Cylinder((0, 0), 1.0)], bounds=FAR_BOUNDS)


# ------------------------------------------------------------------------------------- signed distance
def test_sdf_axis_aligned_box():
    obstacles = ObstacleMap(boxes=[Box((2.0, 1.0), (1.0, 0.5))], bounds=FAR_BOUNDS)
    points = np.array([[5.0, 3.0], [2.0, 2.0], [2.0, 1.2], [2.5, 1.0]])
    # corner region: (3 - 1, 2 - 0.5) -> hypot(2, 1.5); face: 0.5; inside: -(0.5 - 0.2), -(1 - 0.5)
    expected = [2.5, 0.5, -0.3, -0.5]
    np.testing.assert_allclose(obstacles.signed_distance(points), expected, rtol=0, atol=1e-9)


def test_sdf_rotated_box_45_degrees():
    box = Box((1.0, 1.0), (2.0, 0.5), yaw=math.pi / 4)
    obstacles = ObstacleMap(boxes=[box], bounds=FAR_BOUNDS)
    along, across = np.array([1.0, 1.0]) / SQRT2, np.array([-1.0, 1.0]) / SQRT2
    center = np.array(box.center)
    points = np.stack(
        [
            center + 3.0 * along + 2.0 * across,  # box frame (3, 2): corner region, hypot(1, 1.5)
            center + 0.5 * along + 0.1 * across,  # box frame (0.5, 0.1): inside, -(0.5 - 0.1)
            center + 1.0 * along - 1.5 * across,  # box frame (1, -1.5): face, 1.5 - 0.5
        ]
    )
    expected = [math.sqrt(3.25), -0.4, 1.0]
    np.testing.assert_allclose(obstacles.signed_distance(points), expected, rtol=0, atol=1e-9)
    # The same point written out by hand in world coordinates.
    by_hand = obstacles.signed_distance(np.array([1.0 + 1.0 / SQRT2, 1.0 + 5.0 / SQRT2]))
    assert abs(by_hand - math.sqrt(3.25)) < 1e-9


def test_sdf_rotated_box_matches_polygon_reference():
    box = Box((0.3, -0.7), (1.2, 0.4), yaw=0.9)
    obstacles = ObstacleMap(boxes=[box], bounds=FAR_BOUNDS)
    rotation = np.array([[math.cos(box.yaw), -math.sin(box.yaw)], [math.sin(box.yaw), math.cos(box.yaw)]])
    corners = np.array([[-1.2, -0.4], [1.2, -0.4], [1.2, 0.4], [-1.2, 0.4]]) @ rotation.T + box.center  # CCW
    points = np.random.default_rng(0).uniform(-3.0, 3.0, size=(500, 2))
    np.testing.assert_allclose(
        obstacles.signed_distance(points), _polygon_signed_distance(points, corners), rtol=0, atol=1e-9
    )


def test_sdf_disc_bounds_and_union():
    obstacles = ObstacleMap(cylinders=[Cylinder((0.0, 0.0), 1.0)], bounds=FAR_BOUNDS)
    np.testing.assert_allclose(obstacles.signed_distance([[3.0, 4.0], [0.2, 0.0]]), [4.0, -0.8], atol=1e-12)

    empty = ObstacleMap(bounds=(0.0, 0.0, 4.0, 2.0))
    # inside: nearest edge; outside: minus the distance to the rectangle (corner (4, 2))
    np.testing.assert_allclose(empty.signed_distance([[1.0, 0.5], [3.0, 1.0], [5.0, 3.0]]), [0.5, 1.0, -SQRT2], atol=1e-12)

    both = ObstacleMap(
        boxes=[Box((2.0, 0.0), (0.5, 0.5))], cylinders=[Cylinder((-2.0, 0.0), 0.5)], bounds=(-3.0, -3.0, 3.0, 3.0)
    )
    points = np.array([[[0.0, 0.0], [-0.5, 0.0]], [[0.0, 2.9], [2.0, 0.0]]])  # [2, 2, 2] keeps its batch shape
    distances = both.signed_distance(points)
    assert distances.shape == (2, 2)
    np.testing.assert_allclose(distances, [[1.5, 1.0], [0.1, -0.5]], atol=1e-12)


def test_collides_flips_exactly_at_radius():
    obstacles = ObstacleMap(boxes=[Box((0.0, 0.0), (1.0, 1.0))], bounds=FAR_BOUNDS)
    point = np.array([3.0, 0.0])  # signed distance exactly 2
    assert not obstacles.collides(point, 2.0)
    assert not obstacles.collides(point, 2.0 - 1e-9)
    assert obstacles.collides(point, 2.0 + 1e-9)
    assert obstacles.collides([[0.0, 0.0], [99.9, 0.0]], 0.0).tolist() == [True, False]
    assert obstacles.collides([[99.9, 0.0]], 0.2).tolist() == [True]  # leaves the bounds


@pytest.mark.parametrize("bad", [np.zeros((4, 3)), np.zeros(3), np.float64(1.0), [[0.0, np.nan]]])
def test_points_shape_validation(bad):
    obstacles = ObstacleMap(bounds=FAR_BOUNDS)
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]|finite"):
        obstacles.signed_distance(bad)


def test_negative_radius_and_bad_arguments_raise():
    obstacles = ObstacleMap(bounds=FAR_BOUNDS)
    with pytest.raises(ValueError, match="radius"):
        obstacles.collides([0.0, 0.0], -0.1)
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        obstacles.line_of_sight(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="inflate"):
        obstacles.plan_path((0, 0), (1, 1), inflate=-0.3)
    with pytest.raises(ValueError, match=r"\[2\]"):
        obstacles.plan_path((0, 0, 0), (1, 1), inflate=0.3)
    with pytest.raises(ValueError, match="resolution"):
        obstacles.occupancy_grid(0.0, 0.3)


# ------------------------------------------------------------------------------------- line of sight
def test_line_of_sight_wall_low_box_and_disc():
    wall = Box((0.0, 0.0), (0.1, 1.0), height=2.0)
    low = Box((0.0, 5.0), (0.5, 0.5), height=0.5)
    disc = Cylinder((0.0, -5.0), 0.5, height=2.0)
    obstacles = ObstacleMap(boxes=[wall, low], cylinders=[disc], bounds=FAR_BOUNDS)

    assert not obstacles.line_of_sight([-1.0, 0.0], [1.0, 0.0])  # through the wall
    assert obstacles.line_of_sight([-1.0, 2.0], [1.0, 2.0])  # beside it
    assert obstacles.line_of_sight([-1.0, 0.0], [-0.1, 0.0])  # ends on the wall face (open segment)
    assert obstacles.line_of_sight([-1.0, 1.0], [1.0, 1.0])  # slides along the wall's top face
    assert not obstacles.line_of_sight([-1.0, 5.0], [1.0, 5.0], min_height=0.0)  # low box occludes the floor
    assert obstacles.line_of_sight([-1.0, 5.0], [1.0, 5.0], min_height=1.0)  # but not an eye line above it
    assert not obstacles.line_of_sight([-1.0, -4.6], [1.0, -4.6])  # chord of the disc
    assert obstacles.line_of_sight([-1.0, -4.4], [1.0, -4.4])  # passes above it
    assert obstacles.line_of_sight([-1.0, -4.5], [1.0, -4.5])  # tangent
    assert not obstacles.line_of_sight([0.0, -5.0], [0.0, -5.0])  # zero length, inside the disc


def test_line_of_sight_rotated_box_and_broadcasting():
    diamond = Box((0.0, 0.0), (1.0, 1.0), yaw=math.pi / 4, height=2.0)  # vertices at (+-sqrt2, 0), (0, +-sqrt2)
    obstacles = ObstacleMap(boxes=[diamond], bounds=FAR_BOUNDS)
    ends = np.array([[3.0, 1.4], [3.0, 1.5], [3.0, -1.4], [3.0, -1.5]])
    starts = ends * [-1.0, 1.0]  # horizontal segments passing just inside / outside the top and bottom vertices
    visible = obstacles.line_of_sight(starts, ends)
    assert visible.tolist() == [False, True, False, True]
    batch = obstacles.line_of_sight(np.zeros((3, 1, 2)) + [-3.0, 0.0], ends[None])  # [3, 1, 2] vs [1, 4, 2]
    assert batch.shape == (3, 4)


def test_line_of_sight_matches_dense_sampling():
    obstacles = ObstacleMap(
        boxes=[Box((1.0, 0.5), (0.8, 0.3), yaw=0.4, height=2.0), Box((-1.5, -1.0), (0.4, 1.1), yaw=-1.1, height=2.0)],
        cylinders=[Cylinder((-0.5, 1.5), 0.6, height=2.0)],
        bounds=FAR_BOUNDS,
    )
    rng = np.random.default_rng(1)
    starts, ends = rng.uniform(-3, 3, (300, 2)), rng.uniform(-3, 3, (300, 2))
    fractions = np.linspace(0.0, 1.0, 2001)[1:-1]
    samples = starts[:, None] + fractions[None, :, None] * (ends - starts)[:, None]
    deepest = obstacles.signed_distance(samples).min(axis=1)
    decided = np.abs(deepest) > 1e-2
    visible = obstacles.line_of_sight(starts, ends)
    assert decided.sum() > 250 and np.all(visible[decided] == (deepest[decided] > 0))


# ------------------------------------------------------------------------------------------ planning
CORRIDOR = ObstacleMap(boxes=[Box((5.0, 1.5), (0.1, 1.5), height=2.0)], bounds=(0.0, 0.0, 10.0, 4.0))


def test_occupancy_grid_convention():
    grid, origin = CORRIDOR.occupancy_grid(0.5, 0.0)
    assert grid.shape == (8, 20) and grid.dtype == bool
    np.testing.assert_array_equal(origin, [0.0, 0.0])
    assert not grid.any()  # no cell centre (x = 4.75, 5.25 next to it) lies inside the wall x in [4.9, 5.1]
    grid, _ = CORRIDOR.occupancy_grid(0.5, 0.3)
    centers = origin + (np.stack(np.meshgrid(np.arange(20), np.arange(8)), -1) + 0.5) * 0.5  # (x=j, y=i)
    np.testing.assert_array_equal(grid, CORRIDOR.signed_distance(centers) < 0.3)
    assert grid[0].all() and grid[:6, 9:11].all() and not grid[3, 3]  # bottom wall row, the wall, free space


def test_plan_path_around_wall_is_clear_and_near_shortest():
    inflate, start, goal = 0.3, np.array([2.0, 1.0]), np.array([8.0, 1.0])
    path = CORRIDOR.plan_path(start, goal, inflate=inflate, resolution=0.1)
    assert path is not None and path.ndim == 2 and path.shape[1] == 2
    assert np.array_equal(path[0], start) and np.array_equal(path[-1], goal)
    assert CORRIDOR.signed_distance(resample_path(path, 0.002)).min() >= inflate - 1e-3

    # Analytic shortest path for the disc: tangent from the start to the inflated corner (4.9, 3)
    # (circle of radius 0.3), an arc over it, the flat 0.2 m over the wall top, and symmetrically down.
    distance = math.hypot(4.9 - 2.0, 3.0 - 1.0)
    tangent = math.sqrt(distance**2 - inflate**2)
    arc_angle = math.atan2(2.0, 2.9) + math.asin(inflate / distance)
    shortest = 2.0 * (tangent + inflate * arc_angle) + 0.2
    assert shortest <= path_length(path) <= 1.05 * shortest

    again = CORRIDOR.plan_path(start, goal, inflate=inflate, resolution=0.1)
    np.testing.assert_array_equal(path, again)  # deterministic


def test_plan_path_straight_blocked_and_enclosed():
    straight = CORRIDOR.plan_path((1.0, 1.0), (3.0, 2.0), inflate=0.3)
    np.testing.assert_array_equal(straight, [[1.0, 1.0], [3.0, 2.0]])
    assert CORRIDOR.plan_path((5.0, 1.0), (8.0, 1.0), inflate=0.3) is None  # start inside the wall
    assert CORRIDOR.plan_path((2.0, 1.0), (8.0, 3.85), inflate=0.3) is None  # goal too close to the bounds

    cell = [  # a closed room of 4 walls around (7, 2)
        Box((7.0, 3.0), (1.0, 0.1)),
        Box((7.0, 1.0), (1.0, 0.1)),
        Box((6.0, 2.0), (0.1, 1.0)),
        Box((8.0, 2.0), (0.1, 1.0)),
    ]
    enclosed = ObstacleMap(boxes=cell, bounds=(0.0, 0.0, 10.0, 4.0))
    assert not enclosed.collides([7.0, 2.0], 0.3)
    assert enclosed.plan_path((2.0, 2.0), (7.0, 2.0), inflate=0.3) is None


def test_sample_free_point():
    first = CORRIDOR.sample_free_point(np.random.default_rng(3), clearance=0.4)
    second = CORRIDOR.sample_free_point(np.random.default_rng(3), clearance=0.4)
    assert first.shape == (2,) and np.array_equal(first, second)
    assert CORRIDOR.signed_distance(first) >= 0.4
    with pytest.raises(RuntimeError):
        CORRIDOR.sample_free_point(np.random.default_rng(3), clearance=2.5, max_tries=50)


# ------------------------------------------------------------------------------------------ polylines
L_PATH = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0]])


def test_point_along_path():
    assert path_length(L_PATH) == pytest.approx(3.0)
    s = np.array([0.0, 1.5, 2.5, 3.0, 10.0, -1.0])
    position, heading = point_along_path(L_PATH, s)
    assert position.shape == (6, 2) and heading.shape == (6,)
    np.testing.assert_allclose(position, [[0, 0], [1.5, 0], [2, 0.5], [2, 1], [2, 1], [0, 0]], atol=1e-12)
    np.testing.assert_allclose(heading, [0, 0, math.pi / 2, math.pi / 2, math.pi / 2, 0], atol=1e-12)
    position, heading = point_along_path(L_PATH, 2.0)  # at the corner: heading of the leaving segment
    assert position.shape == (2,) and heading.shape == ()
    np.testing.assert_allclose(position, [2.0, 0.0], atol=1e-12)
    assert heading == pytest.approx(math.pi / 2)


def test_resample_path_spacing():
    line = resample_path(np.array([[0.0, 0.0], [1.0, 0.0]]), 0.3)  # ceil(1 / 0.3) = 4 intervals of 0.25
    np.testing.assert_allclose(line[:, 0], [0.0, 0.25, 0.5, 0.75, 1.0], atol=1e-12)
    points = resample_path(L_PATH, 0.4)  # 8 intervals of 0.375 along the arc
    assert points.shape == (9, 2)
    assert np.array_equal(points[0], L_PATH[0]) and np.array_equal(points[-1], L_PATH[-1])
    expected, _ = point_along_path(L_PATH, np.arange(9) * 0.375)
    np.testing.assert_allclose(points, expected, atol=1e-12)
    assert resample_path(L_PATH[:1], 0.4).shape == (1, 2)


def test_polyline_validation():
    with pytest.raises(ValueError, match=r"\[K, 2\]"):
        path_length(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\[K, 2\]"):
        point_along_path(np.zeros((0, 2)), 0.0)
    with pytest.raises(ValueError, match="spacing"):
        resample_path(L_PATH, 0.0)
