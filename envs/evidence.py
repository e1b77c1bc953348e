"""Evidence labels from the segmentation camera: the detector reading H = [H_vis, H_area] (paper Eq. 1).

The paper reads H with GroundingDINO and the prompt "humanoid": H_vis is the top box's
confidence and H_area its area over the image area. We emulate that reading exactly
from the segmentation image, for every humanoid in view (target and distractors):

- visible fraction f_i = (visible pixels of humanoid i) / (image pixels);
- confidence c_i = 1 - exp(-f_i / VIS_SCALE), with VIS_SCALE = 1% of the image: a
  humanoid covering 1% of the view scores 0.63, 3% scores 0.95, and partial occlusion
  lowers the score as it lowers the visible pixels (as a detector's confidence drops);
- a box is reported only when c_i >= BOX_THRESHOLD = 0.20 (GroundingDINO's box
  threshold in the paper's App. A, i.e. f_i >= 0.22%); otherwise H = [0, 0];
- the box is the bounding box of the humanoid's visible pixels, H_area = box area /
  image area.

"Any humanoid" evidence is the top-scoring box over the target and distractors, as a
"humanoid" prompt would give, so a look-alike distractor can fool it; "target"
evidence uses the target's pixels only (for metrics and privileged references).
The visibility threshold of the later learned detector and planner (0.35, paper) is
:data:`VISIBILITY_THRESHOLD`, i.e. f >= 0.43% of the image.
"""

from __future__ import annotations

import numpy as np

VIS_SCALE = 0.01
BOX_THRESHOLD = 0.20
VISIBILITY_THRESHOLD = 0.35


def confidence(pixel_fraction):
    """Detector-like confidence c = 1 - exp(-f / VIS_SCALE) of a visible pixel fraction f."""
    return 1.0 - np.exp(-np.asarray(pixel_fraction, dtype=np.float64) / VIS_SCALE)


def read_evidence(segmentation: np.ndarray, humanoid_ids: list[np.ndarray]) -> dict[str, np.ndarray]:
    """Evidence of each humanoid and of the top-scoring one from one segmentation image.

    Args:
        segmentation: [H, W] integer per-scene ids (0 = background).
        humanoid_ids: one id array per humanoid, the target first.

    Returns:
        dict with
        ``pixel_fraction`` [N] visible fraction per humanoid,
        ``evidence`` [N, 2] (H_vis, H_area) per humanoid (zeros below the box threshold),
        ``box`` [N, 4] (x0, y0, x1, y1) in [0, 1] image coordinates, -1 where no box,
        ``top`` index of the top-scoring humanoid or -1 when no box passes,
        ``evidence_any`` [2] and ``box_any`` [4]: the top-scoring humanoid's reading.
    """
    if segmentation.ndim != 2:
        raise ValueError(f"segmentation must be [H, W], got shape {segmentation.shape}")
    h, w = segmentation.shape
    n = len(humanoid_ids)
    fraction = np.zeros(n)
    evidence = np.zeros((n, 2))
    box = -np.ones((n, 4))
    for i, ids in enumerate(humanoid_ids):
        mask = np.isin(segmentation, ids)
        count = int(mask.sum())
        if count == 0:
            continue
        fraction[i] = count / (h * w)
        conf = float(confidence(fraction[i]))
        if conf < BOX_THRESHOLD:
            continue
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        x0, x1, y0, y1 = cols[0], cols[-1] + 1, rows[0], rows[-1] + 1
        box[i] = (x0 / w, y0 / h, x1 / w, y1 / h)
        evidence[i] = (conf, (x1 - x0) * (y1 - y0) / (h * w))
    top = int(np.argmax(evidence[:, 0])) if n and evidence[:, 0].max() > 0 else -1
    return {
        "pixel_fraction": fraction,
        "evidence": evidence,
        "box": box,
        "top": top,
        "evidence_any": evidence[top] if top >= 0 else np.zeros(2),
        "box_any": box[top] if top >= 0 else -np.ones(4),
    }


def evidence_scalar(h_vis, h_area):
    """The transition's scalar input 0.4 H_vis + 0.6 sqrt(H_area) (paper Sec. 3.2.1).

    Works on floats, numpy arrays and torch tensors alike (differentiable for tensors).
    """
    return 0.4 * h_vis + 0.6 * h_area ** 0.5
