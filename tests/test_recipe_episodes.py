"""The episode recipe end to end on a tiny run: metrics JSON, table and an mp4 that reads back."""

import json
import runpy
import sys
from pathlib import Path

import cv2

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "run_episodes.py"


def test_run_episodes_writes_results(tmp_path, monkeypatch):
    out = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["run_episodes.py", "--method", "pid", "--family", "hall", "--split", "test",
                                      "--episodes", "2", "--videos", "1", "--max-steps", "12", "--out", str(out)])
    runpy.run_path(str(RECIPE), run_name="__main__")
    episodes = json.loads((out / "episodes.json").read_text())["episodes"]
    assert [e["seed"] for e in episodes] == [0, 1]
    assert all(e["scene_seed"] in range(2000, 2020) for e in episodes)
    assert all(len(e["log"]["distance"]) == e["metrics"]["length"] for e in episodes)
    summary = json.loads((out / "summary.json").read_text())["summary"]
    assert summary["TR"]["count"] == 2 and summary["TR"]["lo"] <= summary["TR"]["mean"] <= summary["TR"]["hi"]
    assert "| TR" in (out / "summary.md").read_text() or "TR" in (out / "summary.md").read_text()
    video = cv2.VideoCapture(str(out / "videos" / "seed_0000.mp4"))
    frames = int(video.get(cv2.CAP_PROP_FRAME_COUNT))
    assert frames == episodes[0]["metrics"]["length"] + 1
    assert not (out / "videos" / "seed_0001.mp4").exists()
