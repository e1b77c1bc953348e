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
from cstwm_torchrl.files import write_json
from cstwm_torchrl.options import check_options

OTHER_ON_TOP = 0.1  # image widths between the top humanoid's and the target's box centres: another person on top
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
    """JSON file for the results."""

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
        rows = read_rows([path], sorted({"rgb", evidence_key, box_key, "box_any", "box_target", "segment_id"}))[0]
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
    print(table(["data", *COLUMNS], [[name, *(str(r[c]) if isinstance(r[c], int) else f"{r[c]:.3f}" for c in COLUMNS)]
                                     for name, r in results.items()]))
    if args.out is not None:
        write_json(args.out, {"detector": args.detector, "labels": args.labels, "results": results})
    return results


if __name__ == "__main__":
    main()
