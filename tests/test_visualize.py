"""Tests of cstwm_envs.visualize: top-down map, evidence panel, frame composition and mp4 writing."""
import math
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

from cstwm_envs import visualize as vis
from cstwm_envs.geometry import Box, Cylinder
from cstwm_envs.protocols import EpisodeGenerator, EpisodeSpec, make_track
from cstwm_envs.robot import RobotConfig
from cstwm_envs.scenes import Prop, Scene, make_scene

SIZE = 256


@pytest.fixture(scope="module")
def hall():
    """A generated hall scene and a short standard episode in it."""
    scene = make_scene("hall", 0)
    spec = EpisodeGenerator(scene, RobotConfig(), max_steps=30, num_distractors=1).generate("standard", 0)
    return scene, spec


def _tiny_episode():
    """A hand-built 10 m x 8 m scene, a big shelf and a low plant, two humans far from the robot."""
    props = [
        Prop(Box((8.0, 6.0), (0.6, 0.5), 0.0, 2.0), (0.2, 0.35, 0.6), "shelf"),
        Prop(Cylinder((1.5, 6.5), 0.4, 0.6), (0.2, 0.5, 0.25), "plant"),
        Prop(Box((5.0, -0.15), (5.3, 0.15), 0.0, 2.6), (0.9, 0.9, 0.9), "wall"),
    ]
    scene = Scene("hall", 0, (0.0, 0.0, 10.0, 8.0), props, floor_rgb=(0.5, 0.5, 0.48), ceiling_rgb=(0.8, 0.8, 0.8),
                  light=1.0)
    speeds = np.full(10, 0.5)
    target = make_track(np.array([[1.0, 1.0], [1.0, 4.0]]), speeds, 0.2, (0.85, 0.15, 0.12), (0.3, 0.3, 0.3))
    distractor = make_track(np.array([[9.0, 1.0], [9.0, 3.0]]), speeds, 0.2, (0.1, 0.6, 0.25), (0.3, 0.3, 0.3))
    spec = EpisodeSpec("standard", 0, 0, np.array([5.0, 3.0, math.pi / 2]), target, [distractor])
    return scene, spec


def test_topdown_shape_and_dtype(hall):
    scene, spec = hall
    trail = np.stack([spec.robot_start[:2], spec.robot_start[:2] + 0.5])
    for size in (64, SIZE):
        image = vis.draw_topdown(scene, spec, spec.robot_start, 3, RobotConfig(), size=size, trail=trail)
        assert image.shape == (size, size, 3)
        assert image.dtype == np.uint8
    # a step past the track's end is clamped, not an error
    assert vis.draw_topdown(scene, spec, spec.robot_start, 10_000, RobotConfig()).shape == (SIZE, SIZE, 3)


def test_topdown_rejects_bad_input(hall):
    scene, spec = hall
    with pytest.raises(ValueError):
        vis.draw_topdown(scene, spec, [0.0, 1.0], 0, RobotConfig())
    with pytest.raises(ValueError):
        vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=8)
    with pytest.raises(ValueError):
        vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), trail=np.zeros((3, 3)))


def test_map_transform_y_up_and_fit():
    tf = vis.MapTransform.fit((0.0, 0.0, 10.0, 8.0), SIZE, margin=0.5)
    (c_low, r_low), (c_high, r_high) = tf.to_pixel([[5.0, 0.0], [5.0, 8.0]])
    assert r_high < r_low and c_low == pytest.approx(c_high)        # +y goes up the image
    corners = tf.to_pixel([[-0.5, -0.5], [10.5, 8.5]])
    assert corners.min() >= -1e-9 and corners.max() <= SIZE - 1 + 1e-9  # bounds + margin fit
    assert corners[1, 0] - corners[0, 0] == pytest.approx(SIZE - 1)  # the longer side spans the image


def test_robot_pixel_has_robot_colour(hall):
    scene, spec = hall
    image = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE)
    tf = vis.MapTransform.fit(scene.bounds, SIZE)
    row, col = tf.to_index(spec.robot_start[:2])
    assert tuple(image[row, col]) == vis.ROBOT_RGB


def test_obstacle_centre_has_its_colour():
    scene, spec = _tiny_episode()
    image = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE)
    tf = vis.MapTransform.fit(scene.bounds, SIZE)
    shelf, plant, wall = scene.props
    for prop in (shelf, plant):
        row, col = tf.to_index(prop.shape.center)
        assert tuple(image[row, col]) == vis.prop_color(prop)
    assert vis.prop_color(shelf) == (51, 89, 153)                    # its own colour, tall
    assert vis.prop_color(plant) == tuple(round(c * 0.6) for c in (51, 128, 64))  # low: darkened
    assert vis.prop_color(wall) == vis.WALL_RGB
    row, col = tf.to_index(wall.shape.center)
    assert tuple(image[row, col]) == vis.WALL_RGB


