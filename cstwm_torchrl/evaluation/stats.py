"""Statistics over episode records: per-cell aggregates, paired differences, seed spread, compute curves.

Intervals are 95% bootstrap intervals over episodes (:func:`cstwm_envs.metrics.aggregate`).
"""

from __future__ import annotations

import numpy as np

from cstwm_envs import PROTOCOLS, metrics
from cstwm_torchrl.evaluation.methods import method_label
from cstwm_torchrl.evaluation.records import cell_name
from cstwm_torchrl.planning.cem import PlannerConfig


RECOVERY_PROTOCOLS = ("short_occlusion", "long_occlusion", "out_of_view", "distractor_crossing")
ABLATION_METRICS = ("F", "DRS", "CR_any", "Re-acq")
SPREAD_METRICS = ("TR", "F", "CR_any", "Re-acq")


def summarise(records: list[dict], n_resamples: int = 1000) -> dict:
    """Aggregate episode records per method and cell, and per method over the recovery protocols.

    Returns:
        ``{label: {"method", "method_spec", "denoising_passes", "sample_passes" (:func:`sample_passes`),
        "train_families", "cells": {cell: {"episodes",
        "wall_s_per_step", "metrics": aggregate}}, "protocols": {protocol: the same over the cells of every
        family}, "recovery": aggregate over all recovery-protocol
        episodes, "recovery_by_family": {family: aggregate over its recovery-protocol episodes},
        "all": aggregate over all its episodes, "terminated_by": {ending: count}, "wall_s_per_step"}}``;
        aggregates are :func:`cstwm_envs.metrics.aggregate` (mean, 95% bootstrap interval, count);
        ``train_families`` is None where the records do not say (the expert, random, older records).
    """
    grouped: dict = {}
    for r in records:
        grouped.setdefault(r["label"], {}).setdefault(cell_name(r["family"], r["split"], r["protocol"]), []).append(r)
    out = {}
    for label, cells in grouped.items():
        first = next(iter(cells.values()))[0]
        entry = {"method": first["method"], "method_spec": first["method_spec"],
                 "denoising_passes": first["denoising_passes"],
                 "sample_passes": sample_passes(first["method_spec"]["budget"], first["denoising_passes"]),
                 "train_families": first.get("train_families"), "cells": {}}
        recovery, by_family = [], {}
        for cell, rs in sorted(cells.items()):
            entry["cells"][cell] = {
                "episodes": len(rs), "seeds": [r["seed"] for r in rs], **_endings_and_wall_time(rs),
                "metrics": metrics.aggregate([r["metrics"] for r in rs], n_resamples=n_resamples)}
            for r in rs:
                if r["protocol"] in RECOVERY_PROTOCOLS:
                    recovery.append(r["metrics"])
                    by_family.setdefault(r["family"], []).append(r["metrics"])
        every = [r for rs in cells.values() for r in rs]
        by_protocol = {p: [r for r in every if r["protocol"] == p] for p in protocols_of(every)}
        entry["protocols"] = {p: {"episodes": len(rs), **_endings_and_wall_time(rs),
                                  "metrics": metrics.aggregate([r["metrics"] for r in rs], n_resamples=n_resamples)}
                              for p, rs in by_protocol.items()}
        entry["all"] = metrics.aggregate([r["metrics"] for r in every], n_resamples=n_resamples)
        entry.update(_endings_and_wall_time(every))
        entry["recovery"] = metrics.aggregate(recovery, n_resamples=n_resamples) if recovery else None
        entry["recovery_by_family"] = {f: metrics.aggregate(ms, n_resamples=n_resamples)
                                       for f, ms in sorted(by_family.items())}
        out[label] = entry
    return out


def protocols_of(records: list[dict]) -> list[str]:
    """The protocols of ``records`` in the task's order (:data:`cstwm_envs.PROTOCOLS`), unknown ones after."""
    ran = {r["protocol"] for r in records}
    return [p for p in PROTOCOLS if p in ran] + sorted(ran - set(PROTOCOLS))


def _endings_and_wall_time(records: list[dict]) -> dict:
    """How the episodes of ``records`` ended (counts) and their wall time per step (resets included)."""
    return {"wall_s_per_step": sum(r["wall_s"] for r in records) / max(1, sum(r["steps"] for r in records)),
            "terminated_by": {k: sum(r["terminated_by"] == k for r in records) for k in ("collision", "lost", "step_limit")}}


