"""Offline causal diagnostics of trained world models on paired interventions (paper Sec. 4.4-4.5).

Usage (from the repository root):

    python recipes/diagnose.py --models full=runs/cpu_full/best no_mask=runs/cpu_no_mask/best \\
        --family apartment --split val --out results/diagnostics_apartment

Steps, top to bottom:

1. the bank of paired interventions (:mod:`cstwm_torchrl.diagnostics.interventions`): states saved from
   held-out episodes, 32 candidates executed from each in the simulator, cached in
   ``OUT/interventions`` (made once; every model is compared on the same bank);
2. every model imagines every candidate from every state with the planner's own modules
   (:func:`~cstwm_torchrl.planning.world_model_env.imagine_candidates`: S DDIM steps, the head's
   reading fed back, the candidates of a state sharing their noise);
3. the measures of :mod:`cstwm_torchrl.diagnostics.measures`: planning-value consistency (the
   paper's objective on the first ``--planning-horizon`` imagined steps against the same
   objective on the simulated outcomes, read by the same detector, ranked by Spearman and
   Kendall; plus the simulator-score regret of the model's top candidate), rollout
   fidelity at horizons 1, 5, 10, 20, 40, and the structure of E (|dE/da| in and out of
   view, action-swap variance and W1);
4. the stability of E with the humanoid held still: from the same states, every human held
   still and the robot running 8 constant commands for 10 steps
   (:func:`~cstwm_torchrl.diagnostics.interventions.collect_held_still`, cached in ``OUT/held_still``),
   E_{l+1} at every step's simulated (Z_l, H_l, x_l, a_l), one minus its normalized
   variation along each run (:func:`~cstwm_torchrl.diagnostics.measures.evidence_stability`); the
   same measure of the detector's reading H_l itself is the reference;
5. with ``--closed-loop DIR`` (a ``recipes/benchmark.py`` directory whose method labels
   are the model names here), |dE/da| at the states each model's planner saw in closed
   loop, averaged per episode, and its Pearson correlation across episodes with the
   episode's F and TR (tab:jacobian_distribution's "corr. with performance");
6. with ``--readout-data`` (logged val sets with precomputed latents), the evidence
   read-out of tab:evidence_readout on fixed 9-row logged slices: copying the start's
   reading, the head at u = 0 and at the first pass, decode-and-detect, after 1 and 8
   steps, and Delta_turn (every turn reversed, same noise), plus with ``--latent-head`` a
   separately trained latent head (``recipes/train_latent_head.py``) on the same imagined
   latents; the detector's readings of the logged frames are the labels, as GroundingDINO's
   are in the paper.

Writes ``OUT/diagnostics.json``, ``OUT/diagnostics.md`` (tables laid out like the
paper's tab:structural, tab:jacobian_distribution and fig:offline_rollout_vis, with our
numbers only) and ``OUT/fidelity.png``, each written atomically. Per-model results are cached in
``OUT/models/NAME.json`` with what they were computed from (the checkpoint's digest and the settings
that decide them): a rerun skips finished models, and computes again a model whose weights or settings
changed (delete the file to redo one). The banks' ``config.json`` record their settings and the
detector's and codec's weights: a rerun into the same ``--out`` with other ones is refused, naming
each difference. One diagnose run at a time writes a ``--out`` (a second is refused).
``--quick`` is a smoke size (2 states, 5 steps); the default is 16 states of 40 steps;
``--paper`` is the paper's 500 states.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import torch
import tyro

import cstwm_envs
from cstwm_envs.evidence import evidence_scalar
from cstwm_envs.metrics import mean_interval, table
from cstwm_torchrl.checkpoint import checkpoint_digest
from cstwm_torchrl.data.datasets import provenance, read_rows, slice_buffer
from cstwm_torchrl.data.detectors import detector_checkpoint, is_visible, load_detector
from cstwm_torchrl.diagnostics import measures
from cstwm_torchrl.diagnostics.interventions import (FORWARD_SPEEDS, HELD_OUT_SPLITS, TURN_RATES, InterventionConfig,
                                                    collect_held_still, collect_interventions)
from cstwm_torchrl.evaluation import load_episode_states
from cstwm_torchrl.files import WriterLock, atomic_path, read_json, write_json, write_text
from cstwm_torchrl.options import check_options, differences, flag
from cstwm_torchrl.planning.cem import PlannerBudget
from cstwm_torchrl.planning.objective import TASK_TARGET_SCALE, RewardConfig, TrackingReward
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, imagine_candidates, start_state
from cstwm_torchrl.world_model.codec import SHIPPED_CODEC, LatentCodec
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.latent_head import LatentEvidenceHead
from cstwm_torchrl.world_model.transition import load_transition

HORIZONS = (1, 5, 10, 20, 40)
RESULT_KEYS = {"ranking", "regret", "fidelity", "view_sensitivity", "jacobian", "invariance", "readout"}
# the bank's sizes of --quick and --paper (the other fields keep InterventionConfig's defaults: 16 states of 40 steps)
SIZES = {"quick": dict(episodes=1, states_per_episode=2, first_step=2, stride=3, horizon=5),
         "paper": dict(episodes=125)}
BANK_FIELDS = ("family", "split", "protocol", "episodes", "states_per_episode", "first_step", "stride", "horizon",
               "seed_start")  # the options that are InterventionConfig's fields


@dataclass
class Args:
    """Offline diagnostics (recipes/diagnose.py); the bank's options and defaults are
    :class:`~cstwm_torchrl.diagnostics.interventions.InterventionConfig`'s."""

    models: Annotated[list[str], tyro.conf.arg(metavar="NAME=DIR")]
    """NAME=CHECKPOINT_DIR of each model under test."""
    out: Annotated[Path, tyro.conf.arg(metavar="DIR")]
    """The output directory (banks, per-model caches, the report)."""
    family: Literal[cstwm_envs.FAMILIES] = InterventionConfig.family
    """The scene family of the held-out episodes the states are saved from."""
    split: Literal[HELD_OUT_SPLITS] = InterventionConfig.split
    protocol: Literal[cstwm_envs.PROTOCOLS] = InterventionConfig.protocol
    episodes: int = InterventionConfig.episodes
    """Episodes (seeds --seed-start ..) to save states from."""
    states_per_episode: int = InterventionConfig.states_per_episode
    """States saved per episode (fewer if the episode ends first)."""
    first_step: int = InterventionConfig.first_step
    """The first saved step of an episode."""
    stride: int = InterventionConfig.stride
    """Steps between saved states."""
    horizon: int = InterventionConfig.horizon
    """T, steps every candidate is executed (and imagined) for."""
    seed_start: int = InterventionConfig.seed_start
    """The first episode seed."""
    quick: bool = False
    """Smoke size: 2 states, 5 steps (1 episode; 3-step held-still runs, 8 read-out starts)."""
    paper: bool = False
    """The paper's 500 states (125 episodes; hours on 2 CPU cores)."""
    sampling_steps: int = PlannerBudget.sampling_steps
    """S, DDIM steps per imagined step (the cpu budget's); a distilled student samples with its own distilled_steps."""
    planning_horizon: int = 10
    """Steps the candidates are scored over."""
    detector: str = "learned"
    """The detector of the simulated frames: 'learned', 'segmentation', a CNN directory or 'grounding-dino:PATH'."""
    codec: Path = SHIPPED_CODEC
    """The VAE that encodes the simulated frames."""
    target_scale: float = TASK_TARGET_SCALE
    """alpha, the reference sqrt(H_area) of the objective."""
    readout_data: list[Path] = field(default_factory=list)
    """Logged val sets for the evidence read-out table (with --latents precomputed)."""
    latents: str = "vae_cpu"
    """The latents' name in the --readout-data sets."""
    readout_starts: int = 128
    """Fixed 9-row logged slices of the read-out table."""
    latent_head: Annotated[Path | None, tyro.conf.arg(metavar="DIR")] = None
    """A recipes/train_latent_head.py checkpoint: adds its read-out of the imagined latents."""
    closed_loop: Annotated[Path | None, tyro.conf.arg(metavar="DIR")] = None
    """A recipes/benchmark.py directory: per-episode |dE/da| of the models named as its methods."""
    seed: int = 0
    """Seed of the imagination, the structure inputs and the read-out slices."""

    def __post_init__(self):
        if self.quick and self.paper:
            raise ValueError("--quick and --paper are two sizes of the bank: give one")
        size = "quick" if self.quick else "paper" if self.paper else None
        for name, value in SIZES.get(size, {}).items():  # the size's values, unless an option says otherwise
            if getattr(self, name) not in (getattr(InterventionConfig, name), value):
                raise ValueError(f"{flag(name)} and --{size} both set the bank's size: give one")
            setattr(self, name, value)
        check_options(self, at_least_one=("sampling_steps", "planning_horizon", "readout_starts"), seeds=("seed",))
        self.checkpoints()
        self.interventions()

    def checkpoints(self) -> dict[str, Path]:
        """The models under test: name -> checkpoint directory."""
        models = {}
        for item in self.models:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise ValueError(f"--models takes NAME=CHECKPOINT_DIR, got {item!r}")
            if name in models:
                raise ValueError(f"--models names {name!r} twice")
            models[name] = Path(path)
        if not models:
            raise ValueError("--models takes one or more NAME=CHECKPOINT_DIR")
        return models

    def interventions(self) -> InterventionConfig:
        """The bank's configuration (checked where it is defined)."""
        return InterventionConfig(**{name: getattr(self, name) for name in BANK_FIELDS})


