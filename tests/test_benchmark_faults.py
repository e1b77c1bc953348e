"""A benchmark directory under faults: one writer per cell, a killed run resumes to the records of an
uninterrupted one, a damaged record names its path."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cstwm_torchrl.evaluation import BenchmarkConfig, run_benchmark
from cstwm_torchrl.evaluation.records import cell_dir, load_records
from cstwm_torchrl.files import WriterBusyError

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "benchmark.py"
# fields of a record that measure the run rather than the episode
RUN_FIELDS = ("wall_s",)


def _config(method, episodes=1):
    return BenchmarkConfig(methods=[method], protocols=["standard"], families=["hall"], split="val",
                           episodes=episodes, max_steps=10, videos=0)


def test_a_cell_another_process_runs_is_refused_before_anything_runs_and_other_methods_share_the_directory(
        tmp_path, lock_holder):
    out = tmp_path / "bench"
    with lock_holder(cell_dir(out, "random", "hall", "val", "standard"), "benchmark cell") as holder:
        with pytest.raises(WriterBusyError, match=f"hall-val-standard.*pid {holder.pid}"):
            run_benchmark(BenchmarkConfig(methods=["expert", "random"], protocols=["standard"], families=["hall"],
                                          split="val", episodes=1, max_steps=10, videos=0), out, progress=False)
        assert not list(out.glob("episodes/*/*/seed_*.json"))  # refused before it ran any cell
        assert run_benchmark(_config("expert"), out, progress=False)["ran"] == 1  # another method: runs beside it
    assert run_benchmark(_config("random"), out, progress=False)["ran"] == 1  # the killed holder freed the cell


def test_a_damaged_record_names_its_path(tmp_path):
    out = tmp_path / "bench"
    run_benchmark(_config("random"), out, progress=False)
    record = next(out.glob("episodes/*/*/seed_*.json"))
    record.write_text(record.read_text()[:40])
    with pytest.raises(ValueError, match=f"{record} is truncated or not JSON"):
        load_records(out)


def _records(out):
    return {(r["label"], r["protocol"], r["seed"]): {k: v for k, v in r.items() if k not in RUN_FIELDS}
            for r in load_records(out)}


@pytest.mark.slow
def test_a_killed_benchmark_resumes_to_the_records_of_an_uninterrupted_one(tmp_path):
    """SIGKILL the recipe after a random number of finished episodes plus a random delay, rerun the same
    command, and compare every record (but its wall time) with an uninterrupted run's."""
    draw = random.Random(time.time_ns())
    finished, delay = draw.randint(1, 3), draw.uniform(0.0, 1.0)
    where = f"killed {delay:.2f} s after episode {finished}"

    def argv(out):
        return [sys.executable, str(RECIPE), "--preset", "quick", "--methods", "pid", "random", "--episodes", "2",
                "--videos", "1", "--no-plots", "--out", str(out)]

    process = subprocess.Popen(argv(tmp_path / "killed"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.time() + 300
    while (time.time() < deadline and process.poll() is None
           and len(list((tmp_path / "killed").glob("episodes/*/*/seed_*.json"))) < finished):
        time.sleep(0.05)
    time.sleep(delay)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    subprocess.run(argv(tmp_path / "killed"), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=600)
    subprocess.run(argv(tmp_path / "reference"), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                   timeout=600)
    ours, theirs = _records(tmp_path / "killed"), _records(tmp_path / "reference")
    assert len(ours) == 8 and ours.keys() == theirs.keys(), where
    for key in ours:
        assert ours[key] == theirs[key], f"{key} ({where})"
    import cv2

    def frames(out):  # every video under its final name is whole (a killed writer leaves only a .tmp file)
        return {p.relative_to(out).as_posix(): int(cv2.VideoCapture(str(p)).get(cv2.CAP_PROP_FRAME_COUNT))
                for p in out.glob("videos/*/*/*.mp4")}

    assert frames(tmp_path / "killed") == frames(tmp_path / "reference"), where
    assert json.loads((tmp_path / "killed" / "report.json").read_text())["summary"].keys() == {"pid", "random"}
