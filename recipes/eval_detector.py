"""Score an evidence detector against the segmentation labels of logged data sets.

Usage (from the repository root):

    python recipes/eval_detector.py --detector learned \
        --data data/apartment/val data/hall/val data/apartment_long_occlusion/val data/hall_long_occlusion/val

``--detector`` is ``learned`` (the shipped CNN), ``learned-track`` (the shipped tracking detector), a
CNN checkpoint directory, or ``grounding-dino:PATH`` (a local GroundingDINO checkpoint). Prints a
markdown table, one row per data set and one for all of them together
(:func:`cstwm_torchrl.data.detectors.evaluate_detector`: MAE of H_vis, sqrt(H_area) and the scalar input,
visibility AUROC and accuracy at 0.35, box-centre error), and writes it as JSON with ``--out``.
``--labels target`` scores against the target's own labels instead of the top humanoid's: whether the
reading is of the target; each data set then gets a second row on its views where another person is the
top humanoid (the two label boxes' centres more than 0.1 image widths apart). A tracking detector is run along each logged segment as in closed loop
(:func:`~cstwm_torchrl.data.detectors.track_readings`: each view read with its own last box); a re-identifying
one (``learned-reid``) reads each view with the target description of its segment
(:func:`~cstwm_torchrl.data.detectors.segment_descriptions`).

    python recipes/eval_detector.py --detector learned-track --labels target --data data/evt/hall/val

``--ranges`` also scores the range the planner's target belief takes from each detection
(:func:`~cstwm_torchrl.planning.belief.target_range`) against the rows' robot-target distance (the
``target_distance`` label, ``cstwm target-distance-labels DIR``), on the views where the detector reads a visible
target: the area's k / sqrt(H_area), the feet range of the box's bottom edge and their mean (feet weights 0, 1 and
0.5), over all those views and over those within ``NEAR_BAND`` of the following distance r* = k / alpha of the
tracking objectives (alpha = 0.3), where the range term decides whether the robot closes in or backs off.

    cstwm target-distance-labels data/wm/apartment_standard/val data/wm/hall_standard/val
    python recipes/eval_detector.py --detector learned-reid --labels target --ranges \
        --data data/wm/apartment_standard/val data/wm/hall_standard/val
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import tyro

from cstwm_envs.metrics import table
from cstwm_torchrl.data.datasets import read_rows
from cstwm_torchrl.data.detectors import (ImageEvidenceDetector, ReidEvidenceDetector, TrackingEvidenceDetector,
                                          batched_readings, detector_checkpoint, load_detector, reading_scores,
                                          segment_descriptions, track_readings)
from cstwm_torchrl.files import write_json, write_text
from cstwm_torchrl.options import check_options
from cstwm_torchrl.planning.belief import detected, target_range
from cstwm_torchrl.planning.objective import RANGE_CONSTANT

OTHER_ON_TOP = 0.1  # image widths between the top humanoid's and the target's box centres: another person on top
FEET_WEIGHTS = (0.0, 1.0, 0.5)  # --ranges: the area estimate, the feet range, their mean
FOLLOWING_DISTANCE = RANGE_CONSTANT / 0.3  # r* of the tracking objectives (target_scale 0.3), m
NEAR_BAND = 0.4  # m either side of r*: the views --ranges also scores apart
COLUMNS = ("rows", "visible", "mae_h_vis", "mae_sqrt_area", "mae_scalar", "auroc_visibility", "accuracy_visibility",
           "centre_error")


@dataclass(kw_only=True)
class Args:
    """An evidence detector scored on logged data sets (recipes/eval_detector.py)."""

    detector: str = "learned"
    """'learned' (the shipped CNN), 'learned-track', 'learned-reid', a CNN checkpoint directory or
    'grounding-dino:PATH'."""
    labels: Literal["any", "target"] = "any"
    """The labels scored against: the top humanoid's ('any', what 'learned' learns) or the target's own."""
    data: list[Path]
    """Data set directories."""
    out: Path | None = None
    """JSON file for the results (and the printed tables beside it, as .md)."""
    ranges: bool = False
    """Also score the target belief's range estimates against the rows' target_distance label (module docstring)."""

    def __post_init__(self):
        if detector_checkpoint(self.detector) is None:  # the privileged reference: no weights, no images read
            raise ValueError(f"--detector {self.detector} does not read images (the segmentation reference scores 0 error)")
        check_options(self, non_empty=("data",))


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    detector = load_detector(args.detector)
    if not isinstance(detector, ImageEvidenceDetector):
        raise ValueError(f"--detector {args.detector} does not read images")
    evidence_key, box_key = f"evidence_{args.labels}", f"box_{args.labels}"

    def read(rows):
        """The detector's readings of the rows (evidence [N, 2], box [N, 4]), as in closed loop."""
        if isinstance(detector, TrackingEvidenceDetector):
            return track_readings(detector, rows["rgb"], rows["segment_id"])
        description = (segment_descriptions(rows["rgb"], rows["box_target"], rows["segment_id"])
                       if isinstance(detector, ReidEvidenceDetector) else None)
        return batched_readings(detector, rows["rgb"], description=description)

    def centre(box):
        return (box[:, 0] + box[:, 2]) / 2

    results, everything = {}, []
    for i, path in enumerate(args.data):
        keys = {"rgb", evidence_key, box_key, "box_any", "box_target", "segment_id", *(["target_distance"] * args.ranges)}
        rows = read_rows([path], sorted(keys))[0]
        rows["segment_id"] = rows["segment_id"] + 10 ** 6 * i  # segments of different sets never join
        with torch.no_grad():
            rows["read_evidence"], rows["read_box"] = read(rows)
        everything.append(rows)
    named = {str(path): rows for path, rows in zip(args.data, everything)}
    if len(args.data) > 1:
        named["all"] = torch.cat(everything)
    for name, rows in list(named.items()):
        results[name] = reading_scores(rows["read_evidence"], rows["read_box"], rows[evidence_key], rows[box_key])
        if args.labels == "target":
            # the rows where another person is the most salient: both boxes there, centres > 0.1 apart
            other = ((rows["box_any"][:, 0] >= 0) & (rows["box_target"][:, 0] >= 0)
                     & ((centre(rows["box_any"]) - centre(rows["box_target"])).abs() > OTHER_ON_TOP))
            if other.any():
                rows = rows[other]
                results[f"{name} (another person on top)"] = reading_scores(
                    rows["read_evidence"], rows["read_box"], rows[evidence_key], rows[box_key])
    cell = lambda value: str(value) if isinstance(value, int) else f"{value:.3f}"  # noqa: E731
    text = (f"# {args.detector} against the {args.labels} labels\n\n"
            + table(["data", *COLUMNS], [[name, *(cell(r[c]) for c in COLUMNS)] for name, r in results.items()]))
    ranges = {name: range_errors(rows) for name, rows in named.items()} if args.ranges else None
    if ranges is not None:
        columns = ("views", "bias", "mae", "p90", "near_views", "near_bias", "near_mae", "near_p90")
        text += (f"\n\nRange estimates (m) against the robot-target distance, views with a visible reading; near: "
                 f"within {NEAR_BAND} m of r* = {FOLLOWING_DISTANCE:.2f} m\n\n"
                 + table(["data", "feet weight", *columns],
                         [[name, f"{w:.1f}", *(cell(r[c]) for c in columns)]
                          for name, by_weight in ranges.items() for w, r in zip(FEET_WEIGHTS, by_weight)]))
    print(text)
    if args.out is not None:
        write_json(args.out, {"detector": args.detector, "labels": args.labels, "results": results,
                              **({"ranges": {name: dict(zip(map(str, FEET_WEIGHTS), r)) for name, r in ranges.items()}}
                                 if ranges is not None else {})})
        write_text(args.out.with_suffix(".md"), text + "\n")
    return results if ranges is None else {**results, "ranges": ranges}


def range_errors(rows) -> list[dict]:
    """Per feet weight of :data:`FEET_WEIGHTS`, the errors (estimate - distance, m) of the range estimates of the
    rows' readings with a visible target: over all those views and over those within :data:`NEAR_BAND` of r*."""
    seen = detected(rows["read_evidence"], rows["read_box"])
    distance = rows["target_distance"][:, 0]
    near = seen & ((distance - FOLLOWING_DISTANCE).abs() <= NEAR_BAND)

    def errors(error, where):
        e = error[where]
        if not len(e):
            return {"views": 0, "bias": float("nan"), "mae": float("nan"), "p90": float("nan")}
        return {"views": len(e), "bias": float(e.mean()), "mae": float(e.abs().mean()),
                "p90": float(e.abs().quantile(0.9))}

    out = []
    for weight in FEET_WEIGHTS:
        error = target_range(rows["read_evidence"], rows["read_box"], feet_weight=weight) - distance
        out.append({**errors(error, seen), **{f"near_{k}": v for k, v in errors(error, near).items()}})
    return out


if __name__ == "__main__":
    main()