def test_obstacle_centre_in_generated_scene(hall):
    scene, spec = hall
    image = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE)
    tf = vis.MapTransform.fit(scene.bounds, SIZE)
    # the biggest tall non-wall prop away from the robot's view and the humans
    candidates = [p for p in scene.props if p.kind != "wall"]
    prop = max(candidates, key=lambda p: p.shape.half_size[0] * p.shape.half_size[1] if isinstance(p.shape, Box)
               else p.shape.radius ** 2)
    row, col = tf.to_index(prop.shape.center)
    assert tuple(image[row, col]) == vis.prop_color(prop)


def test_occluder_drawn_in_its_colour():
    scene, spec = _tiny_episode()
    spec.occluders = {"loop_block": Box((3.0, 6.0), (1.25, 0.45), 0.3, 2.2)}
    image = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE)
    row, col = vis.MapTransform.fit(scene.bounds, SIZE).to_index((3.0, 6.0))
    assert tuple(image[row, col]) == vis.OCCLUDER_RGB


def test_fov_wedge_covers_ahead_not_behind():
    scene, spec = _tiny_episode()
    pose = spec.robot_start                                           # (5, 3) facing +y
    image = vis.draw_topdown(scene, spec, pose, 0, RobotConfig(), size=SIZE)
    tf = vis.MapTransform.fit(scene.bounds, SIZE)
    heading = np.array([math.cos(pose[2]), math.sin(pose[2])])
    ahead = tf.to_index(pose[:2] + 2.0 * heading)
    behind = tf.to_index(pose[:2] - 2.0 * heading)
    floor = np.array(vis.floor_color(scene), dtype=np.float64)
    tinted = np.rint((1 - vis.FOV_ALPHA) * floor + vis.FOV_ALPHA * np.array(vis.FOV_RGB))
    assert tuple(image[tuple(ahead)]) == tuple(tinted.astype(np.uint8))
    assert tuple(image[tuple(behind)]) == vis.floor_color(scene)
    # turned round, the wedge covers the other point
    turned = vis.draw_topdown(scene, spec, pose + [0.0, 0.0, math.pi], 0, RobotConfig(), size=SIZE)
    assert tuple(turned[tuple(behind)]) == tuple(tinted.astype(np.uint8))
    assert tuple(turned[tuple(ahead)]) == vis.floor_color(scene)


def test_humans_drawn_in_shirt_colours():
    scene, spec = _tiny_episode()
    tf = vis.MapTransform.fit(scene.bounds, SIZE)
    image = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE)
    # the distractor's disc centre; the target's centre carries the heading tick, so look beside it
    row, col = tf.to_index(spec.distractors[0].xy[0])
    assert tuple(image[row, col]) == (26, 153, 64)
    yaw = spec.target.yaw[0]
    side = spec.target.xy[0] + 0.15 * np.array([math.cos(yaw + math.pi / 2), math.sin(yaw + math.pi / 2)])
    row, col = tf.to_index(side)
    assert tuple(image[row, col]) == (217, 38, 31)


def test_trail_drawn():
    scene, spec = _tiny_episode()
    tf = vis.MapTransform.fit(scene.bounds, SIZE)
    trail = np.array([[3.0, 1.0], [3.0, 3.0]])
    with_trail = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE, trail=trail)
    without = vis.draw_topdown(scene, spec, spec.robot_start, 0, RobotConfig(), size=SIZE)
    row, col = tf.to_index((3.0, 2.0))
    assert tuple(without[row, col]) == vis.floor_color(scene)
    assert tuple(with_trail[row, col]) != vis.floor_color(scene)


def test_evidence_panel():
    panel = vis.draw_evidence_panel([0.8, 0.09], [0.1, 0.1, 0.4, 0.7], [0.5, 0.04], height=200)
    assert panel.shape == (200, 64, 3) and panel.dtype == np.uint8
    empty = vis.draw_evidence_panel([0.0, 0.0], [-1, -1, -1, -1], None, height=120, width=48)
    assert empty.shape == (120, 48, 3)
    # a fuller reading lights more of the bars
    low = vis.draw_evidence_panel([0.1, 0.001], [0.1, 0.1, 0.2, 0.2], None, height=200)
    assert (panel != low).any()
    with pytest.raises(ValueError):
        vis.draw_evidence_panel([0.5], [0, 0, 1, 1], None, height=200)
    with pytest.raises(ValueError):
        vis.draw_evidence_panel([0.5, 0.1], [0, 0, 1, 1], None, height=10)


