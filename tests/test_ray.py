"""Collection and evaluation on Ray (issue 25): a local Ray instance with two workers gives the same data set and
the same benchmark records as this machine's processes, with the same resume and no-duplicates guarantees."""

import dataclasses
import json

import pytest
import ray
import torch

from cstwm_torchrl.data.datasets import CollectionConfig, collect, open_dataset
from cstwm_torchrl.evaluation import BenchmarkConfig, run_benchmark
from cstwm_torchrl.evaluation.runner import _commit

TINY = dict(family="hall", split="val", max_episode_steps=12, image_size=32, num_distractors=0)
ORDER_KEYS = ("episode_id", "segment_id", "index")  # numbered in commit order and storage place, which differ


@pytest.fixture(scope="module")
def local_cluster():
    """One local Ray instance for the module (collect and run_benchmark use it and leave it running)."""
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


def rows_by_seed(path) -> dict[int, dict]:
    buffer, _ = open_dataset(path)
    rows = buffer.storage[: len(buffer)]
    out = {}
    for seed in rows["episode_seed"].unique().tolist():
        mine = rows[rows["episode_seed"] == seed]
        out[seed] = {k: v for k, v in mine.items(include_nested=True, leaves_only=True) if k not in ORDER_KEYS}
    return out


def test_a_ray_collection_is_the_data_set_of_a_local_one_and_resumes_one(tmp_path, local_cluster):
    config = CollectionConfig(**TINY, episodes=4, noise_std=0.3, burst_prob=0.2, walk_prob=0.1)
    collect(tmp_path / "local", config, progress=False)
    # begun here, cut off after two episodes, finished by two Ray workers
    collect(tmp_path / "ray", config, progress=False, max_new_episodes=2)
    on_ray = dataclasses.replace(config, workers=2, backend="ray")
    manifest = collect(tmp_path / "ray", on_ray, progress=False)
    assert [s["backend"] for s in manifest["shards"]] == ["process", "ray"]
    assert sorted(e["episode_seed"] for e in manifest["episodes"]) == [0, 1, 2, 3]   # each planned seed once
    assert manifest["planned_seeds"] == [0, 1, 2, 3]
    assert collect(tmp_path / "ray", on_ray, progress=False)["shards"] == manifest["shards"]   # nothing left
    local, remote = rows_by_seed(tmp_path / "local"), rows_by_seed(tmp_path / "ray")
    assert set(local) == set(remote) == {0, 1, 2, 3}
    for seed in local:
        assert local[seed].keys() == remote[seed].keys()
        for key, value in local[seed].items():
            assert torch.equal(value, remote[seed][key]), (seed, key)


def test_ray_evaluation_writes_the_records_of_a_local_run_and_resumes_it(tmp_path, local_cluster):
    def config(episodes):
        return BenchmarkConfig(methods=["pid"], protocols=["standard"], families=["hall"], split="val",
                               episodes=episodes, max_steps=20, videos=1)

    assert run_benchmark(config(3), tmp_path / "local", progress=False)["ran"] == 3
    assert run_benchmark(config(1), tmp_path / "ray", progress=False)["ran"] == 1       # begun in this process
    done = run_benchmark(config(3), tmp_path / "ray", progress=False, backend="ray", workers=2)
    assert (done["ran"], done["skipped"]) == (2, 1)
    assert run_benchmark(config(3), tmp_path / "ray", progress=False, backend="ray", workers=2)["ran"] == 0
    cell = "episodes/pid/hall-val-standard"
    for seed in range(3):
        local, remote = (json.loads((tmp_path / run / cell / f"seed_{seed:04d}.json").read_text())
                         for run in ("local", "ray"))
        for record in (local, remote):
            record.pop("wall_s")
        assert local == remote
    assert (tmp_path / "ray" / "videos" / "pid" / "hall-val-standard" / "seed_0000.mp4").stat().st_size > 0


def test_a_worker_with_other_weights_is_refused_and_bad_backends_raise(tmp_path):
    config = BenchmarkConfig(methods=["pid"], protocols=["standard"], families=["hall"], split="val", episodes=1)
    record = {"label": "pid", "weights": {"detector": "0123"}, "family": "hall", "protocol": "standard", "seed": 0}
    with pytest.raises(RuntimeError, match="other weights"):
        _commit(tmp_path, config, record, {"pid": {"detector": "abcd"}})
    assert not list(tmp_path.rglob("*.json"))
    with pytest.raises(ValueError, match="needs backend='ray'"):
        run_benchmark(config, tmp_path, workers=2)
    with pytest.raises(ValueError, match="backend must be one of"):
        run_benchmark(config, tmp_path, backend="slurm")
    with pytest.raises(ValueError, match="backend must be one of"):
        CollectionConfig(**TINY, episodes=1, backend="slurm")
