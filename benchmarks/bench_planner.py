"""Planner benchmark: one CEM planning step against the denoising passes it runs, TorchRL's
``CEMPlanner`` on the same env and budget, and the effect of context caching.

For each budget (default ``cpu`` and ``robot``) on the ``cpu`` preset, in one run:

* ``step_s``: median wall time of :meth:`TrackingCEMPlanner.plan` from one start state (after a
  warm-up call), everything included (sampling, the M T imagined steps of N candidates,
  the S DDIM passes of each with the sampler update, read-out, kinematics, reward, refits);
* ``passes_s``: the M T S denoising passes of that step timed alone, back to back
  (``CausalTransition.denoise`` on N candidates with a precomputed step context), and
  ``contexts_s``: its M T step-context computations (``CausalTransition.context``);
  ``step_over_passes`` = step_s / passes_s (goal <= 1.10) and
  ``step_over_passes_and_contexts`` (the overhead beyond the model's own compute);
* ``torchrl_cem_s``: TorchRL's ``CEMPlanner`` on the same :class:`ImaginedTrackingEnv`, same
  T, N, K, M and S (the same number of model evaluations; it calls ``env.rollout`` per
  iteration), and ``speedup_over_torchrl`` = torchrl_cem_s / step_s (goal >= 2);
* ``no_cache_s``: our planner on an env built with ``use_cache=False`` (every pass
  recomputes E, R_x and C), and ``cache_speedup`` = no_cache_s / step_s;
* ``compiled_step_s``: the same planning step with the passes and contexts through ``torch.compile``
  (``PlannerConfig(compile=True)``; compiled in the warm-up call), ``compile_speedup`` = step_s /
  compiled_step_s;
* ``step_gflop``: the floating-point work of one step's passes and contexts (``torch.utils.flop_counter``),
  ``compute_bound_s`` = step_gflop over the machine's measured matmul rate (``matmul_gflops``: a
  1024 x 1024 float32 matmul, same device and threads) and ``step_over_compute_bound`` = step_s /
  compute_bound_s: how far a step is from what the hardware could do at its matmul rate;
* the distilled one-pass student (``--student DIR``, default an untrained one) at the same budget with S = 1,
  in the same rounds: ``student_step_s`` (eager), ``student_compiled_step_s`` and ``student_fast_step_s``
  (compiled, passes in bf16: ``PlannerConfig(compile=True, precision="bfloat16")``), each over the teacher's
  eager float32 ``step_s`` (``student_fast_over_teacher``: the goal is <= 0.25 at the ``cpu`` budget);
  ``student_fast_step_over_passes_and_contexts`` (its planner's overhead over its own M T passes and
  contexts, timed alone) and ``student_fast_step_over_compute_bound`` (against the bf16 matmul rate,
  ``matmul_gflops_bf16``);
* with ``--agreement RECIPE_ARGS`` (a trained ``--world-model`` and ``--student``): how alike the two imagine on
  val, ``agreement["recipe"]``: ``recipes/train_world_model.py --evaluate STUDENT --distill-from TEACHER RECIPE_ARGS``
  run in this process (both models' evidence MAE and visibility AUROC after 1 and 8 imagined steps, and
  ``student_teacher_mae_*``); with ``--diagnostics DIR ...``, ``agreement["ranking"]``: their paired-intervention
  Spearman rho on each ``recipes/diagnose.py`` bank (its per-model results, found by the weights' digests), per
  family and pooled, and the student's minus the teacher's with a 95% interval over the states.

``results["tiny"]`` repeats the ``cpu`` budget with a transition so small (hidden 32, one
layer, patch 4) that a pass takes about a millisecond: there the fixed cost of the
rollout machinery, not the model, sets the planning time.

Timings do not depend on the weights (same shapes, same work), so the default model is an
untrained ``cpu`` transition; ``--world-model DIR`` times a checkpoint instead. All ratios
are measured in the same process, timed round-robin (the order rotating every repeat) and
reported as medians, because these machines are noisy. ``--paper`` adds the ``paper`` preset in
bf16 on CUDA when a GPU is present (skipped, and said so, without one).

``--threads 1 2`` measures instead what the torch thread count does to one planning step of each
budget on this machine as it is loaded now (``step_s_threads_N``, round-robin in one run, the
load average recorded before and after): the reason the benchmark and the collectors default to
one thread per process (``--threads`` of recipes/benchmark.py and recipes/collect.py).

Usage::

    python benchmarks/bench_planner.py [--budgets cpu robot] [--repeats 5] [--quick]
        [--out benchmarks/results/bench_planner.json]
    make bench-student   # the shipped teacher and student, with --agreement and --diagnostics (see the Makefile)
    python benchmarks/bench_planner.py --budgets cpu --threads 1 2 --out benchmarks/results/bench_planner_threads.json
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_env import machine_info  # noqa: E402

from cstwm_torchrl.checkpoint import checkpoint_digest  # noqa: E402
from cstwm_torchrl.diagnostics.measures import seed_state_difference  # noqa: E402
from cstwm_torchrl.files import read_json, write_json  # noqa: E402
from cstwm_torchrl.planning.cem import PlannerBudget, PlannerConfig, TrackingCEMPlanner  # noqa: E402
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, start_state  # noqa: E402
from cstwm_torchrl.world_model.diffusion import DiffusionTransition  # noqa: E402
from cstwm_torchrl.world_model.transition import CausalTransition, TransitionConfig, load_transition  # noqa: E402


def interleaved_medians(fns: dict, repeats: int, device) -> dict:
    """Median wall time of each function, timed round-robin (the order rotates every repeat) so
    that the machine's load drifts over all of them alike."""
    names, times = list(fns), {name: [] for name in fns}
    for r in range(repeats):
        for name in names[r % len(names):] + names[:r % len(names)]:
            if device.type == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            fns[name]()
            if device.type == "cuda":
                torch.cuda.synchronize()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(values) for name, values in times.items()}


