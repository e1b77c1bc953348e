"""The record store of a benchmark directory: one JSON record per episode, and ``config.json``.

Layout of a benchmark directory (resumable: an episode whose record exists is not rerun)::

    OUT/config.json                                      the BenchmarkConfig, the weights of each label
    OUT/episodes/METHOD/FAMILY-SPLIT-PROTOCOL/seed_0003.json   one record per episode
    OUT/episodes/METHOD/FAMILY-SPLIT-PROTOCOL/seed_0003.states.safetensors   a planner's inputs per step
    OUT/videos/METHOD/FAMILY-SPLIT-PROTOCOL/seed_0000.mp4      the first ``videos`` of a cell
    OUT/report.json, OUT/report.md, OUT/*.png            :func:`~cstwm_torchrl.evaluation.report.write_report`

``config.json`` keeps the weights of each label (:func:`~cstwm_torchrl.evaluation.methods.method_weights`):
a checkpoint retrained at the same path is refused under a label that has episodes of the old weights,
instead of pooling with them. Files are written atomically and read without pickle; a record that
does not parse names its path. One process at a time runs a cell of a method: the runner holds the
:class:`~cstwm_torchrl.files.WriterLock` of ``OUT/episodes/METHOD/CELL`` while it runs it, so processes
started together on other methods or families share a directory and a second one on the same
cells is refused.
"""

from __future__ import annotations

import dataclasses
import fcntl
import os
from pathlib import Path

import torch

from cstwm_envs import metrics
from cstwm_torchrl.evaluation.config import BenchmarkConfig
from cstwm_torchrl.evaluation.methods import MethodSpec
from cstwm_torchrl.files import load_tensors, read_json, write_json


# settings added to BenchmarkConfig after directories were written without them: what those directories ran
SETTINGS_BEFORE_THEY_WERE_KEPT = {"rate_limit": "penalise", "contact": "stop", "precision": "float32", "compile": False}
# the MethodSpec fields a record's method_spec may predate, with their values then (their defaults)
SPEC_DEFAULTS = {f.name: f.default for f in dataclasses.fields(MethodSpec) if f.default is not dataclasses.MISSING}


def cell_name(family: str, split: str, protocol: str) -> str:
    return f"{family}-{split}-{protocol}"


def episode_path(out: Path, method: str, family: str, split: str, protocol: str, seed: int) -> Path:
    return cell_dir(out, method, family, split, protocol) / f"seed_{seed:04d}.json"


def cell_dir(out: Path, method: str, family: str, split: str, protocol: str) -> Path:
    """The directory of one method's records of one cell (the unit a runner locks)."""
    return Path(out) / "episodes" / method / cell_name(family, split, protocol)


