"""The clearance label of logged data: written by collections, and added to a data set collected before
rows kept it by replaying its episodes in the planar world (no rendering), equal to what the task reported."""

import shutil

import pytest
import torch

from cstwm_torchrl.cli import main as cstwm
from cstwm_torchrl.data.datasets import add_clearance_labels, load_memmap, open_dataset, read_manifest, replay_episode
from cstwm_torchrl.data.datasets import CollectionConfig


def without_clearance(source, target):
    """A copy of the data set ``source`` whose shards lack the clearance column, as older collections wrote them."""
    shutil.copytree(source, target)
    for shard in read_manifest(target)["shards"]:
        directory = target / "shards" / shard["dir"]
        rows = load_memmap(directory).to_tensordict().exclude("clearance")
        shutil.rmtree(directory)
        rows.memmap(directory)
    return target


def test_collections_write_the_clearance_the_task_reports(tiny_data):
    buffer, manifest = open_dataset(tiny_data / "train")
    rows = buffer[:]
    assert rows["clearance"].shape == (len(rows), 1) and rows["clearance"].dtype == torch.float32
    assert (rows["clearance"] > 0).all()  # every executed position is clear
    # the replay of the episode without a renderer retraces its odometry and its clearance
    episode = manifest["episodes"][0]
    replay = replay_episode(CollectionConfig.of_manifest(manifest["settings"]), episode["episode_seed"],
                            episode["scene_seed"], episode["steps"])
    step = rows["step"]
    torch.testing.assert_close(torch.as_tensor(replay["pose"])[step], rows["pose"], rtol=0, atol=1e-6)
    torch.testing.assert_close(torch.as_tensor(replay["clearance"], dtype=torch.float32)[step].reshape(-1, 1),
                               rows["clearance"], rtol=0, atol=1e-6)


def test_an_older_data_set_gets_the_label_from_the_geometry(tiny_data, tmp_path):
    old = without_clearance(tiny_data / "train", tmp_path / "old")
    assert "clearance" not in open_dataset(old)[0][:].keys()
    assert cstwm(["clearance-labels", str(old)]) == 0
    labelled = open_dataset(old)[0][:]
    torch.testing.assert_close(labelled["clearance"], open_dataset(tiny_data / "train")[0][:]["clearance"],
                               rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="already has the clearance label"):
        add_clearance_labels(tiny_data / "train", progress=False)


def test_a_replay_that_departs_from_the_log_writes_nothing(tiny_data, tmp_path):
    old = without_clearance(tiny_data / "val", tmp_path / "old")
    manifest_path = old / "manifest.json"
    text = manifest_path.read_text()
    # the same rows claimed by a collection with other expert noise: its replay cannot retrace them
    manifest_path.write_text(text.replace('"noise_std": 0.2', '"noise_std": 0.3'))
    with pytest.raises(ValueError, match="departs from its logged odometry"):
        add_clearance_labels(old, progress=False)
    assert not (old / "labels" / "clearance.json").exists()
