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

from importlib import import_module

_LAZY = {  # name: module, imported on first use (the detectors import without the simulator, the rest need it)
    **dict.fromkeys(("CollectionConfig", "collect", "open_dataset", "provenance", "read_rows"), "datasets"),
    **dict.fromkeys(("CNNEvidenceDetector", "EvidenceDetector", "GroundingDinoDetector", "SegmentationEvidence",
                     "load_detector"), "detectors"),
    "ExpertActor": "expert",
    **dict.fromkeys(("INFO_KEYS", "UnbatchedTrackingEnv", "make_env", "task_of"), "tracking_env"),
}
__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(f"cstwm_torchrl.data.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'cstwm_torchrl.data' has no attribute {name!r}")
