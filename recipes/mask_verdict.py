"""The mask verdict: does the full CST-WM rank counterfactual candidates better than w/o masking, over seeds?

Usage (from the repository root; each DIR a ``recipes/diagnose.py`` output on one scene family, whose
models are named VARIANT_sSEED, e.g. ``full_s0 full_s1 full_s2 no_mask_s0 ... nwm_s2``):

    python recipes/mask_verdict.py --diagnostics results/diagnostics/apartment results/diagnostics/hall \\
        --out results/diagnostics

What it does, top to bottom:

1. reads every DIR/diagnostics.json and groups its models by label (the name before ``_sSEED``), keeping each
   seed's per-state Spearman rho (planning-value consistency on the paired-intervention bank);
2. for the ``--full`` label against each of ``--against``, per family and over all families (the states of
   every family side by side; both labels need the same seeds in every family), the mean rho difference
   with a 95% interval over training seeds and states
   (:func:`~cstwm_torchrl.diagnostics.measures.seed_state_difference`), and what it says: the paper's
   direction (full ranks better: the interval above 0), reversed (below 0), or not resolved;
3. writes OUT/report.json and OUT/report.md (atomically).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

from cstwm_envs.metrics import table
from cstwm_torchrl.diagnostics.measures import seed_state_difference
from cstwm_torchrl.files import read_json, write_json, write_text

NAME = re.compile(r"^(?P<label>.+)_s(?P<seed>\d+)$")
RHO_GOAL = 0.55  # issue 23's bar for the full model's paired-intervention rho


@dataclass
class Args:
    """The mask verdict over training seeds (recipes/mask_verdict.py)."""

    diagnostics: list[Path]
    """recipes/diagnose.py output directories, one per scene family (models named VARIANT_sSEED)."""
    out: Path
    """Where report.json and report.md go."""
    full: str = "full"
    """The label of the masked model."""
    against: list[str] = field(default_factory=lambda: ["no_mask", "nwm"])
    """The labels it is compared with."""
    resamples: int = 2000
    """Bootstrap resamples of each interval."""

    def __post_init__(self):
        if not self.diagnostics:
            raise ValueError("--diagnostics takes one or more recipes/diagnose.py directories")
        if self.resamples < 1:
            raise ValueError(f"--resamples must be >= 1, got {self.resamples}")
        if self.full in self.against:
            raise ValueError(f"--full {self.full!r} is also in --against")


def per_state_rho(path: Path) -> tuple[str, dict[str, dict[int, list]]]:
    """A diagnostics directory's family and, per label and seed, its per-state Spearman rho (NaN where excluded)."""
    report = read_json(path / "diagnostics.json")
    family = report["interventions"]["family"]
    models: dict[str, dict[int, list]] = {}
    for result in report["results"]:
        match = NAME.match(result["model"])
        if match is None:
            continue  # not one of a seed series (e.g. the shipped cst-wm)
        if "per_state_spearman" not in result["ranking"]:
            raise ValueError(f"{path}/diagnostics.json: model {result['model']!r} has no per-state ranking; run "
                             "recipes/diagnose.py again (it recomputes caches that lack it)")
        rho = [np.nan if r is None else r for r in result["ranking"]["per_state_spearman"]]
        models.setdefault(match["label"], {})[int(match["seed"])] = rho
    return family, models


def verdict(difference: dict | None, full: str, other: str) -> str:
    if difference is None:
        return "no states"
    if difference["lo"] > 0:
        return f"{full} ranks better (the paper's direction)"
    if difference["hi"] < 0:
        return f"{other} ranks better (reversed)"
    return "not resolved (the interval spans 0)"


def compare(families: dict[str, dict], full: str, other: str, resamples: int) -> list[dict]:
    """Rows of the verdict table: each family, then all families together."""
    rows, pooled = [], {full: [], other: []}
    for family, models in families.items():
        missing = [label for label in (full, other) if label not in models]
        if missing:
            raise ValueError(f"the {family} diagnostics have no {' or '.join(missing)}_sSEED models")
        a, b = (np.array([models[label][s] for s in sorted(models[label])]) for label in (full, other))
        difference = seed_state_difference(a, b, n_resamples=resamples)
        rows.append({"families": [family], "seeds": {full: sorted(models[full]), other: sorted(models[other])},
                     "difference": difference, "verdict": verdict(difference, full, other)})
        pooled[full].append(a)
        pooled[other].append(b)
    if len(families) > 1:
        for label in (full, other):
            seeds = {family: sorted(models[label]) for family, models in families.items()}
            if len({tuple(s) for s in seeds.values()}) > 1:
                raise ValueError(f"{label} has other seeds in other families ({seeds}): the families cannot be pooled")
        difference = seed_state_difference(np.concatenate(pooled[full], 1), np.concatenate(pooled[other], 1),
                                           n_resamples=resamples)
        rows.append({"families": list(families), "seeds": rows[0]["seeds"], "difference": difference,
                     "verdict": verdict(difference, full, other)})
    return rows


def markdown(report: dict) -> str:
    full = report["full"]
    lines = ["# Mask verdict: paired-intervention ranking over training seeds", "",
             f"Spearman rho between each model's imagined scores of the bank's candidates and their simulated "
             f"outcomes, per state (recipes/diagnose.py), from {', '.join(report['sources'])}. A row's difference is "
             f"the mean over states of (mean over {full}'s seeds) minus (mean over the other's seeds), with a 95% "
             "bootstrap interval over both models' seeds and the states (recipes/mask_verdict.py).", ""]
    header = ["comparison", "families", "seeds", "states", f"rho {full}", "rho other", "difference [95%]", "verdict"]
    rows = []
    for other, comparisons in report["comparisons"].items():
        for row in comparisons:
            d = row["difference"]
            cells = ["0", "n/a", "n/a", "n/a"] if d is None else [
                str(d["states"]), f"{d['a']:.3f}", f"{d['b']:.3f}", f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]"]
            rows.append([f"{full} - {other}", " + ".join(row["families"]),
                         f"{len(row['seeds'][full])} / {len(row['seeds'][other])}", *cells, row["verdict"]])
    lines.append(table(header, rows))
    goal = report["full_rho_goal"]
    if goal["rho"] is not None:
        lines += ["", f"{full} over all families and seeds: rho {goal['rho']:.3f} (goal >= {goal['goal']}: "
                      f"{'met' if goal['met'] else 'missed'})."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__)
    families = {}
    for path in args.diagnostics:
        family, models = per_state_rho(path)
        if family in families:
            raise ValueError(f"two --diagnostics directories are of the {family} family")
        families[family] = models
    comparisons = {other: compare(families, args.full, other, args.resamples) for other in args.against}
    overall = next(iter(comparisons.values()))[-1]["difference"]
    rho = None if overall is None else overall["a"]
    report = {"sources": [str(p) for p in args.diagnostics], "full": args.full, "comparisons": comparisons,
              "full_rho_goal": {"rho": rho, "goal": RHO_GOAL, "met": rho is not None and rho >= RHO_GOAL}}
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "report.json", report)
    text = markdown(report)
    write_text(args.out / "report.md", text)
    print(text)
    return report


if __name__ == "__main__":
    main()
