"""CST-WM as TorchRL's ``WorldModel`` and the imagined env as its ``WorldModelEnv`` (tiny random models)."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.model_based import WorldModelEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import CEMPlanner as TorchRLCEMPlanner
from torchrl.modules import WorldModel

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.data.detectors import CNNDetectorConfig, CNNEvidenceDetector
from cstwm_torchrl.planning.world_model_env import (STATE_KEYS, ImaginedTrackingEnv, imagine_candidates,
                                                    start_state, tracking_world_model, world_model_modules)
from cstwm_torchrl.world_model.codec import CodecConfig, LatentCodec
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig

ROBOT = RobotConfig()
VIEW = 16  # views [16, 16, 3] -> latents [4, 8, 8]


@pytest.fixture(scope="module")
def parts():
    """A random transition, codec and CNN detector of matching sizes, in eval mode."""
    torch.manual_seed(0)
    transition = DiffusionTransition(CausalTransition(
        TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=1, heads=2, ffn=64), ROBOT)).eval()
    codec = LatentCodec(CodecConfig(image_size=VIEW, block_out_channels=(8, 16), norm_num_groups=8)).eval()
    detector = CNNEvidenceDetector(CNNDetectorConfig(image_size=VIEW, channels=(8, 16), hidden=16)).eval()
    assert codec.config.latent_shape == tuple(transition.config.latent_shape) == (4, 8, 8)
    return transition, codec, detector


def observation(batch=()):
    """A real-shaped observation: the view, the odometry and the last executed action."""
    g = torch.Generator().manual_seed(2)
    return TensorDict(rgb=torch.randint(0, 256, (*batch, VIEW, VIEW, 3), generator=g, dtype=torch.uint8),
                      pose=torch.rand(*batch, 3, generator=g), prev_action=torch.rand(*batch, 3, generator=g) * 0.4,
                      batch_size=batch)


def actions(b, n, t):
    return (torch.rand(b, n, t, 3, generator=torch.Generator().manual_seed(4)) * 2 - 1) * 0.6


@pytest.mark.parametrize("batch", [(), (3,)])
def test_encode_writes_the_start_state_of_a_real_observation(parts, batch):
    transition, codec, detector = parts
    world_model = tracking_world_model(transition, codec, detector, sampling_steps=1)
    assert isinstance(world_model, WorldModel)
    obs = observation(batch)
    with torch.no_grad():
        start = world_model.encode(obs.clone())
        flat = obs["rgb"].reshape(-1, VIEW, VIEW, 3)
        latent, (evidence, _) = codec.encode(flat), detector.detect(flat)
    assert set(STATE_KEYS) <= set(start.keys())
    assert start["latent"].shape == (*batch, 4, 8, 8) and start["evidence"].shape == (*batch, 2)
    torch.testing.assert_close(start["latent"], latent.reshape(*batch, 4, 8, 8), rtol=0, atol=0)
    torch.testing.assert_close(start["evidence"], evidence.reshape(*batch, 2), rtol=0, atol=0)
    assert torch.equal(start["pose"], obs["pose"]) and torch.equal(start["prev_action"], obs["prev_action"])
    # without a codec and a detector the encoder only checks a start state that is already encoded
    with pytest.raises(KeyError, match="missing"):
        tracking_world_model(transition).encode(obs.clone())


def test_world_model_step_equals_the_flat_sequential_bit_for_bit(parts):
    transition, codec, detector = parts
    world_model = tracking_world_model(transition, codec, detector, sampling_steps=2, seed=7)
    flat = world_model_modules(transition, sampling_steps=2, seed=7)
    with torch.no_grad():
        start = world_model.encode(observation((2,))).select(*STATE_KEYS)
    a = actions(2, 5, 3)
    ours = imagine_candidates(world_model.step_module, start, a, keys=("reward", "evidence", "latent", "pose"))
    theirs = imagine_candidates(flat, start, a, keys=("reward", "evidence", "latent", "pose"))
    for key in ours:
        assert torch.equal(ours[key], theirs[key]), key
    # one WorldModel.step on an [N] batch: the state advances in place, a_t becomes the next step's a_{t-1}
    wm = tracking_world_model(transition, codec, detector, sampling_steps=2, seed=7)
    flat = world_model_modules(transition, sampling_steps=2, seed=7)
    td = start[0].expand(5).clone()
    td["action"] = a[0, :, 0]
    with torch.no_grad():
        one, two = wm.step(td.clone()), flat(td.clone())
    for key in ("latent", "evidence", "pose", "prev_action", "reward"):
        assert torch.equal(one[key], two[key]), key
    assert torch.equal(one["prev_action"], a[0, :, 0])


def test_imagined_env_is_a_torchrl_world_model_env_and_rolls_out_as_imagine_candidates(parts):
    transition, codec, detector = parts
    env = ImaginedTrackingEnv.from_world_model(transition, sampling_steps=2, seed=3, codec=codec, detector=detector)
    assert isinstance(env, WorldModelEnv) and isinstance(env.full_model, WorldModel)
    assert env.world_model is env.full_model.step_module and env.imagined_step.sampling_steps == 2
    check_env_specs(env)
    with torch.no_grad():
        start = env.reset(env.encode(observation()))
    n, t = 4, 3
    a = actions(1, n, t)

    class Replay:  # the policy of the rollout: the t-th action of every candidate
        step = 0

        def __call__(self, td):
            td["action"] = a[0, :, self.step]
            self.step += 1
            return td

    env.imagined_step.seed(3)
    rollout = env.rollout(t, Replay(), auto_reset=False, tensordict=start.expand(n).clone())
    env.imagined_step.seed(3)
    imagined = imagine_candidates(env.world_model, start.unsqueeze(0), a, keys=("reward", "evidence", "latent"))
    assert rollout["next", "reward"].shape == (n, t, 1)
    for key in imagined:
        assert torch.equal(rollout["next", key], imagined[key][0]), key
    torch.testing.assert_close(rollout["next", "prev_action"], rollout["action"])
    assert not rollout["next", "done"].any()
    # TorchRL's own CEM planner runs on it
    planner = TorchRLCEMPlanner(env, planning_horizon=2, optim_steps=1, num_candidates=4, top_k=2)
    action = planner(start.clone())["action"]
    assert action.shape == (3,) and torch.all(action.abs() <= torch.as_tensor(ROBOT.action_high))


def test_decoder_returns_uint8_views_and_the_env_observes_them(parts):
    transition, codec, detector = parts
    world_model = tracking_world_model(transition, codec, detector, sampling_steps=1, decoder=True)
    latent = torch.randn(2, 3, 4, 8, 8)
    frames = world_model.decode(TensorDict(latent=latent, batch_size=[2, 3]))["rgb"]
    assert frames.dtype == torch.uint8 and frames.shape == (2, 3, VIEW, VIEW, 3)
    with torch.no_grad():
        assert torch.equal(frames.reshape(-1, VIEW, VIEW, 3), codec.decode(latent.reshape(-1, 4, 8, 8)))
    env = ImaginedTrackingEnv(world_model, codec.config.latent_shape, ROBOT)
    check_env_specs(env)
    # the rgb of a start state without one is its latent decoded; every imagined step decodes its view
    state = start_state(torch.randn(4, 8, 8), torch.tensor([0.8, 0.03]), torch.zeros(3), torch.zeros(3))
    start = env.reset(state)
    assert start["rgb"].shape == (VIEW, VIEW, 3) and start["rgb"].dtype == torch.uint8
    rollout = env.rollout(2, auto_reset=False, tensordict=start.expand(3).clone())
    assert rollout["next", "rgb"].shape == (3, 2, VIEW, VIEW, 3) and rollout["next", "rgb"].dtype == torch.uint8
    with torch.no_grad():
        expected = codec.decode(rollout["next", "latent"].reshape(-1, 4, 8, 8)).reshape(3, 2, VIEW, VIEW, 3)
    assert torch.equal(rollout["next", "rgb"], expected)
    with pytest.raises(ValueError, match="needs the codec"):
        tracking_world_model(transition, decoder=True)
