"""The ``cstwm`` command.

    cstwm model-info --preset paper                  # CST-WM at the paper's size
    cstwm model-info --preset paper --variant nwm    # the adapted NWM at CDiT-XL/2 size
    cstwm model-info --preset cpu --variant no_mask --json
    cstwm seal runs/old/best                         # record the digests of a checkpoint you trust
    cstwm clearance-labels data/apartment/train      # the clearance label of a data set collected before it was kept
    cstwm free-space-labels data/wm/hall_walls/train # the free space in view of every row, from the geometry
    cstwm people-space-labels data/wm/hall_walls/train  # the people in view of every row, from a replay
    cstwm target-distance-labels data/wm/hall_standard/val  # the robot-target distance of every row, from a replay
    cstwm paired results/benchmark_evt_no_distractors results/benchmark_evt   # each method, one run minus another
    cstwm data-summary data/wm/*/train --out results/data/wm_train.md           # the table of several data sets
    cstwm contacts results/benchmark_evt_reid --methods pid bc   # what cut the robot's moves: walls or people
    cstwm run-histories runs/wm_full_c1_s0 runs/wm_full_c4_s0    # world-model runs' val figures, step by step

``model-info`` prints the card of a transition configuration
(:func:`cstwm_torchrl.world_model.transition.model_card`): parameters, evidence-head parameters,
GFLOPs per sample per denoising pass (and with the step context reused), and the
measured max |dE/da| and max |dE/dO . v| on a random input.

``seal`` writes ``digests.json`` into a checkpoint directory saved before digests were kept (or
copied without it), so that it loads: every load checks a checkpoint's files against it
(:func:`cstwm_torchrl.files.verify`). Seal only what you trust: it blesses the bytes as they are.

``clearance-labels`` adds the ``clearance`` label (the robot disc's distance to the nearest obstacle
or person) to data sets whose rows predate it, from the scene geometry, without rendering: each
episode is replayed in the planar world and must retrace its logged odometry
(:func:`cstwm_torchrl.data.datasets.add_clearance_labels`).

``free-space-labels`` adds the ``free_space`` label (per image column, the distance to the first static
obstacle along its bearing, :func:`cstwm_torchrl.data.datasets.free_space`) from the episodes' geometry and
the rows' odometry (:func:`cstwm_torchrl.data.datasets.add_free_space_labels`); rerunning it replaces it.

``people-space-labels`` adds the ``people_space`` label (per image column, the distance to the first person
along its bearing, :func:`cstwm_torchrl.data.datasets.people_space`) from a replay of each episode, which must
retrace its logged odometry (the people yield to the robot, so where they stood depends on its path;
:func:`cstwm_torchrl.data.datasets.add_people_space_labels`); rerunning it replaces it.

``target-distance-labels`` adds the ``target_distance`` label (the distance from the robot's centre to the
target's) from a replay of each episode, as ``people-space-labels`` does
(:func:`cstwm_torchrl.data.datasets.add_target_distance_labels`): the reference of a detection's range estimate
(``recipes/eval_detector.py --ranges``); rerunning it replaces it.

``paired`` compares two benchmark directories whose settings differ (a task option, the detector): each
method they share (or each ``--pair CHANGED_LABEL=REFERENCE_LABEL``), its per-episode TR, F and Re-acq in
the first minus in the second, on the episodes both ran
(:func:`cstwm_torchrl.evaluation.stats.paired_differences`), over all its episodes and, where it ran
several protocols, per protocol, after the settings that differ.
``--out FILE.md`` also writes the table there and the numbers to ``FILE.json``.

``data-summary`` tabulates :func:`cstwm_torchrl.data.datasets.summarise` of data sets, one row each and a
row of their totals: rows, episodes, the fractions of rows with the target visible, exploring (the logging
expert's command drawn independently of the target), in contact and near an obstacle, and the confounding
of action and next evidence (:func:`~cstwm_torchrl.data.datasets.action_evidence_correlation`: its largest
|r|, and r of omega with the next box's offset and of vx with the next H_area). ``--out FILE.md`` also
writes it there, with every summary in ``FILE.json``.

``run-histories`` tabulates the validation histories of ``recipes/train_world_model.py`` runs side by side, at
the steps every run has validated (a finished run's ``provenance.json``, a running one's ``last/state.json``), every
``--every`` steps and the last common one, and each run's best step (its lowest 8-step evidence MAE, the
checkpoint ``OUT/best`` holds). ``--out FILE.md`` also writes it there and the histories to ``FILE.json``.

``contacts`` replays recorded episodes in their planar worlds, from the actions the record kept (a planner's
states file, or the trace), and tells each cut move apart by what the robot met: a static obstacle, or a person
in view at that step, seen within the last 1 s or 4 s, or not seen (:mod:`cstwm_torchrl.evaluation.contacts`);
each replay must retrace its record's contact flags and distances. ``--moves`` also lists every cut move
(its angle off the camera's axis, speed, the target's distance and the planner's range estimate). ``--out
FILE.md`` also writes the tables there and the counts and moves to ``FILE.json``.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro

from cstwm_torchrl.files import DIGESTS, seal
from cstwm_torchrl.world_model.codec import PRESETS
from cstwm_torchrl.world_model.transition import VARIANTS, TransitionConfig, format_card, model_card


@dataclass
class ModelInfo:
    """Parameters, FLOPs and structure Jacobians of a transition configuration."""

    preset: Literal[PRESETS] = "cpu"
    variant: Literal[VARIANTS] = "full"
    json: bool = False
    """Print the card as JSON."""
    jacobians: bool = True
    """Measure the autograd Jacobians (slow at paper size)."""

    def run(self) -> int:
        card = model_card(TransitionConfig.preset(self.preset, self.variant), jacobians=self.jacobians)
        card["preset"] = self.preset
        print(json.dumps(card, indent=1) if self.json else format_card(card))
        return 0


@dataclass
class Seal:
    """Record the sha256 of every file of a checkpoint directory in its digests.json."""

    path: tyro.conf.Positional[Path]
    """The checkpoint directory."""

    def run(self) -> int:
        if not self.path.is_dir():
            raise SystemExit(f"cstwm seal: {self.path} is not a directory")
        record = seal(self.path)
        print(f"{self.path / DIGESTS}: {len(record['sha256'])} files")
        return 0


@dataclass
class ClearanceLabels:
    """Add the clearance label to data sets collected before their rows kept it."""

    paths: tyro.conf.Positional[list[Path]]
    """The data set directories."""

    def run(self) -> int:
        from cstwm_torchrl.data.datasets import add_clearance_labels

        for path in self.paths:
            record = add_clearance_labels(path)
            print(f"{path}: {record['rows']} rows labelled (odometry retraced to {record['max_odometry_departure']:.2g})")
        return 0


@dataclass
class FreeSpaceLabels:
    """Add (or replace) the free-space label of data sets, from their scene geometry."""

    paths: tyro.conf.Positional[list[Path]]
    """The data set directories."""

    def run(self) -> int:
        from cstwm_torchrl.data.datasets import add_free_space_labels

        for path in self.paths:
            record = add_free_space_labels(path)
            print(f"{path}: {record['rows']} rows labelled ({record['rays']} rays to {record['max_range']} m)")
        return 0


@dataclass
class PeopleSpaceLabels:
    """Add (or replace) the people-space label of data sets, from a replay of their episodes."""

    paths: tyro.conf.Positional[list[Path]]
    """The data set directories."""

    def run(self) -> int:
        from cstwm_torchrl.data.datasets import add_people_space_labels

        for path in self.paths:
            record = add_people_space_labels(path)
            print(f"{path}: {record['rows']} rows labelled ({record['rays']} rays to {record['max_range']} m; odometry "
                  f"retraced to {record['max_odometry_departure']:.2g})")
        return 0


@dataclass
class TargetDistanceLabels:
    """Add (or replace) the robot-target distance label of data sets, from a replay of their episodes."""

    paths: tyro.conf.Positional[list[Path]]
    """The data set directories."""

    def run(self) -> int:
        from cstwm_torchrl.data.datasets import add_target_distance_labels

        for path in self.paths:
            record = add_target_distance_labels(path)
            print(f"{path}: {record['rows']} rows labelled (odometry retraced to {record['max_odometry_departure']:.2g})")
        return 0


@dataclass
class Paired:
    """Each method of two benchmark directories, one run minus the other on the episodes both ran."""

    changed: tyro.conf.Positional[Path]
    """The benchmark directory of the changed setting."""
    reference: tyro.conf.Positional[Path]
    """The benchmark directory it is compared with."""
    out: Path | None = None
    """Also write the markdown here (and the numbers beside it, as .json)."""
    pair: tuple[str, ...] = ()
    """``CHANGED_LABEL=REFERENCE_LABEL``: pair these methods instead of the labels both directories ran (e.g. a
    student in one directory with its teacher in the other). Labels may hold ``=`` themselves (an objective's
    fields): the split is at the ``=`` whose sides are labels of the two directories."""

    def comparison(self) -> tuple[str, dict]:
        """(the markdown, the numbers) of the comparison."""
        from cstwm_torchrl.evaluation import load_records, paired_differences
        from cstwm_torchrl.evaluation.report import paired_table
        from cstwm_torchrl.files import read_json
        from cstwm_torchrl.options import differences

        configs = [read_json(path / "config.json") for path in (self.reference, self.changed)]
        # which methods and episodes each ran (the pairing matches episodes), and what is written beside them
        ignored = ("methods", "weights", "videos", "protocols", "families", "episodes", "seed_start")
        from cstwm_torchrl.evaluation.records import SETTINGS_BEFORE_THEY_WERE_KEPT

        settings = differences(*({k: v for k, v in c.items() if k not in ignored} for c in configs),
                               defaults=SETTINGS_BEFORE_THEY_WERE_KEPT)  # what a setting a config predates ran
        records = [load_records(path) for path in (self.changed, self.reference)]
        labels = [{r["label"] for r in rs} for rs in records]
        splits = [[(p[:i], p[i + 1:]) for i, c in enumerate(p) if c == "="] for p in self.pair]
        splits = [[s for s in options if s[0] in labels[0] and s[1] in labels[1]] or options for options in splits]
        if any(len(options) != 1 for options in splits):
            raise SystemExit(f"cstwm paired: --pair takes CHANGED_LABEL=REFERENCE_LABEL, labels of {self.changed} and "
                             f"{self.reference}; got {list(self.pair)}")
        matched = dict(options[0] for options in splits)
        if len(matched) != len(self.pair):
            raise SystemExit(f"cstwm paired: a changed label is paired twice in {list(self.pair)}")
        matched = matched or {label: label for label in dict.fromkeys(r["label"] for r in records[0])
                              if any(r["label"] == label for r in records[1])}
        for labels, rs, path in ((matched, records[0], self.changed), (matched.values(), records[1], self.reference)):
            missing = [label for label in labels if not any(r["label"] == label for r in rs)]
            if missing:
                raise SystemExit(f"cstwm paired: {path} has no episodes of {missing}")
        if not matched:
            raise SystemExit(f"cstwm paired: {self.changed} and {self.reference} share no method")
        pairs = {}
        for label, theirs in matched.items():
            mine = [[r for r in records[0] if r["label"] == label], [r for r in records[1] if r["label"] == theirs]]
            label = label if label == theirs else f"{label} vs {theirs}"
            pairs[label] = paired_differences(*mine)
            protocols = list(dict.fromkeys(r["protocol"] for r in mine[0]))
            for protocol in protocols if len(protocols) > 1 else ():  # and per protocol, where there are several
                pairs[f"{label}, {protocol}"] = paired_differences(*([r for r in rs if r["protocol"] == protocol]
                                                                     for rs in mine))
        text = (f"# {self.changed} paired with {self.reference}\n\nSettings that differ (reference -> changed): "
                f"{'; '.join(settings) or 'none'}.\n\n"
                + paired_table(pairs, f"{'the paired' if self.pair else 'the same'} method in {self.reference}")
                + "\n")
        return text, {"changed": str(self.changed), "reference": str(self.reference), "settings": settings,
                      "paired": pairs}

    def run(self) -> int:
        text, numbers = self.comparison()
        print(text)
        if self.out is not None:
            from cstwm_torchrl.files import write_json, write_text

            write_text(self.out, text)
            write_json(self.out.with_suffix(".json"), numbers)
        return 0


@dataclass
class DataSummary:
    """A table of logged data sets: sizes, label fractions, exploration and the action-evidence confounding."""

    paths: tyro.conf.Positional[list[Path]]
    """The data set directories."""
    out: Path | None = None
    """Also write the markdown here (and every summary beside it, as .json)."""

    def run(self) -> int:
        import numpy as np

        from cstwm_envs.metrics import table
        from cstwm_torchrl.data.datasets import action_evidence_correlation, read_rows, summarise

        if len(set(map(str, self.paths))) < len(self.paths):
            raise SystemExit("cstwm data-summary: a data set is given twice")
        summaries = {str(path): summarise(path) for path in self.paths}
        # the totals: fractions weighted by rows, the correlation over every set's pairs at once
        rows, _ = read_rows(self.paths, ["action", "evidence_target", "box_target", "segment_id"])
        total = {"rows": sum(s["rows"] for s in summaries.values()),
                 "episodes": sum(s["episodes"] for s in summaries.values()),
                 "action_evidence_correlation": action_evidence_correlation(rows)}
        for key in ("visible_fraction", "exploring_fraction", "contact_fraction", "near_fraction"):
            known = [s for s in summaries.values() if s[key] is not None]
            total[key] = (float(np.average([s[key] for s in known], weights=[s["rows"] for s in known]))
                          if len(known) == len(summaries) else None)

        def cells(name: str, s: dict) -> list[str]:
            c = s["action_evidence_correlation"]
            frac = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
            corr = lambda v: "n/a" if v is None else f"{v:+.2f}"  # noqa: E731
            return [name, str(s["rows"]), str(s["episodes"]), frac(s["visible_fraction"]), frac(s["exploring_fraction"]),
                    frac(s["contact_fraction"]), frac(s["near_fraction"]), frac(c["max_abs"]),
                    corr(c["omega"]["offset"]), corr(c["vx"]["area"])]

        text = table(["data set", "rows", "episodes", "visible", "exploring", "contact", "near (< 0.3 m)", "max abs r",
                      "r(omega, next offset)", "r(vx, next area)"],
                     [cells(name, s) for name, s in summaries.items()] + [cells("all", total)]) + "\n"
        print(text)
        if self.out is not None:
            from cstwm_torchrl.files import write_json, write_text

            write_text(self.out, text)
            write_json(self.out.with_suffix(".json"), {"sets": summaries, "all": total})
        return 0


@dataclass
class Contacts:
    """What cut the robot's moves in recorded benchmark episodes: walls or people, seen or not."""

    results: tyro.conf.Positional[Path]
    """A benchmark results directory."""
    methods: tuple[str, ...] = ()
    """Method labels (default: every method of its config.json with an episode that kept its actions)."""
    out: Path | None = None
    """Also write the markdown here (and the counts and moves beside it, as .json)."""
    moves: bool = False
    """Also list every cut move: where the robot moved (off the camera's axis), how fast, and the target's range."""

    def run(self) -> int:
        from cstwm_torchrl.evaluation.contacts import (contact_table, labels_with_actions, moves_table,
                                                       recorded_contacts)
        from cstwm_torchrl.files import write_json, write_text

        try:
            counts = recorded_contacts(self.results, list(self.methods) or labels_with_actions(self.results))
        except ValueError as error:
            raise SystemExit(f"cstwm contacts: {error}") from None
        text = (f"# What cut the robot's moves in {self.results}\n\nThe episodes that kept their actions, replayed "
                "in their planar worlds (`cstwm contacts`, cstwm_torchrl.evaluation.contacts): each cut move by what "
                "the robot met. A person is a distractor (in slide mode the target does not block); in view: in the "
                "camera's field of view within 2 m; moving outside the view: the commanded translation pointed "
                "outside the camera's field of view.\n\n" + contact_table(counts) + "\n")
        if self.moves:
            text += ("\n## Every cut move\n\nOff axis: the commanded translation's angle from the camera's axis; "
                     "target: the robot-target distance after the step; estimated range: the planner's, from its "
                     "detection (states files only).\n\n" + moves_table(counts) + "\n")
        print(text)
        if self.out is not None:
            write_text(self.out, text)
            write_json(self.out.with_suffix(".json"), {"results": str(self.results), "contacts": counts})
        return 0


