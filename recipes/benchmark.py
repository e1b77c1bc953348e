"""The closed-loop benchmark: every method on the same held-out episodes, with a report.

Usage (from the repository root):

    python recipes/benchmark.py --preset demo --out results/demo            # make demo, about 10 min
    python recipes/benchmark.py --preset full --out results/benchmark \
        --methods cst-wm pid bc expert random nwm=runs/cpu_nwm/best no_mask=runs/cpu_no_mask/best
    python recipes/benchmark.py --preset quick --methods cst-wm pid --out /tmp/smoke   # minutes

Presets (any option given on the command line replaces the preset's value):

=========  ====================  =======================  =====  ==========  =====  =========
preset     methods               protocols                split  families    eps    max steps
=========  ====================  =======================  =====  ==========  =====  =========
``quick``  cst-wm, pid           standard, long_occlusion val    hall        1      20
``demo``   cst-wm, pid           standard, long_occlusion test   apartment   3      200
``full``   cst-wm, pid, bc,      all five                 test   both        5      200
           expert, random
=========  ====================  =======================  =====  ==========  =====  =========

Methods are written ``name[=checkpoint][@budget]`` (see :mod:`cstwm_torchrl.evaluation`):
``cst-wm`` is the shipped cpu checkpoint, ``NAME=DIR`` any other transition checkpoint planned
the same way, ``@robot`` another planner budget. A directory is resumable: rerun the same
command and only the missing episodes run; ``--report-only`` rewrites the report.

Writes ``OUT/episodes/...`` (one JSON record per episode), ``OUT/videos/...`` (mp4s of the
first episodes of each cell), ``OUT/report.md`` / ``report.json`` (tables laid out like the
paper's tab:main_quantitative, tab:reacquisition and tab:extra_ablation_breakdown, with 95%
bootstrap intervals) and ``OUT/*.png``, and prints the report.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cstwm_envs
from cstwm_torchrl.evaluation import BenchmarkConfig, run_benchmark, write_report
from cstwm_torchrl.planning.cem import RATE_LIMITS

PRESETS = {
    "quick": dict(methods=["cst-wm", "pid"], protocols=["standard", "long_occlusion"], families=["hall"],
                  split="val", episodes=1, max_steps=20, videos=1),
    "demo": dict(methods=["cst-wm", "pid"], protocols=["standard", "long_occlusion"], families=["apartment"],
                 split="test", episodes=3, max_steps=200, videos=1),
    "full": dict(methods=["cst-wm", "pid", "bc", "expert", "random"], protocols=list(cstwm_envs.PROTOCOLS),
                 families=list(cstwm_envs.FAMILIES), split="test", episodes=5, max_steps=200, videos=1),
}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="quick", choices=sorted(PRESETS))
    p.add_argument("--methods", nargs="+", help="name[=checkpoint][@budget] ...")
    p.add_argument("--protocols", nargs="+", choices=list(cstwm_envs.PROTOCOLS))
    p.add_argument("--families", nargs="+", choices=list(cstwm_envs.FAMILIES))
    p.add_argument("--split", choices=list(cstwm_envs.SPLITS))
    p.add_argument("--episodes", type=int, help="episodes per cell (seeds seed-start ..)")
    p.add_argument("--seed-start", type=int)
    p.add_argument("--max-steps", type=int)
    p.add_argument("--videos", type=int, help="mp4s for the first K episodes of each cell")
    p.add_argument("--detector", help="evidence detector of PID and the planners (learned, segmentation, DIR)")
    p.add_argument("--planner-seed", type=int)
    p.add_argument("--rate-limit", choices=list(RATE_LIMITS),
                   help="planners: project samples through the platform's rate limiter before scoring "
                        "(default) or penalise those that break delta_max (the paper's A_valid term)")
    p.add_argument("--report-only", action="store_true", help="only rewrite the report of OUT")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    if not args.report_only:
        settings = dict(PRESETS[args.preset])
        for key in ("methods", "protocols", "families", "split", "episodes", "seed_start", "max_steps", "videos",
                    "detector", "planner_seed", "rate_limit"):
            if getattr(args, key) is not None:
                settings[key] = getattr(args, key)
        try:
            config = BenchmarkConfig(**settings)
        except ValueError as error:
            p.error(str(error))
        done = run_benchmark(config, args.out)
        print(f"{done['ran']} episodes run ({done['skipped']} already done) in {done['seconds']:.0f} s")
    write_report(args.out, plots=not args.no_plots)
    print((args.out / "report.md").read_text())


if __name__ == "__main__":
    main()
