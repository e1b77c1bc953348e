import os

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
