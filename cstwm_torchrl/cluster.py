"""More than one machine: the Ray runtime that collection and evaluation fan out over.

``backend="ray"`` in :class:`~cstwm_torchrl.data.datasets.CollectionConfig` and in
:func:`~cstwm_torchrl.evaluation.run_benchmark` runs the simulator workers as Ray actors, one
process each, on whatever cluster :func:`ray_runtime` connects to:

- ``RAY_ADDRESS`` set (``ray start --head`` on one machine, ``ray start --address HEAD:6379`` on the
  others, then ``export RAY_ADDRESS=HEAD:6379``): that cluster;
- unset: a local Ray instance with this machine's cores, shut down when the work ends.

The driver (the process that calls ``collect`` or ``run_benchmark``) stays the one writer of the data
set or results directory: workers send episodes back and never write, so the directory's
:class:`~cstwm_torchrl.files.WriterLock` on the driver's machine covers the whole cluster. Every
node needs this package and its checkpoints installed at the same paths (``make setup``).

Ray is an optional dependency: ``pip install 'cstwm-torchrl[ray]'`` (``make setup`` installs it).
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator

BACKENDS = ("process", "ray")
"""Where the simulator workers run: spawned processes on this machine, or Ray actors (:func:`ray_runtime`)."""


def check_backend(backend: str) -> None:
    """Raise ``ValueError`` unless ``backend`` is one of :data:`BACKENDS` (a data set collected on Ray is read
    without Ray: only running on it needs it, :func:`ray_runtime`)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


@contextlib.contextmanager
def ray_runtime() -> Iterator:
    """The Ray runtime to run workers on: the one already initialised in this process, else the cluster at
    ``RAY_ADDRESS``, else a new local instance (shut down on exit; one that was running stays).

    Example:
        >>> with ray_runtime() as ray:
        ...     print(ray.cluster_resources()["CPU"])
    """
    if importlib.util.find_spec("ray") is None:
        raise ImportError("backend='ray' needs Ray: pip install 'cstwm-torchrl[ray]' (make setup installs it)")
    import ray

    started = not ray.is_initialized()
    if started:
        # no dashboard: its processes take a core of a small machine and nothing here reads it
        ray.init(include_dashboard=False)
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
