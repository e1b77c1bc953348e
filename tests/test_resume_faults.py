"""Killed with SIGKILL at a random point, then run again: a training run and an intervention bank end as
an uninterrupted run does, tensor for tensor (issue 21); resumes with other settings, a second writer
and damaged files are refused, naming what differs."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from cstwm_torchrl.files import WriterBusyError, WriterLock, load_tensors, read_json, write_json

ROOT = Path(__file__).resolve().parents[1]
# one thread and no GPU: every run adds its floats in the same order, so "the same weights" means bit for bit
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "",
             "PYTHONPATH": str(ROOT)}
LAST_TENSORS = ("model", "ema", "optimizer", "rng")


def as_json(value) -> str:
    """``value`` as JSON text: compares figures that are NaN (an AUROC of one class) as equal, as == does not."""
    return json.dumps(value, sort_keys=True)


@pytest.fixture(scope="module")
def wm_data(tiny_data, tmp_path_factory):
    """The tiny data set with latents "tiny" [4, 8, 8] of a randomly initialised 32 px codec (any fixed
    latents will do: the runs compared train on the same ones)."""
    from cstwm_torchrl.data.datasets import write_latents
    from cstwm_torchrl.world_model.codec import CodecConfig, LatentCodec

    root = tmp_path_factory.mktemp("wm_data")
    torch.manual_seed(0)
    codec = LatentCodec(CodecConfig(image_size=32)).eval()
    for split in ("train", "val"):
        shutil.copytree(tiny_data / split, root / split, ignore=shutil.ignore_patterns(".writer.lock"))
        write_latents(root / split, codec, "tiny", progress=False)
    return root


def wm_argv(data: Path, out: Path, steps: int = 40, *extra: str) -> list[str]:
    """A tiny transition (8x8 latents, 2 layers of 32) validated and saved every 4 steps; the heads join at step 8."""
    return ["--preset", "cpu", "--variant", "full", "--latents", "tiny", "--train", str(data / "train"),
            "--val", str(data / "val"), "--set", "latent_size=8", "--set", "hidden=32", "--set", "depth=2",
            "--set", "heads=2", "--set", "ffn=64", "--batch-size", "4", "--warmup-steps", "8", "--val-every", "4",
            "--val-starts", "2", "--sampling-steps", "2", "--steps", str(steps), *extra, "--out", str(out)]


def _spawn(argv: list[str], log: Path) -> subprocess.Popen:
    stream = open(log, "w")
    process = subprocess.Popen(argv, cwd=ROOT, env=CHILD_ENV, stdout=stream, stderr=subprocess.STDOUT)
    stream.close()
    return process


def _finish(process: subprocess.Popen, log: Path, timeout: float = 300) -> str:
    rc = process.wait(timeout=timeout)
    text = log.read_text()
    assert rc == 0, f"{process.args} failed ({rc}):\n{text[-3000:]}"
    return text


def _saved_step(last: Path) -> int:
    try:
        return read_json(last / "state.json")["step"]
    except (FileNotFoundError, ValueError, KeyError):  # not written yet
        return 0


def _assert_same_tensors(ours: dict, theirs: dict, where: str) -> None:
    assert set(ours) == set(theirs), where
    for key in ours:
        assert ours[key].dtype == theirs[key].dtype and torch.equal(ours[key], theirs[key]), f"{where}: {key}"


def test_train_world_model_killed_at_a_random_point_resumes_to_the_same_weights(tmp_path, wm_data):
    script = [sys.executable, str(ROOT / "recipes" / "train_world_model.py")]
    killed_out, reference_out = tmp_path / "killed", tmp_path / "reference"
    # the uninterrupted run, beside the one that is killed
    reference = _spawn(script + wm_argv(wm_data, reference_out), tmp_path / "reference.log")
    chance = random.Random()
    target, delay = chance.randrange(4, 36, 4), chance.uniform(0.0, 0.08)  # after a save, maybe mid-step or mid-save
    where = f"killed after last/ reached step {target}, + {delay:.3f} s"
    run = _spawn(script + wm_argv(wm_data, killed_out), tmp_path / "killed.log")
    deadline = time.time() + 300
    while _saved_step(killed_out / "last") < target:
        assert run.poll() is None, f"the run ended before it was killed:\n{(tmp_path / 'killed.log').read_text()[-3000:]}"
        assert time.time() < deadline, "no last/ in time"
        time.sleep(0.002)
    time.sleep(delay)
    assert run.poll() is None and not (killed_out / "provenance.json").exists(), f"finished before the kill ({where})"
    run.send_signal(signal.SIGKILL)
    run.wait()
    assert _saved_step(killed_out / "last") < 40, where

    log = _finish(_spawn(script + wm_argv(wm_data, killed_out), tmp_path / "resumed.log"), tmp_path / "resumed.log")
    assert "resumed from" in log, where
    _finish(reference, tmp_path / "reference.log")

    for name in LAST_TENSORS:
        _assert_same_tensors(load_tensors(killed_out / "last" / f"{name}.safetensors"),
                             load_tensors(reference_out / "last" / f"{name}.safetensors"), f"{where}: last/{name}")
    _assert_same_tensors(load_tensors(killed_out / "best" / "model.safetensors"),
                         load_tensors(reference_out / "best" / "model.safetensors"), f"{where}: best")
    ours, theirs = read_json(killed_out / "last" / "state.json"), read_json(reference_out / "last" / "state.json")
    assert as_json({**ours, "seconds": 0}) == as_json({**theirs, "seconds": 0}), where  # step, history, optimizer, ...
    assert as_json(read_json(killed_out / "best" / "config.json")) == as_json(read_json(reference_out / "best" / "config.json"))
    assert as_json(read_json(killed_out / "provenance.json")["history"]) == as_json(
        read_json(reference_out / "provenance.json")["history"]), where
    assert not list(killed_out.glob(".*.tmp")), where                    # the killed save's temporary directory is gone


def test_train_world_model_refuses_other_settings_a_second_writer_and_a_damaged_last(tmp_path, wm_data, recipe):
    train = recipe("train_world_model").main
    out = tmp_path / "run"
    first = train(wm_argv(wm_data, out, 4))
    assert [h["step"] for h in first["history"]] == [4]
    assert read_json(out / "run.json")["settings"]["steps"] == 4 and (out / "last" / "digests.json").is_file()
    # the same command again: the finished run is resumed, nothing is trained again
    assert as_json(train(wm_argv(wm_data, out, 4))["history"]) == as_json(first["history"])
    # other settings: refused, each named (old -> new); settings that give the same config in another order are not
    with pytest.raises(ValueError, match=r"lr: 0\.0003 -> 0\.001.*set\.depth: 2 -> 3.*transition\.depth: 2 -> 3"):
        train(wm_argv(wm_data, out, 4, "--lr", "1e-3", "--set", "depth=3"))
    with pytest.raises(ValueError, match=r"steps: 4 -> 8"):
        train(wm_argv(wm_data, out, 8))
    with pytest.raises(ValueError, match=r"seed: 0 -> 1"):
        train(wm_argv(wm_data, out, 4, "--seed", "1"))
    # a run recorded before a setting existed: resumed while the setting is at its default (what the run did),
    # refused when it is set otherwise
    record = read_json(out / "run.json")
    del record["settings"]["teacher_steps"], record["settings"]["transition"]["timestep_spacing"]
    write_json(out / "run.json", record)
    assert as_json(train(wm_argv(wm_data, out, 4))["history"]) == as_json(first["history"])
    with pytest.raises(ValueError, match=r"transition\.timestep_spacing: \"leading\" -> \"trailing\""):
        train(wm_argv(wm_data, out, 4, "--set", 'timestep_spacing="trailing"'))
    # one writer per run directory
    with WriterLock(out, "test"), pytest.raises(WriterBusyError, match="training run"):
        train(wm_argv(wm_data, out, 4))
    # a damaged last/ is refused, naming the file, never trusted
    weights = out / "last" / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"model\.safetensors differs from its digest"):
        train(wm_argv(wm_data, out, 4))
    # a run directory of the older format (a pickled last/state.pt, no run.json): refused, not read
    old = tmp_path / "old"
    (old / "last").mkdir(parents=True)
    (old / "last" / "state.pt").write_bytes(b"not read")
    with pytest.raises(ValueError, match="no run.json"):
        train(wm_argv(wm_data, old, 4))


BANK_CHILD = """
import sys
from cstwm_torchrl.data.detectors import load_detector
from cstwm_torchrl.diagnostics.interventions import InterventionConfig, collect_interventions
from cstwm_torchrl.world_model.codec import SHIPPED_CODEC, LatentCodec

