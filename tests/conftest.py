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