def _groups_of(records: list[dict], key) -> dict[str, list[str]]:
    """The labels of ``records`` grouped by ``key(method_spec)``, only the groups of two or more."""
    groups: dict[str, set[str]] = {}
    for r in records:
        groups.setdefault(key(r["method_spec"]), set()).add(r["label"])
    return {g: sorted(m) for g, m in sorted(groups.items()) if len(m) > 1}


def seed_groups(records: list[dict]) -> dict[str, list[str]]:
    """Labels that are training seeds of one method (the same name, budget and objective; ``NAME`` and
    ``NAME.seedK`` form group ``NAME``), only groups of two or more."""
    return _groups_of(records, lambda spec: method_label(spec["name"], spec["budget"], objective=spec["objective"]))


def budget_groups(records: list[dict]) -> dict[str, list[str]]:
    """Labels that plan one transition with other budgets (the same name, training seed and objective;
    ``NAME`` and ``NAME@BUDGET`` form group ``NAME``), only groups of two or more."""
    return _groups_of(records, lambda spec: method_label(spec["name"], seed=spec["seed"], objective=spec["objective"]))


def _common_episodes(records: list[dict], members: list[str]) -> list[list[dict]]:
    """Per label of ``members``, its records of the episodes (cell, episode seed) that every member ran,
    in one order; empty lists if there is none."""
    by_label: dict[str, dict] = {m: {} for m in members}
    for r in records:
        if r["label"] in by_label:
            by_label[r["label"]][cell_name(r["family"], r["split"], r["protocol"]), r["seed"]] = r
    common = sorted(set.intersection(*(set(episodes) for episodes in by_label.values())))
    return [[by_label[m][k] for k in common] for m in members]


PAIRED_METRICS = ("TR", "F", "Re-acq")
PAIRED_REFERENCE = "pid"  # the report pairs every other method with the deployable non-learned tracker
PAIRED_REFERENCES = (PAIRED_REFERENCE, "bc")  # ... and with the learned reactive baseline


def paired_differences(records: list[dict], reference: list[dict], names: tuple[str, ...] = PAIRED_METRICS,
                       n_resamples: int = 1000) -> dict:
    """One method minus another on the episodes both ran: the sensitive comparison on identical episodes.

    Args:
        records: the records of one method (any directories; only cell and episode seed are matched).
        reference: the records of the method it is compared with.
        names: the metrics to difference.
        n_resamples: bootstrap resamples of the interval.

    Returns:
        ``{"episodes": n common episodes, "metrics": {name: {"mean", "lo", "hi", "count"}} of the
        per-episode differences (:func:`cstwm_envs.metrics.aggregate`: a metric undefined in either
        episode, Re-acq without a loss event, is left out, so ``count`` may be below ``episodes``),
        "better": {name: episodes where the method scored higher}, "worse": {name: ... lower}}``.

    Example:
        >>> records = load_records("results/benchmark_projected")
        >>> mine = [r for r in records if r["label"] == "cst-wm"]
        >>> old = [r for r in load_records("results/benchmark") if r["label"] == "cst-wm"]
        >>> paired_differences(mine, old)["metrics"]["TR"]      # the mean difference and its interval
    """
    for name, rs in (("records", records), ("reference", reference)):
        labels = sorted({r["label"] for r in rs})
        if len(labels) > 1:  # two methods' records of one episode would overwrite each other
            raise ValueError(f"{name} must hold the records of one method, got labels {labels}")

    def by_episode(rs):
        return {(cell_name(r["family"], r["split"], r["protocol"]), r["seed"]): r["metrics"] for r in rs}

    ours, theirs = by_episode(records), by_episode(reference)
    common = sorted(set(ours) & set(theirs))
    differences = [{m: ours[k][m] - theirs[k][m] for m in names} for k in common]
    return {"episodes": len(common),
            "metrics": metrics.aggregate(differences, n_resamples=n_resamples) if common else {},
            "better": {m: sum(d[m] > 0 for d in differences) for m in names},
            "worse": {m: sum(d[m] < 0 for d in differences) for m in names}}


