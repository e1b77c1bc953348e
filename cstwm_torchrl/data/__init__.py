"""The data's path into the model: the simulator as a TorchRL env, the logging expert, logged data
sets and the target-evidence detectors (the paper's Figure 2a: H from the current frame).

- :mod:`~cstwm_torchrl.data.tracking_env`: :func:`make_env`, ``CSTWM-Track-v0`` as a TorchRL env, and
  :func:`task_of`, the live task under it.
- :mod:`~cstwm_torchrl.data.expert`: :class:`ExpertActor`, the noisy privileged logging policy.
- :mod:`~cstwm_torchrl.data.datasets`: :func:`collect` and :func:`open_dataset`, logged episodes in
  replay-buffer storage, with provenance and precomputed latents.
- :mod:`~cstwm_torchrl.data.detectors`: :func:`load_detector`, the evidence detectors (segmentation
  reference, the shipped RGB CNN, GroundingDINO).
"""

from cstwm_torchrl.data.datasets import CollectionConfig, collect, open_dataset, provenance, read_rows
from cstwm_torchrl.data.detectors import (CNNEvidenceDetector, EvidenceDetector, GroundingDinoDetector,
                                          SegmentationEvidence, load_detector)
from cstwm_torchrl.data.expert import ExpertActor
from cstwm_torchrl.data.tracking_env import INFO_KEYS, UnbatchedTrackingEnv, make_env, task_of

__all__ = ["INFO_KEYS", "CNNEvidenceDetector", "CollectionConfig", "EvidenceDetector", "ExpertActor",
           "GroundingDinoDetector", "SegmentationEvidence", "UnbatchedTrackingEnv", "collect", "load_detector",
           "make_env", "open_dataset", "provenance", "read_rows", "task_of"]
