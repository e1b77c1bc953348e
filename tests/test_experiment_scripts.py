"""The experiment scripts' shared preamble (recipes/experiments/common.sh) and that every script uses it."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "recipes" / "experiments"
SCRIPTS = sorted(p for p in EXPERIMENTS.glob("*.sh") if p.name != "common.sh")


def _bash(script: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "-c", script], cwd=cwd, env={"PATH": "/usr/bin:/bin", **env},
                          capture_output=True, text=True, timeout=30)


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_every_script_parses_and_sources_the_preamble_before_its_first_command(script):
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    commands = [line for line in script.read_text().splitlines() if line.strip() and not line.lstrip().startswith("#")]
    assert commands[0].startswith('source "$(dirname "${BASH_SOURCE[0]}")/common.sh"'), commands[0]


def test_the_preamble_moves_to_the_root_keeps_words_unglobbed_and_stops_at_a_failure(tmp_path):
    (tmp_path / "a_file").write_text("")
    run = _bash(f'source "{EXPERIMENTS}/common.sh"; pwd; echo "$PY"; echo *; false; echo unreachable', tmp_path)
    assert run.returncode != 0
    assert run.stdout.split("\n")[:3] == [str(ROOT), ".venv/bin/python", "*"]
    assert "unreachable" not in run.stdout


def test_the_preamble_keeps_an_interpreter_given_from_the_environment(tmp_path):
    run = _bash(f'source "{EXPERIMENTS}/common.sh"; echo "$PY"', tmp_path, PY="/opt/python")
    assert run.stdout.strip() == "/opt/python"