def test_overlay_box():
    rgb = np.zeros((64, 64, 3), dtype=np.uint8)
    out = vis.overlay_box(rgb, [0.25, 0.25, 0.75, 0.75], color=(255, 0, 0))
    assert out is not rgb and not rgb.any()                          # a copy; the input is untouched
    assert tuple(out[16, 16]) == (255, 0, 0) and tuple(out[47, 47]) == (255, 0, 0)
    assert tuple(out[32, 32]) == (0, 0, 0)
    assert not vis.overlay_box(rgb, [-1, -1, -1, -1]).any()           # no box: nothing drawn


def test_compose_frame_sizes():
    rgb = np.zeros((64, 64, 3), dtype=np.uint8)
    topdown = np.zeros((SIZE, SIZE, 3), dtype=np.uint8)
    panel = np.zeros((SIZE, 64, 3), dtype=np.uint8)
    frame = vis.compose_frame(rgb, topdown, panel)
    assert frame.shape == (SIZE, SIZE + SIZE + 64, 3) and frame.dtype == np.uint8
    captioned = vis.compose_frame(rgb, topdown, panel, caption="standard seed 0")
    assert captioned.shape == (SIZE + vis.CAPTION_HEIGHT, SIZE + SIZE + 64, 3)
    scaled = vis.compose_frame(rgb, topdown, panel, scale=2)          # 128-pixel view, padded
    assert scaled.shape == (SIZE, 128 + SIZE + 64, 3)
    # nearest-neighbour: each egocentric pixel becomes a 4x4 block
    rgb = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
    frame = vis.compose_frame(rgb, topdown, panel)
    assert np.array_equal(frame[:4, :4], np.broadcast_to(rgb[0, 0], (4, 4, 3)))
    with pytest.raises(ValueError):
        vis.compose_frame(rgb.astype(np.float32), topdown, panel)


def test_video_round_trip(tmp_path):
    path = tmp_path / "sub" / "episode.mp4"
    frames = [np.full((48, 80, 3), (40 * i, 100, 200 - 20 * i), dtype=np.uint8) for i in range(6)]
    with vis.VideoWriter(path, fps=5) as video:
        for frame in frames:
            video.write(frame)
    assert path.exists() and video.frames_written == 6
    capture = cv2.VideoCapture(str(path))
    read = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        read.append(frame)
    capture.release()
    assert len(read) == len(frames)
    assert read[0].shape == (48, 80, 3)
    # colours survive (RGB in, BGR in the file): the mean of a flat frame is close
    assert np.abs(read[3][..., ::-1].astype(float).mean((0, 1)) - frames[3][0, 0]).max() < 12


def test_video_odd_size_and_mismatch(tmp_path):
    video = vis.VideoWriter(tmp_path / "odd.mp4", fps=5)
    video.write(np.zeros((33, 45, 3), dtype=np.uint8))
    with pytest.raises(ValueError):
        video.write(np.zeros((32, 45, 3), dtype=np.uint8))
    video.write(np.zeros((33, 45, 3), dtype=np.uint8))
    video.close()
    video.close()                                                     # idempotent
    with pytest.raises(RuntimeError):
        video.write(np.zeros((33, 45, 3), dtype=np.uint8))
    capture = cv2.VideoCapture(str(tmp_path / "odd.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    capture.release()


def test_frame_for_env_with_a_stand_in(hall):
    scene, spec = hall
    rgb = torch.zeros((1, 64, 64, 3), dtype=torch.uint8)
    reading = {
        "evidence": np.array([[0.6, 0.05], [0.0, 0.0]]),
        "box": np.array([[0.2, 0.2, 0.6, 0.9], [-1, -1, -1, -1]]),
        "evidence_any": np.array([0.6, 0.05]),
        "box_any": np.array([0.2, 0.2, 0.6, 0.9]),
    }
    base = SimpleNamespace(_rgb=rgb, _last_reading=reading, layout=scene, spec_episode=spec,
                           world=SimpleNamespace(robot_pose=spec.robot_start.copy(), step_count=2),
                           robot_config=RobotConfig())
    env = SimpleNamespace(unwrapped=base)
    frame = vis.frame_for_env(env, trail=spec.robot_start[None, :2], caption="hall standard 0")
    assert frame.shape == (SIZE + vis.CAPTION_HEIGHT, SIZE + SIZE + 64, 3) and frame.dtype == np.uint8
    ego = frame[vis.CAPTION_HEIGHT:, :SIZE]
    assert ego.any()                                                  # the box was drawn on the black view
