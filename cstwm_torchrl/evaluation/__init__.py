"""The closed-loop benchmark: methods x protocols x scene families x episode seeds, one runner.

- :mod:`~cstwm_torchrl.evaluation.methods`: :class:`MethodSpec` and :func:`build_method`.
- :mod:`~cstwm_torchrl.evaluation.config`: :class:`BenchmarkConfig`, what a run covers.
- :mod:`~cstwm_torchrl.evaluation.runner`: :func:`run_episode` and :func:`run_benchmark` (resumable).
- :mod:`~cstwm_torchrl.evaluation.records`: the record store of a results directory.
- :mod:`~cstwm_torchrl.evaluation.stats`: aggregates, paired differences, seed spread, compute curves.
- :mod:`~cstwm_torchrl.evaluation.report` and :mod:`~cstwm_torchrl.evaluation.plots`: ``report.md``,
  ``report.json`` and the plots.

Example:
    >>> config = BenchmarkConfig(methods=["pid", "random"], protocols=["standard"], families=["hall"],
    ...                          split="val", episodes=2, max_steps=40)
    >>> run_benchmark(config, "results/bench_smoke")
    >>> report = write_report("results/bench_smoke")
"""

from cstwm_torchrl.evaluation.config import BenchmarkConfig
from cstwm_torchrl.evaluation.methods import BUILTIN_METHODS, MethodSpec, build_method, method_weights
from cstwm_torchrl.evaluation.records import load_episode_states, load_records
from cstwm_torchrl.evaluation.report import report_markdown, write_report
from cstwm_torchrl.evaluation.runner import run_benchmark, run_episode
from cstwm_torchrl.evaluation.stats import (compute_curves, paired_differences, paired_with_reference, seed_spread,
                                            summarise)

__all__ = ["BUILTIN_METHODS", "BenchmarkConfig", "MethodSpec", "build_method", "compute_curves", "load_episode_states",
           "load_records", "method_weights", "paired_differences", "paired_with_reference", "report_markdown",
           "run_benchmark", "run_episode", "seed_spread", "summarise", "write_report"]
