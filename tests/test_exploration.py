"""The logging expert's exploration: random-walk segments, the exploring flag, and the confounding measure."""

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cstwm_envs.policies import WALK_STEP, WALK_STEPS, ExplorationNoise
from cstwm_torchrl.data.datasets import CollectionConfig, action_evidence_correlation, collect, summarise

HIGH = np.array([1.2, 1.2, 1.2])


def run(noise: ExplorationNoise, steps: int):
    actions, exploring, walk_left = [], [], []
    for _ in range(steps):
        actions.append(noise.perturb(np.zeros(3)))
        exploring.append(noise.exploring)
        walk_left.append(noise.walk_left)
        noise.advance()
    return np.array(actions), np.array(exploring), np.array(walk_left)


def test_walks_stay_in_the_box_move_by_at_most_the_walk_step_and_last_their_length():
    actions, exploring, walk_left = run(ExplorationNoise(HIGH, 0.2, 0.0, seed=3, walk_prob=0.1), 3000)
    assert np.all(np.abs(actions) <= HIGH + 1e-12)
    # a walk starts where its counter jumps up (a new walk may follow the last one at once)
    starts = np.flatnonzero(walk_left[1:] > walk_left[:-1]) + 1
    lengths = walk_left[starts]
    assert len(starts) > 50 and lengths.min() >= WALK_STEPS[0] and lengths.max() <= WALK_STEPS[1]
    within = (walk_left[1:] > 0) & (walk_left[1:] < walk_left[:-1])   # the step after t is in t's walk
    change = np.abs(np.diff(actions, axis=0))[within]
    assert change.max() <= WALK_STEP * HIGH.max() + 1e-9 and change.max() > 0.5 * WALK_STEP * HIGH.max()
    assert np.array_equal(exploring, walk_left > 0)        # no bursts here: exploring is the walks


def test_without_walks_the_noise_draws_what_it_drew_before_walks_existed():
    # values of the implementation before walks (seed 7, burst_prob 0.3): data sets collected then replay exactly
    actions, _, _ = run(ExplorationNoise(HIGH, 0.2, 0.3, seed=7, walk_prob=0.0), 40)
    reference = [[0.245468, -0.033815, 0.185991], [0.620637, -0.9891, -0.019667], [0.819366, -0.02183, -0.256653],
                 [0.602339, -0.90866, 0.450392], [0.130954, -0.273421, 0.115639]]
    np.testing.assert_allclose(actions[[0, 5, 13, 27, 39]], reference, atol=1e-6)


def test_state_round_trip_inside_a_walk_and_raw_walks():
    noise = ExplorationNoise(HIGH, 0.2, 0.05, seed=11, walk_prob=0.2, raw_bursts=True)
    while noise.walk_left == 0:
        noise.advance()
    assert noise.exploring and noise.in_raw_burst
    copy = ExplorationNoise(HIGH, 0.2, 0.05, seed=0, walk_prob=0.2, raw_bursts=True)
    copy.load(noise.state())
    a, _, _ = run(noise, 60)
    b, _, _ = run(copy, 60)
    assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="walk_prob"):
        ExplorationNoise(HIGH, walk_prob=1.5)
    with pytest.raises(ValueError, match="walk_prob"):
        CollectionConfig(walk_prob=-0.1)


def test_action_evidence_correlation_on_hand_built_rows():
    n = 9
    omega = torch.tensor([0.0, 1.0, -1.0, 0.5, 2.0, -0.5, 1.5, 0.0, 1.0])
    cx = torch.empty(n)
    cx[1:] = 0.5 - 0.1 * omega[:-1]            # each turn moves the next box by -0.1 * omega: r(omega, offset) = -1
    cx[0] = 0.5
    box = torch.stack([cx - 0.05, torch.zeros(n), cx + 0.05, torch.ones(n)], 1)
    box[5] = -1                                 # no box at row 5: the pair (4, 5) is left out of offset
    rows = TensorDict({
        "action": torch.stack([torch.ones(n), torch.zeros(n), omega], 1),
        "evidence_target": torch.stack([torch.ones(n), torch.arange(n).float()], 1),
        "box_target": box,
        "segment_id": torch.tensor([0, 0, 0, 0, 0, 0, 0, 0, 1]),   # the pair (7, 8) crosses segments
    }, batch_size=[n])
    table = action_evidence_correlation(rows)
    assert table["pairs"] == 7
    assert table["omega"]["offset"] == pytest.approx(-1.0)
    assert table["vx"]["vis"] is None and table["omega"]["vis"] is None   # constant columns have no correlation
    assert table["max_abs"] == pytest.approx(1.0)


def test_a_collection_with_walks_marks_its_exploring_rows(tmp_path):
    config = CollectionConfig(family="hall", split="val", max_episode_steps=60, image_size=32, num_distractors=0,
                              episodes=1, seed_start=1, noise_std=0.2, burst_prob=0.0, walk_prob=0.05)
    collect(tmp_path, config, progress=False)
    summary = summarise(tmp_path)
    assert summary["settings"]["walk_prob"] == 0.05
    assert 0.2 < summary["exploring_fraction"] < 1.0
    assert summary["action_evidence_correlation"]["pairs"] == summary["rows"] - summary["segments"]
    # the table of data sets: the set's row and the totals, which here are the set's
    from cstwm_torchrl.cli import main

    assert main(["data-summary", str(tmp_path), "--out", str(tmp_path / "summary.md")]) == 0
    lines = (tmp_path / "summary.md").read_text().splitlines()
    assert len(lines) == 4 and lines[-1].startswith(f"| all | {summary['rows']} | 1 |")
    numbers = json.loads((tmp_path / "summary.json").read_text())
    assert numbers["all"]["exploring_fraction"] == pytest.approx(summary["exploring_fraction"])
    assert numbers["all"]["action_evidence_correlation"] == summary["action_evidence_correlation"]
    with pytest.raises(SystemExit, match="given twice"):
        main(["data-summary", str(tmp_path), str(tmp_path)])
