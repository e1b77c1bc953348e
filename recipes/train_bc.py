"""Train the behaviour-cloned reactive baseline on logged frames against the logged actions.

Usage (from the repository root; data sets from ``recipes/collect.py``):

    OMP_NUM_THREADS=1 python recipes/train_bc.py --train data/apartment/train data/hall/train \
        --val data/apartment/val data/hall/val --out cstwm_torchrl/checkpoints/bc_cpu

The policy (:class:`cstwm_torchrl.baselines.reactive.ReactivePolicy`) reads the view and the previous
executed action ``prev_action`` and learns the logging expert's logged ``action`` (the
noisy expert's command, kept valid, so the executed one): an MSE loss on the command over
``action_high`` (each component in units of its bound). Augmentation: horizontal flips, which
mirror the scene about the robot's forward axis and so negate vy and omega (of the target
action and of ``prev_action``; (vx, vy, omega) is the robot frame, y to the left, omega
counter-clockwise), and a brightness scale. Writes ``OUT/model.safetensors``,
``OUT/config.json`` and ``OUT/provenance.json`` (command, data manifests, seed, code version,
training time and the val figures of :func:`cstwm_torchrl.baselines.reactive.evaluate_policy`), and
prints the val MSE per action component beside those of the trivial baselines "repeat
prev_action" and "predict the train mean". The weights of the epoch with the lowest val MSE are
kept (early stopping). The defaults (12 epochs) train in about 2.5 minutes on one CPU thread
(13.7k rows of 64 px).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F
import tyro
from tensordict import TensorDict

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.baselines.reactive import ACTION_NAMES, ReactivePolicy, ReactivePolicyConfig, evaluate_policy
from cstwm_torchrl.data.datasets import provenance, read_rows
from cstwm_torchrl.files import write_json
from cstwm_torchrl.training import TrainingConfig, fit

KEYS = ["rgb", "prev_action", "action"]
MIRROR = torch.tensor([1.0, -1.0, -1.0])  # a horizontal image flip negates vy and omega


@dataclass(kw_only=True)
class Args(TrainingConfig):
    """The behaviour-cloned reactive baseline (recipes/train_bc.py); the training options are
    :class:`~cstwm_torchrl.training.TrainingConfig`'s."""

    epochs: int = 12


def augment(rgb: torch.Tensor, prev_action: torch.Tensor, action: torch.Tensor, generator: torch.Generator):
    """Random horizontal flip (vy and omega of both actions negated) and brightness scale in [0.7, 1.3].

    Args:
        rgb: [B, S, S, 3] uint8; prev_action, action: [B, 3] float32.

    Returns:
        (rgb, prev_action, action), the same shapes.
    """
    flip = torch.rand(len(rgb), generator=generator) < 0.5
    rgb = torch.where(flip[:, None, None, None], rgb.flip(2), rgb)
    sign = torch.where(flip[:, None], MIRROR, torch.ones(3))
    scale = 0.7 + 0.6 * torch.rand(len(rgb), 1, 1, 1, generator=generator)
    return (rgb.float() * scale).clamp(0, 255).to(torch.uint8), prev_action * sign, action * sign


