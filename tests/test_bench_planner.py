"""benchmarks/bench_planner.py's agreement of a student with its teacher: the paired-intervention rho read from
recipes/diagnose.py's per-model results (the recipe's --evaluate figures are checked in test_world_model)."""

import json

import pytest


def _checkpoint(path, content: str):
    path.mkdir(parents=True)
    (path / "model.safetensors").write_text(content)  # checkpoint_digest hashes the files, whatever they hold
    return path


def _diagnosed(directory, family: str, models: dict[str, tuple], settings: dict | None = None):
    """A recipes/diagnose.py directory whose models/NAME.json hold (checkpoint, per-state rho)."""
    from cstwm_torchrl.checkpoint import checkpoint_digest

    (directory / "models").mkdir(parents=True)
    for name, (checkpoint, rho) in models.items():
        made_from = {"checkpoint": checkpoint_digest(checkpoint),
                     "settings": {"interventions": {"family": family}, "sampling_steps": 3, **(settings or {})}}
        (directory / "models" / f"{name}.json").write_text(json.dumps(
            {"computed_from": made_from, "ranking": {"per_state_spearman": rho}}))
    return directory


def test_ranking_agreement_pairs_the_two_models_state_by_state_whatever_their_names(tmp_path, bench):
    planner = bench("bench_planner")
    teacher, student, other = (_checkpoint(tmp_path / n, n) for n in ("teacher", "student", "other"))
    apartment = _diagnosed(tmp_path / "apartment", "apartment", {
        "cst-wm": (teacher, [0.3, 0.3, 0.1]), "distilled": (student, [0.5, 0.7, None]), "x": (other, [1.0, 1.0, 1.0])})
    hall = _diagnosed(tmp_path / "hall", "hall", {"t": (teacher, [0.2, 0.4]), "s": (student, [0.2, 0.2])})
    rows = planner.ranking_agreement(teacher, student, [apartment, hall], resamples=200)
    assert [r["families"] for r in rows] == [["apartment"], ["hall"], ["apartment", "hall"]]
    # the state the student left out (None) is left out of both; the other model in the directory is not read
    first = rows[0]
    assert first["states"] == 2 and first["student"] == pytest.approx(0.6) and first["teacher"] == pytest.approx(0.3)
    assert first["difference"]["mean"] == pytest.approx(0.3)
    assert first["difference"]["lo"] == pytest.approx(0.2) and first["difference"]["hi"] == pytest.approx(0.4)
    assert rows[1]["difference"]["mean"] == pytest.approx(-0.1)
    pooled = rows[2]   # the four kept states side by side: differences 0.2, 0.4, 0.0, -0.2
    assert pooled["states"] == 4 and pooled["difference"]["mean"] == pytest.approx(0.1)


def test_ranking_agreement_refuses_a_missing_model_and_other_settings(tmp_path, bench):
    planner = bench("bench_planner")
    teacher, student = (_checkpoint(tmp_path / n, n) for n in ("teacher", "student"))
    alone = _diagnosed(tmp_path / "alone", "hall", {"cst-wm": (teacher, [0.3])})
    with pytest.raises(SystemExit, match=r"no recipes/diagnose.py result of the student .*student"):
        planner.ranking_agreement(teacher, student, [alone])
    mixed = _diagnosed(tmp_path / "mixed", "hall", {"cst-wm": (teacher, [0.3])})
    _diagnosed(tmp_path / "elsewhere", "hall", {"s": (student, [0.5])}, settings={"planning_horizon": 4})
    (mixed / "models" / "s.json").write_text((tmp_path / "elsewhere" / "models" / "s.json").read_text())
    with pytest.raises(SystemExit, match="diagnosed with other settings"):
        planner.ranking_agreement(teacher, student, [mixed])


def test_bench_planner_refuses_agreement_without_trained_models(bench):
    planner = bench("bench_planner")
    with pytest.raises(SystemExit):
        planner.main(["--agreement", "--latents vae_cpu"])
