"""The paper preset on a GPU: a planning step at the ``robot`` and ``paper`` budgets, and a training step, in bf16.

For each budget, on the ``paper`` transition preset with random weights (timings do not depend on them), in one
run:

* ``step_s``: median wall time of one CEM planning step (:meth:`TrackingCEMPlanner.plan`) with its passes in bf16
  (``PlannerConfig(precision="bfloat16")``: autocast inside each pass, the sampler and the reward in float32),
  eager;
* ``compiled_step_s``: the same with the transition's pass and step context through ``torch.compile``
  (``--compile-mode``, default ``reduce-overhead``: CUDA graphs), and ``compile_speedup``;
* ``training``: one AdamW step of the diffusion loss on a random batch of ``--batch-size`` pairs under bf16
  autocast: ``step_s``, ``samples_per_s`` and the peak GPU memory (``peak_memory_gib``).

The goal (issue 24): paper preset, ``robot`` budget, one planning step <= 0.35 s on one H100 (the paper: 1.4 s on
an RTX 6000 Ada). The ``paper`` budget (800 passes over 128 candidates) is timed once after its warm-up.

Usage::

    python benchmarks/bench_gpu.py --out benchmarks/results/bench_gpu.json   # a CUDA machine
    python benchmarks/bench_gpu.py --reduced --out /tmp/bench_gpu.json       # any machine: small shapes (a test)
    bash benchmarks/gpu_check.sh                                             # the prepared device check

Without CUDA and without ``--reduced`` it refuses (the paper preset on CPU takes hours). It needs neither
ManiSkill nor SAPIEN: the model and the planner import without the simulator.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_env import machine_info  # noqa: E402
from bench_planner import interleaved_medians  # noqa: E402

from cstwm_torchrl.files import write_json  # noqa: E402
from cstwm_torchrl.planning.cem import PlannerBudget, TrackingCEMPlanner  # noqa: E402
from cstwm_torchrl.planning.world_model_env import start_state  # noqa: E402
from cstwm_torchrl.world_model.diffusion import DiffusionTransition  # noqa: E402
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig  # noqa: E402

# --reduced: shapes small enough for a CPU test of the same code path
REDUCED_CONFIG = dict(latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64)
REDUCED_BUDGET = PlannerBudget(horizon=2, candidates=8, elites=2, iterations=1, sampling_steps=2)


def planning(model: DiffusionTransition, budget: PlannerBudget, device: torch.device, repeats: int,
             compile_mode: str | None) -> dict:
    """Eager and compiled planning-step times of ``model`` at ``budget`` under bf16 autocast."""
    c = model.config
    g = torch.Generator(device).manual_seed(0)
    state = start_state(torch.randn(c.latent_shape, generator=g, device=device), torch.tensor([0.8, 0.04], device=device),
                        torch.zeros(3, device=device), torch.zeros(3, device=device)).unsqueeze(0)
    eager = copy.deepcopy(model)
    eager.prepare_passes("bfloat16")  # what PlannerConfig(precision="bfloat16") does
    fns = {"step": TrackingCEMPlanner.from_world_model(eager, budget).plan}
    if compile_mode is not None:
        compiled = copy.deepcopy(model)
        compiled.prepare_passes("bfloat16", compile=True, mode=compile_mode)
        fns["compiled_step"] = TrackingCEMPlanner.from_world_model(compiled, budget).plan
    with torch.inference_mode():
        started = time.perf_counter()
        for fn in fns.values():
            fn(state)  # warm-up: compilation and CUDA graph capture happen here
            fn(state)
        warm_up_s = time.perf_counter() - started
        t = interleaved_medians({name: (lambda fn=fn: fn(state)) for name, fn in fns.items()}, repeats, device)
    out = {"budget": budget.to_dict(), "denoising_passes": budget.denoising_passes, "repeats": repeats,
           "warm_up_s": round(warm_up_s, 2), "step_s": round(t["step"], 4)}
    if "compiled_step" in t:
        out.update(compiled_step_s=round(t["compiled_step"], 4), compile_speedup=round(t["step"] / t["compiled_step"], 3))
    return out


def training(config: TransitionConfig, batch_size: int, device: torch.device, steps: int) -> dict:
    """One AdamW step of the diffusion loss (heads on) on a random batch, under bf16 autocast."""
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(config)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    shape = (batch_size, *config.latent_shape)
    batch = {"latent": torch.randn(shape, device=device), "next_latent": torch.randn(shape, device=device),
             "evidence": torch.rand(batch_size, 2, device=device), "next_evidence": torch.rand(batch_size, 2, device=device),
             "pose": torch.randn(batch_size, 3, device=device), "action": torch.rand(batch_size, 3, device=device) - 0.5,
             "next_in_range": torch.rand(batch_size, device=device) > 0.5}

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16):
            loss = model.loss(batch)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    for _ in range(2):
        step()  # warm-up (allocator, kernels)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    seconds = interleaved_medians({"train": step}, steps, device)["train"]
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None
    return {"batch_size": batch_size, "steps": steps, "step_s": round(seconds, 4),
            "samples_per_s": round(batch_size / seconds, 1), "parameters_m": round(sum(p.numel() for p in model.parameters()) / 1e6, 1),
            "peak_memory_gib": None if peak is None else round(peak, 2)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budgets", nargs="+", default=["robot", "paper"])
    p.add_argument("--repeats", type=int, default=5, help="timed planning steps per budget (the paper budget: 1)")
    p.add_argument("--batch-size", type=int, default=64, help="pairs per training step")
    p.add_argument("--train-steps", type=int, default=5)
    p.add_argument("--compile-mode", default="reduce-overhead",
                   help="torch.compile mode of the passes ('reduce-overhead': CUDA graphs); 'none': eager only")
    p.add_argument("--reduced", action="store_true", help="small shapes and budget, on any device (the CPU test)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_gpu.json")
    args = p.parse_args(argv)
    cuda = torch.cuda.is_available()
    if not (cuda or args.reduced):
        p.error("no CUDA device: the paper preset needs a GPU (run with --reduced for the small shapes)")
    device = torch.device("cuda" if cuda else "cpu")
    compile_mode = None if args.compile_mode == "none" else args.compile_mode
    config = TransitionConfig(**REDUCED_CONFIG) if args.reduced else TransitionConfig.preset("paper")
    budgets = {"reduced": REDUCED_BUDGET} if args.reduced else {b: PlannerBudget.preset(b) for b in args.budgets}
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(config).to(device).eval())
    results = {name: planning(model, budget, device, 1 if name == "paper" else args.repeats, compile_mode)
               for name, budget in budgets.items()}
    results["training"] = training(config, args.batch_size, device, args.train_steps)
    report = {"benchmark": "bench_gpu", "machine": machine_info(), "preset": "reduced" if args.reduced else "paper",
              "config": config.to_dict(), "compile_mode": args.compile_mode, "results": results}
    write_json(args.out, report)
    for name, r in results.items():
        print(name, json.dumps(r))
    return report


if __name__ == "__main__":
    main()