def instruments(args) -> dict:
    """What the banks' readings and latents depend on besides their InterventionConfig: the detector (its
    weights' digest, or the name of the weight-free segmentation reference) and the codec's weights."""
    weights = detector_checkpoint(args.detector)
    return {"detector": args.detector if weights is None else checkpoint_digest(weights),
            "codec": checkpoint_digest(args.codec)}


def _readout_source(path: Path, latents: str) -> dict:
    """A read-out data set as a model's cache records it: where, and which latents (their codec fingerprint, rows)."""
    record_path = Path(path) / "latents" / f"{latents}.json"
    record = read_json(record_path) if record_path.is_file() else {}
    return {"path": str(Path(path).resolve()), "latents": latents, "fingerprint": record.get("fingerprint"),
            "rows": record.get("rows")}


def computed_from(path: Path, args, config: InterventionConfig, bank_instruments: dict) -> dict:
    """What a model's cached measures (``OUT/models/NAME.json``) were computed from: the checkpoint's digest
    and every setting that decides them (the bank, the imagination, the objective, the read-out); a cache
    that records anything else is computed again."""
    readout = None
    if args.readout_data:
        readout = {"data": [_readout_source(p, args.latents) for p in args.readout_data],
                   "starts": 8 if args.quick else args.readout_starts,
                   "latent_head": None if args.latent_head is None else checkpoint_digest(args.latent_head)}
    return {"checkpoint": checkpoint_digest(path),
            "settings": {"interventions": config.to_dict(), **bank_instruments, "sampling_steps": args.sampling_steps,
                         "planning_horizon": args.planning_horizon, "target_scale": args.target_scale,
                         "seed": args.seed, "readout": readout}}


