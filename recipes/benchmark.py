"""The closed-loop benchmark: every method on the same held-out episodes, with a report.

Usage (from the repository root):

    python recipes/benchmark.py --preset demo --out results/demo            # make demo, about 30 min
    python recipes/benchmark.py --preset full --out results/benchmark \
        --methods cst-wm pid bc expert random nwm=runs/cpu_nwm/best no_mask=runs/cpu_no_mask/best
    python recipes/benchmark.py --preset quick --methods cst-wm pid --out /tmp/smoke   # minutes
    RAY_ADDRESS=head:6379 python recipes/benchmark.py --preset full --out results/benchmark \
        --backend ray --workers 50                                          # one episode per Ray worker
    python recipes/benchmark.py --help                                      # every option, with its default

The options are the fields of :class:`~cstwm_torchrl.evaluation.config.BenchmarkConfig`; a preset
(:data:`~cstwm_torchrl.evaluation.config.PRESETS`) sets their values first, and any option given on
the command line replaces the preset's:

=========  ====================  =======================  =====  ==========  =====  =========
preset     methods               protocols                split  families    eps    max steps
=========  ====================  =======================  =====  ==========  =====  =========
``quick``  cst-wm, pid           standard,                val    hall        1      20
                                 distractor_crossing
``demo``   cst-wm, pid           standard, long_occlusion test   apartment   2      200
``full``   cst-wm, pid, bc,      all five                 test   both        5      200
           expert, random
=========  ====================  =======================  =====  ==========  =====  =========

Methods are written ``name[.seedK][=checkpoint[+latent_head]][@budget][:objective]`` (see
:mod:`cstwm_torchrl.evaluation.methods`): ``cst-wm`` is the shipped cpu checkpoint, ``NAME=DIR`` any
other transition checkpoint planned the same way, ``@robot`` another planner budget. A directory is
resumable: rerun the same command and only the missing episodes run; ``--report-only`` rewrites the
report.

Writes ``OUT/episodes/...`` (one JSON record per episode), ``OUT/videos/...`` (mp4s of the
first episodes of each cell), ``OUT/report.md`` / ``report.json`` (tables laid out like the
paper's tab:main_quantitative, tab:reacquisition and tab:extra_ablation_breakdown, with 95%
bootstrap intervals) and ``OUT/*.png``, and prints the report.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from cstwm_torchrl.cluster import BACKENDS
from cstwm_torchrl.evaluation import BenchmarkConfig, run_benchmark, write_report
from cstwm_torchrl.evaluation.config import PRESETS


@dataclass
class Args:
    """The closed-loop benchmark (recipes/benchmark.py)."""

    out: Path
    """The results directory (resumable)."""
    benchmark: BenchmarkConfig
    preset: Literal[tuple(PRESETS)] = "quick"
    """The named settings the other options start from."""
    report_only: bool = False
    """Only rewrite the report of OUT from its records."""
    plots: bool = True
    """Write the report's plots."""
    threads: int = 1
    """Torch threads of this process (recorded in each record). On 2 cores one is fastest when anything else
    runs: benchmarks/bench_planner.py --threads 1 2 measured a planning step 2.5 times slower with two.
    With --backend ray, the threads of each worker (each reserves as many CPUs)."""
    backend: Literal[BACKENDS] = "process"
    """Where the episodes run: one after another in this process, or on Ray workers (the cluster at RAY_ADDRESS,
    a local Ray instance when it is unset); this process writes every record either way (docs/scale.md)."""
    workers: int = 1
    """Ray workers (--backend ray)."""
    paired_with: tuple[str, ...] = ()
    """Method labels every method is also paired with in the report, beside PID and BC (e.g. a teacher)."""


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    # The preset decides the defaults of every other option, so it is read first.
    preset = argparse.ArgumentParser(add_help=False)
    preset.add_argument("--preset", default="quick", choices=list(PRESETS))
    known, _ = preset.parse_known_args(argv)
    default = Args(out=tyro.MISSING, benchmark=PRESETS[known.preset], preset=known.preset)
    args = tyro.cli(tyro.conf.OmitArgPrefixes[Args], args=argv, default=default, description=__doc__)
    if not args.report_only:
        done = run_benchmark(args.benchmark, args.out, threads=args.threads, backend=args.backend,
                             workers=args.workers)
        print(f"{done['ran']} episodes run ({done['skipped']} already done) in {done['seconds']:.0f} s")
    write_report(args.out, plots=args.plots, paired_with=args.paired_with)
    print((args.out / "report.md").read_text())


if __name__ == "__main__":
    main()