def run_history(run: Path) -> list[dict]:
    """The validation history of a ``recipes/train_world_model.py`` run directory: ``{"step", FIGURE: value}`` per
    validation, from its ``provenance.json`` once it finished, else from its ``last/state.json``."""
    from cstwm_torchrl.files import read_json

    for source in (run / "provenance.json", run / "last" / "state.json"):
        if source.is_file():
            return read_json(source)["history"]
    raise SystemExit(f"cstwm run-histories: {run} holds no provenance.json or last/state.json (not a training run)")


@dataclass
class RunHistories:
    """The validation histories of world-model training runs side by side, at the steps every run validated."""

    runs: tyro.conf.Positional[list[Path]]
    """Run directories of recipes/train_world_model.py."""
    measures: list[str] = field(default_factory=lambda: ["evidence_mae_8", "visibility_auroc_8", "visibility_auroc_1"])
    """The validation figures to show (keys of the history, e.g. val_diffusion, copy_evidence_mae_8)."""
    every: int = 1000
    """Show the steps that are multiples of this (and the last step every run has reached)."""
    out: Path | None = None
    """Also write the markdown here (and the histories beside it, as .json)."""

    def run(self) -> int:
        from cstwm_envs.metrics import table
        from cstwm_torchrl.files import write_json, write_text

        if self.every < 1:
            raise SystemExit(f"cstwm run-histories: --every must be >= 1, got {self.every}")
        histories = {run.name: {h["step"]: h for h in run_history(run)} for run in self.runs}
        if len(histories) < len(self.runs):
            raise SystemExit("cstwm run-histories: two runs have the same directory name")
        for name, history in histories.items():
            missing = [m for m in self.measures if history and m not in next(iter(history.values()))]
            if missing:
                raise SystemExit(f"cstwm run-histories: {name}'s history has no {', '.join(missing)}")
        common = sorted(set.intersection(*(set(h) for h in histories.values())))
        if not common:
            raise SystemExit("cstwm run-histories: no step was validated by every run")
        steps = [step for step in common if step % self.every == 0 or step == common[-1]]
        figure = lambda value: "n/a" if value is None else f"{value:.3f}"  # noqa: E731
        text = ("# Validation histories\n\nEach run's own validation (recipes/train_world_model.py, fixed val "
                "material) at the steps every run reached.\n\n"
                + table(["step", *(f"{name} {m}" for name in histories for m in self.measures)],
                        [[str(step), *(figure(histories[name][step].get(m)) for name in histories for m in self.measures)]
                         for step in steps])
                + "\n\nBest step so far (lowest 8-step evidence MAE, what OUT/best holds):\n\n"
                + table(["run", "best step", "of steps", *self.measures],
                        [[name, str(best["step"]), str(max(history)), *(figure(best.get(m)) for m in self.measures)]
                         for name, history in histories.items()
                         for best in [min(history.values(), key=lambda h: h["evidence_mae_8"])]]))
        print(text)
        if self.out is not None:
            write_text(self.out, text + "\n")
            write_json(self.out.with_suffix(".json"), {name: list(h.values()) for name, h in histories.items()})
        return 0


def main(argv=None) -> int:
    command = tyro.extras.subcommand_cli_from_dict({"model-info": ModelInfo, "seal": Seal,
                                                    "clearance-labels": ClearanceLabels,
                                                    "free-space-labels": FreeSpaceLabels,
                                                    "people-space-labels": PeopleSpaceLabels,
                                                    "target-distance-labels": TargetDistanceLabels, "paired": Paired,
                                                    "data-summary": DataSummary, "contacts": Contacts,
                                                    "run-histories": RunHistories},
                                                   args=argv, prog="cstwm", description=__doc__)
    return command.run()


if __name__ == "__main__":
    sys.exit(main())