def cached_result(cache: Path, made_from: dict) -> dict | None:
    """The cached measures in ``cache`` if they were computed from ``made_from`` with every current measure;
    None (with a line saying why) when they must be computed again."""
    if not cache.exists():
        return None
    cached = read_json(cache)  # a truncated file is an error naming it
    saved = cached.get("computed_from") if isinstance(cached, dict) else None
    if saved != json.loads(json.dumps(made_from)):
        why = "it does not record what it was computed from" if saved is None else \
            f"it was computed from other weights or settings ({'; '.join(differences(saved, made_from))})"
        print(f"[diagnose] {cache}: {why}; computing it again", flush=True)
        return None
    if not RESULT_KEYS <= set(cached):  # a cache from before a measure was added
        print(f"[diagnose] {cache} lacks {sorted(RESULT_KEYS - set(cached))}; computing it again", flush=True)
        return None
    if "per_state_spearman" not in cached["ranking"]:  # kept since the mask verdict (recipes/mask_verdict.py)
        print(f"[diagnose] {cache} lacks the per-state ranking; computing it again", flush=True)
        return None
    return cached


def simulated_scores(bank: dict, reward: TrackingReward, steps: int) -> torch.Tensor:
    """The objective on the simulated outcomes [K, 32]: detector readings, executed actions, true displacements."""
    actions = bank["actions"][:, :, :steps]
    previous = torch.cat([bank["prev_action"][:, None, None].expand(-1, actions.shape[1], 1, 3), actions[:, :, :-1]], 2)
    poses = torch.cat([bank["pose"][:, None, None].expand(-1, actions.shape[1], 1, 3), bank["sim_pose"][:, :, :steps]], 2)
    displacement = (poses[:, :, 1:, :2] - poses[:, :, :-1, :2]).norm(dim=-1)
    return reward(bank["sim_evidence"][:, :, :steps], actions, previous, displacement).sum((2, 3))