def update_config(out: Path, config: BenchmarkConfig, weights: dict[str, dict[str, str]]) -> None:
    """Merge ``config`` and the methods' ``weights`` into ``out/config.json`` under an exclusive lock, so
    that processes started together on other methods or families of one directory all land in it."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".config.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        write_json(out / "config.json", _merged_config(out, config, weights))


def _merged_config(out: Path, config: BenchmarkConfig, weights: dict[str, dict[str, str]]) -> dict:
    """The directory's config after this run: the union of the methods, protocols and families run
    so far, the most episodes, and ``weights`` (``{label: method_weights}``) of every label run;
    raises if a fixed setting differs, or a label names another checkpoint or other weights."""
    path, new = out / "config.json", dict(config.to_dict(), weights=weights)
    if not path.exists():
        return new
    old = read_json(path)
    fixed = [k for k in new if k not in ("methods", "protocols", "families", "episodes", "videos", "weights")]
    old = {**SETTINGS_BEFORE_THEY_WERE_KEPT, **old}
    changed = [k for k in fixed if old.get(k) != new[k]]
    if changed:
        raise ValueError(f"{out} holds a benchmark with other settings "
                         f"({', '.join(f'{k}: {old.get(k)!r} -> {new[k]!r}' for k in changed)}); "
                         "use another directory")
    ours = {MethodSpec.parse(m).label: m for m in new["methods"]}
    theirs = {MethodSpec.parse(m).label: m for m in old["methods"]}
    clash = [label for label in ours if label in theirs and ours[label] != theirs[label]]
    if clash:
        raise ValueError(f"{out}: method label(s) {clash} were run as {[theirs[c] for c in clash]}, "
                         "another checkpoint or budget; give the new one another name")
    _check_weights(out, old.get("weights", {}), weights)
    unchecked = [label for label in weights if label not in old.get("weights", {})
                 and any((out / "episodes" / label).glob("*/seed_*.json"))]
    if unchecked:  # records written before digests were kept: new episodes could pool with other weights
        raise ValueError(f"{out}: the records of {unchecked} name no weights, so new episodes cannot be checked "
                         "against them; delete episodes/LABEL to rerun it, or give the method another label")
    merged = dict(new, episodes=max(old["episodes"], new["episodes"]), weights={**old.get("weights", {}), **weights})
    for key in ("methods", "protocols", "families"):
        merged[key] = old[key] + [v for v in new[key] if v not in old[key]]
    return merged


def _check_weights(where, old: dict[str, dict[str, str]], new: dict[str, dict[str, str]]) -> None:
    """Raise if a label of both ``{label: method_weights}`` maps names other weights in ``new``."""
    for label in sorted(set(old) & set(new)):
        changed = [f"{role} {old[label].get(role)} -> {new[label].get(role)}"
                   for role in sorted(set(old[label]) | set(new[label])) if old[label].get(role) != new[label].get(role)]
        if changed:
            raise ValueError(f"{where}: method {label!r} was run with other weights ({', '.join(changed)}); "
                             f"give the new weights another label, or delete episodes/{label} to rerun it")


def load_records(out: str | os.PathLike) -> list[dict]:
    """Every episode record under ``out/episodes`` (sorted by method, cell, seed).

    Each has ``method_spec``, the fields of its :class:`~cstwm_torchrl.evaluation.methods.MethodSpec`
    (for a record written before records kept them: parsed from its ``method``; a field it predates
    takes its default; here and only here),
    and every metric of :data:`cstwm_envs.metrics.METRIC_NAMES` (one a record predates is computed
    from its ``log``, here and only here, so that old and new records aggregate together).

    Raises:
        ValueError: two records of one label name other weights (their ``weights``, see
            :func:`method_weights`; records written before digests were kept have none, and pass).
    """
    records = [read_json(p) for p in sorted((Path(out) / "episodes").glob("*/*/seed_*.json"))]
    first: dict[str, dict] = {}
    for r in records:
        # a record written before records kept the spec, or before one of its fields: the field's default
        if "method_spec" not in r:
            r["method_spec"] = MethodSpec.parse(r["method"]).to_dict()
        r["method_spec"] = {**SPEC_DEFAULTS, **r["method_spec"]}
        if not set(metrics.METRIC_NAMES) <= set(r["metrics"]):
            r["metrics"] = {**metrics.episode_metrics(metrics.EpisodeLog.from_dict(r["log"])), **r["metrics"]}
        if "weights" in r:
            seen = first.setdefault(r["label"], r)
            if r["weights"] != seen["weights"]:
                where = [f"{cell_name(x['family'], x['split'], x['protocol'])} seed {x['seed']}" for x in (seen, r)]
                raise ValueError(f"{out}: the records of {r['label']!r} come from other weights ({where[0]}: "
                                 f"{seen['weights']}, {where[1]}: {r['weights']}); delete the stale ones and rerun")
    return records


def config_labels(config: dict) -> list[str]:
    """The labels of the methods of a ``config.json``, in the order they were given."""
    return [MethodSpec.parse(m).label for m in config["methods"]]


def load_episode_states(out: str | os.PathLike, label: str) -> list[tuple[dict, dict[str, torch.Tensor]]]:
    """(record, states) of every episode of planner ``label`` under ``out`` that saved its states
    (see :func:`run_episode`); safetensors only, nothing is unpickled."""
    pairs = []
    for path in sorted((Path(out) / "episodes" / label).glob("*/seed_*.json")):
        states = path.with_suffix(".states.safetensors")
        if states.exists():
            pairs.append((read_json(path), load_tensors(states)))
    return pairs
