"""The benchmark report: ``report.md`` (tables laid out like the paper's) and ``report.json``."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

import cstwm_envs
from cstwm_envs.metrics import table
from cstwm_torchrl.evaluation.methods import SEED_SUFFIX
from cstwm_torchrl.evaluation.plots import plot_report
from cstwm_torchrl.evaluation.records import SETTINGS_BEFORE_THEY_WERE_KEPT, cell_name, config_labels, load_records
from cstwm_torchrl.evaluation.stats import (ABLATION_METRICS, PAIRED_METRICS, PAIRED_REFERENCES, RECOVERY_PROTOCOLS,
                                            SPREAD_METRICS, _pooled_means, compute_curves, paired_with_reference,
                                            protocols_of, seed_spread, summarise)
from cstwm_torchrl.files import read_json, write_json, write_text


# Columns of the tables; which paper table each one mirrors is said in the report.
MAIN_METRICS = ("SR", "TR", "CR_any", "F", "DRS", "ES")
RECOVERY_METRICS = ("Re-acq", "TTR", "Post-F", "Rec-ES")
TRANSFER_METRICS = ("TR", "F", "DRS", "CR_any", "ES")
PROTOCOL_METRICS = ("TR", "CR", "CR_contact", "contact_rate")  # the per-protocol table: tracking, and both kinds of collision
RATE_LIMIT_WORDS = {"project": "through the platform's rate limiter before scoring",
                    "penalise": "scored as drawn, with the A_valid penalty for breaking the rate limit"}


def _cell(agg: dict | None, metric: str, precision: int = 2) -> str:
    if agg is None or metric not in agg or agg[metric]["count"] == 0:
        return "n/a"
    a = agg[metric]
    return f"{a['mean']:.{precision}f} [{a['lo']:.{precision}f}, {a['hi']:.{precision}f}]"


def _number(value: float) -> str:
    return "n/a" if np.isnan(value) else f"{value:.2f}"


def report_markdown(summary: dict, config: dict, spread: dict | None = None, curves: dict | None = None,
                    paired: dict | None = None) -> str:
    """The report's tables (mean [95% bootstrap CI] over episodes; ``n`` = episodes), with the spread
    over training seeds of :func:`seed_spread`, the budgets of :func:`compute_curves` and the
    differences of :func:`paired_with_reference` where given (``{reference: {label: ...}}``)."""
    labels = list(summary)
    families = config["families"]
    split = config["split"]
    rate_limit = {**SETTINGS_BEFORE_THEY_WERE_KEPT, **config}["rate_limit"]
    recorded = [label in summary for label in config_labels(config)]
    methods = ", ".join(m for m, r in zip(config["methods"], recorded) if r)
    waiting = [m for m, r in zip(config["methods"], recorded) if not r]  # asked for, no episode recorded yet
    methods += f" (no records yet: {', '.join(waiting)})" if waiting else ""
    parts = [f"# Closed-loop benchmark ({split} split)\n",
             f"Methods: {methods}. Episode seeds {config['seed_start']}.."
             f"{config['seed_start'] + config['episodes'] - 1} per cell, max {config['max_steps']} steps, "
             f"{config['detector']} detector, planners' samples {RATE_LIMIT_WORDS[rate_limit]}. "
             "Cells: mean [95% bootstrap interval over episodes]. "
             "CR_any: the episode came within 0.5 m of the target or a move was blocked. "
             "The paper's numbers are not reproduced here; the tables only mirror its layouts.\n"]
    parts += _headline_section(summary, families, split)
    if "standard" in config["protocols"]:
        parts.append("## Standard tracking (layout of the paper's tab:main_quantitative)\n")
        for family in families:
            cell = cell_name(family, split, "standard")
            rows = [[label, str(summary[label]["cells"].get(cell, {}).get("episodes", 0))]
                    + [_cell(summary[label]["cells"].get(cell, {}).get("metrics"), m) for m in MAIN_METRICS]
                    for label in labels]
            parts += [f"### {family}\n", table(["Method", "n", *MAIN_METRICS], rows), ""]
    recovery = [p for p in config["protocols"] if p in RECOVERY_PROTOCOLS]
    if recovery:
        parts.append("## Recovery after target loss (layout of the paper's tab:reacquisition)\n")
        for family in families:
            first, second = RECOVERY_METRICS[:2], RECOVERY_METRICS[2:]  # (Re-acq, TTR), (Post-F, Rec-ES)
            header = ["Method"] + [f"{p} {m}" for p in recovery for m in ("n", *first)]
            rows, rows2 = [], []
            for label in labels:
                cells = [summary[label]["cells"].get(cell_name(family, split, p), {}) for p in recovery]
                rows.append([label] + [x for c in cells for x in
                                       (str(c.get("metrics", {}).get("Re-acq", {}).get("count", 0)),
                                        _cell(c.get("metrics"), "Re-acq"), _cell(c.get("metrics"), "TTR", 1))])
                rows2.append([label] + [_cell(c.get("metrics"), m) for c in cells for m in second])
            header2 = ["Method"] + [f"{p} {m}" for p in recovery for m in second]
            parts += [f"### {family}\n", "n = episodes with a loss event (Re-acq is defined only there).\n",
                      table(header, rows), "", table(header2, rows2), ""]
    parts += _protocol_section(summary)
    parts.append("## All protocols pooled per method (layout of the paper's tab:extra_ablation_breakdown)\n")
    rows = []
    for label in labels:
        pooled = _pooled_means(summary[label])
        rows.append([label, str(summary[label]["denoising_passes"])]
                    + ["n/a" if np.isnan(pooled[m]) else f"{pooled[m]:.2f}" for m in ABLATION_METRICS[:3]]
                    + [_cell(summary[label]["recovery"], "Re-acq")])
    parts += ["F, DRS, CR_any: the mean of the per-cell means; Re-acq: over all recovery-protocol episodes.\n",
              table(["Method", "passes/step", *ABLATION_METRICS], rows), ""]
    parts += _transfer_section(summary, families, split)
    if spread:
        parts.append("## Spread over training seeds\n")
        rows = []
        for group, g in spread.items():
            for label, values in g["per_seed"].items():
                rows.append([label, str(g["episodes"])] + [_number(values[m]) for m in SPREAD_METRICS[:-1]]
                            + [f"{_number(values['Re-acq'])} (n={g['loss_episodes'][label]})"])
            rows.append([f"**{group}: mean ± std over {len(g['per_seed'])} seeds**", str(g["episodes"])]
                        + [f"{g['mean'][m]:.2f} ± {g['std'][m]:.2f}" if not np.isnan(g["mean"][m]) else "n/a"
                           for m in SPREAD_METRICS])
        parts += [f"Methods named NAME{SEED_SUFFIX}K are training seeds of NAME. Only the episodes that every seed "
                  "of a group ran (the same cells and episode seeds; n) are compared. Per seed: TR, F and CR_any as the "
                  "mean of the cell means, Re-acq over the recovery-protocol episodes with a loss event; then the "
                  "mean ± population standard deviation over the seeds.\n",
                  table(["Method", "n", *SPREAD_METRICS], rows), ""]
    if curves:
        parts.append("## Re-acquisition against planning compute (the data of the paper's fig:runtime_pareto)\n")
        rows = [[q["label"], str(q["denoising_passes"]), str(q["sample_passes"]), f"{q['wall_s_per_step']:.3f}",
                 str(c["episodes"]),
                 f"{_cell(q, 'Re-acq')} (n={q['Re-acq']['count']})"] for c in curves.values() for q in c["points"]]
        parts += ["One transition planned with other budgets (NAME@BUDGET), compared on the recovery-protocol "
                  "episodes that every budget of it ran (n episodes; Re-acq's n: those with a loss event). Wall time "
                  "per step as measured, on a shared machine.\n",
                  table(["Method", "passes/step (M T S)", "x candidates (M T S N)", "wall s/step", "episodes",
                          "Re-acq"], rows), ""]
    for reference, pairs in (paired or {}).items():
        if pairs:
            parts += [f"## Paired with {reference} on the same episodes\n", paired_table(pairs, reference), ""]
    parts.append("## Episode endings and compute\n")
    rows = []
    for label in labels:
        for cell, c in summary[label]["cells"].items():
            t = c["terminated_by"]
            rows.append([label, cell, str(c["episodes"]), str(t["collision"]), str(t["lost"]), str(t["step_limit"]),
                         f"{c['wall_s_per_step']:.3f}"])
    parts += [table(["Method", "cell", "episodes", "collision", "lost", "step limit", "wall s/step"], rows), ""]
    return "\n".join(parts)


def paired_table(pairs: dict, reference: str) -> str:
    """The markdown of paired differences ``{label: paired_differences(...)}`` against ``reference`` (a
    method, or another run of each method), with the sentence that says how to read it."""
    rows = [[label, str(p["episodes"])] + [
        f"{_cell(p['metrics'], m)} (n={p['metrics'][m]['count']}; {p['better'][m]} / {p['worse'][m]})"
        if p["metrics"] else "n/a" for m in PAIRED_METRICS] for label, p in pairs.items()]
    return (f"Per-episode difference method minus {reference} on the episodes both ran, mean [95% bootstrap "
            "interval]; n = episodes where the metric is defined for both (Re-acq: a loss event in both), then how "
            "many of them the method scored higher / lower.\n\n"
            + table(["Method", "common episodes", *(f"{m} difference" for m in PAIRED_METRICS)], rows))


def _headline_section(summary: dict, families: list[str], split: str) -> list[str]:
    """One row per method: TR on the standard protocol per family, F there (the mean of the family
    means), CR_any over all its episodes, Re-acq over its recovery episodes, how its episodes ended
    and the wall time per step (the README's table)."""
    header = (["Method"] + [f"TR, {f} standard" for f in families]
              + ["F, standard (mean of families)", "CR_any (episodes)", "Re-acq, recovery (n)",
                 "endings: collision / lost / step limit", "wall s/step"])
    rows = []
    for label, e in summary.items():
        standard = [e["cells"].get(cell_name(f, split, "standard"), {}).get("metrics") for f in families]
        f_means = [m["F"]["mean"] for m in standard if m and m["F"]["count"] > 0]
        rec = e["recovery"]
        t = e["terminated_by"]
        rows.append([label] + [_cell(m, "TR") for m in standard]
                    + [f"{np.mean(f_means):.2f}" if f_means else "n/a",
                       f"{e['all']['CR_any']['mean']:.2f} ({e['all']['CR_any']['count']})",
                       f"{_cell(rec, 'Re-acq')} (n={rec['Re-acq']['count'] if rec else 0})",
                       f"{t['collision']} / {t['lost']} / {t['step_limit']}", f"{e['wall_s_per_step']:.2f}"])
    return ["## Headline per method\n", "TR: mean [95% bootstrap interval] over the standard-protocol episodes "
            "of a family; Re-acq over the recovery-protocol episodes that had a loss event.\n",
            table(header, rows), ""]


def _protocol_section(summary: dict) -> list[str]:
    """Per method, one row per protocol (the families pooled) and one for all its episodes: TR, EVT-Bench's CR,
    CR_contact, the contact rate (each the mean over episodes), Re-acq over the episodes with a loss event and
    how the episodes ended."""
    header = ["Method", "protocol", "n", *PROTOCOL_METRICS, "Re-acq (n)", "endings: collision / lost / step limit"]
    rows = []
    for label, e in summary.items():
        groups = [(p, c["episodes"], c["metrics"], c["terminated_by"]) for p, c in e["protocols"].items()]
        if len(groups) > 1:
            groups.append(("**all**", sum(g[1] for g in groups), e["all"], e["terminated_by"]))
        for protocol, n, agg, t in groups:
            rate = agg["contact_rate"]["mean"]  # three decimals: a few contact steps in hundreds
            rows.append([label, protocol, str(n)] + [_number(agg[m]["mean"]) for m in PROTOCOL_METRICS[:-1]]
                        + ["n/a" if np.isnan(rate) else f"{rate:.3f}",
                           f"{_number(agg['Re-acq']['mean'])} (n={agg['Re-acq']['count']})",
                           f"{t['collision']} / {t['lost']} / {t['step_limit']}"])
    return ["## Per protocol, both families pooled\n",
            "Means over the episodes of a protocol (and over all of a method's episodes): CR, the robot came within "
            "0.5 m of the target (EVT-Bench's); CR_contact, a move was blocked at least once; contact rate, the "
            "share of steps with a blocked move. Re-acq over the episodes with a loss event. Endings: collision "
            "is the 0.5 m rule (and, under `--contact stop`, a blocked move), lost the lost rule.\n", table(header, rows), ""]


def _transfer_section(summary: dict, families: list[str], split: str) -> list[str]:
    """The transfer table: for every family that some method was not trained on, the standard-protocol
    metrics and the recovery Re-acq there of every method with known training families, in-family
    and transfer side by side (empty if every method was trained on every family it ran on)."""
    parts = []
    for family in families:
        cell = cell_name(family, split, "standard")
        ran = {label: e for label, e in summary.items() if e["train_families"] is not None
               and (cell in e["cells"] or family in e["recovery_by_family"])}
        if not any(family not in e["train_families"] for e in ran.values()):
            continue
        if not parts:
            parts = ["## Transfer to an unseen scene family (the transfer column of the paper's tab:main_quantitative)\n",
                     "Trained on: the families of the learned part's training data (the transition for a planner; "
                     "its VAE and detector are the shipped ones, trained on both families, standing in for the "
                     "paper's pretrained SD-VAE and GroundingDINO). Metrics on the standard protocol; Re-acq over "
                     "this family's recovery-protocol episodes.\n"]
        rows = []
        for label, e in ran.items():
            c = e["cells"].get(cell, {})
            rows.append([label, ", ".join(e["train_families"]),
                         "in-family" if family in e["train_families"] else "transfer", str(c.get("episodes", 0))]
                        + [_cell(c.get("metrics"), m) for m in TRANSFER_METRICS]
                        + [_cell(e["recovery_by_family"].get(family), "Re-acq")])
        parts += [f"### tested on {family}\n",
                  table(["Method", "trained on", "setting", "n", *TRANSFER_METRICS, "Re-acq"], rows), ""]
    return parts


def write_report(out: str | os.PathLike, plots: bool = True, paired_with: tuple[str, ...] = ()) -> dict:
    """Summarise the records under ``out`` into ``report.json``, ``report.md`` (and plots); returns the summary.
    Every method is paired with PID and BC on the episodes both ran, and with each label of ``paired_with``."""
    out = Path(out)
    config = read_json(out / "config.json")
    records = load_records(out)
    if not records:
        raise FileNotFoundError(f"no episode records under {out / 'episodes'}; run the benchmark first")
    summary = summarise(records)
    order = config_labels(config)  # rows in the order the methods were given
    summary = dict(sorted(summary.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))
    # The tables show every family and protocol that has records (a grown directory keeps older cells).
    config["families"] = [f for f in cstwm_envs.FAMILIES if any(r["family"] == f for r in records)]
    config["protocols"] = protocols_of(records)
    spread, curves = seed_spread(records), compute_curves(records)
    labels = {r["label"] for r in records}
    unknown = [label for label in paired_with if label not in labels]
    if unknown:
        raise ValueError(f"paired_with names {unknown}, which have no records under {out} (labels: {sorted(labels)})")
    paired = {reference: paired_with_reference(records, reference)
              for reference in dict.fromkeys((*PAIRED_REFERENCES, *paired_with))}
    write_json(out / "report.json", {"config": config, "summary": summary, "seed_spread": spread,
                                      "compute_curves": curves, "paired_with_reference": paired})
    write_text(out / "report.md", report_markdown(summary, config, spread, curves, paired))
    if plots:
        plot_report(summary, config, out, curves)
    return summary
