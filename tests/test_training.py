"""The shared supervised loop: it fits, it keeps the best (or last) epoch's weights, it rejects bad settings."""

import pytest
import torch
from torch import nn

from cstwm_torchrl.training import fit


def _problem():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(256, 2, generator=g)
    y = x @ torch.tensor([[2.0], [-1.0]]) + 0.5
    return x, y


@pytest.mark.parametrize("keep", ["best", "last"])
def test_fit_learns_and_keeps_the_chosen_epoch(keep):
    x, y = _problem()
    torch.manual_seed(0)
    model = nn.Linear(2, 1)
    scores, snapshots = iter([3.0, 1.0, 2.0, 4.0]), []

    def validate():
        snapshots.append(model.weight.detach().clone())
        return next(scores), {"mse": float(((model(x) - y) ** 2).mean())}

    history = fit(model, len(x), lambda index, g: ((model(x[index]) - y[index]) ** 2).mean(), validate,
                  epochs=4, batch_size=8, lr=0.1, seed=0, desc="test", keep=keep, progress=False)
    assert [h["epoch"] for h in history] == [0, 1, 2, 3] and history[-1]["mse"] < 0.1 * history[0]["mse"]
    expected = snapshots[1] if keep == "best" else snapshots[3]  # epoch 1 had the lowest score
    assert torch.equal(model.weight, expected) and not model.training


def test_fit_rejects_bad_settings():
    model = nn.Linear(1, 1)
    with pytest.raises(ValueError, match="epochs"):
        fit(model, 10, None, None, epochs=0, batch_size=4, lr=1e-3, seed=0, desc="x")
    with pytest.raises(ValueError, match="keep"):
        fit(model, 10, None, None, epochs=1, batch_size=4, lr=1e-3, seed=0, desc="x", keep="median")


def test_every_seed_option_must_be_a_non_negative_integer(tmp_path):
    from cstwm_torchrl.data.datasets import CollectionConfig
    from cstwm_torchrl.diagnostics.interventions import InterventionConfig
    from cstwm_torchrl.evaluation import BenchmarkConfig
    from cstwm_torchrl.training import TrainingConfig

    for make, match in [(lambda: TrainingConfig(train=[tmp_path], val=[tmp_path], out=tmp_path, seed=-1), "--seed"),
                        (lambda: CollectionConfig(seed_start=-2), "seed_start"),
                        (lambda: InterventionConfig(seed=-1), "InterventionConfig.seed"),
                        (lambda: InterventionConfig(seed_start=1.5), "InterventionConfig.seed_start"),
                        (lambda: BenchmarkConfig(planner_seed=-1), "planner_seed"),
                        (lambda: BenchmarkConfig(seed_start=-1), "seed_start")]:
        with pytest.raises(ValueError, match=f"{match} must be an integer >= 0"):
            make()
