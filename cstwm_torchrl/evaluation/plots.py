"""The benchmark report's plots: metric bars per cell, Re-acq against planning compute."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cstwm_torchrl.files import atomic_path


def plot_report(summary: dict, config: dict, out: Path, curves: dict | None = None) -> list[Path]:
    """Metric bars with 95% intervals per cell, and Re-acq against candidate passes per planning step
    (M T S N, :func:`~cstwm_torchrl.evaluation.stats.sample_passes`):
    a line per group of :func:`compute_curves` (its budgets on their common episodes), a point for
    every other planner (on all its recovery episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels, written = list(summary), []
    cells = sorted({c for s in summary.values() for c in s["cells"]})
    for metric in ("TR", "F", "CR_any", "Re-acq"):
        fig, ax = plt.subplots(figsize=(min(16.0, max(6.0, 0.25 * len(cells) * len(labels) + 2)), 3.5))
        width = 0.8 / len(labels)
        for i, label in enumerate(labels):
            aggs = [summary[label]["cells"].get(c, {}).get("metrics", {}).get(metric) for c in cells]
            mean = np.array([a["mean"] if a and a["count"] else np.nan for a in aggs])
            lo = np.array([a["lo"] if a and a["count"] else np.nan for a in aggs])
            hi = np.array([a["hi"] if a and a["count"] else np.nan for a in aggs])
            x = np.arange(len(cells)) + (i - (len(labels) - 1) / 2) * width
            ax.bar(x, mean, width, label=label, yerr=np.nan_to_num(np.stack([mean - lo, hi - mean])), capsize=2)
        ax.set_xticks(np.arange(len(cells)), [c.replace(f"-{config['split']}-", "\n") for c in cells], fontsize=7)
        ax.set_ylabel(metric)
        ax.legend(fontsize=7, ncol=min(4, len(labels)))
        ax.set_title(f"{metric}, mean and 95% bootstrap interval over episodes")
        fig.tight_layout()
        path = out / f"bars_{metric}.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120)
        plt.close(fig)
        written.append(path)
    curves = curves or {}
    on_curves = {q["label"] for c in curves.values() for q in c["points"]}
    planners = [label for label in labels if summary[label]["denoising_passes"] > 0 and summary[label]["recovery"]
                and summary[label]["recovery"]["Re-acq"]["count"] > 0 and label not in on_curves]
    if planners or curves:
        fig, ax = plt.subplots(figsize=(7.5, 3.5))
        for group, c in curves.items():
            points = [q for q in c["points"] if q["Re-acq"]["count"] > 0]
            if not points:  # no budget lost the target on the common episodes
                continue
            mean = np.array([q["Re-acq"]["mean"] for q in points])
            errors = np.stack([mean - [q["Re-acq"]["lo"] for q in points], [q["Re-acq"]["hi"] for q in points] - mean])
            ax.errorbar([q["sample_passes"] for q in points], mean, yerr=errors, fmt="o-", capsize=3,
                        label=f"{group} budgets ({c['episodes']} common episodes)")
        for label in planners:
            s = summary[label]
            a = s["recovery"]["Re-acq"]
            ax.errorbar([s["sample_passes"]], [a["mean"]],
                        yerr=[[a["mean"] - a["lo"]], [a["hi"] - a["mean"]]],
                        fmt="o", capsize=3, label=label)
        ax.set_xlabel("candidate denoising passes per planning step (M T S N)")
        ax.set_ylabel("Re-acq (recovery protocols)")
        ax.set_title("Re-acquisition against planning compute")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # beside the axes: points overlap
        fig.tight_layout()
        path = out / "reacq_vs_compute.png"
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120)
        plt.close(fig)
        written.append(path)
    return written
