"""benchmarks/bench_training.py: the recipe's training step on a batch of the data's shapes, eager and compiled."""
import json

import pytest
import torch


def test_the_benchmarked_step_is_the_recipes_step_after_the_warm_start(bench):
    module = bench("bench_training")
    config = module.TransitionConfig.preset("cpu", variant="full")  # with the distance head
    model = module.DiffusionTransition(module.CausalTransition(config))
    generator = torch.Generator().manual_seed(0)
    batch = module.synthetic_batch(config, 4, generator)
    noise, timestep = model.draw_noise(4, generator)
    step = module.Stepper(model, compiled=False)
    before = [p.detach().clone() for p in step.model.parameters()]
    losses = step(batch, noise, timestep)
    # the heads train (past the warm start), the step's own copy moves, the benchmarked model does not
    assert all(torch.isfinite(v) for v in losses.values()) and losses["evidence"] > 0 and losses["distance"] > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, step.model.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters()))


@pytest.mark.slow  # torch.compile of a forward and backward: about a minute
def test_the_training_benchmark_writes_its_ratios(bench, tmp_path):
    out = tmp_path / "bench_training.json"
    bench("bench_training").main(["--variants", "nwm", "--repeats", "1", "--steps", "1", "--out", str(out)])
    [result] = json.loads(out.read_text())["variants"]
    assert result["compile_speedup"] > 0 and result["loss_difference"] < 1e-4
