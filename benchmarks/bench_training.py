"""Training-step benchmark: one optimisation step of the world model, eager against ``torch.compile``.

For each transition variant (default ``full``, ``no_mask`` and ``nwm`` of the ``cpu`` preset), at the
recipe's batch, in one run: a whole step of ``recipes/train_world_model.py`` after its warm start (the
diffusion loss and both heads' losses, backward, gradient clipping, AdamW), on a synthetic batch of the
data's shapes (timings do not depend on the values):

* ``step_s``: the median wall time of an eager step;
* ``compiled_step_s``: the same step with the loss's forward through ``torch.compile`` (what
  ``--compile`` of the recipe does; compiled in the warm-up steps), and ``compile_speedup`` = step_s /
  compiled_step_s;
* ``loss_difference``: the largest |eager - compiled| of the losses on the same batch from the same weights
  (compiled kernels reorder float sums; they must agree to rounding, not bit for bit).

Timed round-robin (the order rotating every repeat, ``--steps`` steps per turn) and reported as medians,
because these machines are noisy; the load average is recorded before and after.

Usage::

    python benchmarks/bench_training.py [--variants full no_mask nwm] [--repeats 5] [--steps 10]
        [--out benchmarks/results/bench_training.json]
"""
from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from train_world_model import TrainingLoss  # noqa: E402  the recipe's loss module, as it trains

from cstwm_torchrl.files import write_json  # noqa: E402
from cstwm_torchrl.world_model.diffusion import DiffusionTransition  # noqa: E402
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig  # noqa: E402


def synthetic_batch(config: TransitionConfig, batch_size: int, generator: torch.Generator) -> dict:
    """A batch of one-step transitions of the data's shapes (``DiffusionTransition.loss``'s keys)."""
    c, h, w = config.latent_shape
    return {"latent": torch.randn(batch_size, c, h, w, generator=generator),
            "next_latent": torch.randn(batch_size, c, h, w, generator=generator),
            "evidence": torch.rand(batch_size, 2, generator=generator),
            "next_evidence": torch.rand(batch_size, 2, generator=generator),
            "pose": torch.randn(batch_size, 3, generator=generator),
            "action": torch.rand(batch_size, 3, generator=generator) * 2 - 1,
            "next_in_range": torch.rand(batch_size, generator=generator) < 0.5}


class Stepper:
    """One training step of the recipe (loss, backward, clipping, AdamW) on its own copy of the model."""

    def __init__(self, model: DiffusionTransition, compiled: bool):
        self.model = copy.deepcopy(model).train()
        loss = TrainingLoss(self.model)
        self.loss = torch.compile(loss) if compiled else loss
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=3e-4, weight_decay=0.0)

    def __call__(self, batch: dict, noise: torch.Tensor, timestep: torch.Tensor) -> dict:
        losses = self.loss(batch, True, noise, timestep)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.optimizer.step()
        return losses


def bench_variant(variant: str, batch_size: int, repeats: int, steps: int) -> dict:
    config = TransitionConfig.preset("cpu", variant=variant)
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(config))
    generator = torch.Generator().manual_seed(1)
    batch = synthetic_batch(config, batch_size, generator)
    noise, timestep = model.draw_noise(batch_size, generator)
    runs = {"eager": Stepper(model, False), "compiled": Stepper(model, True)}
    first = {name: run(batch, noise, timestep) for name, run in runs.items()}  # from the same weights
    difference = max(float((first["eager"][k] - first["compiled"][k]).detach().abs()) for k in first["eager"])
    for run in runs.values():  # warm-up: the compiled loss compiles (forward and backward) here
        for _ in range(2):
            run(batch, noise, timestep)
    times = {name: [] for name in runs}
    order = list(runs)
    for r in range(repeats):
        for name in order[r % 2:] + order[:r % 2]:
            start = time.perf_counter()
            for _ in range(steps):
                runs[name](batch, noise, timestep)
            times[name].append((time.perf_counter() - start) / steps)
    step_s, compiled_s = statistics.median(times["eager"]), statistics.median(times["compiled"])
    return {"variant": variant, "batch_size": batch_size, "step_s": step_s, "compiled_step_s": compiled_s,
            "compile_speedup": step_s / compiled_s, "loss_difference": difference,
            "parameters": sum(p.numel() for p in model.parameters())}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", nargs="+", default=["full", "no_mask", "nwm"])
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10, help="steps per timed turn")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/bench_training.json"))
    args = parser.parse_args(argv)
    load_before = os.getloadavg()
    results = {"threads": torch.get_num_threads(), "torch": torch.__version__, "load_before": load_before,
               "variants": [bench_variant(v, args.batch_size, args.repeats, args.steps) for v in args.variants]}
    results["load_after"] = os.getloadavg()
    write_json(args.out, results)
    for r in results["variants"]:
        print(f"{r['variant']}: eager {r['step_s'] * 1e3:.0f} ms/step, compiled {r['compiled_step_s'] * 1e3:.0f} "
              f"ms/step ({r['compile_speedup']:.2f}x), |loss difference| {r['loss_difference']:.2e}")
    return results


if __name__ == "__main__":
    main()
