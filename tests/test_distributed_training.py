"""Data-parallel training under torchrun: two CPU processes (gloo) train the weights one process does."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cstwm_torchrl.files import load_tensors

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow  # two torchrun processes: over a minute on 2 cores
def test_two_processes_train_the_weights_of_one_and_resume_alike(tmp_path, recipe, tiny_data, lock_holder):
    recipe("train_vae").main(["--train", str(tiny_data / "train"), "--val", str(tiny_data / "val"), "--steps", "2",
                              "--batch-size", "4", "--out", str(tmp_path / "vae_tiny")])
    recipe("encode_latents").main(["--codec", str(tmp_path / "vae_tiny"), "--data", str(tiny_data / "train"),
                                   str(tiny_data / "val"), "--force"])
    # 4 steps, the heads joining after the first (unused parameters in the warm start), validation every 2
    common = ["--preset", "cpu", "--variant", "full", "--latents", "vae_tiny", "--train", str(tiny_data / "train"),
              "--val", str(tiny_data / "val"), "--set", "latent_size=8", "--set", "hidden=32", "--set", "depth=2",
              "--set", "heads=2", "--set", "ffn=64", "--batch-size", "8", "--warmup-steps", "1", "--val-every", "2",
              "--val-starts", "2", "--sampling-steps", "2"]
    one = recipe("train_world_model").main(common + ["--steps", "4", "--out", str(tmp_path / "one")])

    def torchrun(steps: int, out: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                               str(REPO / "recipes" / "train_world_model.py"), *common, "--steps", str(steps),
                               "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=300,
                              env={**os.environ, "OMP_NUM_THREADS": "1"})

    def weights(out: Path) -> dict:
        return load_tensors(out / "last" / "model.safetensors")

    done = torchrun(4, tmp_path / "two")
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    reference, parallel = weights(tmp_path / "one"), weights(tmp_path / "two")
    assert reference.keys() == parallel.keys()
    # the averaged gradient of two halves is the whole batch's. Float tolerance: Adam scales a gradient that is
    # float noise (an attention key bias, which softmax ignores) to a full step, so those may differ by ~1e-5;
    # the weights themselves moved by ~1e-3 (4 steps at lr 3e-4)
    for name in reference:
        torch.testing.assert_close(parallel[name], reference[name], rtol=1e-4, atol=5e-5, msg=lambda m: f"{name}: {m}")
    two = json.loads((tmp_path / "two" / "provenance.json").read_text())
    assert [h["step"] for h in two["history"]] == [h["step"] for h in one["history"]] == [2, 4]
    files = lambda out: sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())  # noqa: E731
    assert files(tmp_path / "two") == files(tmp_path / "one")   # one writer (rank 0), the same run directory
    # the same command again: every rank resumes from last at step 4 and nothing is redone
    again = torchrun(4, tmp_path / "two")
    assert again.returncode == 0 and again.stdout.count("resumed from") == 2, again.stdout[-3000:]
    assert all(torch.equal(weights(tmp_path / "two")[k], parallel[k]) for k in parallel)
    # another budget is refused by rank 0's settings check, and every rank stops (no rank waits forever)
    refused = torchrun(6, tmp_path / "two")
    assert refused.returncode != 0 and "steps: 4 -> 6" in refused.stdout + refused.stderr
    # and while another process writes the run, every rank stops too
    with lock_holder(tmp_path / "two", "training run"):
        busy = torchrun(4, tmp_path / "two")
    assert busy.returncode != 0 and "is being written by another process" in busy.stdout + busy.stderr