def readout_starts(paths, latents: str, count: int, detector, seed: int) -> dict:
    """``count`` fixed 9-row slices of the logged val sets, with the detector's readings of their frames."""
    rows, _ = read_rows(paths, ["rgb", "pose", "action", "segment_id", "latent"], latents=latents)
    torch.manual_seed(seed)
    s = slice_buffer(rows, 9, count).sample().reshape(count, 9)
    with torch.no_grad():
        evidence = detector.detect(s["rgb"].reshape(-1, *s["rgb"].shape[2:]))[0].reshape(count, 9, 2)
    return {"latent": s["latent"], "evidence": evidence, "pose": s["pose"], "action": s["action"]}


def structure_inputs(latent: torch.Tensor, evidence: torch.Tensor, generator: torch.Generator):
    """Where the structure of E is taken at states (latent [B, C, h, w], evidence [B, 2]): the transition's
    evidence input h [B], a random noisy next latent [B, C, h, w] and the middle diffusion step [B] (500)."""
    h = evidence_scalar(evidence[:, 0], evidence[:, 1])
    noisy = torch.randn(latent.shape, generator=generator)
    return h, noisy, torch.full((len(latent),), 500, dtype=torch.long)


@torch.no_grad()
def diagnose_model(name: str, path: Path, transition, bank: dict, reward: TrackingReward, args, starts=None,
                   codec=None, detector=None, latent_head=None) -> dict:
    """The cached measures of one model: ``transition`` is the eval-mode checkpoint loaded from ``path``."""
    model = DiffusionTransition(transition)
    steps_per_step = transition.config.distilled_steps or args.sampling_steps  # a distilled student samples its own
    env = ImaginedTrackingEnv.from_world_model(model, steps_per_step, reward=reward, seed=args.seed)
    k, n, t = bank["actions"].shape[:3]
    imagined = {key: [] for key in ("latent", "evidence", "reward")}
    for i in range(k):  # one state at a time: [1, 32] candidates per call
        state = start_state(bank["latent"][i:i + 1], bank["evidence"][i:i + 1], bank["pose"][i:i + 1],
                            bank["prev_action"][i:i + 1])
        out = imagine_candidates(env.world_model, state, bank["actions"][i:i + 1], keys=tuple(imagined))
        for key in imagined:
            imagined[key].append(out[key][0])
    imagined = {key: torch.stack(values) for key, values in imagined.items()}
    steps = min(args.planning_horizon, t)
    model_scores = imagined["reward"][:, :, :steps].sum((2, 3))
    sim_scores = simulated_scores(bank, reward, steps)
    ranking = measures.ranking_agreement(model_scores, sim_scores)
    chosen = model_scores.argmax(1)
    regret = sim_scores.max(1).values - sim_scores.gather(1, chosen[:, None])[:, 0]
    fidelity = measures.rollout_fidelity(
        imagined["latent"].reshape(k * n, t, *imagined["latent"].shape[3:]),
        bank["sim_latent"].reshape(k * n, t, *bank["sim_latent"].shape[3:]),
        imagined["evidence"][..., 0].reshape(k * n, t), bank["sim_evidence"][..., 0].reshape(k * n, t),
        horizons=HORIZONS)
    views = measures.view_sensitivity(imagined["latent"], bank["sim_latent"], horizons=HORIZONS)
    h, noisy, timestep = structure_inputs(bank["latent"], bank["evidence"], torch.Generator().manual_seed(args.seed))
    sensitivity = measures.evidence_action_sensitivity(transition, bank["latent"], h, bank["pose"],
                                                          bank["actions"][:, 0, 0], noisy, timestep)
    swap_actions = torch.tensor([[vx, 0.0, w] for w in TURN_RATES for vx in FORWARD_SPEEDS])
    invariance = measures.action_swap_invariance(transition, bank["latent"], h, bank["pose"], noisy, timestep,
                                                    swap_actions)
    invariance = {key: value for key, value in invariance.items() if not key.startswith("per_state")}
    readout = None
    if starts is not None:
        readout = measures.evidence_readout(model, starts["latent"], starts["evidence"], starts["pose"],
                                               starts["action"], steps_per_step, codec, detector, args.seed,
                                               latent_head=latent_head)
    return {"readout": readout, "model": name, "checkpoint": str(path), "variant": transition.config.variant,
            "sampling_steps": steps_per_step,
            "ranking": {key: ranking[key] for key in ("spearman", "kendall", "states", "excluded", "per_state_spearman")},
            "regret": mean_interval(regret.numpy()),
            "model_top_is_simulator_top": float((chosen == sim_scores.argmax(1)).float().mean()),
            "fidelity": fidelity, "view_sensitivity": views,
            "jacobian": measures.jacobian_distribution(sensitivity, is_visible(bank["evidence"][:, 0])),
            "invariance": invariance}