def paired_with_reference(records: list[dict], reference: str = PAIRED_REFERENCE) -> dict:
    """:func:`paired_differences` of every label of ``records`` against the label ``reference``
    (``{label: ...}``; empty if the reference has no records)."""
    labels = list(dict.fromkeys(r["label"] for r in records))
    if reference not in labels:
        return {}
    theirs = [r for r in records if r["label"] == reference]
    return {label: paired_differences([r for r in records if r["label"] == label], theirs)
            for label in labels if label != reference}


def _pooled_means(entry: dict, names: tuple[str, ...] = ABLATION_METRICS) -> dict[str, float]:
    """A method's pooled values: each metric but Re-acq as the mean of its cell means, Re-acq over its
    recovery episodes."""
    out = {}
    for metric in names:
        if metric == "Re-acq":
            rec = entry["recovery"]
            out[metric] = rec[metric]["mean"] if rec and rec[metric]["count"] > 0 else float("nan")
            continue
        means = [c["metrics"][metric]["mean"] for c in entry["cells"].values() if c["metrics"][metric]["count"] > 0]
        out[metric] = float(np.mean(means)) if means else float("nan")
    return out


def seed_spread(records: list[dict]) -> dict:
    """The spread over training seeds of every group of :func:`seed_groups`, on the episodes that all
    of its seeds ran (the same cell and episode seed), so that a seed with fewer episodes does not
    move the comparison.

    Returns:
        ``{group: {"members": [label], "episodes": n common, "per_seed": {label: {metric: value}},
        "loss_episodes": {label: episodes with a loss event (Re-acq's n)}, "mean": {metric: value},
        "std": {metric: value}}}`` over :data:`SPREAD_METRICS`; a
        metric no seed defines is NaN, and a group with no common episode is left out.
    """
    out = {}
    for group, members in seed_groups(records).items():
        common = _common_episodes(records, members)
        if not common[0]:
            continue
        per_seed, loss_episodes = {}, {}
        for m, rs in zip(members, common):
            entry = summarise(rs, n_resamples=1)[m]
            per_seed[m] = _pooled_means(entry, SPREAD_METRICS)
            loss_episodes[m] = entry["recovery"]["Re-acq"]["count"] if entry["recovery"] else 0
        stats = {}
        for name, fn in (("mean", np.mean), ("std", np.std)):
            stats[name] = {}
            for metric in SPREAD_METRICS:
                values = [v[metric] for v in per_seed.values() if not np.isnan(v[metric])]
                stats[name][metric] = float(fn(values)) if values else float("nan")
        out[group] = {"members": members, "episodes": len(common[0]), "per_seed": per_seed,
                      "loss_episodes": loss_episodes, **stats}
    return out


def sample_passes(budget: str, denoising_passes: int) -> int:
    """Denoising passes per planning step times the candidates N of the planner ``budget`` (M T S N): the
    paper's compute axis in units of one candidate's pass."""
    return denoising_passes * PlannerConfig(budget).planner_budget.candidates


def compute_curves(records: list[dict], n_resamples: int = 1000) -> dict:
    """Re-acquisition against planning compute (the paper's fig:runtime_pareto): for every group of
    :func:`budget_groups`, Re-acq of each budget on the recovery-protocol episodes that every budget
    of the group ran, so that the budgets are compared on the same episodes.

    Returns:
        ``{group: {"episodes": n common recovery episodes, "points": [{"label", "denoising_passes",
        "sample_passes" (:func:`sample_passes`), "wall_s_per_step", "Re-acq": aggregate (its count:
        episodes with a loss event)}] in order of sample passes}}``; a group with no common recovery
        episode is left out.
    """
    recovery = [r for r in records if r["protocol"] in RECOVERY_PROTOCOLS]
    out = {}
    for group, members in budget_groups(recovery).items():
        common = _common_episodes(recovery, members)
        if not common[0]:
            continue
        points = []
        for m, rs in zip(members, common):
            entry = summarise(rs, n_resamples=n_resamples)[m]
            points.append({"label": m, "denoising_passes": entry["denoising_passes"],
                           "sample_passes": entry["sample_passes"],
                           "wall_s_per_step": entry["wall_s_per_step"], "Re-acq": entry["recovery"]["Re-acq"]})
        out[group] = {"episodes": len(common[0]), "points": sorted(points, key=lambda q: q["sample_passes"])}
    return out
