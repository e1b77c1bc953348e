"""A data set trusts no file it did not just write: manifests are checked against the shards,
one writer at a time, settings that do not change the data may change on a rerun."""

import json
import time

import pytest
import torch

from cstwm_torchrl.data.datasets import CollectionConfig, collect, open_dataset, read_latents, read_manifest
from cstwm_torchrl.files import WriterBusyError, WriterLock
from test_dataset import TINY, _write_fake_dataset

LENGTHS = {0: 6, 1: 4, 2: 5}


@pytest.fixture
def dataset(tmp_path):
    """A fake data set of 3 committed episodes (seeds 0, 1, 2; 5 + 3 + 4 rows) with latents named ``fake``."""
    path = tmp_path / "data"
    _write_fake_dataset(path, [0, 1, 2], LENGTHS)
    return path


def _edit_manifest(path, change):
    manifest = json.loads((path / "manifest.json").read_text())
    change(manifest)
    (path / "manifest.json").write_text(json.dumps(manifest))


def _claim_more_rows(manifest):  # consistently: the episode, its shard and the total
    manifest["episodes"][-1]["rows"] += 5
    manifest["shards"][0]["rows"] += 5
    manifest["rows"] += 5


@pytest.mark.parametrize("change, message", [
    (lambda m: m.clear(), "format"),
    (lambda m: m.pop("episodes"), r"episodes \(missing"),
    (lambda m: m["shards"][0].update(rows=3), "shard run_000 lists 3 rows, its episodes 12"),
    (_claim_more_rows, "holds 12 rows, the manifest commits 17"),
    (lambda m: m["episodes"][1].update(episode_seed=0), "committed twice"),
    (lambda m: m["episodes"][0].update(episode_seed=9), "was not planned"),
    (lambda m: m["settings"].update(image_size=7), "not a CollectionConfig"),
    (lambda m: m["episodes"][0].update(shard="run_007"), r"shards it does not list \(\['run_007'\]\)"),
])
def test_a_manifest_that_does_not_match_its_shards_is_refused_with_the_mismatch(dataset, change, message):
    _edit_manifest(dataset, change)
    with pytest.raises(ValueError, match=message) as error:
        open_dataset(dataset)
    assert str(dataset / "manifest.json") in str(error.value)


def test_rows_the_manifest_claims_but_no_episode_wrote_are_found_in_the_columns(dataset):
    """An inflated manifest over a shard with spare capacity (as a collection preallocates): the
    uninitialised rows are zeros, and their episode ids and seeds give them away."""
    from cstwm_torchrl.data.datasets import load_memmap

    shard = dataset / "shards" / "run_000"
    rows = load_memmap(shard).to_tensordict()
    padded = torch.cat([rows, torch.zeros_like(rows[:5])])
    import shutil
    shutil.rmtree(shard)
    padded.memmap(shard)
    open_dataset(dataset)  # the committed 12 rows are fine
    _edit_manifest(dataset, _claim_more_rows)
    with pytest.raises(ValueError, match="episode_id column of shard run_000"):
        open_dataset(dataset)


def test_a_truncated_manifest_names_its_path(dataset):
    text = (dataset / "manifest.json").read_text()
    (dataset / "manifest.json").write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=f"{dataset / 'manifest.json'} is truncated or not JSON"):
        open_dataset(dataset)


def test_a_missing_shard_is_refused(dataset):
    import shutil

    shutil.rmtree(dataset / "shards" / "run_000")
    with pytest.raises(ValueError, match="shard run_000 is missing"):
        open_dataset(dataset)


def test_collect_refuses_a_replaced_manifest_and_overwrites_nothing(dataset):
    shard = dataset / "shards" / "run_000"
    before = {f.name: f.read_bytes() for f in shard.iterdir()}
    (dataset / "manifest.json").write_text("{}")
    with pytest.raises(ValueError, match="does not match the data set"):
        collect(dataset, CollectionConfig(**TINY, episodes=3), progress=False)
    assert {f.name: f.read_bytes() for f in shard.iterdir()} == before
    assert (dataset / "manifest.json").read_text() == "{}"


def test_settings_that_do_not_change_the_data_may_change_on_a_rerun(dataset):
    """workers and threads decide how a collection runs, not what it collects; image size is refused by name."""
    done = collect(dataset, CollectionConfig(**TINY, episodes=3, workers=2, threads=2), progress=False)
    assert done == read_manifest(dataset)  # nothing left to collect, nothing rewritten
    with pytest.raises(ValueError, match="image_size: 32 -> 48"):
        collect(dataset, CollectionConfig(**{**TINY, "image_size": 48}, episodes=3), progress=False)


def test_a_second_writer_is_refused_naming_the_holder_and_a_killed_holder_frees_the_lock(dataset, lock_holder):
    with lock_holder(dataset, "data set") as holder:
        with pytest.raises(WriterBusyError, match=f"pid {holder.pid} on .* since"):
            collect(dataset, CollectionConfig(**TINY, episodes=3), progress=False)
        from cstwm_torchrl.data.datasets import write_latents
        with pytest.raises(WriterBusyError, match="data set"):
            write_latents(dataset, None, "other", progress=False)
    deadline = time.time() + 10
    while True:
        try:
            with WriterLock(dataset):
                break
        except WriterBusyError:
            assert time.time() < deadline, "the lock of a killed process was not released"
            time.sleep(0.05)


def test_latents_whose_record_or_rows_are_damaged_are_refused(dataset):
    assert read_latents(dataset, "fake", 12).shape == (12, 2, 1, 1)
    with pytest.raises(ValueError, match="cover 12 rows but the data set has 13"):
        read_latents(dataset, "fake", 13)
    record = dataset / "latents" / "fake.json"
    record.write_text(record.read_text()[:10])
    with pytest.raises(ValueError, match=f"{record} is truncated"):
        read_latents(dataset, "fake", 12)


def test_a_data_set_records_its_episode_semantics_and_refuses_another(dataset):
    assert read_manifest(dataset)["settings"]["contact"] == "slide" == CollectionConfig().contact  # the default
    with pytest.raises(ValueError, match="contact: 'slide' -> 'stop'"):
        collect(dataset, CollectionConfig(**TINY, episodes=3, contact="stop"), progress=False)
    # a manifest written before data sets kept the setting (or raw_bursts) was collected under "stop"
    _edit_manifest(dataset, lambda m: [m["settings"].pop(k) for k in ("contact", "raw_bursts")])
    assert CollectionConfig.of_manifest(read_manifest(dataset)["settings"]).contact == "stop"
    with pytest.raises(ValueError, match="contact: 'stop' -> 'slide'"):
        collect(dataset, CollectionConfig(**TINY, episodes=3), progress=False)
