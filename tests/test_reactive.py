"""The behaviour-cloned reactive baseline: shapes, limits, save/load, a tiny training run, the shipped checkpoint."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.baselines.reactive import SHIPPED_POLICY, ReactivePolicy, ReactivePolicyConfig, evaluate_policy

TINY = ReactivePolicyConfig(image_size=16, channels=(8, 16), hidden=32)


def _inputs(batch, size=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (*batch, size, size, 3), dtype=torch.uint8, generator=g)
    high = torch.as_tensor(RobotConfig().action_high)
    prev = (torch.rand(*batch, 3, generator=g) * 2 - 1) * high
    return rgb, prev


@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_shapes(batch):
    policy = ReactivePolicy(TINY).eval()
    rgb, prev = _inputs(batch)
    td = policy(TensorDict({"rgb": rgb, "prev_action": prev}, batch_size=batch))
    assert td["action"].shape == (*batch, 3) and td["action"].dtype == torch.float32
    policy.reset(seed=3)  # a no-op the benchmark runner calls


def test_bad_inputs_raise():
    policy = ReactivePolicy(TINY)
    rgb, prev = _inputs((4,))
    with pytest.raises(ValueError, match="16x16"):
        policy.actions(_inputs((4,), size=32)[0], prev)
    with pytest.raises(ValueError, match="uint8"):
        policy.actions(rgb.float(), prev)
    with pytest.raises(ValueError, match="prev_action"):
        policy.actions(rgb, prev[:, :2])
    with pytest.raises(ValueError, match="prev_action"):
        policy.actions(rgb, prev.double())
    with pytest.raises(ValueError, match="finite"):
        policy.actions(rgb, torch.full((4, 3), float("nan")))
    with pytest.raises(ValueError, match="same"):
        policy(TensorDict({"rgb": rgb, "prev_action": prev[:2]}, batch_size=[]))
    with pytest.raises(ValueError, match="multiple"):
        ReactivePolicyConfig(image_size=20, channels=(8, 16, 32))
    with pytest.raises(ValueError, match="RobotConfig"):
        ReactivePolicyConfig(robot="fast")


def test_output_within_limits():
    robot = RobotConfig()
    policy = ReactivePolicy(TINY).eval()
    rgb, prev = _inputs((64,))
    prev[:8] = torch.as_tensor(robot.action_high) * torch.tensor([1.0, -1.0, 1.0])  # the untrained command is far
    action, command = policy.actions(rgb, prev), policy.command(rgb, prev).detach()
    high = torch.as_tensor(robot.action_high)
    assert (command.abs() < high).all() and (action.abs() <= high + 1e-6).all()
    assert ((action - prev).abs() <= robot.delta_max + 1e-6).all()
    assert not torch.allclose(action[:8], command[:8])  # the rate limit did act
    expected = np.stack([robot.saturate(c, p)[0] for c, p in zip(command.double().numpy(), prev.double().numpy())])
    np.testing.assert_allclose(action.numpy(), expected, atol=1e-6)


def test_save_load_round_trip(tmp_path):
    policy = ReactivePolicy(ReactivePolicyConfig(image_size=16, channels=(8, 16), hidden=32,
                                                 robot=RobotConfig(v_max=0.8, delta_max=0.3))).eval()
    policy.save(tmp_path / "bc", extra={"note": "test"})
    loaded = ReactivePolicy.load(tmp_path / "bc")
    assert loaded.config == policy.config and loaded.config.robot.delta_max == 0.3
    rgb, prev = _inputs((5,))
    prev = prev.clamp(-0.8, 0.8)
    assert torch.equal(loaded.actions(rgb, prev), policy.actions(rgb, prev))
    with pytest.raises(FileNotFoundError):
        ReactivePolicy.load(tmp_path / "missing")


def test_flip_augmentation_mirrors_vy_and_omega(recipe):
    augment = recipe("train_bc").augment
    _, prev = _inputs((64,))
    rgb = torch.full((64, 16, 16, 3), 40, dtype=torch.uint8)
    rgb[:, :, :8] = 160  # the left half is brighter
    action = prev.flip(0)
    out_rgb, out_prev, out_action = augment(rgb, prev, action, torch.Generator().manual_seed(0))
    flipped = out_action[:, 2] == -action[:, 2]
    assert 0 < flipped.sum() < 64 and torch.equal(out_action[:, 0], action[:, 0])
    assert torch.equal(out_action[flipped], action[flipped] * torch.tensor([1.0, -1.0, -1.0]))
    assert torch.equal(out_prev[flipped], prev[flipped] * torch.tensor([1.0, -1.0, -1.0]))
    assert torch.equal(out_prev[~flipped], prev[~flipped]) and torch.equal(out_action[~flipped], action[~flipped])
    left, right = out_rgb[:, :, :8].float().mean((1, 2, 3)), out_rgb[:, :, 8:].float().mean((1, 2, 3))
    assert torch.equal(right > left, flipped)


def _synthetic(n, seed):
    """Views whose brighter half says where to turn: left half brighter -> omega = +0.4, right -> -0.4."""
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(n, generator=g) < 0.5
    rgb = torch.full((n, 16, 16, 3), 90.0) + 20 * torch.rand(n, 16, 16, 3, generator=g)
    rgb[left, :, :8] += 80
    rgb[~left, :, 8:] += 80
    action = torch.stack([torch.full((n,), 0.3), torch.zeros(n), torch.where(left, 0.4, -0.4)], dim=-1)
    prev = action.clone()
    prev[:, 2] = 0.2 * torch.rand(n, generator=g) - 0.1  # says nothing about the turn
    return TensorDict({"rgb": rgb.to(torch.uint8), "prev_action": prev, "action": action}, batch_size=[n])


def test_training_beats_trivial_baselines(recipe):
    rows, val_rows = _synthetic(512, 0), _synthetic(256, 1)
    policy, history, mean = recipe("train_bc").train(rows, val_rows, TINY, epochs=12, batch_size=64, lr=3e-3, seed=0,
                                                     progress=False)
    val = history[-1]
    assert len(history) == 12 and mean.shape == (3,)
    best_trivial = min(val["prev_action"]["omega"], val["train_mean"]["omega"])
    assert best_trivial > 0.15
    assert val["bc"]["omega"] < 0.25 * best_trivial, val
    assert val["bc"]["normalised"] < 0.5 * min(val["prev_action"]["normalised"], val["train_mean"]["normalised"]), val
    # the returned weights are those of the epoch with the lowest val MSE (early stopping)
    again = evaluate_policy(policy, val_rows["rgb"], val_rows["prev_action"], val_rows["action"], mean)
    assert again["bc"] == min(history, key=lambda h: h["bc"]["normalised"])["bc"]


def test_shipped_checkpoint_acts():
    size = sum(f.stat().st_size for f in SHIPPED_POLICY.iterdir())
    assert size < 2 * 2 ** 20
    policy = ReactivePolicy.load()
    s, robot = policy.config.image_size, policy.config.robot
    rgb, prev = _inputs((), size=s, seed=1)
    action = policy(TensorDict({"rgb": rgb, "prev_action": prev}, batch_size=[]))["action"]
    assert action.shape == (3,) and torch.isfinite(action).all()
    assert (action.abs() <= torch.as_tensor(robot.action_high) + 1e-6).all()
    assert ((action - prev).abs() <= robot.delta_max + 1e-6).all()
