"""Data sets: whole-episode commits, resume, filtering, reopening, sampling."""

import json

import pytest
import torch
from tensordict import TensorDict

from cstwm_torchrl.data.datasets import CollectionConfig, collect, episode_rows, open_dataset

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
        "distance": torch.tensor([[0.5], [1.0], [2.0], [3.0], [3.5], [2.5]])[:n], "clearance": f(1),
        "exploring": torch.zeros(n, 1, dtype=torch.bool),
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


@pytest.mark.slow  # three simulator processes (about 45 s); CI resumes in test_two_workers_collect_resume_reopen_and_sample
def test_a_killed_collection_resumes_to_the_data_of_an_uninterrupted_one(tmp_path):
    """Kill the collect recipe's process (SIGKILL) at a random point after its k-th commit (k random),
    run it again, and compare with the same collection run without interruption."""
    import json
    import os
    import random
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from cstwm_torchrl.data.datasets import read_rows

    draw = random.Random(time.time_ns())
    commits, delay = draw.randint(1, 3), draw.uniform(0.0, 0.5)
    where = f"killed {delay:.2f} s after commit {commits}"   # in every failure message: the point to replay
    recipe = Path(__file__).resolve().parents[1] / "recipes" / "collect.py"
    argv = [sys.executable, str(recipe), "--family", "hall", "--train-episodes", "4", "--val-episodes", "0",
            "--test-episodes", "0", "--workers", "1", "--image-size", "32", "--num-distractors", "0",
            "--max-steps", "30", "--out", str(tmp_path / "killed")]
    manifest_file = tmp_path / "killed" / "train" / "manifest.json"
    process = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)

    def committed():
        return len(json.loads(manifest_file.read_text())["episodes"]) if manifest_file.exists() else 0

    deadline = time.time() + 240
    while time.time() < deadline and committed() < commits and process.poll() is None:
        time.sleep(0.02)
    time.sleep(delay)
    os.killpg(process.pid, signal.SIGKILL)   # the recipe and anything it started
    process.wait()
    assert manifest_file.exists(), f"the collection committed nothing within the time limit ({where})"
    first = json.loads(manifest_file.read_text())
    assert commits <= len(first["episodes"]), where
    subprocess.run(argv, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=300)
    buffer, manifest = open_dataset(tmp_path / "killed" / "train")
    reference = collect(tmp_path / "reference", CollectionConfig("hall", "train", episodes=4, image_size=32,
                                                                 num_distractors=0, max_episode_steps=30),
                        progress=False)
    keys = ["rgb", "pose", "prev_action", "action", "evidence_any", "evidence_target", "distance", "contact",
            "done", "step", "episode_seed", "scene_seed", "segment_id", "episode_id"]
    ours, _ = read_rows([tmp_path / "killed" / "train"], keys)
    theirs, _ = read_rows([tmp_path / "reference"], keys)
    assert (ours == theirs).all(), where                      # the same rows, whatever the kill point
    assert manifest["rows"] == reference["rows"], where
    assert sorted(e["episode_seed"] for e in manifest["episodes"]) == [0, 1, 2, 3]     # each planned seed once
    assert manifest["episodes"][: len(first["episodes"])] == first["episodes"]       # committed ones kept
    rows = buffer[:]
    for episode in manifest["episodes"]:
        mine = rows["episode_id"] == episode["episode_id"]
        assert int(mine.sum()) == episode["rows"]
        assert torch.all(rows["episode_seed"][mine] == episode["episode_seed"])
        assert rows["step"][mine].tolist() == sorted(rows["step"][mine].tolist())


def _manifest(config, episodes, segments):
    """A well-formed manifest of ``config`` whose ``episodes`` ({episode_id, episode_seed, rows}) are in shard run_000."""
    from dataclasses import asdict

    from cstwm_torchrl.data.datasets import FORMAT

    episodes = [{"scene_seed": 0, "shard": "run_000", "steps": e["rows"], **e} for e in episodes]
    rows = sum(e["rows"] for e in episodes)
    return {"format": FORMAT, "settings": asdict(config), "planned_seeds": config.seeds, "episodes": episodes,
            "rows": rows, "segments": segments, "dropped": {"action_limited": 0, "unplanned_episodes": 0},
            "shards": [{"dir": "run_000", "rows": rows, "code_version": "test"}]}


