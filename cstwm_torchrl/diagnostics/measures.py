"""Measures of the offline causal diagnostics (paper Sec. "Offline World-Model Evaluation",
"Structural and Invariance Analysis", App. C "Metrics", App. D).

Pure functions of what a diagnostics recipe has gathered (scores, latents, readings) or of a
:class:`~cstwm_torchrl.world_model.transition.CausalTransition` at given inputs; saving simulator states and
executing candidates happen elsewhere. Means come with a 95% percentile-bootstrap interval
(:func:`cstwm_envs.metrics.mean_interval`, the same as the episode tables) as
``{"mean", "lo", "hi", "count"}``.

====================================  ====================================================================
measure                               feeds
====================================  ====================================================================
:func:`ranking_agreement`             tab:structural (ranking rows), the Plan. rho of the ablations
:func:`seed_state_difference`         the mask verdict (full minus w/o masking, over training seeds and states)
:func:`rollout_fidelity`              fig:offline_rollout_vis (latent error, visibility AUROC)
:func:`view_sensitivity`              tab:structural (view-sensitivity row)
:func:`evidence_action_sensitivity`   tab:structural |dE/da| row, tab:jacobian_distribution, tab causal
:func:`jacobian_distribution`         tab:jacobian_distribution (all / in-view / out-of-view)
:func:`pearson_correlation`           tab:jacobian_distribution (corr. with performance)
:func:`action_swap_invariance`        tab:structural (action-swap rows), tab:interventional_invariance
:func:`evidence_stability`            tab:structural (stability of E with the humanoid held still)
:func:`turn_reversal_gap`             tab:evidence_readout (Delta_turn)
:func:`evidence_readout`              tab:evidence_readout (read-outs of imagined views, logged rollouts)
:func:`decoded_person_kept`           whether decoded imagined views keep a person who is there (issue 23's bar)
====================================  ====================================================================

E is the target representation ``model.evidence_representation(out)`` [B, F] (the final E tokens,
or the evidence head's input for variants without an E branch), a the action [B, 3] = (v_x, v_y,
omega), H_vis the visibility confidence.
"""

from __future__ import annotations

import warnings
from itertools import combinations

import numpy as np
import scipy.stats
import torch

from cstwm_envs.metrics import mean_interval
from cstwm_torchrl.data.detectors import auroc, is_visible
from cstwm_torchrl.world_model.diffusion import head_target
from cstwm_torchrl.world_model.transition import CausalTransition

__all__ = ["action_swap_invariance", "decoded_person_kept", "evidence_readout", "evidence_action_sensitivity", "evidence_stability",
           "jacobian_distribution",
           "pearson_correlation", "ranking_agreement", "rollout_fidelity", "seed_state_difference", "turn_reversal_gap",
           "view_sensitivity"]


