"""The behaviour-cloned reactive baseline: a small CNN from the current view to the action.

It stands in for the reactive VLA trackers of the paper's comparison: no memory, no world
model, no planning; one frame in, one command out. Besides the egocentric frame it is given
the previous executed action, because the platform rate-limits the change of the command
(``delta_max`` per step): the right command depends on where the platform is now. It is
trained (``recipes/train_bc.py``) on the same logged data as the world models, against the
noisy logging expert's logged ``action`` (which the logging pipeline keeps within the
platform's limits, so it is what the platform executed, :mod:`cstwm_torchrl.data.expert`).

:class:`ReactivePolicy` is a TensorDict module: it reads ``rgb`` [*B, S, S, 3] uint8 and
``prev_action`` [*B, 3] float32 and writes ``action`` [*B, 3] float32, any batch shape
``B``, so TorchRL collectors and the benchmark runner drive it like any other policy.
:func:`evaluate_policy` gives its per-component MSE beside those of the trivial baselines
"repeat prev_action" and "predict the train mean".

Example:
    >>> from cstwm_torchrl.baselines.reactive import ReactivePolicy
    >>> policy = ReactivePolicy.load()  # the shipped checkpoint, checkpoints/bc_cpu
    >>> td = policy(make_env("hall", "val").reset())
    >>> td["action"].shape
    torch.Size([3])
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from cstwm_envs import TaskConfig
from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.checkpoint import SHIPPED_CHECKPOINTS, CheckpointMixin
from cstwm_torchrl.data.detectors import CNNDetectorConfig, ImageEvidenceDetector, view_features, view_input

__all__ = ["ACTION_NAMES", "ReactivePolicyConfig", "ReactivePolicy", "SHIPPED_POLICY", "evaluate_policy"]

SHIPPED_POLICY = SHIPPED_CHECKPOINTS / "bc_cpu"
ACTION_NAMES = ("vx", "vy", "omega")


@dataclass
class ReactivePolicyConfig:
    """Sizes and platform of :class:`ReactivePolicy`; validated on construction.

    Args:
        image_size: side of the square input views (the data set's; 64 for the ``cpu`` preset).
        channels: output channels of the stride-2 conv stages (each halves the side).
        hidden: width of the image feature and of the action head's hidden layer.
        robot: the platform whose velocity box bounds the output and whose ``delta_max``
            limits its change (a :class:`~cstwm_envs.robot.RobotConfig` or a dict of its fields).

    Example:
        >>> ReactivePolicyConfig(image_size=64, channels=(24, 48, 64, 96), hidden=128).robot.delta_max
        0.5
    """

    image_size: int = TaskConfig.image_size
    channels: tuple[int, ...] = (24, 48, 64, 96)
    hidden: int = 128
    robot: RobotConfig = field(default_factory=RobotConfig)

    def __post_init__(self):
        if isinstance(self.robot, dict):
            self.robot = RobotConfig(**self.robot)
        if not isinstance(self.robot, RobotConfig):
            raise ValueError(f"robot must be a RobotConfig or a dict of its fields, got {type(self.robot).__name__}")
        # the image encoder is the detector's: its config validates channels, image_size and hidden
        self.channels = self.backbone().channels

    def backbone(self) -> CNNDetectorConfig:
        """The :class:`~cstwm_torchrl.data.detectors.CNNDetectorConfig` of the image encoder."""
        return CNNDetectorConfig(image_size=int(self.image_size), channels=self.channels, hidden=int(self.hidden))


class ReactivePolicy(CheckpointMixin, TensorDictModuleBase):
    """The reactive BC policy: (view, previous action) -> action within the platform's limits.

    The image encoder is the evidence detector's (:func:`~cstwm_torchrl.data.detectors.view_features`:
    stride-2 3x3 conv stages with GroupNorm and SiLU, then a fully connected layer to
    ``hidden``). The feature and
    ``prev_action / action_high`` go through an MLP to three outputs ``u``; the command is
    ``action_high * tanh(u)``, inside the velocity box by construction (:meth:`command`,
    what training fits). The executed output (:meth:`actions`, ``forward``) is that command
    kept within ``delta_max`` of ``prev_action`` by :meth:`RobotConfig.saturate
    <cstwm_envs.robot.RobotConfig.saturate>`, as :class:`~cstwm_torchrl.ExpertActor` does, so
    the env never has to limit it (``action_limited`` stays False). The rate limit can only
    bring a command closer to any valid target (it projects onto a box that holds it).

    Args:
        config: :class:`ReactivePolicyConfig`.

    Example:
        >>> policy = ReactivePolicy(ReactivePolicyConfig(image_size=64))
        >>> policy.actions(torch.zeros(8, 64, 64, 3, dtype=torch.uint8), torch.zeros(8, 3)).shape
        torch.Size([8, 3])
    """

    config_class = ReactivePolicyConfig

    in_keys = ["rgb", "prev_action"]
    out_keys = ["action"]

    def __init__(self, config: ReactivePolicyConfig = ReactivePolicyConfig()):
        super().__init__()
        self.config = config
        self.features = view_features(config.backbone())  # [B, 3, S, S] -> [B, hidden]
        self.head = nn.Sequential(nn.Linear(config.hidden + 3, config.hidden), nn.SiLU(), nn.Linear(config.hidden, 3))
        self.register_buffer("action_high", torch.as_tensor(config.robot.action_high, dtype=torch.float32),
                             persistent=False)

    def reset(self, seed: int | None = None) -> None:
        """A new episode: nothing to do (the policy keeps no state; the benchmark calls it on every policy)."""

    def check_inputs(self, images: torch.Tensor, prev_action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``images`` [B, S, S, 3] uint8 and ``prev_action`` [B, 3] float32 (finite), or a clear error."""
        images = ImageEvidenceDetector.check_images(images)
        s = self.config.image_size
        if images.shape[1:3] != (s, s):
            raise ValueError(f"images must be {s}x{s} (the policy's image_size), got {tuple(images.shape[1:3])}")
        prev_action = torch.as_tensor(prev_action)
        if prev_action.dtype != torch.float32 or prev_action.shape != (images.shape[0], 3):
            raise ValueError(f"prev_action must be float32 [B={images.shape[0]}, 3] = (vx, vy, omega), got "
                             f"{prev_action.dtype} {tuple(prev_action.shape)}")
        if not torch.isfinite(prev_action).all():
            raise ValueError("prev_action must be finite")
        return images, prev_action

    def command(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The command before the rate limit (differentiable; what training fits).

        Args:
            images: [B, S, S, 3] uint8 views.
            prev_action: [B, 3] float32, the previous executed action (vx, vy, omega).

        Returns:
            [B, 3] float32 ``action_high * tanh(u)``, inside the velocity box.
        """
        images, prev_action = self.check_inputs(images, prev_action)
        device = self.action_high.device
        previous = prev_action.to(device) / self.action_high
        features = self.features(view_input(images, device))
        return self.action_high * torch.tanh(self.head(torch.cat([features, previous], dim=-1)))

    @torch.no_grad()
    def actions(self, images: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """The executed actions of a batch: :meth:`command` kept within ``delta_max`` of ``prev_action``.

        Args:
            images: [B, S, S, 3] uint8 views.
            prev_action: [B, 3] float32.

        Returns:
            [B, 3] float32 on ``prev_action``'s device, within the velocity box and within
            ``delta_max`` (per component) of ``prev_action``.
        """
        commands = self.command(images, prev_action).cpu().numpy().astype(np.float64)
        previous = prev_action.detach().cpu().numpy().astype(np.float64)
        limited = [self.config.robot.saturate(a, prev)[0] for a, prev in zip(commands, previous)]
        return torch.as_tensor(np.stack(limited).reshape(-1, 3), dtype=torch.float32, device=prev_action.device)

    def batched_actions(self, rgb: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """:meth:`actions` of ``rgb`` [*B, S, S, 3] and ``prev_action`` [*B, 3] -> [*B, 3] (any batch shape)."""
        if rgb.ndim < 3 or prev_action.shape[:-1] != rgb.shape[:-3]:
            raise ValueError(f"rgb must be [*B, S, S, 3] and prev_action [*B, 3] with the same *B, got "
                             f"{tuple(rgb.shape)} and {tuple(prev_action.shape)}")
        batch = rgb.shape[:-3]
        action = self.actions(rgb.reshape(-1, *rgb.shape[-3:]), prev_action.reshape(-1, *prev_action.shape[len(batch):]))
        return action.reshape(*batch, 3)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("action", self.batched_actions(tensordict.get("rgb"), tensordict.get("prev_action")))
        return tensordict

    @classmethod
    def load(cls, path: str | os.PathLike = SHIPPED_POLICY, device: str | torch.device = "cpu") -> "ReactivePolicy":
        """A policy saved with :meth:`save` (safetensors: nothing is unpickled); the shipped one by default."""
        return super().load(path, device)


@torch.no_grad()
def evaluate_policy(policy: ReactivePolicy, images: torch.Tensor, prev_action: torch.Tensor, action: torch.Tensor,
                    train_mean: torch.Tensor, batch_size: int = 512) -> dict:
    """Per-component MSE of the policy's executed actions against logged actions, beside the trivial baselines.

    Args:
        policy: the policy.
        images: [N, S, S, 3] uint8 views.
        prev_action: [N, 3] float32 previous executed actions; action: [N, 3] the logged actions.
        train_mean: [3] the training set's mean action (the "predict the mean" baseline).
        batch_size: views per policy call.

    Returns:
        ``rows`` and, for each of ``bc`` (the policy's :meth:`~ReactivePolicy.actions`),
        ``prev_action`` (repeat the previous action) and ``train_mean``: a dict with the MSE of
        ``vx``, ``vy``, ``omega`` (in the action's units) and ``normalised`` (the mean over the
        components of the MSE of action / action_high, the training loss).
    """
    n = images.shape[0]
    if prev_action.shape != (n, 3) or action.shape != (n, 3) or tuple(train_mean.shape) != (3,):
        raise ValueError(f"expected images [N, S, S, 3], prev_action [N, 3], action [N, 3], train_mean [3]; got "
                         f"{tuple(images.shape)}, {tuple(prev_action.shape)}, {tuple(action.shape)}, "
                         f"{tuple(train_mean.shape)}")
    predicted = torch.cat([policy.actions(images[i:i + batch_size], prev_action[i:i + batch_size])
                           for i in range(0, n, batch_size)]).cpu().double()
    action, high = action.cpu().double(), policy.action_high.cpu().double()

    def figures(prediction):
        error = (prediction - action) ** 2
        per_component = {name: float(e) for name, e in zip(ACTION_NAMES, error.mean(0))}
        return {**per_component, "normalised": float((error / high ** 2).mean())}

    return {"rows": int(n), "bc": figures(predicted), "prev_action": figures(prev_action.cpu().double()),
            "train_mean": figures(train_mean.cpu().double().expand(n, 3))}