def train(rows: TensorDict, val_rows: TensorDict, config: ReactivePolicyConfig, epochs: int, batch_size: int,
          lr: float, seed: int, progress: bool = True) -> tuple[ReactivePolicy, list[dict], torch.Tensor]:
    """Fit a :class:`ReactivePolicy` to logged (view, previous action) -> action rows.

    Args:
        rows, val_rows: TensorDicts [N] with ``rgb`` [N, S, S, 3] uint8, ``prev_action`` and
            ``action`` [N, 3] float32 (within ``config.robot``'s velocity box).
        config: the policy's sizes and platform.
        epochs, batch_size, lr: AdamW with a one-cycle schedule peaking at ``lr``.
        seed: initialisation, shuffling and augmentation.
        progress: show a progress bar and print the val figures of every epoch.

    Returns:
        (the policy in eval mode with the weights of the epoch of lowest val normalised MSE
        (early stopping: behaviour cloning on this little data overfits within tens of epochs),
        the val figures of :func:`evaluate_policy` after each epoch, the train mean action [3]).

    Example:
        >>> policy, history, mean = train(rows, val_rows, ReactivePolicyConfig(image_size=64), 2, 128, 2e-3, 0)
    """
    high = torch.as_tensor(config.robot.action_high)
    for name, part in (("train", rows), ("val", val_rows)):
        if part["action"].abs().gt(high + 1e-5).any() or part["prev_action"].abs().gt(high + 1e-5).any():
            raise ValueError(f"{name} actions leave the velocity box {high.tolist()} of config.robot: "
                             f"the data were logged with other platform limits")
    rgb, prev_action, action = rows["rgb"], rows["prev_action"], rows["action"]
    train_mean = action.mean(0)
    torch.manual_seed(seed)
    policy = ReactivePolicy(config)

    def batch_loss(index, generator):
        images, previous, target = augment(rgb[index], prev_action[index], action[index], generator)
        return F.mse_loss(policy.command(images, previous) / high, target / high)

    def validate():
        val = evaluate_policy(policy, val_rows["rgb"], val_rows["prev_action"], val_rows["action"], train_mean)
        return val["bc"]["normalised"], val

    def describe(val):
        return (f"val normalised MSE {val['bc']['normalised']:.4f} (prev_action {val['prev_action']['normalised']:.4f}, "
                f"train mean {val['train_mean']['normalised']:.4f})")

    history = fit(policy, len(rgb), batch_loss, validate, epochs, batch_size, lr, seed, "bc", progress=progress,
                  describe=describe)
    return policy, history, train_mean


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)

    # the logged action: the noisy expert's command, kept within the platform's limits (so the executed one)
    rows, train_manifests = read_rows(args.train, KEYS)
    val_rows, val_manifests = read_rows(args.val, KEYS)
    image_size = rows["rgb"].shape[1]
    if val_rows["rgb"].shape[1:] != rows["rgb"].shape[1:]:
        raise ValueError(f"train views are {tuple(rows['rgb'].shape[1:])} but val views are "
                         f"{tuple(val_rows['rgb'].shape[1:])}")
    train_scenes = {m["settings"]["family"] + "/" + m["settings"]["split"] for m in train_manifests}
    print(f"[train_bc] {len(rows)} train rows ({sorted(train_scenes)}), {len(val_rows)} val rows, "
          f"{image_size} px", flush=True)

    # the data sets are logged with the default platform (make_env's RobotConfig())
    config = ReactivePolicyConfig(image_size=image_size, robot=RobotConfig())
    start = time.time()
    policy, history, train_mean = train(rows, val_rows, config, args.epochs, args.batch_size, args.lr, args.seed)
    seconds = time.time() - start

    val = min(history, key=lambda h: h["bc"]["normalised"])  # the kept epoch's figures
    record = provenance("recipes/train_bc.py", argv, args, seed=args.seed, train_seconds=round(seconds, 1),
                        train_data=train_manifests, val_data=val_manifests, train_rows=len(rows),
                        train_mean_action=[round(float(v), 4) for v in train_mean], best_epoch=val["epoch"], val=val,
                        history=history)
    policy.save(args.out, extra={"target": "logged action (noisy expert, kept valid)", "val": val})
    write_json(args.out / "provenance.json", record)
    print("val MSE     " + "  ".join(f"{name:>8}" for name in (*ACTION_NAMES, "normalised")))
    for method in ("bc", "prev_action", "train_mean"):
        print(f"{method:<11} " + "  ".join(f"{val[method][name]:8.4f}" for name in (*ACTION_NAMES, "normalised")))
    print(json.dumps({"train_seconds": round(seconds, 1)}))
    return record


if __name__ == "__main__":
    main()
