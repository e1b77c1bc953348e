"""The CEM planner of CST-WM (paper Sec. 3.3, App. A "CEM update", Algorithm 2) as a TorchRL planner.

:class:`TrackingCEMPlanner` subclasses ``torchrl.modules.MPCPlannerBase`` and plans on any env
that accepts batched start states, usually the :class:`~cstwm_torchrl.planning.world_model_env.ImaginedTrackingEnv`.
One call:

1. start from the previous plan's mean shifted by one step (warm start; zeros at an
   episode start) and the initial standard deviation;
2. for M iterations: sample N sequences a_{0:T-1} ~ N(mu, Sigma) (diagonal Sigma by
   default, the full [3T, 3T] covariance of App. A as an option), clamp them to the
   action bounds and (by default) pass them through the platform's rate limiter, roll all
   N out as one batch through the env's world model, sum the per-step rewards, refit mu
   and Sigma to the top K (biased estimates, as App. A writes them), keep the standard
   deviation above ``min_std``;
3. return the first action of the best sequence seen in any iteration (Algorithm 2,
   step 6; TorchRL's ``CEMPlanner`` returns the elite mean instead), with that sequence,
   its imagined evidence and its return.

How it differs from TorchRL's ``CEMPlanner`` (which runs on the same env, unchanged):
warm start, best sequence, full-covariance option, rate-limited samples, a seeded
generator, and the rollout calls the env's world model (the same ``TensorDictSequential``,
so a swapped reward or read-out is used) in a plain loop over the horizon instead of
``env.rollout``: imagined episodes never end, so there is nothing for the rollout
machinery (done checks, spec checks, ``step_mdp``, stacking) to do.

What a planner does is one :class:`PlannerConfig` (budget, rate limit, covariance, spreads, warm
start, seed), checked once. Named budgets (:class:`PlannerBudget`): ``paper`` (T=10, N=128, K=16, M=4, S=20),
``fast`` (6, 64, 8, 2, 10), ``robot`` (4, 24, 8, 2, 10) and ``cpu`` (4, 32, 8, 2, 3),
chosen for the ``cpu`` model on 2 CPU cores (see the README for its measured rate).

Example:
    >>> planner = TrackingCEMPlanner.from_world_model(world_model, "cpu")
    >>> out = planner(start_state(z0, h0, x0, a_prev))   # batch () or [B]
    >>> out["action"].shape, out["plan_actions"].shape, out["plan_evidence"].shape
    (torch.Size([3]), torch.Size([4, 3]), torch.Size([4, 2]))
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules.planners.common import MPCPlannerBase

from cstwm_torchrl.options import parse_preset
from cstwm_torchrl.world_model.diffusion import PRECISIONS
from cstwm_torchrl.planning.world_model_env import (STATE_KEYS, ImaginedTrackingEnv, carried_inputs, check_start_state,
                                                    imagine_candidates)

RATE_LIMITS = ("project", "penalise")  # TrackingCEMPlanner's rate_limit modes, the default first
DEFAULT_BUDGET = "cpu"  # the budget of PlannerBudget()'s defaults; method labels leave it out


@dataclass(frozen=True)
class PlannerBudget:
    """How much a CEM planning step may compute.

    Args:
        horizon: T, imagined steps per candidate.
        candidates: N, sequences per iteration (one batch).
        elites: K, top sequences the distribution is refit to (>= 2 to estimate a spread).
        iterations: M, CEM iterations.
        sampling_steps: S, DDIM passes per imagined step.
        prior_candidates: P of the N candidates of every iteration are drawn around a prior policy's plan
            (beyond the paper, as TD-MPC2 mixes its policy's trajectories into MPPI): the state's
            ``prior_action`` [3] held over the horizon is the first, the other P - 1 add the iteration's
            sampling noise to it; at an episode start the sampling mean starts at that plan instead of 0.
            0 (every preset): no prior, the paper's planner.

    A planning step runs M T S denoising passes over N candidates. The defaults are the ``cpu``
    budget (:data:`DEFAULT_BUDGET`), chosen for the ``cpu`` model on 2 CPU cores.

    Example:
        >>> PlannerBudget.preset("robot")
        PlannerBudget(horizon=4, candidates=24, elites=8, iterations=2, sampling_steps=10)
    """

    horizon: int = 4
    candidates: int = 32
    elites: int = 8
    iterations: int = 2
    sampling_steps: int = 3
    prior_candidates: int = 0

    def __post_init__(self):
        for name, value in asdict(self).items():
            least = 0 if name == "prior_candidates" else 1
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= least):
                raise ValueError(f"PlannerBudget.{name} must be an integer >= {least}, got {value!r}")
        if not 2 <= self.elites <= self.candidates:
            raise ValueError(f"PlannerBudget.elites must lie in [2, candidates={self.candidates}], got {self.elites}")
        if self.prior_candidates > self.candidates:
            raise ValueError(f"PlannerBudget.prior_candidates must be at most candidates={self.candidates}, got "
                             f"{self.prior_candidates}")

    @classmethod
    def preset(cls, name: str, **overrides) -> "PlannerBudget":
        """A named budget (``paper``, ``fast``, ``robot``, ``cpu``, ``cpu-distilled``), optionally with fields replaced."""
        presets = {
            "paper": cls(horizon=10, candidates=128, elites=16, iterations=4, sampling_steps=20),
            # the paper leaves K of the fast budget open ("-"); 8 keeps its N/K ratio of 8
            "fast": cls(horizon=6, candidates=64, elites=8, iterations=2, sampling_steps=10),
            "robot": cls(horizon=4, candidates=24, elites=8, iterations=2, sampling_steps=10),
            DEFAULT_BUDGET: cls(),  # the field defaults
            # the cpu budget with one pass per imagined step: a distilled student's (TransitionConfig.distilled_steps)
            "cpu-distilled": cls(sampling_steps=1),
        }
        if name not in presets:
            raise ValueError(f"unknown planner budget {name!r}; choose one of {sorted(presets)}")
        return replace(presets[name], **overrides)

    @classmethod
    def parse(cls, text: str) -> "PlannerBudget":
        """The budget written ``NAME[,FIELD=VALUE...]``: a preset with fields replaced (a benchmark method's
        ``@budget``, e.g. ``cpu,horizon=6``; the val sweeps' settings)."""
        name, overrides = parse_preset(text, cls, int, "budget")
        return cls.preset(name, **overrides)

    @property
    def denoising_passes(self) -> int:
        """M T S, the sequential denoising passes of one planning step (each over N candidates)."""
        return self.iterations * self.horizon * self.sampling_steps

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PlannerConfig:
    """How a CEM planner plans: its budget and sampling options, checked once, here.

    Args:
        budget: a :class:`PlannerBudget`, a preset name (``cpu``, ``robot``, ``fast``, ``paper``) or a
            preset with fields replaced (``cpu,horizon=6``, :meth:`PlannerBudget.parse`).
        rate_limit: ``"project"`` (default): each sampled sequence is passed through the platform's
            rate limiter from a_{-1} (a_t <- a_{t-1} + clip(a_t - a_{t-1}, +-delta_max)), what the
            platform would execute anyway, as the samples are clamped to the velocity box; every
            candidate is then in A_valid and the elites are ranked by the evidence terms.
            ``"penalise"``: sequences are scored as drawn and the objective's A_valid term charges
            every step that changes by more than delta_max (the paper states only the penalty). With
            independent per-step samples most candidates break the limit a few times, so the
            penalty count, not the evidence, decides the ranking: on this task even the simulator
            as world model then lets the target walk away (docs/planning.md).
        covariance: ``"diagonal"`` (default) or ``"full"`` (App. A: Sigma over all 3T entries).
        init_std: initial standard deviation, as a fraction of each action bound (the paper does
            not give one; 0.25, i.e. 0.3 m/s and 0.3 rad/s on the task's platform, keeps a fair share
            of independently sampled steps within the smoothness limit delta_max = 0.5, whose
            violations the objective penalises by 1 each).
        min_std: the floor of the standard deviation, as a fraction of each action bound.
        warm_start: start from the previous plan shifted by one step.
        seed: seeds the planner's candidate sampling (and a world-model env's imagined noise).
        compile: run the world model's passes through ``torch.compile`` (eager where compilation fails).
        precision: ``"float32"`` (default) or ``"bfloat16"``: the world model's passes under bf16 autocast,
            their outputs, the sampler and the reward in float32 (fast on CUDA and on CPUs with bf16
            matmuls, AMX or AVX512-BF16). :meth:`TrackingCEMPlanner.from_world_model` applies both, in place
            (:meth:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition.prepare_passes`).

    Example:
        >>> PlannerConfig("robot", rate_limit="penalise").planner_budget.denoising_passes
        80
        >>> PlannerConfig.of("cpu", covariance="full").covariance
        'full'
    """

    budget: PlannerBudget | str = DEFAULT_BUDGET
    rate_limit: str = RATE_LIMITS[0]
    covariance: str = "diagonal"
    init_std: float = 0.25
    min_std: float = 0.05
    warm_start: bool = True
    seed: int = 0
    compile: bool = False
    precision: str = PRECISIONS[0]

    def __post_init__(self):
        if isinstance(self.budget, str):
            PlannerBudget.parse(self.budget)  # an unknown name or field raises here, before any planning
        if self.rate_limit not in RATE_LIMITS:
            raise ValueError(f"rate_limit must be one of {list(RATE_LIMITS)}, got {self.rate_limit!r}")
        if self.covariance not in ("diagonal", "full"):
            raise ValueError(f"covariance must be 'diagonal' or 'full', got {self.covariance!r}")
        if not (0 < self.min_std <= self.init_std and math.isfinite(self.init_std)):
            raise ValueError(f"need 0 < min_std <= init_std, got min_std={self.min_std}, init_std={self.init_std}")
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {self.precision!r}")
        if not (isinstance(self.seed, int) and not isinstance(self.seed, bool) and self.seed >= 0):
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    @classmethod
    def of(cls, config: "PlannerConfig | PlannerBudget | str" = DEFAULT_BUDGET, **options) -> "PlannerConfig":
        """``config`` (a PlannerConfig, or a budget for one) with ``options`` (its fields) replaced."""
        if isinstance(config, PlannerConfig):
            return replace(config, **options)
        return cls(config, **options)

    @property
    def planner_budget(self) -> PlannerBudget:
        """The budget as a :class:`PlannerBudget` (a written budget resolved)."""
        return PlannerBudget.parse(self.budget) if isinstance(self.budget, str) else self.budget


class TrackingCEMPlanner(MPCPlannerBase):
    """CEM over whole action sequences with warm start, returning the best sequence's first action.

    Args:
        env: an env with ``batch_size=()`` that accepts batched start states; its
            ``world_model`` (a ``TensorDictSequential``) maps a state with ``action`` to the
            next state with ``reward`` [..., 1] (a :class:`ImaginedTrackingEnv`). If the env has an
            :class:`~cstwm_torchrl.planning.world_model_env.ImaginedStep`, its sampling steps must equal
            the budget's S.
        config: a :class:`PlannerConfig` (budget, rate limit, covariance, spreads, warm start, seed),
            or a budget (a :class:`PlannerBudget` or a preset name) for the default one.
        evidence_key: the state key whose per-step values are returned as ``plan_evidence``.
        **options: :class:`PlannerConfig` fields that replace ``config``'s (``rate_limit=``, ``seed=`` ...).

    Reads the start state (``latent``, ``evidence``, ``pose``, ``prev_action``; batch () or
    [B]), with a budget of prior candidates ``prior_action`` [*B, 3] (a prior policy's action, e.g. the
    BC baseline's, written by :class:`~cstwm_torchrl.planning.mpc.MPCPolicy`), with an objective that reads it
    ``target_belief`` [*B, 6] and ``blocked_planes`` [*B, J, 5] (the memories of :mod:`~cstwm_torchrl.planning.belief`,
    the same), and, if present,
    ``is_init`` [*B, 1] (an episode starts: the warm start is dropped
    for that element; add TorchRL's ``InitTracker`` to a collector's env). Writes
    ``action`` [*B, 3], ``plan_actions`` [*B, T, 3] (the best sequence), ``plan_evidence``
    [*B, T, 2] (its imagined evidence, H_vis and H_area) and ``plan_return`` [*B, 1].

    Example:
        >>> planner = TrackingCEMPlanner.from_world_model(world_model, PlannerConfig("robot", covariance="full"))
        >>> planner.reset()                          # new episode: no warm start
        >>> action = planner(state)["action"]        # [3]
    """

    def __init__(self, env: ImaginedTrackingEnv, config: PlannerConfig | PlannerBudget | str = DEFAULT_BUDGET,
                 evidence_key: str = "evidence", **options):
        super().__init__(env=env, action_key="action")
        self.config = PlannerConfig.of(config, **options)
        self.budget, self.rate_limit = self.config.planner_budget, self.config.rate_limit
        step = getattr(env, "imagined_step", None)
        if step is not None and step.sampling_steps != self.budget.sampling_steps:
            raise ValueError(f"the env samples {step.sampling_steps} DDIM steps per imagined step but the budget asks "
                             f"for S={self.budget.sampling_steps}; build the env with the budget's sampling steps "
                             f"(TrackingCEMPlanner.from_world_model does)")
        self.init_std, self.min_std, self.covariance = self.config.init_std, self.config.min_std, self.config.covariance
        self.warm_start, self.seed, self.evidence_key = self.config.warm_start, self.config.seed, evidence_key
        self.out_keys = ["action", "plan_actions", "plan_evidence", "plan_return"]
        self.carried_keys = carried_inputs(env.world_model)  # start-state entries the objective reads
        high = self.action_spec.space.high
        self.register_buffer("action_high", torch.as_tensor(high, dtype=torch.float32).reshape(3), persistent=False)
        self.generator = None
        self.reset()

    @classmethod
    def from_world_model(cls, world_model, config: PlannerConfig | PlannerBudget | str = DEFAULT_BUDGET,
                         reward: nn.Module | None = None, readout=None, use_cache: bool = True,
                         **options) -> "TrackingCEMPlanner":
        """The planner on a :class:`ImaginedTrackingEnv` built for the budget's sampling steps.

        Args:
            world_model: a trained :class:`~cstwm_torchrl.world_model.diffusion.DiffusionTransition`.
            config: a :class:`PlannerConfig`, or a budget for the default one; its seed also seeds
                the env's imagined noise.
            reward, readout, use_cache: passed to :meth:`ImaginedTrackingEnv.from_world_model`.
            **options: :class:`PlannerConfig` fields that replace ``config``'s.
        """
        config = PlannerConfig.of(config, **options)
        if config.compile or config.precision != PRECISIONS[0]:
            world_model.prepare_passes(config.precision, config.compile)
        env = ImaginedTrackingEnv.from_world_model(world_model, config.planner_budget.sampling_steps, use_cache, reward,
                                                   readout, config.seed)
        return cls(env, config)

    @property
    def denoising_passes(self) -> int:
        """Sequential transition passes of one planning step: M T S, or M T for a deterministic
        transition (one regression pass per imagined step)."""
        step = getattr(self.env, "imagined_step", None)
        if step is not None and step.world_model.config.deterministic:
            return self.budget.iterations * self.budget.horizon
        return self.budget.denoising_passes

    def reset(self, seed: int | None = None) -> None:
        """Forget the warm start (call at an episode start); optionally re-seed the generators."""
        self._previous_mean = None
        if seed is not None:
            self.seed = seed
            step = getattr(self.env, "imagined_step", None)
            if step is not None:
                step.seed(seed)
        self.generator = None

    def _generator(self, device) -> torch.Generator:
        if self.generator is None or self.generator.device != torch.device(device):
            self.generator = torch.Generator(device).manual_seed(self.seed)
        return self.generator

    def warm_start_mean(self, batch: int, is_init: torch.Tensor | None = None,
                        device: str | torch.device = "cpu", prior_plan: torch.Tensor | None = None) -> torch.Tensor:
        """The sampling mean a planning call starts from, [batch, T, 3]: the previous call's final mean
        shifted by one step (its last step repeated), or at an episode start (``reset``, ``is_init``
        [batch] true, no previous call, another batch size or ``warm_start=False``) zeros, or
        ``prior_plan`` [batch, T, 3] when given."""
        t = self.budget.horizon
        fresh = torch.zeros(batch, t, 3, device=device) if prior_plan is None else prior_plan.to(device)
        mean = fresh
        previous = self._previous_mean
        if self.warm_start and previous is not None and previous.shape[0] == batch:
            mean = torch.cat([previous[:, 1:], previous[:, -1:]], dim=1).to(device)
            if is_init is not None:
                mean = torch.where(is_init.reshape(batch, 1, 1), fresh, mean)
        return mean

    def rate_limited(self, actions: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """Sequences [B, N, T, 3] through the platform's rate limiter from a_{-1} = ``prev_action`` [B, 3]:
        a_t <- a_{t-1} + clip(a_t - a_{t-1}, -delta_max, delta_max) (box-bounded input stays in the box)."""
        delta = self.env.robot.delta_max
        previous = prev_action[:, None].to(actions).expand_as(actions[:, :, 0])
        steps = []
        for t in range(actions.shape[2]):
            previous = previous + (actions[:, :, t] - previous).clamp(-delta, delta)
            steps.append(previous)
        return torch.stack(steps, 2)

    @torch.no_grad()
    def rollout_returns(self, state: TensorDictBase, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Imagine every candidate and sum its rewards.

        Args:
            state: start states, batch [B].
            actions: [B, N, T, 3]; the world model sees batches [B, N] (with the env's default
                :class:`~cstwm_torchrl.planning.world_model_env.ImaginedStep`, the N candidates of a start
                state share their sampling noise).

        Returns:
            (returns [B, N], imagined ``evidence_key`` values [B, N, T, ...]).
        """
        out = imagine_candidates(self.env.world_model, state, actions, keys=("reward", self.evidence_key))
        return out["reward"].sum((2, 3)), out[self.evidence_key]

    @torch.no_grad()
    def plan(self, state: TensorDictBase, is_init: torch.Tensor | None = None,
             prior_action: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """One CEM planning step from start states of batch [B] (see the class docstring); ``prior_action``
        [B, 3] is required when the budget has prior candidates (and refused otherwise).

        Returns:
            ``action`` [B, 3], ``plan_actions`` [B, T, 3], ``plan_evidence`` [B, T, ...],
            ``plan_return`` [B], ``mean`` [B, T, 3] (the final sampling mean).
        """
        bud = self.budget
        b, n, t, k = state.shape[0], bud.candidates, bud.horizon, bud.elites
        device = state.get("latent").device
        high = self.action_high.to(device)
        gen = self._generator(device)
        p = bud.prior_candidates
        if (prior_action is None) != (p == 0):
            raise ValueError(f"the budget has {p} prior candidates: "
                             + ("give prior_action [B, 3]" if p else "prior_action is not used, do not give one"))
        prior_plan = None
        if p:
            if prior_action.shape != (b, 3) or not torch.isfinite(prior_action).all():
                raise ValueError(f"prior_action must be finite [B={b}, 3], got {tuple(prior_action.shape)}")
            prior_plan = prior_action.to(device)[:, None].expand(b, t, 3)
        mean = self.warm_start_mean(b, is_init, device, prior_plan)
        if self.covariance == "diagonal":
            std = (self.init_std * high).expand(b, t, 3).clone()
        else:
            scale = (self.init_std * high).repeat(t)
            cov = torch.diag_embed(scale ** 2).expand(b, 3 * t, 3 * t).clone()
        floor = self.min_std * high
        best_return = torch.full((b,), -torch.inf, device=device)
        best_actions, best_evidence = mean.clone(), None
        for _ in range(bud.iterations):
            noise = torch.randn(b, n, t, 3, generator=gen, device=device)
            if self.covariance == "diagonal":
                actions = mean[:, None] + std[:, None] * noise
            else:
                chol = torch.linalg.cholesky(cov)
                actions = mean[:, None] + (chol[:, None] @ noise.reshape(b, n, 3 * t, 1)).reshape(b, n, t, 3)
            if p:  # the prior plan itself, and P - 1 samples around it with this iteration's spread
                actions[:, :p] = prior_plan[:, None] + (actions[:, :p] - mean[:, None])
                actions[:, 0] = prior_plan
            actions = torch.maximum(torch.minimum(actions, high), -high)
            if self.rate_limit == "project":
                actions = self.rate_limited(actions, state.get("prev_action"))
            returns, evidence = self.rollout_returns(state, actions)
            if best_evidence is None:
                best_evidence = evidence.new_zeros(b, *evidence.shape[2:])
            top, index = returns.max(1)
            better = top > best_return
            rows = torch.arange(b, device=device)
            best_return = torch.where(better, top, best_return)
            best_actions[better] = actions[rows, index][better]
            best_evidence[better] = evidence[rows, index][better]
            elites = actions.gather(1, returns.topk(k, dim=1).indices[:, :, None, None].expand(b, k, t, 3))
            mean = elites.mean(1)
            if self.covariance == "diagonal":
                std = torch.maximum(elites.std(1, unbiased=False), floor)
            else:
                centred = (elites - mean[:, None]).reshape(b, k, 3 * t)
                cov = centred.transpose(1, 2) @ centred / k + torch.diag_embed(floor.repeat(t) ** 2)
        self._previous_mean = mean
        return {"action": best_actions[:, 0], "plan_actions": best_actions, "plan_evidence": best_evidence,
                "plan_return": best_return, "mean": mean}

    def planning(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self._plan_tensordict(tensordict)["action"]

    def _plan_tensordict(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        if tensordict.batch_dims > 1:
            raise ValueError(f"the planner takes a start state of batch () or [B], got {tuple(tensordict.batch_size)}")
        check_start_state(tensordict, self.env.state_spec)  # the boundary: a NaN here would plan a NaN action
        missing = [k for k in self.carried_keys if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"the planner's objective reads {missing} from the start state, which has none "
                           f"(MPCPolicy writes them with the memories of cstwm_torchrl.planning.belief)")
        for key in self.carried_keys:
            shape, expected = tuple(tensordict.get(key).shape[tensordict.batch_dims:]), self.env.state_spec[key].shape
            if shape != tuple(expected):
                raise ValueError(f"the start state's {key!r} is [*B, {', '.join(map(str, shape))}] but the planner's "
                                 f"env carries [*B, {', '.join(map(str, expected))}]: size it to the memory that "
                                 f"writes it, env.size_memories({{{key!r}: memory.entry_shape}}) (MPCPolicy does)")
        state = tensordict.select(*STATE_KEYS, *self.carried_keys)
        unbatched = tensordict.batch_dims == 0
        if unbatched:
            state = state.unsqueeze(0)
        is_init = tensordict.get("is_init", None)
        if is_init is not None:
            is_init = is_init.reshape(state.shape[0])
        prior_action = None
        if self.budget.prior_candidates:
            if "prior_action" not in tensordict.keys():
                raise KeyError(f"the budget has {self.budget.prior_candidates} prior candidates but the input has no "
                               "prior_action [*B, 3] (MPCPolicy writes it with its prior policy)")
            prior_action = tensordict.get("prior_action").reshape(state.shape[0], 3)
        out = self.plan(state, is_init, prior_action)
        if unbatched:
            out = {key: value[0] for key, value in out.items()}
        return out

    def forward(self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None,
                **kwargs) -> TensorDictBase:
        out = self._plan_tensordict(tensordict)
        target = tensordict if tensordict_out is None else tensordict_out
        target.set("action", self.action_spec.project(out["action"]))
        target.set("plan_actions", out["plan_actions"])
        target.set("plan_evidence", out["plan_evidence"])
        target.set("plan_return", out["plan_return"].unsqueeze(-1))
        return target