def _write_fake_dataset(path, seeds, lengths):
    """A data set of fake episodes committed in the order of ``seeds`` (as a collection's workers
    do, in the order they finish), with a per-row latent that encodes (seed, step)."""
    from cstwm_torchrl.data.datasets import write_latents

    config = CollectionConfig(**TINY, episodes=len(seeds))
    parts, episodes, segments = [], [], 0
    for episode_id, seed in enumerate(seeds):
        episode = fake_episode(lengths[seed])
        episode["episode_seed"].fill_(seed)
        episode["rgb"][..., 0] = torch.arange(lengths[seed], dtype=torch.uint8).reshape(-1, 1, 1)   # step
        episode["rgb"][..., 1] = seed
        rows, dropped, n_segments = episode_rows(episode, config, episode_id, segments)
        parts.append(rows)
        episodes.append({"episode_id": episode_id, "episode_seed": seed, "rows": len(rows)})
        segments += n_segments
    rows = torch.cat(parts)
    rows.memmap(path / "shards" / "run_000")
    (path / "manifest.json").write_text(json.dumps(_manifest(config, episodes, segments)))

    class Codec:   # the view's two marked channels as a [2, 1, 1] latent
        config = CollectionConfig(**TINY)

        def encode(self, rgb):
            return rgb[..., :2].permute(0, 3, 1, 2)[:, :, :1, :1].float()

    write_latents(path, Codec(), "fake", progress=False)


def test_read_rows_orders_episodes_by_seed_whatever_order_they_were_committed_in(tmp_path):
    from cstwm_torchrl.data.datasets import read_rows

    lengths = {0: 6, 1: 4, 2: 5}
    _write_fake_dataset(tmp_path / "a", [0, 1, 2], lengths)
    _write_fake_dataset(tmp_path / "b", [2, 0, 1], lengths)      # the same episodes, finished in another order
    keys = ["episode_seed", "episode_id", "segment_id", "step", "latent"]
    a, _ = read_rows([tmp_path / "a"], keys, latents="fake")
    b, _ = read_rows([tmp_path / "b"], keys, latents="fake")
    assert (a == b).all()
    # seed order, each episode in step order (fake_episode drops step 2, which splits it in two segments)
    assert a["episode_seed"].tolist() == [0] * 5 + [1] * 3 + [2] * 4
    assert a["step"].tolist() == [0, 1, 3, 4, 5, 0, 1, 3, 0, 1, 3, 4]
    assert a["episode_id"].tolist() == [0] * 5 + [1] * 3 + [2] * 4
    assert a["segment_id"].tolist() == [0, 0, 1, 1, 1, 2, 2, 3, 4, 4, 5, 5]
    # the latents moved with their rows
    assert torch.equal(a["latent"][:, 0, 0, 0].long(), a["step"])
    assert torch.equal(a["latent"][:, 1, 0, 0].long(), a["episode_seed"])
    # a second data set's ids continue after the first's
    both, _ = read_rows([tmp_path / "a", tmp_path / "b"], keys, latents="fake")
    assert both["segment_id"][12:].tolist() == [6 + s for s in a["segment_id"].tolist()]
    assert both["episode_id"][12:].tolist() == [3 + e for e in a["episode_id"].tolist()]


class _WritesAFileWhenUnpickled:
    marker = None

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_shard_with_a_pickled_field_is_refused_and_runs_no_code(tmp_path):
    """A crafted shard whose non-tensor field would write a file when unpickled: a clear error, no file."""
    from tensordict import NonTensorData, TensorDict

    marker = tmp_path / "written_by_pickle"
    _WritesAFileWhenUnpickled.marker = marker
    shard = TensorDict(action=torch.zeros(3, 3), batch_size=[3])
    shard["note"] = NonTensorData(_WritesAFileWhenUnpickled(), batch_size=[3])
    shard.memmap(tmp_path / "data" / "shards" / "run_000")
    marker.unlink(missing_ok=True)  # writing the shard pickled the object, not loading it
    manifest = _manifest(CollectionConfig(**TINY, episodes=1), [{"episode_id": 0, "episode_seed": 0, "rows": 3}], 1)
    (tmp_path / "data" / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="pickled field"):
        open_dataset(tmp_path / "data")
    assert not marker.exists()