def closed_loop_sensitivity(transition, pairs: list, seed: int) -> dict:
    """Per closed-loop episode, the mean over its steps of max |dE/da| at the planner's start states and chosen
    actions (``benchmark.load_episode_states`` pairs), and its Pearson r across episodes with F and TR."""
    g = torch.Generator().manual_seed(seed)
    per_episode, follow, track = [], [], []
    for record, states in pairs:
        h, noisy, timestep = structure_inputs(states["latent"], states["evidence"], g)  # as at the saved states
        sensitivity = measures.evidence_action_sensitivity(transition, states["latent"], h, states["pose"],
                                                              states["action"], noisy, timestep)
        per_episode.append(float(sensitivity.mean()))
        follow.append(record["metrics"]["F"])
        track.append(record["metrics"]["TR"])
    if len(pairs) < 2:
        return {"episodes": len(pairs), "sensitivity": None, "corr_F": None, "corr_TR": None}
    return {"episodes": len(pairs), "sensitivity": mean_interval(per_episode),
            "corr_F": measures.pearson_correlation(per_episode, follow),
            "corr_TR": measures.pearson_correlation(per_episode, track)}


@torch.no_grad()
def held_still_stability(transition, held: dict, seed: int, batch: int = 256) -> dict | None:
    """:func:`measures.evidence_stability` of E_{l+1} along the held-still runs ``held``
    (:func:`collect_held_still`): E from each step's simulated state (Z_l, H_l, x_l) and executed a_l,
    at the structure inputs of :func:`structure_inputs` (one noisy latent per run, the middle step)."""
    k, m, t = held["actions"].shape[:3]
    flat = {key: held[key][:, :, :t].reshape(k * m * t, *held[key].shape[3:]) for key in ("latent", "evidence", "pose")}
    actions = held["actions"].reshape(k * m * t, 3)
    h, noisy, timestep = structure_inputs(flat["latent"], flat["evidence"], torch.Generator().manual_seed(seed))
    noisy = noisy.reshape(k * m, t, *noisy.shape[1:])[:, :1].expand(-1, t, *noisy.shape[1:]).reshape(noisy.shape)
    chunks = [slice(i, i + batch) for i in range(0, len(actions), batch)]
    e = torch.cat([transition.evidence_representation(transition(
        noisy[c], timestep[c], flat["latent"][c], h[c], flat["pose"][c], actions[c])) for c in chunks])
    result = measures.evidence_stability(e.reshape(k, m, t, -1))
    return None if result is None else result["stability"]


