"""Data sets: whole-episode commits, resume, filtering, reopening, sampling."""

import pytest
import torch
from tensordict import TensorDict

from cstwm_torchrl.data import CollectionConfig, collect, episode_rows, open_dataset

TINY = dict(family="hall", split="val", max_episode_steps=12, image_size=32, num_distractors=0)


def fake_episode(n=6, limited_at=(2,)):
    limited = torch.zeros(n, 1, dtype=torch.bool)
    limited[list(limited_at)] = True
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[-1] = True
    f = lambda *shape: torch.zeros(n, *shape)
    return TensorDict({
        "rgb": torch.zeros(n, 4, 4, 3, dtype=torch.uint8), "pose": f(3), "prev_action": f(3),
        "evidence_any": f(2), "box_any": f(4), "evidence_target": f(2), "box_target": f(4),
        "distance": torch.tensor([[0.5], [1.0], [2.0], [3.0], [3.5], [2.5]])[:n],
        "step_count": torch.arange(n).reshape(n, 1), "episode_seed": torch.full((n, 1), 7),
        "scene_seed": torch.full((n, 1), 1007),
        "next": {"prev_action": f(3), "action_limited": limited, "contact": torch.zeros(n, 1, dtype=torch.bool),
                 "done": done, "terminated": torch.zeros(n, 1, dtype=torch.bool), "truncated": done.clone()},
    }, batch_size=[n])


def test_limited_rows_are_dropped_and_split_the_episode_into_segments():
    config = CollectionConfig(**TINY, episodes=1)
    rows, dropped, segments = episode_rows(fake_episode(), config, episode_id=3, first_segment=10)
    assert dropped == 1 and segments == 2 and len(rows) == 5
    assert rows["step"].tolist() == [0, 1, 3, 4, 5]
    assert rows["segment_id"].tolist() == [10, 10, 11, 11, 11]          # no segment spans the dropped row
    assert rows["in_range"].reshape(-1).tolist() == [False, True, True, False, True]   # 1 m <= d <= 3 m
    assert torch.all(rows["episode_id"] == 3)


def test_config_validates():
    with pytest.raises(ValueError, match="family"):
        CollectionConfig(family="garden")
    with pytest.raises(ValueError, match="workers"):
        CollectionConfig(episodes=2, workers=3)


def test_two_workers_collect_resume_reopen_and_sample(tmp_path):
    config = CollectionConfig(**TINY, episodes=4, workers=2, noise_std=0.3, burst_prob=0.2)
    first = collect(tmp_path, config, progress=False, max_new_episodes=2)     # an interrupted collection
    assert sorted(e["episode_seed"] for e in first["episodes"]) == [0, 1]
    manifest = collect(tmp_path, config, progress=False)                        # resumes: the other two only
    seeds = [e["episode_seed"] for e in manifest["episodes"]]
    assert sorted(seeds) == [0, 1, 2, 3] and len(manifest["shards"]) == 2
    assert collect(tmp_path, config, progress=False)["rows"] == manifest["rows"]   # nothing left to do
    with pytest.raises(ValueError, match="other settings"):
        collect(tmp_path, CollectionConfig(**{**TINY, "image_size": 48}, episodes=4), progress=False)
    buffer, reopened = open_dataset(tmp_path, slice_len=4, batch_size=16)
    assert reopened == manifest and len(buffer) == manifest["rows"] == sum(e["rows"] for e in manifest["episodes"])
    assert manifest["dropped"]["action_limited"] == 0          # the expert logs only valid commands
    sample = buffer.sample()
    assert sample["rgb"].shape == (16, 32, 32, 3) and sample["rgb"].dtype == torch.uint8
    for segment, step in zip(sample["segment_id"].reshape(4, 4), sample["step"].reshape(4, 4)):
        assert torch.all(segment == segment[0]) and torch.equal(step - step[0], torch.arange(4))
    # each committed episode's rows are stored once, in order
    for episode in manifest["episodes"]:
        mine = buffer[:]["episode_id"] == episode["episode_id"]
        assert int(mine.sum()) == episode["rows"]


def test_collect_recipe_end_to_end(tmp_path, recipe):
    summaries = recipe("collect").main(["--family", "hall", "--train-episodes", "2", "--val-episodes", "1", "--test-episodes", "0",
                             "--workers", "1", "--image-size", "32", "--num-distractors", "0", "--max-steps", "10",
                             "--out", str(tmp_path)])
    assert set(summaries) == {"train", "val"}
    train, val = summaries["train"], summaries["val"]
    assert train["episodes"] == 2 and val["episodes"] == 1
    assert not set(train["scenes"]) & set(val["scenes"])                   # scene-disjoint splits
    assert sum(train["action_histograms"]["vx"]) == train["rows"]
    assert 0.0 <= train["visible_fraction"] <= 1.0


def test_a_killed_collection_resumes_without_losing_or_duplicating_episodes(tmp_path):
    """Kill the collect recipe's process (SIGKILL) once it has committed an episode, then run it again."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    recipe = Path(__file__).resolve().parents[1] / "recipes" / "collect.py"
    argv = [sys.executable, str(recipe), "--family", "hall", "--train-episodes", "4", "--val-episodes", "0",
            "--test-episodes", "0", "--workers", "1", "--image-size", "32", "--num-distractors", "0",
            "--max-steps", "30", "--out", str(tmp_path)]
    manifest_file = tmp_path / "train" / "manifest.json"
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and not manifest_file.exists():
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)   # the recipe and anything it started
    process.wait()
    assert manifest_file.exists(), "the collection committed nothing within the time limit"
    first = json.loads(manifest_file.read_text())
    assert 1 <= len(first["episodes"]) < 4
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    buffer, manifest = open_dataset(tmp_path / "train")
    assert sorted(e["episode_seed"] for e in manifest["episodes"]) == [0, 1, 2, 3]     # each planned seed once
    assert manifest["episodes"][: len(first["episodes"])] == first["episodes"]       # committed ones kept
    rows = buffer[:]
    for episode in manifest["episodes"]:
        mine = rows["episode_id"] == episode["episode_id"]
        assert int(mine.sum()) == episode["rows"]
        assert torch.all(rows["episode_seed"][mine] == episode["episode_seed"])
        assert rows["step"][mine].tolist() == sorted(rows["step"][mine].tolist())
