"""The closed-loop benchmark: the recipe end to end, resume, configuration errors, and the report
on hand-made records with known answers; the shipped CST-WM checkpoint loads and plans."""

import json
import math
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cstwm_envs.metrics import METRIC_NAMES
from cstwm_torchrl.evaluation import (BenchmarkConfig, MethodSpec, load_episode_states, report_markdown, run_benchmark,
                                      summarise, write_report)
from cstwm_torchrl.world_model.transition import SHIPPED_WORLD_MODEL

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "benchmark.py"
# the shipped model at a quarter of the cpu budget's candidates and half its iterations: the recipe's code path,
# at a cost CI can afford (the cpu budget itself plans in tests/test_mpc.py and below)
SMOKE_PLANNER = "cst-wm@cpu,candidates=8,elites=2,iterations=1"


def test_recipe_quick_runs_two_methods_end_to_end_and_resumes(tmp_path, monkeypatch):
    out = tmp_path / "bench"
    argv = ["benchmark.py", "--preset", "quick", "--methods", SMOKE_PLANNER, "pid", "--out", str(out)]
    monkeypatch.setattr(sys, "argv", argv)
    runpy.run_path(str(RECIPE), run_name="__main__")
    records = sorted(out.glob("episodes/*/*/seed_*.json"))
    assert [p.relative_to(out / "episodes").as_posix() for p in records] == [
        f"{SMOKE_PLANNER}/hall-val-distractor_crossing/seed_0000.json",
        f"{SMOKE_PLANNER}/hall-val-standard/seed_0000.json",
        "pid/hall-val-distractor_crossing/seed_0000.json", "pid/hall-val-standard/seed_0000.json"]
    record = json.loads(records[0].read_text())
    assert record["steps"] == 20 and len(record["log"]["distance"]) == 20 and record["denoising_passes"] == 12
    assert record["threads"] == 1 and record["events"] and max(end for _, _, end in record["events"]) < 20  # in the episode
    assert record["seed"] == 0 and record["protocol"] == "distractor_crossing"
    # each record names the weights it came from, as config.json does for its label
    from cstwm_torchrl.checkpoint import checkpoint_digest

    assert record["weights"]["transition"] == checkpoint_digest(SHIPPED_WORLD_MODEL)
    assert set(record["weights"]) == {"transition", "codec", "detector"}
    assert json.loads(records[2].read_text())["weights"] == {"detector": record["weights"]["detector"]}
    assert json.loads((out / "config.json").read_text())["weights"][SMOKE_PLANNER] == record["weights"]
    # a planner's per-step inputs are saved beside its records (the diagnostics' closed-loop input)
    pairs = load_episode_states(out, SMOKE_PLANNER)
    assert len(pairs) == 2 and not list((out / "episodes" / "pid").glob("*/*.safetensors"))
    states = pairs[0][1]
    assert states["latent"].shape == (20, 4, 16, 16) and states["evidence"].shape == (20, 2)
    assert states["action"].shape == (20, 3) and states["pose"].shape == (20, 3)
    assert states["evidence_box"].shape == (20, 4) and "target_belief" not in states   # the paper's objective: no belief
    assert pairs[0][0]["steps"] == 20 and all(torch.isfinite(v).all() for v in states.values())
    # every record's trace: the path and commands (and a planner's readings) without the states file
    trace = pairs[0][0]["trace"]
    assert set(trace) == {"pose", "bearing", "clearance", "action", "evidence", "evidence_box"}
    assert len(trace["bearing"]) == 20 and len(trace["evidence_box"][0]) == 4

    def column(key, steps=slice(None)):
        return torch.tensor(trace[key][steps], dtype=torch.float64)

    torch.testing.assert_close(column("action"), states["action"].double(), atol=5e-5, rtol=0)
    torch.testing.assert_close(column("evidence"), states["evidence"].double(), atol=5e-5, rtol=0)
    # the pose after step t is the next step's start pose
    torch.testing.assert_close(column("pose", slice(-1)), states["pose"][1:].double(), atol=5e-5, rtol=0)
    pid_trace = json.loads(records[3].read_text())["trace"]
    assert set(pid_trace) == {"pose", "bearing", "clearance", "action"} and len(pid_trace["pose"]) == 20
    videos = sorted(p.relative_to(out / "videos").as_posix() for p in out.glob("videos/*/*/*.mp4"))
    assert len(videos) == 4
    import cv2

    video = cv2.VideoCapture(str(out / "videos" / SMOKE_PLANNER / "hall-val-standard" / "seed_0000.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 21  # the first view and one per step
    report = json.loads((out / "report.json").read_text())["summary"]
    assert set(report) == {SMOKE_PLANNER, "pid"}
    assert report["pid"]["cells"]["hall-val-standard"]["metrics"]["TR"]["count"] == 1
    md = (out / "report.md").read_text()
    assert "tab:main_quantitative" in md and "tab:reacquisition" in md and f"| {SMOKE_PLANNER} | 1 |" in md
    assert (out / "bars_TR.png").exists()

    # resume: nothing is rerun (the records keep their bytes), and one more episode per cell runs alone
    before = {p: p.read_bytes() for p in records}
    config = BenchmarkConfig(methods=["pid"], protocols=["standard"], families=["hall"], split="val", episodes=2,
                             max_steps=20, videos=0)
    assert run_benchmark(config, out, progress=False)["ran"] == 1
    assert all(p.read_bytes() == b for p, b in before.items())
    assert (out / "episodes" / "pid" / "hall-val-standard" / "seed_0001.json").exists()
    assert run_benchmark(config, out, progress=False) == {"ran": 0, "skipped": 2, "seconds": pytest.approx(0, abs=5)}
    # a directory holds one benchmark: other fixed settings, or a label reused for another checkpoint, raise
    with pytest.raises(ValueError, match="max_steps"):
        run_benchmark(BenchmarkConfig(methods=["pid"], protocols=["standard"], families=["hall"], split="val",
                                      episodes=1, max_steps=21), out)
    with pytest.raises(ValueError, match="another checkpoint or budget"):
        run_benchmark(BenchmarkConfig(methods=[SMOKE_PLANNER.replace("@", f"={tmp_path}@")], protocols=["standard"],
                                      families=["hall"], split="val", episodes=1, max_steps=20), out)


def test_method_specs_and_config_validate():
    assert MethodSpec.parse("nwm=runs/cpu_nwm/best@robot") == MethodSpec("nwm", "runs/cpu_nwm/best", "robot")
    assert MethodSpec.parse("cst-wm@robot").label == "cst-wm@robot" and MethodSpec.parse("cst-wm").denoising_passes == 24
    assert MethodSpec.parse("pid").denoising_passes == 0 and str(MethodSpec.parse("a=b@fast")) == "a=b@fast"
    with pytest.raises(ValueError, match="unknown method"):
        MethodSpec.parse("trackvla")
    with pytest.raises(ValueError, match="built-in method without a checkpoint"):
        MethodSpec.parse("pid=runs/x")
    with pytest.raises(ValueError, match="does not plan"):
        MethodSpec.parse("pid@robot")
    with pytest.raises(ValueError, match="unknown planner budget"):
        MethodSpec.parse("cst-wm@huge")
    with_head = MethodSpec.parse("lh=runs/cpu_full/best+runs/latent_head@robot")
    assert with_head == MethodSpec("lh", "runs/cpu_full/best", "robot", "runs/latent_head")
    assert str(with_head) == "lh=runs/cpu_full/best+runs/latent_head@robot" and with_head.label == "lh@robot"
    for text in ("cst-wm=runs/cpu_full/best+runs/latent_head", "lh+runs/latent_head"):
        with pytest.raises(ValueError, match="name of its own"):  # would mix with the head read-out's records
            MethodSpec.parse(text)
    with pytest.raises(ValueError, match="latent-head directory"):
        MethodSpec.parse("lh=runs/cpu_full/best+")
    with pytest.raises(ValueError, match="distinct labels"):
        BenchmarkConfig(methods=["pid", "pid"])
    with pytest.raises(ValueError, match="protocols"):
        BenchmarkConfig(protocols=["standard", "hide_and_seek"])
    with pytest.raises(ValueError, match="episodes"):
        BenchmarkConfig(episodes=0)


def _record(label, family, protocol, seed, passes=0, name=None, budget="cpu", training_seed=None, **values):
    """A record as the runner writes it, of method ``label`` (its MethodSpec fields: ``name``, default the
    label, ``budget`` and ``training_seed``)."""
    m = {k: math.nan for k in METRIC_NAMES}
    m.update(values)
    spec = {"name": name or label, "checkpoint": None, "budget": budget, "latent_head": None, "seed": training_seed,
            "objective": "paper"}
    return {"label": label, "method": label, "method_spec": spec, "family": family, "split": "test",
            "protocol": protocol, "seed": seed, "denoising_passes": passes, "steps": 10, "wall_s": 2.0,
            "terminated_by": "step_limit", "metrics": m}


def test_cstwm_paired_compares_two_directories_method_by_method(tmp_path, capsys):
    """``cstwm paired``: each method both directories ran, changed minus reference on common episodes, after
    the settings that differ (a method only one directory ran is left out)."""
    from cstwm_torchrl.cli import main
    from cstwm_torchrl.evaluation.records import episode_path
    from cstwm_torchrl.files import read_json, write_json

    config = {"methods": ["a", "pid"], "split": "test", "num_distractors": 2, "weights": {}, "videos": 1}
    runs = {"with": ([0.2, 0.1, 0.4], [0.1, 0.1]), "without": ([0.6, 0.5, 0.4], [0.1, 0.2, 0.9])}
    for run, (a_tr, pid_tr) in runs.items():
        out = tmp_path / run
        write_json(out / "config.json", dict(config, num_distractors=2 if run == "with" else 0,
                                             videos=0 if run == "without" else 1))
        for label, trs in (("a", a_tr), ("pid", pid_tr)):
            for seed, tr in enumerate(trs):
                write_json(episode_path(out, label, "hall", "test", "standard", seed),
                           _record(label, "hall", "standard", seed, TR=tr, F=tr))
    write_json(episode_path(tmp_path / "without", "bc", "hall", "test", "standard", 0),
               _record("bc", "hall", "standard", 0, TR=1.0, F=1.0))  # only in one directory
    for run, tr in (("with", 0.5), ("without", 0.3)):  # pid on a second protocol: a row per protocol too
        write_json(episode_path(tmp_path / run, "pid", "hall", "test", "long_occlusion", 0),
                   _record("pid", "hall", "long_occlusion", 0, TR=tr, F=tr))
    assert main(["paired", str(tmp_path / "without"), str(tmp_path / "with"), "--out", str(tmp_path / "p.md")]) == 0
    printed = capsys.readouterr().out
    assert "Settings that differ (reference -> changed): num_distractors: 2 -> 0." in printed  # videos ignored
    assert "| a | 3 | 0.27 [" in printed and "(n=3; 2 / 0)" in printed  # +0.4, +0.4, 0.0
    assert "| pid, standard | 2 | 0.05 [" in printed and "| bc |" not in printed  # pid's seed 2 is in one run only
    assert "| pid | 3 | -0.03 [" in printed and "| pid, long_occlusion | 1 | -0.20 [" in printed
    assert "| a, standard |" not in printed  # a method of one protocol has no per-protocol rows
    numbers = read_json(tmp_path / "p.json")
    assert numbers["paired"]["a"]["metrics"]["TR"]["mean"] == pytest.approx(0.8 / 3)
    assert (tmp_path / "p.md").read_text() == printed[:-1]  # the printed table, as written
    # --pair: one method of the changed run against another of the reference (a student against its teacher)
    assert main(["paired", str(tmp_path / "without"), str(tmp_path / "with"), "--pair", "a=pid"]) == 0
    printed = capsys.readouterr().out
    assert "| a vs pid | 2 | 0.45 [" in printed and "the paired method in" in printed  # 0.6 - 0.1, 0.5 - 0.1
    assert "| a |" not in printed and "| pid |" not in printed
    for pair, message in (("bc=pid", "with has no episodes of"), ("a", "takes CHANGED_LABEL=REFERENCE_LABEL")):
        with pytest.raises(SystemExit, match=message):
            main(["paired", str(tmp_path / "with"), str(tmp_path / "with"), "--pair", pair])
    # labels that hold '=' (an objective's fields): split where both sides are labels of the directories
    for label, tr in (("s:tracking,pursuit_weight=1", 0.7), ("s:tracking", 0.4)):
        write_json(episode_path(tmp_path / "with", label, "hall", "test", "standard", 0),
                   _record(label, "hall", "standard", 0, TR=tr, F=tr))
    assert main(["paired", str(tmp_path / "with"), str(tmp_path / "with"),
                 "--pair", "s:tracking,pursuit_weight=1=s:tracking"]) == 0
    assert "| s:tracking,pursuit_weight=1 vs s:tracking | 1 | 0.30 [" in capsys.readouterr().out


def test_summary_and_tables_on_hand_made_records():
    records = [_record("a", "hall", "standard", s, passes=24, F=f, TR=f, DRS=1.0, CR_any=0.0)
               for s, f in enumerate([0.2, 0.4, 0.6])]
    records += [_record("a", "hall", "long_occlusion", 0, passes=24, F=0.0, DRS=0.0, CR_any=1.0, **{"Re-acq": 1.0, "TTR": 4.0}),
                _record("a", "hall", "long_occlusion", 1, passes=24, F=0.0, DRS=0.0, CR_any=1.0, **{"Re-acq": 0.0}),
                _record("a", "hall", "long_occlusion", 2, passes=24, F=0.0, DRS=0.0, CR_any=1.0)]  # no loss event
    records += [_record("b", "hall", "standard", 0, F=1.0, TR=1.0, DRS=1.0, CR_any=0.0)]
    summary = summarise(records, n_resamples=200)
    cell = summary["a"]["cells"]["hall-test-standard"]
    assert cell["episodes"] == 3 and cell["seeds"] == [0, 1, 2] and cell["wall_s_per_step"] == pytest.approx(0.2)
    assert cell["metrics"]["F"]["mean"] == pytest.approx(0.4)
    assert cell["metrics"]["F"]["lo"] <= 0.4 <= cell["metrics"]["F"]["hi"]
    recovery = summary["a"]["recovery"]
    assert recovery["Re-acq"]["count"] == 2 and recovery["Re-acq"]["mean"] == pytest.approx(0.5)
    assert recovery["TTR"]["count"] == 1 and recovery["TTR"]["mean"] == 4.0
    assert summary["b"]["recovery"] is None and summary["b"]["denoising_passes"] == 0
    config = {"methods": ["a=runs/a", "b=runs/b"], "families": ["hall"], "protocols": ["standard", "long_occlusion"],
              "split": "test", "seed_start": 0, "episodes": 3, "max_steps": 10, "detector": "learned"}
    md = report_markdown(summary, config)
    assert "| b | 1 | n/a | 1.00 [1.00, 1.00] | 0.00 [0.00, 0.00] | 1.00 [1.00, 1.00] |" in md
    # pooled row: F = mean of the cell means (0.4, 0.0); Re-acq over the recovery episodes with an event
    assert "| a | 24 | 0.20 | 0.50 | 0.50 | 0.50 [0.00, 1.00] |" in md
    assert "| a | 2 | 0.50 [0.00, 1.00] | 4.0 [4.0, 4.0] |" in md
    # headline: TR on standard, F there, CR_any over all 6 episodes (3 of 6), Re-acq (2 with an event)
    assert summary["a"]["terminated_by"] == {"collision": 0, "lost": 0, "step_limit": 6}
    assert "| a | 0.40 [0.20, 0.60] | 0.40 | 0.50 (6) | 0.50 [0.00, 1.00] (n=2) | 0 / 0 / 6 | 0.20 |" in md
    # the planners' rate-limit setting is stated; a config from before it was kept ran the penalty
    assert "scored as drawn, with the A_valid penalty" in md
    assert "through the platform's rate limiter" in report_markdown(summary, dict(config, rate_limit="project"))


def test_per_protocol_table_pools_the_families_on_hand_made_records():
    records = [_record("a", "hall", "standard", 0, TR=0.2, CR=0.0, CR_contact=1.0, contact_rate=0.1),
               _record("a", "apartment", "standard", 0, TR=0.6, CR=0.0, CR_contact=0.0, contact_rate=0.0),
               dict(_record("a", "hall", "long_occlusion", 0, TR=0.0, CR=1.0, CR_contact=0.0, contact_rate=0.0,
                            **{"Re-acq": 1.0}), terminated_by="collision"),
               _record("b", "hall", "standard", 0, TR=1.0, CR=0.0, CR_contact=0.0, contact_rate=0.0)]
    summary = summarise(records, n_resamples=50)
    assert list(summary["a"]["protocols"]) == ["standard", "long_occlusion"]  # the task's order
    assert summary["a"]["protocols"]["standard"]["terminated_by"] == {"collision": 0, "lost": 0, "step_limit": 2}
    config = {"methods": ["a=runs/a", "b=runs/b"], "families": ["apartment", "hall"], "protocols": ["standard", "long_occlusion"],
              "split": "test", "seed_start": 0, "episodes": 1, "max_steps": 10, "detector": "learned"}
    section = report_markdown(summary, config).split("## Per protocol, both families pooled")[1].split("\n## ")[0]
    assert "| a | standard | 2 | 0.40 | 0.00 | 0.50 | 0.050 | n/a (n=0) | 0 / 0 / 2 |" in section
    assert "| a | long_occlusion | 1 | 0.00 | 1.00 | 0.00 | 0.000 | 1.00 (n=1) | 1 / 0 / 0 |" in section
    assert "| a | **all** | 3 | 0.27 | 0.33 | 0.33 | 0.033 | 1.00 (n=1) | 1 / 0 / 2 |" in section
    assert "| b | standard | 1 | 1.00 |" in section and "| b | **all** |" not in section  # one protocol: no total


def test_paired_differences_on_hand_made_records():
    from cstwm_torchrl.evaluation import paired_differences, paired_with_reference

    ours = [_record("a", "hall", "standard", s, TR=tr, F=0.5, **{"Re-acq": ra})
            for s, tr, ra in [(0, 0.3, 1.0), (1, 0.2, math.nan), (2, 0.4, 0.0), (3, 0.9, 1.0)]]
    theirs = [_record("pid", "hall", "standard", s, TR=tr, F=0.5, **{"Re-acq": ra})
              for s, tr, ra in [(0, 0.1, 0.0), (1, 0.3, 1.0), (2, 0.1, 0.0)]]  # no seed 3: not paired
    theirs.append(_record("pid", "apartment", "standard", 3, TR=0.0, F=0.0))  # another cell: not paired either
    p = paired_differences(ours, theirs, n_resamples=200)
    assert p["episodes"] == 3
    assert p["metrics"]["TR"]["mean"] == pytest.approx((0.2 - 0.1 + 0.3) / 3) and p["metrics"]["TR"]["count"] == 3
    assert p["better"]["TR"] == 2 and p["worse"]["TR"] == 1
    assert p["metrics"]["F"]["mean"] == 0.0 and p["better"]["F"] == p["worse"]["F"] == 0
    # Re-acq is paired only where both had a loss event (seed 1: none in ours)
    assert p["metrics"]["Re-acq"]["count"] == 2 and p["metrics"]["Re-acq"]["mean"] == pytest.approx(0.5)
    both = paired_with_reference(ours + theirs)
    assert list(both) == ["a"] and both["a"]["episodes"] == 3
    assert paired_with_reference(ours) == {}
    with pytest.raises(ValueError, match="one method"):
        paired_differences(ours + theirs, theirs)
    config = {"methods": ["a=runs/a", "pid"], "families": ["hall"], "protocols": ["standard"], "split": "test",
              "seed_start": 0, "episodes": 4, "max_steps": 10, "detector": "learned"}
    md = report_markdown(summarise(ours + theirs, n_resamples=50), config, paired={"pid": both, "bc": {}})
    assert "## Paired with pid on the same episodes" in md and "| a | 3 | 0.13 [" in md and "(n=3; 2 / 1)" in md
    assert "Paired with bc" not in md  # a reference without records has no table
    assert "Methods: a=runs/a, pid. " in md  # a method asked for that has no record yet is named as such
    md = report_markdown(summarise(ours + theirs, n_resamples=50), dict(config, methods=["a=runs/a", "bc", "pid"]))
    assert "Methods: a=runs/a, pid (no records yet: bc). " in md


def test_spread_over_training_seeds_on_hand_made_records():
    from cstwm_torchrl.evaluation.stats import seed_groups, seed_spread

    grouped = [_record("cst-wm", "hall", "standard", 0), _record("cst-wm.seed1", "hall", "standard", 0, name="cst-wm",
                                                                  training_seed=1),
               _record("cst-wm@robot", "hall", "standard", 0, name="cst-wm", budget="robot"),
               _record("pid", "hall", "standard", 0), _record("nwm.seed2", "hall", "standard", 0, name="nwm", training_seed=2)]
    assert seed_groups(grouped) == {"cst-wm": ["cst-wm", "cst-wm.seed1"]}
    seed1 = dict(name="m", training_seed=1)
    records = [_record(label, "hall", "standard", s, passes=24, F=f, TR=f, CR_any=0.0, **fields)
               for label, f, fields in (("m", 0.2, {}), ("m.seed1", 0.6, seed1)) for s in range(2)]
    records += [_record("m", "hall", "long_occlusion", 0, passes=24, TR=0.0, F=0.0, CR_any=1.0, **{"Re-acq": 1.0}),
                _record("m.seed1", "hall", "long_occlusion", 0, passes=24, TR=0.0, F=0.0, CR_any=1.0, **seed1,
                        **{"Re-acq": 0.0})]
    # episodes only seed 0 ran (another cell, another episode seed): left out of the comparison
    records += [_record("m", "hall", "standard", 2, passes=24, F=1.0, TR=1.0, CR_any=1.0),
                _record("m", "apartment", "standard", 0, passes=24, F=1.0, TR=1.0, CR_any=1.0),
                _record("pid", "hall", "standard", 0, F=1.0, TR=1.0, CR_any=1.0)]
    spread = seed_spread(records)
    assert set(spread) == {"m"}
    g = spread["m"]
    assert g["members"] == ["m", "m.seed1"] and g["episodes"] == 3 and g["loss_episodes"] == {"m": 1, "m.seed1": 1}
    # per seed, the mean of the cell means: m (0.2 + 0.0) / 2, m.seed1 (0.6 + 0.0) / 2
    assert g["per_seed"]["m"]["TR"] == pytest.approx(0.1) and g["per_seed"]["m.seed1"]["F"] == pytest.approx(0.3)
    assert g["per_seed"]["m"]["CR_any"] == pytest.approx(0.5)
    assert g["mean"]["TR"] == pytest.approx(0.2) and g["std"]["TR"] == pytest.approx(0.1)   # population std
    assert g["mean"]["Re-acq"] == pytest.approx(0.5) and g["std"]["Re-acq"] == pytest.approx(0.5)
    config = {"methods": ["m=runs/m", "m.seed1=runs/m1", "pid"], "families": ["apartment", "hall"],
              "protocols": ["standard", "long_occlusion"], "split": "test",
              "seed_start": 0, "episodes": 3, "max_steps": 10, "detector": "learned"}
    md = report_markdown(summarise(records, n_resamples=50), config, spread)
    section = md.split("## Spread over training seeds")[1].split("\n## ")[0]
    assert "| m | 3 | 0.10 | 0.10 | 0.50 | 1.00 (n=1) |" in section
    assert "| m.seed1 | 3 | 0.30 | 0.30 | 0.50 | 0.00 (n=1) |" in section
    assert "| **m: mean ± std over 2 seeds** | 3 | 0.20 ± 0.10 | 0.20 ± 0.10 | 0.50 ± 0.00 | 0.50 ± 0.50 |" in section
    assert "## Spread over training seeds" not in report_markdown(summarise(records, n_resamples=50), config)


def test_compute_curves_compare_budgets_on_common_episodes(tmp_path):
    from cstwm_torchrl.evaluation.stats import budget_groups, compute_curves

    grouped = [_record("cst-wm", "hall", "standard", 0), _record("cst-wm@robot", "hall", "standard", 0, name="cst-wm",
                                                                  budget="robot"),
               _record("cst-wm.seed1", "hall", "standard", 0, name="cst-wm", training_seed=1),
               _record("nwm@fast", "hall", "standard", 0, name="nwm", budget="fast"), _record("pid", "hall", "standard", 0)]
    assert budget_groups(grouped) == {"cst-wm": ["cst-wm", "cst-wm@robot"]}
    records = [_record("m", "hall", "long_occlusion", s, passes=24, **{"Re-acq": v})
               for s, v in enumerate([1.0, 0.0, 1.0, math.nan])]  # seed 3: no loss event
    robot = dict(name="m", budget="robot")
    records += [_record("m@robot", "hall", "long_occlusion", s, passes=80, **robot, **{"Re-acq": 1.0}) for s in (0, 1, 3)]
    records += [_record("m", "hall", "standard", 0, passes=24, **{"Re-acq": 0.0}),  # not a recovery protocol
                _record("m@robot", "hall", "standard", 0, passes=80, **robot, **{"Re-acq": 1.0}),
                _record("n", "hall", "long_occlusion", 0, passes=24, **{"Re-acq": 0.0})]  # one budget: no curve
    curves = compute_curves(records, n_resamples=50)
    assert set(curves) == {"m"} and curves["m"]["episodes"] == 3  # seeds 0, 1, 3 of long_occlusion
    low, high = curves["m"]["points"]
    assert (low["label"], low["denoising_passes"], high["label"], high["denoising_passes"]) == ("m", 24, "m@robot", 80)
    assert (low["sample_passes"], high["sample_passes"]) == (24 * 32, 80 * 24)  # x the budgets' candidates N
    assert low["Re-acq"]["mean"] == pytest.approx(0.5) and low["Re-acq"]["count"] == 2  # seed 2 left out
    assert high["Re-acq"]["mean"] == 1.0 and high["Re-acq"]["count"] == 3
    config = {"methods": ["m=runs/m", "m=runs/m@robot", "n=runs/n"], "families": ["hall"], "protocols": ["standard", "long_occlusion"],
              "split": "test", "seed_start": 0, "episodes": 4, "max_steps": 10, "detector": "learned"}
    summary = summarise(records, n_resamples=50)
    section = report_markdown(summary, config, curves=curves).split("## Re-acquisition against planning compute")[1]
    assert "| m | 24 | 768 | 0.200 | 3 | 0.50 [" in section
    assert "| m@robot | 80 | 1920 | 0.200 | 3 | 1.00 [1.00, 1.00] (n=3) |" in section
    assert "## Re-acquisition against planning compute" not in report_markdown(summary, config)
    from cstwm_torchrl.evaluation.plots import plot_report

    assert tmp_path / "reacq_vs_compute.png" in plot_report(summary, config, tmp_path, curves)


def test_transfer_table_on_hand_made_records(tmp_path):
    from cstwm_torchrl.data.datasets import trained_families
    from cstwm_torchrl.evaluation.methods import method_train_families

    # a recipe's OUT/best reads OUT/provenance.json; the shipped checkpoints name both families
    run = tmp_path / "run"
    (run / "best").mkdir(parents=True)
    (run / "provenance.json").write_text(json.dumps({"train_data": [
        {"path": "data/apartment/train", "settings": {"family": "apartment"}},
        {"path": "data/apartment_long_occlusion/train", "settings": {"family": "apartment"}}]}))
    assert trained_families(run / "best") == ["apartment"] and trained_families(tmp_path) is None
    assert method_train_families(MethodSpec.parse(f"t={run / 'best'}")) == ["apartment"]
    for name in ("cst-wm", "bc", "pid"):
        assert method_train_families(MethodSpec.parse(name)) == ["apartment", "hall"]
    # a latent-head read-out is a learned part too: the method was trained on the union
    head = tmp_path / "head"
    head.mkdir()
    (head / "provenance.json").write_text(json.dumps({"train_data": [{"settings": {"family": "hall"}}]}))
    assert method_train_families(MethodSpec.parse(f"t={run / 'best'}+{head}")) == ["apartment", "hall"]
    assert method_train_families(MethodSpec.parse(f"t={run / 'best'}+{tmp_path}")) is None  # no provenance
    assert method_train_families(MethodSpec.parse("expert")) is None
    assert method_train_families(MethodSpec.parse("pid"), detector="segmentation") is None

    records = [dict(_record("cst-wm", "hall", "standard", s, passes=24, TR=0.5, F=0.5), train_families=["apartment", "hall"])
               for s in range(2)]
    records += [dict(_record("t", "hall", "standard", s, passes=24, TR=tr, F=tr), train_families=["apartment"])
                for s, tr in enumerate([0.1, 0.3])]
    records += [dict(_record("t", "hall", "long_occlusion", 0, passes=24, **{"Re-acq": 1.0}), train_families=["apartment"]),
                dict(_record("t", "apartment", "long_occlusion", 0, passes=24, **{"Re-acq": 0.0}), train_families=["apartment"]),
                _record("random", "hall", "standard", 0, TR=0.0)]  # no train_families: not in the table
    summary = summarise(records, n_resamples=50)
    assert summary["t"]["recovery_by_family"]["hall"]["Re-acq"]["mean"] == 1.0
    assert summary["t"]["recovery"]["Re-acq"]["mean"] == 0.5
    config = {"methods": ["cst-wm", "t=runs/t", "random"], "families": ["apartment", "hall"],
              "protocols": ["standard", "long_occlusion"], "split": "test", "seed_start": 0, "episodes": 2,
              "max_steps": 10, "detector": "learned"}
    md = report_markdown(summary, config)
    transfer = md.split("## Transfer")[1].split("\n## ")[0]
    assert "### tested on hall" in transfer and "### tested on apartment" not in transfer  # t was trained there
    assert "| t | apartment | transfer | 2 | 0.20 [0.10, 0.30] | 0.20 [0.10, 0.30] |" in transfer
    assert "| cst-wm | apartment, hall | in-family | 2 | 0.50 [0.50, 0.50] |" in transfer
    assert "| random |" not in transfer and transfer.rstrip().endswith("| 1.00 [1.00, 1.00] |")
    # every method trained on every family it ran on: no transfer section
    assert "## Transfer" not in report_markdown(summarise(records[:2], n_resamples=50), config)


def test_a_latent_head_read_out_is_what_the_planner_scores(tmp_path):
    """With ``+HEAD`` the planner's imagined evidence is the latent head's reading of the imagined latents:
    a head whose output is a constant gives exactly that constant (in the detector's format) at every step."""
    from tensordict import TensorDict

    from cstwm_envs.robot import RobotConfig
    from cstwm_torchrl.evaluation import build_method
    from cstwm_torchrl.world_model.latent_head import LatentEvidenceHead, LatentHeadConfig

    head = LatentEvidenceHead(LatentHeadConfig(latent_channels=4, latent_size=16))
    with torch.no_grad():
        head.mlp[-1].weight.zero_()
        head.mlp[-1].bias.copy_(torch.tensor([0.4, -1.0]))  # sigmoid: H_vis 0.599, sqrt(H_area) 0.269
    head.save(tmp_path / "head")
    spec = MethodSpec.parse(f"lh={SHIPPED_WORLD_MODEL}+{tmp_path / 'head'}")
    policy = build_method(spec, RobotConfig(), detector="segmentation")
    rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
    td = TensorDict(rgb=rgb, pose=torch.zeros(3), prev_action=torch.zeros(3), evidence_any=torch.tensor([1.0, 0.04]),
                    box_any=torch.tensor([0.4, 0.3, 0.6, 0.7]), batch_size=[])
    reading = torch.tensor([0.4, -1.0]).sigmoid()
    expected = torch.stack([reading[0], reading[1] ** 2]).expand(4, 2)
    torch.testing.assert_close(policy(td)["plan_evidence"], expected)
    # the transition's own head reads something else from the same imagined futures
    own = build_method(MethodSpec.parse("cst-wm"), RobotConfig(), detector="segmentation")
    assert not torch.allclose(own(td.exclude("action", "plan_actions", "plan_evidence", "plan_return"))["plan_evidence"],
                              expected)
    bad = LatentEvidenceHead(LatentHeadConfig(latent_channels=4, latent_size=8))
    bad.save(tmp_path / "bad")
    with pytest.raises(ValueError, match=r"reads latents \(4, 8, 8\) but the world model imagines \(4, 16, 16\)"):
        build_method(MethodSpec.parse(f"lh={SHIPPED_WORLD_MODEL}+{tmp_path / 'bad'}"), RobotConfig())


def test_config_updates_of_concurrent_runs_wait_for_each_other(tmp_path):
    """Processes started together on one directory merge their methods into config.json one at a time."""
    import fcntl
    import threading

    from cstwm_torchrl.evaluation.records import update_config

    update_config(tmp_path, BenchmarkConfig(methods=["pid"], families=["hall"]), {"pid": {}})
    with open(tmp_path / ".config.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # another run is merging its config
        writer = threading.Thread(target=update_config,
                                  args=(tmp_path, BenchmarkConfig(methods=["random"]), {"random": {}}))
        writer.start()
        writer.join(timeout=1.0)
        assert writer.is_alive(), "the update did not wait for the lock"
        assert json.loads((tmp_path / "config.json").read_text())["methods"] == ["pid"]
    writer.join(timeout=10)
    merged = json.loads((tmp_path / "config.json").read_text())
    assert merged["methods"] == ["pid", "random"] and merged["families"] == ["hall", "apartment"]
    assert not list(tmp_path.glob("*.tmp"))


def test_a_directory_from_before_the_rate_limit_setting_ran_the_penalty(tmp_path):
    from cstwm_torchrl.evaluation.records import update_config

    update_config(tmp_path, BenchmarkConfig(methods=["pid"], families=["hall"], rate_limit="penalise"), {"pid": {}})
    path = tmp_path / "config.json"
    old = json.loads(path.read_text())
    assert old.pop("rate_limit") == "penalise"
    path.write_text(json.dumps(old))  # as written before the setting existed
    update_config(tmp_path, BenchmarkConfig(methods=["random"], families=["hall"], rate_limit="penalise"), {"random": {}})
    with pytest.raises(ValueError, match="rate_limit: 'penalise' -> 'project'"):
        update_config(tmp_path, BenchmarkConfig(methods=["sim-cem"], families=["hall"], rate_limit="project"), {})


def test_a_label_rerun_with_other_weights_is_refused(tmp_path):
    """A checkpoint retrained at the same path (same label, same spec) must not pool its episodes
    with the old ones: the weights digest of config.json and of each record tells them apart."""
    from cstwm_torchrl.checkpoint import checkpoint_digest, save_checkpoint
    from cstwm_torchrl.evaluation import method_weights
    from cstwm_torchrl.evaluation.records import update_config

    run = tmp_path / "run"
    save_checkpoint(run, torch.nn.Linear(2, 2), {"in": 2})
    (run / "provenance.json").write_text("{}")
    spec = MethodSpec.parse(f"t={run}")
    config = BenchmarkConfig(methods=[spec], families=["hall"])
    weights = {"t": method_weights(spec)}
    assert set(weights["t"]) == {"transition", "codec", "detector"}
    assert method_weights(MethodSpec.parse("pid"), detector="segmentation") == {}  # privileged: no weights
    out = tmp_path / "bench"
    update_config(out, config, weights)
    update_config(out, config, weights)  # the same weights: fine
    (run / "provenance.json").write_text('{"note": "rewritten"}')  # not weights: same digest
    assert method_weights(spec) == weights["t"]
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in run.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    assert checkpoint_digest(copy) == checkpoint_digest(run)  # the bytes, not the path
    save_checkpoint(run, torch.nn.Linear(2, 2), {"in": 2})  # retrained: other random weights
    retrained = {"t": method_weights(spec)}
    assert retrained["t"]["transition"] != weights["t"]["transition"]
    assert retrained["t"]["codec"] == weights["t"]["codec"]
    with pytest.raises(ValueError, match=r"'t' was run with other weights \(transition [0-9a-f]{16} -> [0-9a-f]{16}\)"):
        update_config(out, config, retrained)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        checkpoint_digest(tmp_path / "missing")

    # records of one label from two weights are refused when read; records without digests pass
    episodes = out / "episodes" / "t" / "hall-test-standard"
    episodes.mkdir(parents=True)
    for seed, w in enumerate([weights["t"], weights["t"], None]):
        record = _record("t", "hall", "standard", seed, TR=0.5)
        if w is not None:
            record["weights"] = w
        (episodes / f"seed_{seed:04d}.json").write_text(json.dumps(record))
    assert len(write_report(out, plots=False)) == 1
    (episodes / "seed_0003.json").write_text(json.dumps(dict(_record("t", "hall", "standard", 3, TR=0.5),
                                                             weights=retrained["t"])))
    with pytest.raises(ValueError, match="the records of 't' come from other weights"):
        write_report(out, plots=False)
    # a label whose records predate the digests cannot be checked: more episodes of it are refused
    old = out / "episodes" / "u" / "hall-test-standard"
    old.mkdir(parents=True)
    (old / "seed_0000.json").write_text(json.dumps(_record("u", "hall", "standard", 0, TR=0.5)))
    with pytest.raises(ValueError, match=r"the records of \['u'\] name no weights"):
        update_config(out, BenchmarkConfig(methods=[f"u={run}"], families=["hall"]), {"u": retrained["t"]})


def test_report_pairs_every_method_with_the_labels_asked_for(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(BenchmarkConfig(methods=["pid", "bc", "random"]).to_dict()))
    for label, values in (("pid", [0.1, 0.3, 0.2]), ("bc", [0.4, 0.5, 0.6]), ("random", [0.0, 0.1, 0.2])):
        cell = tmp_path / "episodes" / label / "hall-test-standard"
        cell.mkdir(parents=True)
        for seed, tr in enumerate(values):
            (cell / f"seed_{seed:04d}.json").write_text(json.dumps(_record(label, "hall", "standard", seed, TR=tr)))
    write_report(tmp_path, plots=False, paired_with=("random", "pid"))  # pid asked for again: still one table
    md = (tmp_path / "report.md").read_text()
    assert md.count("## Paired with pid on the same episodes") == 1
    assert md.count("## Paired with random on the same episodes") == 1
    assert md.count("## Paired with bc on the same episodes") == 1   # PID and BC are always references
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["paired_with_reference"]["pid"]["bc"]["metrics"]["TR"]["mean"] == pytest.approx(0.3)
    assert report["paired_with_reference"]["random"]["bc"]["metrics"]["TR"]["mean"] == pytest.approx(0.4)
    with pytest.raises(ValueError, match=r"paired_with names \['teacher'\], which have no records"):
        write_report(tmp_path, plots=False, paired_with=("teacher",))


def test_the_planners_precision_and_compilation_are_settings_of_a_directory(tmp_path):
    from cstwm_torchrl.evaluation.records import update_config

    fast = BenchmarkConfig(methods=["pid"], families=["hall"], precision="bfloat16", compile=True)
    assert (fast.planner_config().precision, fast.planner_config().compile) == ("bfloat16", True)
    older = BenchmarkConfig(methods=["pid"], families=["hall"]).to_dict()
    del older["precision"], older["compile"]      # a directory written before they were kept ran float32, eager
    (tmp_path / "config.json").write_text(json.dumps(dict(older, weights={})))
    update_config(tmp_path, BenchmarkConfig(methods=["pid"], families=["hall"]), {})
    with pytest.raises(ValueError, match=r"other settings \(precision: 'float32' -> 'bfloat16', compile: False -> True\)"):
        update_config(tmp_path, fast, {})
    with pytest.raises(ValueError):
        BenchmarkConfig(methods=["pid"], precision="float16")


def test_report_needs_records(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps(BenchmarkConfig(methods=["pid"]).to_dict()))
    with pytest.raises(FileNotFoundError, match="no episode records"):
        write_report(tmp_path)


def test_shipped_world_model_loads_and_plans_within_the_limits():
    from cstwm_torchrl.planning.mpc import MPCPolicy
    from tensordict import TensorDict

    provenance = json.loads((SHIPPED_WORLD_MODEL / "provenance.json").read_text())
    assert provenance["shipped"]["step"] == json.loads((SHIPPED_WORLD_MODEL / "config.json").read_text())["extra"]["step"]
    policy = MPCPolicy.from_checkpoint(SHIPPED_WORLD_MODEL, "cpu", detector="segmentation")
    rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))
    td = TensorDict(rgb=rgb, pose=torch.zeros(3), prev_action=torch.zeros(3), evidence_any=torch.tensor([1.0, 0.04]),
                    box_any=torch.tensor([0.4, 0.3, 0.6, 0.7]), batch_size=[])
    out = policy(td)
    high = policy.planner.action_high
    assert out["plan_actions"].shape == (4, 3) and out["plan_evidence"].shape == (4, 2)
    assert torch.all(out["action"].abs() <= high + 1e-6)
    assert torch.isfinite(out["plan_return"]).all() and torch.isfinite(out["plan_evidence"]).all()
    # seeded: the same episode seed plans the same action again
    policy.reset(0)
    first = policy(td.exclude("action", "plan_actions", "plan_evidence", "plan_return"))["action"].clone()
    policy.reset(0)
    torch.testing.assert_close(policy(td.exclude("action", "plan_actions", "plan_evidence", "plan_return"))["action"], first)


def test_a_directory_holds_one_episode_semantics(tmp_path):
    """A directory of stop-mode episodes (every one written before the setting existed) refuses slide-mode ones."""
    from cstwm_torchrl.evaluation.records import update_config

    assert BenchmarkConfig().contact == "slide"  # the task's default, EVT-Bench's
    update_config(tmp_path, BenchmarkConfig(methods=["pid"], families=["hall"], contact="stop"), {"pid": {}})
    path = tmp_path / "config.json"
    old = json.loads(path.read_text())
    assert old.pop("contact") == "stop"
    path.write_text(json.dumps(old))  # as written before the setting existed
    update_config(tmp_path, BenchmarkConfig(methods=["random"], families=["hall"], contact="stop"), {"random": {}})
    with pytest.raises(ValueError, match="contact: 'stop' -> 'slide'"):
        update_config(tmp_path, BenchmarkConfig(methods=["expert"], families=["hall"]), {})
    with pytest.raises(ValueError, match="contact"):
        BenchmarkConfig(contact="bounce")