def _array(x, name: str, ndim: int) -> np.ndarray:
    """``x`` (tensor, array or sequence) as a finite float64 array of ``ndim`` dimensions."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} must be finite")
    return x


def _same_shape(a: np.ndarray, b: np.ndarray, names: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{names} must have the same shape, got {a.shape} and {b.shape}")


def _summary(values) -> dict[str, float] | None:
    """``{"mean", "lo", "hi", "count"}`` (:func:`cstwm_envs.metrics.mean_interval`, as the episode tables);
    None for no values."""
    if len(values) == 0:
        return None
    return mean_interval(_array(values, "values", 1))


def ranking_agreement(model_scores, simulator_scores) -> dict:
    """Planning-value consistency: per state, Spearman rho and Kendall tau-b between the model's scores of
    its C candidates (Eq. reward on imagined rollouts) and their simulated outcomes.

    Ties take average ranks (``scipy.stats.spearmanr``) and tau-b's tie correction
    (``scipy.stats.kendalltau``). A state whose model or simulator row is constant has no defined
    correlation: it is excluded (None in the per-state lists) and counted in ``excluded``.

    Args:
        model_scores: [K, C] scores of C >= 2 candidates from each of K states.
        simulator_scores: [K, C] the simulated outcomes of the same candidates.

    Returns:
        ``spearman``, ``kendall``: mean over the included states with bootstrap interval (None if no state
        is included); ``per_state_spearman``, ``per_state_kendall``: [K] lists (None where excluded);
        ``states``: included states; ``excluded``: excluded states.
    """
    model_scores = _array(model_scores, "model_scores", 2)
    simulator_scores = _array(simulator_scores, "simulator_scores", 2)
    _same_shape(model_scores, simulator_scores, "model_scores and simulator_scores")
    if model_scores.shape[1] < 2:
        raise ValueError(f"need at least 2 candidates per state, got {model_scores.shape[1]}")
    rho, tau = [], []
    for m, s in zip(model_scores, simulator_scores):
        if np.ptp(m) == 0 or np.ptp(s) == 0:
            rho.append(None)
            tau.append(None)
            continue
        rho.append(float(scipy.stats.spearmanr(m, s).statistic))
        tau.append(float(scipy.stats.kendalltau(m, s).statistic))
    included = [r for r in rho if r is not None]
    return {"spearman": _summary(included), "kendall": _summary([t for t in tau if t is not None]),
            "per_state_spearman": rho, "per_state_kendall": tau,
            "states": len(included), "excluded": len(rho) - len(included)}


def seed_state_difference(a, b, n_resamples: int = 2000, seed: int = 0, confidence: float = 0.95) -> dict | None:
    """Mean difference of a per-state measure between two models, each trained with several seeds, on the same
    states, with an interval over both seeds and states: the mask verdict (full minus w/o masking).

    The estimate is the mean over states k of ``mean_r a[r, k] - mean_r b[r, k]``. The interval is a percentile
    bootstrap that resamples, with replacement and ``n_resamples`` times, the seeds of ``a`` and of ``b``
    (independently: seed r of one model is not paired with seed r of the other) and the states (shared:
    every model saw the same states). NaN marks an excluded state of one seed (e.g. a constant score row);
    a state no seed of ``a`` or of ``b`` scored is left out.

    Args:
        a, b: [R_a, K] and [R_b, K] per-state values (e.g. ``per_state_spearman``) of each training seed.
        n_resamples, seed, confidence: of the bootstrap (``np.random.default_rng(seed)``).

    Returns:
        ``{"mean", "lo", "hi", "a", "b", "states", "seeds_a", "seeds_b"}`` (``a``, ``b``: the models' own means
        over the states kept), or None when no state is kept.

    Example:
        >>> seed_state_difference([[0.6, 0.4], [0.5, 0.5]], [[0.3, 0.2]])["mean"]
        0.25
    """
    a = np.array(a, dtype=np.float64)
    b = np.array(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or 0 in a.shape or 0 in b.shape:
        raise ValueError(f"need a [R_a, K] and b [R_b, K] over the same K states, got {list(a.shape)} and {list(b.shape)}")
    kept = ~np.all(np.isnan(a), 0) & ~np.all(np.isnan(b), 0)
    if not kept.any():
        return None
    a, b = a[:, kept], b[:, kept]

    def estimate(ra, rb, states):
        with warnings.catch_warnings():  # a resample may hold only NaN for a state: that state drops out
            warnings.simplefilter("ignore", RuntimeWarning)
            d = np.nanmean(ra[:, states], 0) - np.nanmean(rb[:, states], 0)
        return float(np.nanmean(d))

    k = a.shape[1]
    rng = np.random.default_rng(seed)
    draws = [estimate(a[rng.integers(0, len(a), len(a))], b[rng.integers(0, len(b), len(b))], rng.integers(0, k, k))
             for _ in range(n_resamples)]
    lo, hi = np.nanpercentile(draws, [50 * (1 - confidence), 50 * (1 + confidence)])
    every = np.arange(k)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        means = float(np.nanmean(np.nanmean(a, 0))), float(np.nanmean(np.nanmean(b, 0)))
    return {"mean": estimate(a, b, every), "lo": float(lo), "hi": float(hi), "a": means[0], "b": means[1],
            "states": int(k), "seeds_a": len(a), "seeds_b": len(b)}


def rollout_fidelity(predicted_latents, simulated_latents, predicted_visibility, simulated_visibility,
                     horizons=(1, 5, 10, 20, 40)) -> dict:
    """Multi-step rollout fidelity: latent error and visibility AUROC of imagined against simulated futures.

    At horizon h (step index h - 1): the latent MSE of rollout k is the mean over the latent's entries of
    (predicted - simulated)^2, averaged over the K rollouts with a bootstrap interval; the visibility AUROC
    scores the predicted H_vis against the label ``is_visible(simulated H_vis)`` (H_vis >= 0.35), None when
    the labels at that horizon are all one class.

    Args:
        predicted_latents: [K, L, C, h, w] imagined latents of K rollouts of L steps.
        simulated_latents: [K, L, C, h, w] encoder latents of the simulated frames.
        predicted_visibility: [K, L] the evidence head's H_vis on the imagined steps.
        simulated_visibility: [K, L] the detector's H_vis on the simulated frames.
        horizons: horizons h >= 1 (steps); those beyond L are skipped.

    Returns:
        ``horizons``: {h: {"latent_mse": summary, "visibility_auroc": float | None, "visible": labels that
        are visible}} for the evaluated horizons; ``skipped``: the horizons beyond L.
    """
    predicted_latents = _array(predicted_latents, "predicted_latents", 5)
    simulated_latents = _array(simulated_latents, "simulated_latents", 5)
    predicted_visibility = _array(predicted_visibility, "predicted_visibility", 2)
    simulated_visibility = _array(simulated_visibility, "simulated_visibility", 2)
    _same_shape(predicted_latents, simulated_latents, "predicted_latents and simulated_latents")
    _same_shape(predicted_visibility, simulated_visibility, "predicted_visibility and simulated_visibility")
    if predicted_visibility.shape != predicted_latents.shape[:2]:
        raise ValueError(f"visibility must be [K, L] = {list(predicted_latents.shape[:2])}, "
                         f"got {list(predicted_visibility.shape)}")
    if any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 for h in horizons):
        raise ValueError(f"horizons must be integers >= 1, got {horizons}")
    steps = predicted_latents.shape[1]
    result, skipped = {}, []
    for h in horizons:
        if h > steps:
            skipped.append(int(h))
            continue
        mse = ((predicted_latents[:, h - 1] - simulated_latents[:, h - 1]) ** 2).reshape(len(predicted_latents), -1)
        labels = is_visible(simulated_visibility[:, h - 1])
        area = auroc(predicted_visibility[:, h - 1], labels)
        result[int(h)] = {"latent_mse": _summary(mse.mean(axis=1)),
                          "visibility_auroc": None if np.isnan(area) else area, "visible": int(labels.sum())}
    return {"horizons": result, "skipped": skipped}


def view_sensitivity(predicted_latents, simulated_latents, horizons=(1, 5, 10, 20, 40)) -> dict:
    """How much of the viewpoint-driven change of the view the imagined latents reproduce.

    From one saved state, the N candidates move the robot differently, so their simulated frames
    differ by viewpoint. At horizon h, for state k, with ``d_c = Z_c - mean_c Z`` the simulated
    latents' deviations from their candidate mean and ``d^_c`` the imagined ones',

        sensitivity_k = 1 - sum_c ||d^_c - d_c||^2 / sum_c ||d_c||^2,

    the fraction of the across-candidate variation reproduced (1: imagined views move with the
    viewpoint exactly; 0: as good as ignoring the action, e.g. the same latent for every
    candidate; < 0: worse). States whose simulated latents do not vary (sum ||d_c||^2 = 0) are
    excluded.

    Args:
        predicted_latents: [K, N, L, C, h, w] imagined latents of N candidates from each of K states.
        simulated_latents: [K, N, L, C, h, w] encoder latents of the simulated frames.
        horizons: horizons h >= 1 (steps); those beyond L are skipped.

    Returns:
        ``horizons``: {h: summary over states (mean, 95% bootstrap interval, count)}; ``skipped``.
    """
    predicted = _array(predicted_latents, "predicted_latents", 6)
    simulated = _array(simulated_latents, "simulated_latents", 6)
    _same_shape(predicted, simulated, "predicted_latents and simulated_latents")
    if predicted.shape[1] < 2:
        raise ValueError(f"need N >= 2 candidates per state, got {predicted.shape[1]}")
    if any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 for h in horizons):
        raise ValueError(f"horizons must be integers >= 1, got {horizons}")
    result, skipped = {}, []
    for h in horizons:
        if h > predicted.shape[2]:
            skipped.append(int(h))
            continue
        p, z = predicted[:, :, h - 1], simulated[:, :, h - 1]
        dp, dz = p - p.mean(1, keepdims=True), z - z.mean(1, keepdims=True)
        spread = (dz ** 2).reshape(len(z), -1).sum(1)
        error = ((dp - dz) ** 2).reshape(len(z), -1).sum(1)
        keep = spread > 0
        result[int(h)] = _summary(1.0 - error[keep] / spread[keep])
    return {"horizons": result, "skipped": skipped}


def evidence_stability(representations) -> dict | None:
    """Stability of a target representation under robot motion alone: one minus its normalized variation.

    ``representations`` holds E [K, M, L, F] along robot-motion-only runs, the humans held still: M runs
    from each of K states, L steps each (:func:`cstwm_torchrl.diagnostics.interventions.collect_held_still`). With
    E-bar_r the mean of run r over its steps and E-bar the mean over everything,

        stability_r = 1 - mean_l ||E_{r,l} - E-bar_r||^2 / mean_{r',l} ||E_{r',l} - E-bar||^2,

    the share of E's total variation (across states, runs and steps) that is *not* variation along one
    run, where only the viewpoint changes (1: robot motion alone does not move E; 0: it moves E as much as
    everything else together; < 0: more). The summary is over the K*M runs.

    Args:
        representations: [K, M, L, F] with L >= 2 (a [K, M, L] array is read as F = 1).

    Returns:
        ``stability``: summary (mean, 95% bootstrap interval, count) over runs; ``per_run`` [K*M]; or None
        when E does not vary at all (nothing to normalize by).
    """
    e = _array(representations, "representations", np.ndim(representations))
    if e.ndim == 3:
        e = e[..., None]
    if e.ndim != 4 or e.shape[2] < 2:
        raise ValueError(f"representations must be [K, M, L, F] (or [K, M, L]) with L >= 2 steps, got {e.shape}")
    runs = e.reshape(-1, e.shape[2], e.shape[3])
    total = ((runs - runs.mean((0, 1))) ** 2).sum(-1).mean()
    if total == 0:
        return None
    within = ((runs - runs.mean(1, keepdims=True)) ** 2).sum(-1).mean(1)
    per_run = 1.0 - within / total
    return {"stability": _summary(per_run), "per_run": per_run.tolist()}


def _check_state(latent, evidence_input, pose, noisy, timestep) -> int:
    """The batch size B shared by the state inputs (the model checks the per-sample shapes)."""
    batch = pose.shape[0] if pose.ndim == 2 else None
    if batch is None or pose.shape[1] != 3:
        raise ValueError(f"pose must be [B, 3], got {tuple(pose.shape)}")
    for name, x in (("latent", latent), ("evidence_input", evidence_input), ("noisy", noisy)):
        if x.ndim < 1 or x.shape[0] != batch:
            raise ValueError(f"{name} must have batch size B = {batch}, got shape {tuple(x.shape)}")
    if evidence_input.ndim != 1:
        raise ValueError(f"evidence_input must be [B], got {tuple(evidence_input.shape)}")
    if torch.as_tensor(timestep).numel() not in (1, batch):
        raise ValueError(f"timestep must be a scalar or [B] = [{batch}], got {tuple(torch.as_tensor(timestep).shape)}")
    return batch


def evidence_action_sensitivity(model: CausalTransition, latent: torch.Tensor, evidence_input: torch.Tensor,
                                pose: torch.Tensor, action: torch.Tensor, noisy: torch.Tensor,
                                timestep: torch.Tensor) -> torch.Tensor:
    """Per sample, max_{f, i} |dE_{b,f} / da_{b,i}|: the largest entry of the exact Jacobian of the target
    representation E [F] with respect to the action a [3], at the given inputs.

    Exact, by forward-mode autograd (``torch.func.jvp``), one pass per action component over the whole
    batch (samples are independent in the model, so the tangent of sample b is its own column). SDPA runs
    its math backend, which supports forward-mode AD. Zero exactly when E cannot read the action (``full``).

    Args:
        model: the transition.
        latent: [B, C, h, w] (or [B, F, C, h, w]) the clean context latent Z_l.
        evidence_input: [B] the scalar evidence input h_l.
        pose: [B, 3] x_l.
        action: [B, 3] a_l.
        noisy: [B, C, h, w] the noisy next latent.
        timestep: [B] (or a scalar) diffusion step.

    Returns:
        [B] the per-sample sensitivities.
    """
    from torch.nn.attention import SDPBackend, sdpa_kernel

    batch = _check_state(latent, evidence_input, pose, noisy, timestep)
    if tuple(action.shape) != (batch, 3):
        raise ValueError(f"action must be [B, 3] = [{batch}, 3], got {tuple(action.shape)}")

    def representation(a):
        return model.evidence_representation(model(noisy, timestep, latent, evidence_input, pose, a))

    columns = []
    with sdpa_kernel(SDPBackend.MATH), torch.no_grad():
        for i in range(3):
            tangent = torch.zeros_like(action)
            tangent[:, i] = 1.0
            columns.append(torch.func.jvp(representation, (action,), (tangent,))[1].abs().amax(dim=1))
    return torch.stack(columns, dim=1).amax(dim=1)


def jacobian_distribution(sensitivities, visible) -> dict:
    """The distribution of per-state sensitivities |dE/da| over all states, in view and out of view.

    Args:
        sensitivities: [N] per-state values (:func:`evidence_action_sensitivity`).
        visible: [N] bool, whether the target is in view at that state.

    Returns:
        ``all``, ``in_view``, ``out_of_view``: each {"mean", "median", "p95" (95th percentile, linear
        interpolation), "max", "count"}; the statistics are None for an empty group.
    """
    sensitivities = _array(sensitivities, "sensitivities", 1)
    if isinstance(visible, torch.Tensor):
        visible = visible.detach().cpu().numpy()
    visible = np.asarray(visible)
    if visible.dtype != bool:
        raise ValueError(f"visible must be bool, got {visible.dtype}")
    if visible.shape != sensitivities.shape:
        raise ValueError(f"visible must be [N] = {list(sensitivities.shape)}, got {list(visible.shape)}")

    def stats(x: np.ndarray) -> dict:
        if x.size == 0:
            return {"mean": None, "median": None, "p95": None, "max": None, "count": 0}
        return {"mean": float(x.mean()), "median": float(np.median(x)), "p95": float(np.percentile(x, 95)),
                "max": float(x.max()), "count": int(x.size)}

    return {"all": stats(sensitivities), "in_view": stats(sensitivities[visible]),
            "out_of_view": stats(sensitivities[~visible])}


def action_swap_invariance(model: CausalTransition, latent: torch.Tensor, evidence_input: torch.Tensor,
                           pose: torch.Tensor, noisy: torch.Tensor, timestep: torch.Tensor,
                           actions: torch.Tensor) -> dict:
    """Spread of the target representation when the action at a fixed state is swapped for others.

    E [B, A, F] is ``model.evidence_representation`` at the B states under each of the A actions (one pass
    per action). Per state: the variance is the mean over the F entries of the population variance over
    the A actions; the pairwise W_1 is the mean over the A(A-1)/2 unordered action pairs of the 1-D
    Wasserstein-1 distance between the empirical distributions of the F entries of E under the two actions
    (``scipy.stats.wasserstein_distance``). Both are averaged over the states. Exactly 0 when E cannot read
    the action (``full``).

    Args:
        model: the transition.
        latent, evidence_input, pose, noisy, timestep: the B states, as in :func:`evidence_action_sensitivity`.
        actions: [A, 3] valid actions (within the model's robot limits), A >= 2.

    Returns:
        ``variance``, ``pairwise_w1``: summaries over states; ``per_state_variance``, ``per_state_w1``: [B]
        lists; ``states``: B; ``actions``: A.
    """
    batch = _check_state(latent, evidence_input, pose, noisy, timestep)
    if actions.ndim != 2 or actions.shape[1] != 3 or actions.shape[0] < 2:
        raise ValueError(f"actions must be [A, 3] with A >= 2, got {tuple(actions.shape)}")
    high = torch.as_tensor(model.robot.action_high, dtype=actions.dtype, device=actions.device)
    if (actions.abs() > high).any():
        raise ValueError(f"actions must be valid: |a| <= {model.robot.action_high.tolist()} componentwise")
    with torch.no_grad():
        e = torch.stack([model.evidence_representation(
            model(noisy, timestep, latent, evidence_input, pose, a.expand(batch, 3))) for a in actions], dim=1)
    e = e.double().cpu().numpy()
    # the variance is shift-invariant: centring on the first action keeps identical E's at exactly 0
    variance = (e - e[:, :1]).var(axis=1).mean(axis=1)
    w1 = [float(np.mean([scipy.stats.wasserstein_distance(s[i], s[j]) for i, j in combinations(range(len(s)), 2)]))
          for s in e]
    return {"variance": _summary(variance), "pairwise_w1": _summary(w1), "per_state_variance": variance.tolist(),
            "per_state_w1": w1, "states": batch, "actions": len(actions)}


def pearson_correlation(x, y) -> dict | None:
    """Pearson r of paired values (e.g. per-episode mean |dE/da| against closed-loop performance), with a
    95% percentile-bootstrap interval over resampled pairs (2000 resamples, seed 0; scipy's ``pearsonr``
    ``confidence_interval``).

    Args:
        x, y: [N] paired values, N >= 2.

    Returns:
        {"r", "lo", "hi", "count"}, or None when x or y is constant (r undefined). ``lo``/``hi`` are None
        when some resample is constant (likely only for a handful of pairs).
    """
    x, y = _array(x, "x", 1), _array(y, "y", 1)
    _same_shape(x, y, "x and y")
    if x.size < 2:
        raise ValueError(f"need at least 2 pairs, got {x.size}")
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    result = scipy.stats.pearsonr(x, y)
    ci = result.confidence_interval(method=scipy.stats.BootstrapMethod(method="percentile", n_resamples=2000, rng=0))
    lo, hi = (None if np.isnan(v) else float(v) for v in (ci.low, ci.high))
    return {"r": float(result.statistic), "lo": lo, "hi": hi, "count": int(x.size)}


def turn_reversal_gap(readings_forward, readings_reversed) -> dict:
    """Delta_turn of tab:evidence_readout: "the change of predicted confidence after 8 steps when every
    turn is reversed"; "the angular velocity of every action is negated and the rollout is repeated with
    the same noise" (App. D).

    Per start k: |H_vis[k, T] (logged actions) - H_vis[k, T] (every omega negated)|, the absolute change
    of the head's predicted H_vis at the final step T (8 in the paper); Delta_turn is its mean over the K
    starts, with a bootstrap interval.

    Args:
        readings_forward: [K, T] predicted H_vis along the rollouts under the logged actions.
        readings_reversed: [K, T] the same along the rollouts with every turn reversed, same noise.

    Returns:
        ``delta_turn``: summary over starts; ``per_start``: [K] list; ``step``: T.
    """
    forward = _array(readings_forward, "readings_forward", 2)
    reversed_ = _array(readings_reversed, "readings_reversed", 2)
    _same_shape(forward, reversed_, "readings_forward and readings_reversed")
    if forward.size == 0:
        raise ValueError(f"readings must be non-empty [K, T], got {forward.shape}")
    gap = np.abs(forward[:, -1] - reversed_[:, -1])
    return {"delta_turn": _summary(gap), "per_start": gap.tolist(), "step": forward.shape[1]}


@torch.no_grad()
def decoded_person_kept(world_model, latent: torch.Tensor, evidence: torch.Tensor, pose: torch.Tensor, codec, detector,
                        turn_rate: float = 0.3, steps: int = 3, sampling_steps: int = 3, seed: int = 0) -> dict:
    """Whether the decoded imagined views keep a person who is there: from the starts where the detector sees
    the target, the model imagines ``steps`` steps of a small turn on the spot (omega = +turn_rate and, from
    the same start and noise, -turn_rate), and the detector reads the decoded view of the last step.

    Args:
        world_model: a :class:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition`.
        latent: [K, C, h, w] start latents; evidence: [K, 2] the detector's readings of the start frames;
            pose: [K, 3] (the imagined pose starts there; a turn moves it only in yaw).
        codec, detector: decode the imagined latent, read the view (:meth:`detect`, visibility by
            :func:`~cstwm_torchrl.data.detectors.is_visible`).
        turn_rate: |omega| of the turn (rad/s; 0.3 is a quarter of the platform's limit: the target stays in
            the 90-degree view of a start where it is near the centre).
        steps, sampling_steps, seed: imagined steps, DDIM steps per step, imagination noise.

    Returns:
        ``{"kept": fraction of the rollouts whose last decoded view is read visible (None without visible
        starts), "starts": visible starts, "rollouts": 2 * starts}``.
    """
    visible = is_visible(evidence[:, 0])
    n = int(visible.sum())
    if n == 0:
        return {"kept": None, "starts": 0, "rollouts": 0}
    turns = torch.zeros(2 * n, steps, 3)
    turns[:n, :, 2], turns[n:, :, 2] = turn_rate, -turn_rate
    twice = lambda x: torch.cat([x[visible], x[visible]])  # noqa: E731
    out = world_model.imagine(twice(latent), twice(evidence), twice(pose), turns, sampling_steps=sampling_steps,
                              generator=torch.Generator().manual_seed(seed))
    read, _ = detector.detect(codec.decode(out["latent"][:, -1]))
    return {"kept": float(is_visible(read[:, 0]).float().mean()), "starts": n, "rollouts": 2 * n}


@torch.no_grad()
def evidence_readout(world_model, latent: torch.Tensor, evidence: torch.Tensor, pose: torch.Tensor,
                     actions: torch.Tensor, sampling_steps: int = 3, codec=None, detector=None, seed: int = 0,
                     horizons=(1, 8), latent_head=None) -> dict:
    """tab:evidence_readout on logged rollouts (App. D protocol): how well each read-out of the imagined
    views predicts the detector's reading of the real future frames.

    From K logged starts, the model is rolled out under the logged actions (the head's reading fed back,
    :meth:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition.imagine`, noise seeded by ``seed``). Read-outs: ``copy``
    (the start's reading held, no model), ``head`` (the evidence head at the final pass, u = 0, as the
    planner reads it), ``head_first_pass`` (at the first sampling pass), with a codec and a detector
    ``decode_and_detect`` (the detector on the decoded imagined view) and, with ``latent_head``,
    ``latent_head`` (a separately trained :class:`~cstwm_torchrl.world_model.latent_head.LatentEvidenceHead` on the
    imagined latents). All read the same imagined latents. Per read-out and horizon h: the
    visibility AUROC of its H_vis against the label's visibility at step h, and after one step the mean
    absolute error of (H_vis, sqrt(H_area)) against the label's. ``delta_turn``
    (:func:`turn_reversal_gap`) repeats the rollout with every omega negated and the same noise.

    Args:
        world_model: a :class:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition`.
        latent: [K, L + 1, C, h, w] logged latents (index 0 = the start).
        evidence: [K, L + 1, 2] the detector's readings (H_vis, H_area) of the logged frames (labels).
        pose: [K, L + 1, 3]; actions: [K, L + 1, 3] (the first L are executed).
        sampling_steps: S.
        codec, detector: for ``decode_and_detect`` (both or neither).
        latent_head: a module mapping latents [B, C, h, w] to head readings [B, 2], or None.
        seed: imagination noise.
        horizons: steps h <= L at which AUROC is reported.

    Returns:
        ``{reader: {"auroc": {h: float | None}, "mae_1": float}}``, ``delta_turn`` and, with a codec and a
        detector, ``person_kept`` (:func:`decoded_person_kept` from the same starts).
    """
    k, length = latent.shape[0], latent.shape[1] - 1
    if max(horizons) > length:
        raise ValueError(f"horizons {horizons} need rollouts of {max(horizons)} steps, the starts have {length}")
    steps = max(horizons)

    def imagine(acts):
        return world_model.imagine(latent[:, 0], evidence[:, 0], pose[:, 0], acts, sampling_steps=sampling_steps,
                                   generator=torch.Generator().manual_seed(seed), first_step_evidence=True)

    out = imagine(actions[:, :steps])
    reversed_actions = actions[:, :steps].clone()
    reversed_actions[..., 2] = -reversed_actions[..., 2]
    turned = imagine(reversed_actions)
    start = head_target(evidence[:, 0])
    readers = {"copy": start[:, None].expand(k, steps, 2), "head": out["evidence"],
               "head_first_pass": out["first_step_evidence"]}
    if (codec is None) != (detector is None):
        raise ValueError("decode_and_detect needs both a codec and a detector")
    if codec is not None:
        views = codec.decode(out["latent"].reshape(k * steps, *out["latent"].shape[2:]))
        read, _ = detector.detect(views)
        readers["decode_and_detect"] = head_target(read).reshape(k, steps, 2)
        kept = decoded_person_kept(world_model, latent[:, 0], evidence[:, 0], pose[:, 0], codec, detector,
                                   sampling_steps=sampling_steps, seed=seed)
    if latent_head is not None:
        readers["latent_head"] = latent_head(out["latent"].reshape(k * steps, *out["latent"].shape[2:])).reshape(k, steps, 2)
    label = head_target(evidence[:, 1:])
    result = {}
    for name, reading in readers.items():
        scores = {}
        for h in horizons:
            visible = is_visible(label[:, h - 1, 0])
            area = auroc(reading[:, h - 1, 0].numpy(), visible.numpy())
            scores[int(h)] = None if np.isnan(area) else float(area)
        result[name] = {"auroc": scores, "mae_1": float((reading[:, 0] - label[:, 0]).abs().mean())}
    result["delta_turn"] = turn_reversal_gap(out["evidence"][..., 0], turned["evidence"][..., 0])["delta_turn"]
    if codec is not None:
        result["person_kept"] = kept
    return result