config = InterventionConfig(family="hall", episodes=1, states_per_episode=3, first_step=2, stride=3, horizon=5)
collect_interventions(sys.argv[1], config, load_detector("learned"), LatentCodec.load(SHIPPED_CODEC), progress=False,
                      made_with={"test": 1})
"""


@pytest.mark.slow
def test_intervention_bank_killed_at_a_random_point_resumes_to_the_same_bank(tmp_path):
    from cstwm_torchrl.diagnostics.interventions import load_interventions

    child = [sys.executable, "-c", BANK_CHILD]
    killed_out, reference_out = tmp_path / "killed", tmp_path / "reference"
    reference = _spawn(child + [str(reference_out)], tmp_path / "reference.log")
    delay = random.Random().uniform(0.0, 3.0)  # a state takes seconds: mid-simulation, mid-encoding or mid-write
    where = f"killed {delay:.2f} s after the first state file"
    run = _spawn(child + [str(killed_out)], tmp_path / "killed.log")
    deadline = time.time() + 300
    while not (killed_out / "state_0000.safetensors").exists():
        assert run.poll() is None, f"the collection ended before it was killed:\n{(tmp_path / 'killed.log').read_text()[-3000:]}"
        assert time.time() < deadline, "no state file in time"
        time.sleep(0.01)
    time.sleep(delay)
    done = sorted(p.name for p in killed_out.glob("state_*.safetensors"))
    assert run.poll() is None and len(done) < 3, f"finished before the kill ({where})"
    run.send_signal(signal.SIGKILL)
    run.wait()

    _finish(_spawn(child + [str(killed_out)], tmp_path / "resumed.log"), tmp_path / "resumed.log")
    _finish(reference, tmp_path / "reference.log")
    assert as_json(read_json(killed_out / "config.json")) == as_json(read_json(reference_out / "config.json"))
    _assert_same_tensors(load_interventions(killed_out), load_interventions(reference_out), where)
    assert not list(killed_out.glob(".*.tmp")), where
