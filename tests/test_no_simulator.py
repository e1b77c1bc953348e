"""The model and the planner without the simulator (a GPU node that only plans or trains): with ManiSkill and SAPIEN
not importable, the package imports, the prepared GPU benchmark runs its reduced shapes (a planning step and a
training step), and asking for the task says what is missing."""

import json
import re
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
WITHOUT_SIMULATOR = "import sys\nfor name in ('mani_skill', 'sapien'):\n    sys.modules[name] = None  # as if not installed\n"


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", WITHOUT_SIMULATOR + code], cwd=REPO, capture_output=True, text=True,
                          timeout=600)


def test_the_gpu_benchmark_runs_its_reduced_shapes_without_the_simulator(tmp_path):
    out = tmp_path / "bench_gpu.json"
    done = run("import runpy\n"
               f"sys.argv = ['bench_gpu.py', '--reduced', '--compile-mode', 'none', '--repeats', '1', "
               f"'--batch-size', '4', '--train-steps', '1', '--out', {str(out)!r}]\n"
               "runpy.run_path('benchmarks/bench_gpu.py', run_name='__main__')\n"
               "assert not any(m.startswith(('mani_skill', 'sapien')) for m in sys.modules if sys.modules[m])\n")
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["preset"] == "reduced"
    step = report["results"]["reduced"]
    assert step["denoising_passes"] == 4 and step["step_s"] > 0
    assert report["results"]["training"]["samples_per_s"] > 0


def test_the_task_names_the_missing_simulator():
    done = run("import cstwm_envs\n"
               "assert cstwm_envs.TaskConfig(scene_family='hall').scene_family == 'hall'\n"
               "try:\n    cstwm_envs.TrackingEnv\nexcept ImportError as e:\n    print(e)\n")
    assert done.returncode == 0, done.stderr[-3000:]
    assert re.search(r"needs the simulator \((mani_skill|sapien) is not installed\)", done.stdout), done.stdout