def matmul_gflops(device, repeats: int = 20, size: int = 1024, dtype=torch.float32) -> float:
    """The machine's ``dtype`` matmul rate (GFLOP/s) on ``device`` with the current torch threads."""
    a, b = torch.randn(size, size, device=device, dtype=dtype), torch.randn(size, size, device=device, dtype=dtype)
    for _ in range(3):
        a @ b  # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 2 * size ** 3 * repeats / (time.perf_counter() - start) / 1e9


def flops(fn) -> int:
    """The floating-point operations of one call (``torch.utils.flop_counter``: matmuls, convolutions, attention)."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def bench_budget(model: DiffusionTransition, budget: PlannerBudget, repeats: int, device, autocast: bool,
                 machine_gflops: float, student: DiffusionTransition | None = None, bf16_gflops: float | None = None
                 ) -> dict:
    from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

    c = model.config
    g = torch.Generator(device).manual_seed(0)
    state = start_state(torch.randn(c.latent_shape, generator=g, device=device), torch.tensor([0.8, 0.04], device=device),
                        torch.zeros(3, device=device), torch.zeros(3, device=device))
    batched = state.unsqueeze(0)
    n, imagined_steps = budget.candidates, budget.iterations * budget.horizon
    ctx = torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast)

    ours = TrackingCEMPlanner.from_world_model(model, budget)
    no_cache = TrackingCEMPlanner.from_world_model(model, budget, use_cache=False)
    compiled = TrackingCEMPlanner.from_world_model(copy.deepcopy(model), PlannerConfig(budget, compile=True))
    env = ImaginedTrackingEnv.from_world_model(model, budget.sampling_steps)
    theirs = TorchRLCEMPlanner(env, budget.horizon, budget.iterations, n, budget.elites)

    transition = model.transition
    z = torch.randn(n, *c.latent_shape, generator=g, device=device)
    h, x, a = torch.rand(n, device=device), torch.zeros(n, 3, device=device), torch.zeros(n, 3, device=device)
    timestep = torch.full((n,), 500, device=device, dtype=torch.long)
    with torch.inference_mode(), ctx:
        step_context = transition.context(z, h, x, a)

        def passes():  # the M T S denoising passes of one planning step, back to back, over N candidates
            for _ in range(budget.denoising_passes):
                transition.denoise(z, timestep, step_context)

        def contexts():  # the M T step contexts
            for _ in range(imagined_steps):
                transition.context(z, h, x, a)

        fns = {"step": lambda: ours.plan(batched), "passes": passes, "contexts": contexts,
               "torchrl_cem": lambda: theirs(state.clone()), "no_cache": lambda: no_cache.plan(batched),
               "compiled_step": lambda: compiled.plan(batched)}
        if student is not None:  # the same budget with the student's passes per imagined step, timed in the same rounds
            distilled = dataclasses.replace(budget, sampling_steps=student.config.distilled_steps)
            mine = TrackingCEMPlanner.from_world_model(student, distilled)
            mine_compiled = TrackingCEMPlanner.from_world_model(copy.deepcopy(student), PlannerConfig(distilled, compile=True))
            fast = PlannerConfig(distilled, compile=True, precision="bfloat16")
            fast_model = copy.deepcopy(student)  # its passes are compiled in bf16, in place, by from_world_model
            mine_fast = TrackingCEMPlanner.from_world_model(fast_model, fast)
            student_context = student.transition.context(z, h, x, a)

            def student_passes():
                for _ in range(distilled.denoising_passes):
                    student.transition.denoise(z, timestep, student_context)

            def student_fast_passes_and_contexts():  # the fast student's own model compute, back to back
                for _ in range(imagined_steps):
                    fast_model.transition.denoise(z, timestep, fast_model.transition.context(z, h, x, a))

            fns.update(student_step=lambda: mine.plan(batched), student_compiled_step=lambda: mine_compiled.plan(batched),
                       student_passes=student_passes, student_fast_step=lambda: mine_fast.plan(batched),
                       student_fast_passes_and_contexts=student_fast_passes_and_contexts)
        for fn in fns.values():
            fn()  # warm-up (and compilation)
        t = interleaved_medians(fns, repeats, device)
        step_flops = (budget.denoising_passes * flops(lambda: transition.denoise(z, timestep, step_context))
                      + imagined_steps * flops(lambda: transition.context(z, h, x, a)))
        student_flops = 0 if student is None else imagined_steps * (
            flops(lambda: student.transition.denoise(z, timestep, student_context))
            + flops(lambda: student.transition.context(z, h, x, a)))
    compute_bound = step_flops / 1e9 / machine_gflops
    students = {} if student is None else {
        # the goal: the student with compiled bf16 passes at most 0.25 x today's step (the teacher, eager, fp32)
        "student_fast_step_s": round(t["student_fast_step"], 4),
        "student_fast_over_teacher": round(t["student_fast_step"] / t["step"], 3),
        "student_fast_step_over_passes_and_contexts": round(t["student_fast_step"] / t["student_fast_passes_and_contexts"], 3),
        "student_step_gflop": round(student_flops / 1e9, 3), "matmul_gflops_bf16": round(bf16_gflops, 1),
        "student_fast_step_over_compute_bound": round(t["student_fast_step"] / (student_flops / 1e9 / bf16_gflops), 2),
        "student_step_s": round(t["student_step"], 4), "student_compiled_step_s": round(t["student_compiled_step"], 4),
        "student_passes_s": round(t["student_passes"], 4),
        "student_step_over_passes": round(t["student_step"] / t["student_passes"], 3),
        "student_compiled_over_teacher": round(t["student_compiled_step"] / t["step"], 3),
        "student_over_teacher": round(t["student_step"] / t["step"], 3)}
    return {"budget": budget.to_dict(), "denoising_passes": budget.denoising_passes, "repeats": repeats,
            "step_s": round(t["step"], 4), "planning_steps_per_s": round(1 / t["step"], 3),
            "passes_s": round(t["passes"], 4), "pass_ms": round(t["passes"] / budget.denoising_passes * 1e3, 3),
            "contexts_s": round(t["contexts"], 4),
            "step_over_passes": round(t["step"] / t["passes"], 3),
            "step_over_passes_and_contexts": round(t["step"] / (t["passes"] + t["contexts"]), 3),
            "torchrl_cem_s": round(t["torchrl_cem"], 4), "speedup_over_torchrl": round(t["torchrl_cem"] / t["step"], 3),
            "no_cache_s": round(t["no_cache"], 4), "cache_speedup": round(t["no_cache"] / t["step"], 3),
            "compiled_step_s": round(t["compiled_step"], 4), "compile_speedup": round(t["step"] / t["compiled_step"], 3),
            "step_gflop": round(step_flops / 1e9, 3), "matmul_gflops": round(machine_gflops, 1),
            "compute_bound_s": round(compute_bound, 4), "step_over_compute_bound": round(t["step"] / compute_bound, 2), **students}


def bench_threads(model: DiffusionTransition, budget: PlannerBudget, counts: list[int], repeats: int) -> dict:
    """One planning step with each torch thread count of ``counts``, timed round-robin in one run."""
    g = torch.Generator().manual_seed(0)
    state = start_state(torch.randn(model.config.latent_shape, generator=g), torch.tensor([0.8, 0.04]),
                        torch.zeros(3), torch.zeros(3)).unsqueeze(0)
    planner, before = TrackingCEMPlanner.from_world_model(model, budget), torch.get_num_threads()

    def on(threads):
        def step():
            torch.set_num_threads(threads)
            planner.plan(state)
        return step

    fns = {threads: on(threads) for threads in counts}
    try:
        with torch.inference_mode():
            for fn in fns.values():
                fn()  # warm-up
            load = os.getloadavg()[0]
            t = interleaved_medians(fns, repeats, torch.device("cpu"))
    finally:
        torch.set_num_threads(before)
    return {"budget": budget.to_dict(), "repeats": repeats, "loadavg_1min": [round(load, 2), round(os.getloadavg()[0], 2)],
            **{f"step_s_threads_{n}": round(t[n], 4) for n in counts},
            **{f"threads_{n}_over_threads_{counts[0]}": round(t[n] / t[counts[0]], 3) for n in counts[1:]}}


def recipe_agreement(teacher: Path, student: Path, recipe_args: str) -> dict:
    """The student's and the teacher's imagined evidence on the recipe's fixed val material:
    ``recipes/train_world_model.py --evaluate STUDENT --distill-from TEACHER`` plus ``recipe_args`` (its data and
    latents, e.g. ``--latents vae_cpu --train ... --val ...``; ``--teacher-steps`` sets the teacher's passes), run in
    this process. Returns the recipe's figures (``evidence_mae_8``, ``teacher_evidence_mae_8``,
    ``student_teacher_mae_8``, ...)."""
    sys.path.insert(0, str(REPO / "recipes"))
    import train_world_model

    return train_world_model.main(["--evaluate", str(student), "--distill-from", str(teacher), *shlex.split(recipe_args)])


def ranking_agreement(teacher: Path, student: Path, directories: list[Path], resamples: int = 2000) -> list[dict]:
    """The student's and the teacher's paired-intervention Spearman rho on the same ``recipes/diagnose.py`` banks.

    Each directory's per-model results (``DIR/models/NAME.json``) are searched for the two checkpoints' weight
    digests, whatever names they were diagnosed under; both must have been computed with the same settings (the
    bank, the teacher's S, the horizon). Per directory, then over all of them (their states side by side): both
    models' mean rho over the states, and the student's minus the teacher's with a 95% bootstrap interval over
    the states (:func:`~cstwm_torchrl.diagnostics.measures.seed_state_difference`, one model each).

    Returns:
        One row per directory and, with several, a pooled row: ``{"families", "states", "student", "teacher",
        "difference": {"mean", "lo", "hi"}}``.

    Raises:
        SystemExit: a directory lacks one of the two, or diagnosed them with other settings.
    """
    checkpoints = {"teacher": Path(teacher), "student": Path(student)}
    digests = {role: checkpoint_digest(path) for role, path in checkpoints.items()}
    rows, pooled = [], {role: [] for role in checkpoints}
    for directory in directories:
        found = {}
        for cache in sorted((Path(directory) / "models").glob("*.json")):
            result = read_json(cache)
            for role, digest in digests.items():
                if result.get("computed_from", {}).get("checkpoint") == digest:
                    found[role] = result
        for role, path in checkpoints.items():
            if role not in found:
                raise SystemExit(f"--diagnostics {directory}: no recipes/diagnose.py result of the {role} {path} "
                                 f"(weights {digests[role]}); run recipes/diagnose.py --models NAME={path} ... "
                                 f"--out {directory} first")
        settings = {role: found[role]["computed_from"]["settings"] for role in checkpoints}
        if settings["teacher"] != settings["student"]:
            raise SystemExit(f"--diagnostics {directory}: the teacher and the student were diagnosed with other "
                             "settings; run recipes/diagnose.py on both in one call")
        rho = {role: [np.nan if r is None else r for r in found[role]["ranking"]["per_state_spearman"]]
               for role in checkpoints}
        for role in checkpoints:
            pooled[role].extend(rho[role])
        rows.append(_ranking_row([settings["teacher"]["interventions"]["family"]], rho, resamples))
    if len(rows) > 1:
        rows.append(_ranking_row([f for row in rows for f in row["families"]], pooled, resamples))
    return rows


def _ranking_row(families: list[str], rho: dict[str, list], resamples: int) -> dict:
    difference = seed_state_difference([rho["student"]], [rho["teacher"]], n_resamples=resamples)
    if difference is None:
        return {"families": families, "states": 0, "student": None, "teacher": None, "difference": None}
    return {"families": families, "states": difference["states"], "student": difference["a"],
            "teacher": difference["b"], "difference": {k: difference[k] for k in ("mean", "lo", "hi")}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--budgets", nargs="+", default=["cpu", "robot"])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--world-model", type=Path, default=None, help="a cpu-preset checkpoint (default: untrained)")
    p.add_argument("--student", type=Path, default=None,
                   help="a distilled student checkpoint (default: an untrained one-pass student of the model's config)")
    p.add_argument("--quick", action="store_true", help="one repeat, the cpu budget only (smoke run)")
    p.add_argument("--paper", action="store_true", help="also the paper preset in bf16 (CUDA only)")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help="compare these torch thread counts on one planning step (instead of the other measures)")
    p.add_argument("--agreement", metavar="RECIPE_ARGS", default=None,
                   help="also score the student against the teacher on val: recipes/train_world_model.py --evaluate "
                        "STUDENT --distill-from WORLD_MODEL plus these options (one quoted string: data and latents)")
    p.add_argument("--diagnostics", type=Path, nargs="+", default=[], metavar="DIR",
                   help="recipes/diagnose.py directories where both were diagnosed: their paired-intervention rho")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results" / "bench_planner.json")
    args = p.parse_args(argv)
    if args.threads is not None and (len(args.threads) < 2 or min(args.threads) < 1):
        p.error("--threads takes two or more thread counts >= 1")
    if (args.agreement is not None or args.diagnostics) and (args.world_model is None or args.student is None):
        p.error("--agreement and --diagnostics compare trained models: give --world-model and --student")
    if args.threads is not None and (args.agreement is not None or args.diagnostics):
        p.error("--threads measures thread counts only: run --agreement and --diagnostics without it")
    agreement = {}  # first: a wrong data path or a missing diagnosis fails before the timing
    if args.diagnostics:
        agreement["ranking"] = ranking_agreement(args.world_model, args.student, args.diagnostics)
    if args.agreement is not None:
        agreement["recipe"] = recipe_agreement(args.world_model, args.student, args.agreement)
    budgets, repeats = (["cpu"], 1) if args.quick else (args.budgets, args.repeats)
    device = torch.device("cpu")
    torch.manual_seed(0)
    transition = (load_transition(args.world_model) if args.world_model else
                  CausalTransition(TransitionConfig.preset("cpu")))
    model = DiffusionTransition(transition.to(device).eval())
    student = DiffusionTransition((load_transition(args.student) if args.student else CausalTransition(
        transition.config.student())).to(device).eval())
    if args.threads is not None:
        report = {"benchmark": "bench_planner --threads", "machine": machine_info(),
                  "model": str(args.world_model) if args.world_model else "untrained cpu preset",
                  "results": [bench_threads(model, PlannerBudget.preset(b), args.threads, repeats) for b in budgets]}
        write_json(args.out, report)
        for r in report["results"]:
            print(json.dumps(r))
        return report
    cpu_gflops, bf16_gflops = matmul_gflops(device), matmul_gflops(device, dtype=torch.bfloat16)
    results = {"cpu": [bench_budget(model, PlannerBudget.preset(b), repeats, device, False, cpu_gflops, student,
                                    bf16_gflops)
                       for b in budgets]}
    # where fixed per-step overhead matters: a transition so small that one pass takes about a millisecond
    tiny = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1, heads=2, ffn=64)
    results["tiny"] = [bench_budget(DiffusionTransition(CausalTransition(tiny).eval()), PlannerBudget.preset("cpu"), repeats,
                                    device, False, cpu_gflops)]
    if args.paper:
        if torch.cuda.is_available():
            cuda = torch.device("cuda")
            paper = DiffusionTransition(CausalTransition(TransitionConfig.preset("paper")).to(cuda).eval())
            cuda_gflops = matmul_gflops(cuda)
            results["paper_bf16"] = [bench_budget(paper, PlannerBudget.preset(b), repeats, cuda, True, cuda_gflops)
                                     for b in ("robot", "fast")]
        else:
            results["paper_bf16"] = "skipped: no CUDA device"
    report = {"benchmark": "bench_planner", "machine": machine_info(), "threads": torch.get_num_threads(),
              "model": str(args.world_model) if args.world_model else "untrained cpu preset",
              "student": str(args.student) if args.student else "untrained one-pass student", "results": results}
    if agreement:
        report["agreement"] = agreement
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, report)
    for r in results["cpu"] + results["tiny"]:
        print(f"{r['budget']}: step {r['step_s']:.3f} s ({r['planning_steps_per_s']:.2f}/s), "
              f"step/passes {r['step_over_passes']:.2f}, step/(passes+contexts) {r['step_over_passes_and_contexts']:.2f}, "
              f"x{r['speedup_over_torchrl']:.2f} vs TorchRL CEMPlanner, cache x{r['cache_speedup']:.2f}, "
              f"compiled x{r['compile_speedup']:.2f}, {r['step_over_compute_bound']:.1f}x the compute bound "
              f"({r['step_gflop']:.2f} GFLOP at {r['matmul_gflops']:.0f} GFLOP/s)")
        if "student_step_s" in r:
            print(f"  student (S=1): step {r['student_step_s']:.3f} s, compiled {r['student_compiled_step_s']:.3f} s = "
                  f"{r['student_compiled_over_teacher']:.2f}x the teacher's eager step, step/passes "
                  f"{r['student_step_over_passes']:.2f}; compiled in bf16 {r['student_fast_step_s']:.3f} s = "
                  f"{r['student_fast_over_teacher']:.2f}x the teacher's eager step (goal <= 0.25), step/(its passes "
                  f"and contexts) {r['student_fast_step_over_passes_and_contexts']:.2f}")
    if "recipe" in agreement:
        a = agreement["recipe"]
        print(f"agreement on val, 8 imagined steps: evidence MAE student {a['evidence_mae_8']:.3f}, teacher "
              f"{a['teacher_evidence_mae_8']:.3f}; visibility AUROC student {a['visibility_auroc_8']:.3f}, teacher "
              f"{a['teacher_visibility_auroc_8']:.3f}; student-teacher MAE {a['student_teacher_mae_8']:.3f}")
    for row in agreement.get("ranking", []):
        d = row["difference"]
        print(f"paired-intervention rho, {' + '.join(row['families'])} ({row['states']} states): " + (
            "no states" if d is None else f"student {row['student']:.3f}, teacher {row['teacher']:.3f}, "
            f"difference {d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]"))
    return report


if __name__ == "__main__":
    main()