def fmt(summary, digits: int = 3) -> str:
    if summary is None:
        return "n/a"
    if isinstance(summary, dict):
        return f"{summary['mean']:.{digits}f} [{summary['lo']:.{digits}f}, {summary['hi']:.{digits}f}]"
    return f"{summary:.{digits}f}"


def copy_reference(bank: dict) -> dict:
    """Rollout fidelity of copying the start: Z_0 and the detector's H_0 held for every step (no model)."""
    k, n, t = bank["actions"].shape[:3]
    latent = bank["latent"][:, None, None].expand(k, n, t, *bank["latent"].shape[1:])
    vis = bank["evidence"][:, None, None, 0].expand(k, n, t)
    return measures.rollout_fidelity(latent.reshape(k * n, t, *latent.shape[3:]),
                                        bank["sim_latent"].reshape(k * n, t, *bank["sim_latent"].shape[3:]),
                                        vis.reshape(k * n, t), bank["sim_evidence"][..., 0].reshape(k * n, t),
                                        horizons=HORIZONS)


def markdown(results: list[dict], settings: dict, states: int, reference: dict, held_reference: dict | None) -> str:
    names = [r["model"] for r in results]
    rows = [("Spearman rho (ranking of the 32 candidates)", lambda r: fmt(r["ranking"]["spearman"])),
            ("Kendall tau", lambda r: fmt(r["ranking"]["kendall"])),
            ("regret of the top candidate (simulator objective)", lambda r: fmt(r["regret"])),
            ("top candidate = simulator's top", lambda r: f"{r['model_top_is_simulator_top']:.2f}"),
            ("max abs dE/da, mean over states", lambda r: fmt(r["jacobian"]["all"]["mean"], 4)),
            ("E variance under action swap", lambda r: fmt(r["invariance"]["variance"], 4)),
            ("E mean pairwise W1 under action swap", lambda r: fmt(r["invariance"]["pairwise_w1"], 4)),
            ("stability of E, humanoid held still (1 = robot motion does not move E)",
             lambda r: fmt(r.get("stability")))]
    text = [f"# Offline diagnostics ({settings['family']}/{settings['split']}/{settings['protocol']}, {states} states x "
            f"32 candidates)\n",
            "Planning-value consistency and structure (laid out like the paper's tab:structural; our numbers). "
            f"Scores: the objective over the first {settings['planning_horizon']} steps; mean [95% bootstrap CI] "
            "over states.\n", table(["measure", *names], [[label, *(f(r) for r in results)] for label, f in rows]) + "\n",
            "\nStability: E along robot-motion-only runs (every human held still, 8 commands x 10 steps from each "
            "state); the transition's evidence input h_l (the detector's reading) along the same steps scores "
            f"{fmt(held_reference)} on the same measure.\n"]
    jac = [[r["model"], group, *("n/a" if r["jacobian"][group][k] is None else f"{r['jacobian'][group][k]:.4g}"
                                 for k in ("mean", "median", "p95", "max")), str(r["jacobian"][group]["count"])]
           for r in results for group in ("all", "in_view", "out_of_view")]
    text += ["\nmax |dE/da| at the saved states (like tab:jacobian_distribution):\n",
             table(["model", "group", "mean", "median", "p95", "max", "states"], jac) + "\n"]
    loops = [r for r in results if r.get("closed_loop")]
    if loops:
        def corr(c):
            return "n/a (constant)" if c is None else (f"{c['r']:.2f}" + ("" if c["lo"] is None else
                                                                          f" [{c['lo']:.2f}, {c['hi']:.2f}]"))
        tab = table(["model", "episodes", "mean max abs dE/da per episode", "r with F", "r with TR"],
                    [[r["model"], str(r["closed_loop"]["episodes"]), fmt(r["closed_loop"]["sensitivity"], 4),
                      corr(r["closed_loop"]["corr_F"]), corr(r["closed_loop"]["corr_TR"])] for r in loops]) + "\n"
        text += ["\nmax |dE/da| at the states of the closed-loop benchmark episodes, per episode, and its Pearson r "
                 "across episodes with the episode's F and TR (tab:jacobian_distribution, corr. with performance):\n",
                 tab]
    fidelities = [(r["model"], r["fidelity"]) for r in results] + [("copy the start (no model)", reference)]
    fid = [[name, str(h), fmt(s["latent_mse"], 4), fmt(s["visibility_auroc"])]
           for name, fidelity in fidelities for h, s in fidelity["horizons"].items()]
    text += ["\nRollout fidelity under the 32 candidates (fig:offline_rollout_vis as a table):\n",
             table(["model", "horizon", "latent MSE", "visibility AUROC"], fid) + "\n"]
    def by_horizon(horizons: dict, h: int):  # keys are ints when computed, strings when read from the cache
        return horizons.get(h, horizons.get(str(h)))

    views = table(["model", *(f"h = {h}" for h in HORIZONS)],
                  [[r["model"], *(fmt(by_horizon(r["view_sensitivity"]["horizons"], h)) for h in HORIZONS)]
                   for r in results]) + "\n"
    text += ["\nView sensitivity (tab:structural): the fraction of the simulated frames' across-candidate latent "
             "variation the imagined latents reproduce (1 = all; 0 = none, as the same latent for every "
             "candidate):\n", views]
    readouts = [r for r in results if r.get("readout")]
    if readouts:
        copy = readouts[0]["readout"]["copy"]
        rows = [("copy the current evidence (no model)", copy)]
        for r in readouts:
            rows += [(f"{r['model']}: {label}", r["readout"][key]) for key, label in
                     (("decode_and_detect", "detect on the decoded view"),
                      ("latent_head", "separately trained latent head on the imagined latent"),
                      ("head_first_pass", "head at the first pass"), ("head", "head at u = 0")) if key in r["readout"]]
        tab = table(["read-out", "AUROC after 1 step", "AUROC after 8 steps", "MAE after 1 step"],
                    [[label, fmt(by_horizon(row["auroc"], 1)), fmt(by_horizon(row["auroc"], 8)), f"{row['mae_1']:.3f}"]
                     for label, row in rows]) + "\n"
        turns = ", ".join(f"{r['model']} {fmt(r['readout']['delta_turn'])}" for r in readouts)
        text += ["\nEvidence read-out on logged 8-step val rollouts (like tab:evidence_readout):\n", tab,
                 f"\nDelta_turn (change of the head's H_vis after 8 steps with every turn reversed, same noise): "
                 f"{turns}\n"]
        kept = [r for r in readouts if (r["readout"].get("person_kept") or {}).get("kept") is not None]
        if kept:
            text += ["\nA person kept in the decoded imagined views (the detector reads the target visible after 3 "
                     "imagined steps of a 0.3 rad/s turn either way, from the starts where it is visible; goal >= "
                     "0.80): " + ", ".join(f"{r['model']} {r['readout']['person_kept']['kept']:.2f} "
                                           f"({r['readout']['person_kept']['rollouts']} rollouts)" for r in kept) + "\n"]
    return "\n".join(text)


def plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    for r in results:
        hs = sorted(int(h) for h in r["fidelity"]["horizons"])
        rows = [r["fidelity"]["horizons"][str(h) if str(h) in r["fidelity"]["horizons"] else h] for h in hs]
        axes[0].plot(hs, [row["latent_mse"]["mean"] for row in rows], marker="o", label=r["model"])
        axes[1].plot(hs, [row["visibility_auroc"] if row["visibility_auroc"] is not None else float("nan")
                          for row in rows], marker="o", label=r["model"])
    axes[0].set(xlabel="horizon (steps)", ylabel="latent MSE", title="latent error")
    axes[1].set(xlabel="horizon (steps)", ylabel="AUROC", title="visibility AUROC", ylim=(0.4, 1.0))
    axes[1].legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    with WriterLock(args.out, "diagnostics directory"):
        return diagnose(args, argv)


def diagnose(args: Args, argv=None) -> dict:
    """The run of :func:`main` (holding ``--out``'s writer lock)."""
    models, config = args.checkpoints(), args.interventions()
    start = time.time()
    detector, codec = load_detector(args.detector), LatentCodec.load(args.codec)
    used = instruments(args)
    bank = collect_interventions(args.out / "interventions", config, detector, codec, made_with=used)
    held = collect_held_still(args.out / "held_still", config, detector, codec, steps=3 if args.quick else 10,
                              made_with=used)
    # the transition's evidence input h_l along the same steps: how much robot motion alone moves the reading
    held_reference = measures.evidence_stability(evidence_scalar(*held["evidence"][:, :, :-1].unbind(-1)))
    held_reference = None if held_reference is None else held_reference["stability"]
    starts = None
    if args.readout_data:
        starts = readout_starts(args.readout_data, args.latents, 8 if args.quick else args.readout_starts, detector,
                                args.seed)
    latent_head = None if args.latent_head is None else LatentEvidenceHead.load(args.latent_head)
    reward = TrackingReward(RewardConfig(target_scale=args.target_scale))
    results = []
    for name, path in models.items():
        transition = load_transition(path).eval()
        cache = args.out / "models" / f"{name}.json"
        made_from = computed_from(path, args, config, used)
        result = cached_result(cache, made_from)
        if result is None:
            started = time.time()
            result = diagnose_model(name, path, transition, bank, reward, args, starts, codec, detector, latent_head)
            result["seconds"] = round(time.time() - started, 1)
            result["computed_from"] = made_from
            write_json(cache, result)
        results.append({**result, "checkpoint": str(path)})
        # cheap, and the benchmark may have grown: never cached
        results[-1]["stability"] = held_still_stability(transition, held, args.seed)
        if args.closed_loop is not None:
            pairs = load_episode_states(args.closed_loop, name)
            planned_with = {r["weights"]["transition"] for r, _ in pairs if "weights" in r} - {checkpoint_digest(path)}
            if planned_with:  # the label's episodes were planned by other weights than the model measured here
                raise SystemExit(f"--closed-loop {args.closed_loop}: the episodes of {name!r} were planned with transition "
                                 f"weights {sorted(planned_with)}, not those of {path} ({checkpoint_digest(path)})")
            results[-1]["closed_loop"] = closed_loop_sensitivity(transition, pairs, args.seed) if pairs else None
    record = provenance("recipes/diagnose.py", argv, args)
    settings = record["settings"]
    reference = copy_reference(bank)
    report = {"settings": settings, "interventions": config.to_dict(), "states": int(bank["actions"].shape[0]),
              "results": results, "copy_reference": {"fidelity": reference}, "held_still_reference": held_reference,
              "visible_states": int(is_visible(bank["evidence"][:, 0]).sum()), "seconds": round(time.time() - start, 1)}
    write_json(args.out / "diagnostics.json", report)
    write_json(args.out / "provenance.json", record)
    text = markdown(results, settings, report["states"], reference, held_reference)
    write_text(args.out / "diagnostics.md", text)
    plot(results, args.out / "fidelity.png")
    print(text)
    return report


if __name__ == "__main__":
    main()
