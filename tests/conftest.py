import os
import sys

import pytest

os.environ.setdefault("MS_RENDERER_LOG_LEVEL", "error")


@pytest.fixture(scope="session")
def make_task():
    """Build (and cache) gymnasium tracking envs by options; each distinct option set is built once."""
    import gymnasium as gym

    import cstwm_envs

    cache = {}

    def make(**kwargs):
        key = tuple(sorted(kwargs.items()))
        if key not in cache:
            cache[key] = gym.make(cstwm_envs.ENV_ID, **kwargs)
        return cache[key]

    yield make
    for env in cache.values():
        env.close()


@pytest.fixture(scope="session")
def logged_slices():
    """``logged_slices(B, K, generator)``: random stand-ins for B runs of K + 1 consecutive logged rows of a tiny
    transition's data (4x8x8 latents): ``latent``, ``evidence`` (H_vis, H_area), ``pose``, ``action`` and ``in_range``,
    each [B, K + 1, ...], drawn from ``generator`` in that order."""
    import torch

    def draw(b: int, k: int, g):
        return {"latent": torch.randn(b, k + 1, 4, 8, 8, generator=g),
                "evidence": torch.rand(b, k + 1, 2, generator=g) * torch.tensor([1.0, 0.1]),
                "pose": torch.randn(b, k + 1, 3, generator=g), "action": torch.rand(b, k + 1, 3, generator=g) - 0.5,
                "in_range": torch.rand(b, k + 1, generator=g) > 0.5}

    return draw


def _script_module(folder: str, name: str):
    """The module of the script ``FOLDER/NAME.py`` (recipes and benchmarks are scripts, not packages)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(f"{folder}_{name}",
                                                  Path(__file__).resolve().parents[1] / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their annotations through sys.modules
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def recipe():
    """``recipe("collect")``: the module ``recipes/collect.py``."""
    return lambda name: _script_module("recipes", name)


@pytest.fixture(scope="session")
def bench():
    """``bench("bench_planner")``: the module ``benchmarks/bench_planner.py``."""
    return lambda name: _script_module("benchmarks", name)


@pytest.fixture(scope="session")
def expert_replay():
    """``expert_replay(DIR)``: a one-episode data set's rows and its episode stepped again in the planar world, as
    the collection's noisy expert drove it: ``(rows, obstacles, poses [steps, 3], humans [steps, H, 2])``, the
    world poses and the humans' positions at each step before its action (the reference of the label tests)."""
    import numpy as np

    from cstwm_envs.robot import RobotConfig
    from cstwm_envs.task import check_action, generate_episode
    from cstwm_torchrl.data.datasets import CollectionConfig, open_dataset

    def replay(path):
        rows, manifest = open_dataset(path)
        config, robot = CollectionConfig.of_manifest(manifest["settings"]), RobotConfig()
        [episode] = manifest["episodes"]
        task = config.task_config()
        _, layout, spec = generate_episode(task, robot, episode["episode_seed"], episode["scene_seed"])
        world = spec.world(layout, robot, config.noise_std, config.burst_prob, config.raw_bursts, config.walk_prob)
        world.contact_mode = task.contact
        poses, humans = [], []
        for _ in range(episode["steps"]):
            poses.append(world.robot_pose.copy())
            humans.append(world.human_positions())
            world.step(check_action(np.asarray(world.expert_action(), dtype=np.float32)))
        return rows[:], spec.obstacle_map(layout), np.array(poses), np.array(humans)

    return replay


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory, recipe):
    """A tiny logged data set (hall, 1 train + 1 val episode of at most 16 steps, 32 px) for recipe smoke runs."""
    out = tmp_path_factory.mktemp("tiny_data")
    recipe("collect").main(["--family", "hall", "--train-episodes", "1", "--val-episodes", "1", "--test-episodes", "0",
                            "--workers", "1", "--image-size", "32", "--num-distractors", "1", "--max-steps", "16",
                            "--out", str(out)])
    return out


@pytest.fixture
def lock_holder():
    """``with lock_holder(path) as process:`` another process that holds the :class:`WriterLock` of ``path``
    until it is killed (SIGKILL on leaving the block: the holder never releases the lock itself)."""
    import contextlib
    import subprocess

    @contextlib.contextmanager
    def hold(path, what="directory"):
        process = subprocess.Popen(
            [sys.executable, "-c", "import time; from cstwm_torchrl.files import WriterLock\n"
             f"with WriterLock({str(path)!r}, {what!r}):\n    print('held', flush=True); time.sleep(300)"],
            stdout=subprocess.PIPE, text=True)
        try:
            assert process.stdout.readline().strip() == "held"
            yield process
        finally:
            process.kill()
            process.wait()

    return hold
