"""Collection benchmark: transitions/s into the data set with 1 and 2 worker processes at
64 px, and bytes per stored transition.

Each setting collects the same planned episodes (expert with the default logging noise,
``apartment`` / ``train``, 2 distractors) into a fresh data set directory with
:func:`cstwm_torchrl.data.datasets.collect`; the time covers the whole call (worker start-up
included, which is why the ``--quick`` size understates the steady rate). Bytes per
transition = size of the committed rows' memmap files / rows (a shard is allocated for
the planned episodes; the figure counts what the rows need, not the preallocation).
The 2-worker speed-up is reported as a ratio measured in the same run.

Usage::

    python benchmarks/bench_collect.py [--episodes 6] [--quick] [--out benchmarks/results/bench_collect.json]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_env import machine_info  # noqa: E402

from cstwm_torchrl.data.datasets import CollectionConfig, collect, open_dataset  # noqa: E402
from cstwm_torchrl.files import write_json  # noqa: E402


def run(workers: int, episodes: int, steps: int) -> dict:
    config = CollectionConfig("apartment", "train", episodes=episodes, workers=workers, max_episode_steps=steps)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        manifest = collect(tmp, config, progress=False)
        seconds = time.perf_counter() - start
        buffer, _ = open_dataset(tmp)
        row = buffer[:1]
        bytes_per_row = sum(v.numel() * v.element_size() for k, v in row.items(True, True)
                            if k not in ("index",) and hasattr(v, "element_size"))
    return {"workers": workers, "episodes": episodes, "rows": manifest["rows"], "seconds": round(seconds, 2),
            "transitions_per_s": round(manifest["rows"] / seconds, 2), "bytes_per_transition": int(bytes_per_row)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=6)
    p.add_argument("--steps", type=int, default=100, help="max_episode_steps")
    p.add_argument("--quick", action="store_true", help="2 episodes of 40 steps")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_collect.json")
    args = p.parse_args(argv)
    episodes, steps = (2, 40) if args.quick else (args.episodes, args.steps)
    results = [run(1, episodes, steps), run(2, episodes, steps)]
    report = {"benchmark": "bench_collect", "machine": machine_info(), "quick": args.quick, "results": results,
              "speedup_2_workers": round(results[1]["transitions_per_s"] / results[0]["transitions_per_s"], 2)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, report)
    for r in results:
        print(f"  {r['workers']} worker(s): {r['transitions_per_s']} transitions/s ({r['rows']} rows in {r['seconds']} s), "
              f"{r['bytes_per_transition']} bytes/transition")
    print(f"  2 workers vs 1: x{report['speedup_2_workers']}\nwrote {args.out}")
    return report


if __name__ == "__main__":
    main()
