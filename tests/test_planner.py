"""The planning objective, the world-model env and the CEM planner (paper Sec. 3.3, App. A, Algorithm 2)."""

from dataclasses import replace

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs.utils import check_env_specs

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl.planning.cem import PlannerBudget, PlannerConfig, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward, invalid_actions, unsafe_states
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, start_state
from cstwm_torchrl.world_model.diffusion import DiffusionTransition
from cstwm_torchrl.world_model.transition import CausalTransition, TanhGELU, TransitionConfig, random_inputs

ROBOT = RobotConfig()  # v_max 1.2, omega_max 1.2, delta_max 0.5, dt 0.2: v_max dt + d_safe = 0.44 m


# ------------------------------------------------------------------------------------------ stub envs
class StepCounter(nn.Module):
    """The stub's 'latent' [..., 1, 1, 1] counts imagined steps, so a reward can depend on t."""

    def forward(self, latent):
        return latent + 1


class PeakedReward(nn.Module):
    """r_t = -||a_t - target_t||^2: the optimum of the summed reward is exactly ``target`` [T, 3]."""

    def __init__(self, target):
        super().__init__()
        self.target = target

    def forward(self, latent, action):
        t = latent.reshape(action.shape[:-1]).long() - 1
        return -((action - self.target[t]) ** 2).sum(-1, keepdim=True)


class TwoPeakReward(nn.Module):
    """A one-step reward with two narrow peaks, vx = +1 and vx = -1 (their mean, vx = 0, scores ~0)."""

    def forward(self, action):
        vx = action[..., :1]
        return torch.maximum(torch.exp(-(vx - 1) ** 2 / 0.02), torch.exp(-(vx + 1) ** 2 / 0.02))


def stub_env(reward_module, reward_in_keys):
    modules = TensorDictSequential(
        TensorDictModule(StepCounter(), in_keys=["latent"], out_keys=["latent"]),
        TensorDictModule(reward_module, in_keys=reward_in_keys, out_keys=["reward"]),
    )
    return ImaginedTrackingEnv(modules, latent_shape=(1, 1, 1), robot=ROBOT)


def stub_state(batch=()):
    return start_state(torch.zeros(*batch, 1, 1, 1), torch.zeros(*batch, 2), torch.zeros(*batch, 3),
                       torch.zeros(*batch, 3))


TARGET = torch.tensor([[0.5, -0.3, 0.8], [-0.6, 0.2, 0.1], [0.9, 0.9, -1.0]])


# The full covariance is estimated from K elites in 3T dimensions; with T = 3 and K = 16 it shrinks
# in noisy directions and converges more slowly than the diagonal one (as plain CEM does on an
# isotropic quadratic), so its test uses a 2-step horizon.
@pytest.mark.parametrize("covariance,horizon", [("diagonal", 3), ("full", 2)])
def test_planner_finds_the_known_optimum_of_a_peaked_reward(covariance, horizon):
    target = TARGET[:horizon]
    env = stub_env(PeakedReward(target), ["latent", "action"])
    budget = PlannerBudget(horizon=horizon, candidates=256, elites=16, iterations=10, sampling_steps=1)
    # the stub rewards have no A_valid term: "penalise" leaves samples as drawn, so CEM optimises the reward alone
    planner = TrackingCEMPlanner(env, budget, covariance=covariance, init_std=0.5, min_std=0.01, warm_start=False, seed=3,
                         rate_limit="penalise")
    out = planner(stub_state())
    torch.testing.assert_close(out["plan_actions"], target, atol=0.05, rtol=0)
    torch.testing.assert_close(out["action"], target[0], atol=0.05, rtol=0)
    assert out["plan_return"].shape == (1,) and out["plan_return"].item() > -horizon * 3 * 0.05 ** 2
    # a batch of start states plans each element
    batched = TrackingCEMPlanner(env, budget, covariance=covariance, init_std=0.5, min_std=0.01, warm_start=False,
                         seed=3, rate_limit="penalise")(stub_state((2,)))
    assert batched["action"].shape == (2, 3) and batched["plan_evidence"].shape == (2, horizon, 2)
    torch.testing.assert_close(batched["plan_actions"], target.expand(2, horizon, 3), atol=0.05, rtol=0)


def test_best_sequence_is_returned_not_the_elite_mean():
    from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

    env = stub_env(TwoPeakReward(), ["action"])
    budget = PlannerBudget(horizon=1, candidates=512, elites=64, iterations=1, sampling_steps=1)
    ours = TrackingCEMPlanner(env, budget, init_std=1.0, warm_start=False, seed=0, rate_limit="penalise")
    out = ours.plan(stub_state((1,)))
    reward = TwoPeakReward()
    # the returned action is the best sample, and its return is the reward of the returned sequence
    assert out["plan_return"].item() == pytest.approx(reward(out["action"]).item(), abs=1e-6)
    assert reward(out["action"]).item() > 0.95 and abs(out["action"][0, 0].abs().item() - 1) < 0.05
    # the elites sit on both peaks, so their mean falls between them, where the reward is low
    assert reward(out["mean"][:, 0]).item() < 0.5
    torch.manual_seed(0)
    elite_mean = TorchRLCEMPlanner(env, 1, 1, 512, 64)(stub_state())["action"]
    assert reward(elite_mean).item() < reward(out["action"][0]).item()


def test_warm_start_shifts_the_previous_mean_and_resets_at_an_episode_start():
    env = stub_env(PeakedReward(TARGET), ["latent", "action"])
    budget = PlannerBudget(horizon=3, candidates=128, elites=16, iterations=6, sampling_steps=1)
    planner = TrackingCEMPlanner(env, budget, seed=0)
    assert torch.equal(planner.warm_start_mean(1), torch.zeros(1, 3, 3))
    out = planner.plan(stub_state((1,)))
    shifted = planner.warm_start_mean(1)
    torch.testing.assert_close(shifted[:, :2], out["mean"][:, 1:])
    torch.testing.assert_close(shifted[:, 2], out["mean"][:, 2])
    assert torch.equal(planner.warm_start_mean(1, is_init=torch.tensor([True])), torch.zeros(1, 3, 3))
    # ``is_init`` in the input tensordict (TorchRL's InitTracker) drops it for that element
    state = stub_state()
    state["is_init"] = torch.tensor([True])
    planner(state)
    planner.reset()
    assert torch.equal(planner.warm_start_mean(1), torch.zeros(1, 3, 3))
    assert torch.equal(TrackingCEMPlanner(env, budget, warm_start=False).warm_start_mean(1), torch.zeros(1, 3, 3))


def test_prior_candidates_put_the_prior_plan_among_the_samples_and_start_the_mean_there():
    # a constant optimum: the prior at it is returned exactly (the prior plan is a candidate), in one iteration
    # with a spread that would leave the plain planner far from it
    constant = torch.tensor([0.7, -0.4, 0.9])
    env = stub_env(PeakedReward(constant.expand(3, 3)), ["latent", "action"])
    budget = PlannerBudget(horizon=3, candidates=16, elites=4, iterations=1, sampling_steps=1, prior_candidates=4)
    planner = TrackingCEMPlanner(env, budget, seed=0, rate_limit="penalise", init_std=0.05, min_std=0.01)
    state = stub_state()
    state["prior_action"] = constant
    out = planner(state)
    assert torch.equal(out["plan_actions"], constant.expand(3, 3)) and out["plan_return"].item() == 0.0
    plain = TrackingCEMPlanner(env, replace(budget, prior_candidates=0), seed=0, rate_limit="penalise", init_std=0.05,
                               min_std=0.01)(stub_state())
    assert (plain["action"] - constant).abs().max() > 0.3          # from the zero mean, a small spread stays near 0
    # at an episode start the sampling mean is the prior plan; later the warm start takes over
    torch.testing.assert_close(planner.warm_start_mean(1, prior_plan=constant.expand(1, 3, 3)),
                               planner._previous_mean[:, [1, 2, 2]])
    planner.reset()
    assert torch.equal(planner.warm_start_mean(1, prior_plan=constant.expand(1, 3, 3)), constant.expand(1, 3, 3))
    # the budget needs the prior action, a budget without prior candidates refuses one, and P <= N
    with pytest.raises(KeyError, match="prior_action"):
        planner(stub_state())
    with pytest.raises(ValueError, match="prior_action is not used"):
        TrackingCEMPlanner(env, replace(budget, prior_candidates=0)).plan(stub_state((1,)), prior_action=torch.zeros(1, 3))
    with pytest.raises(ValueError, match="prior_candidates must be at most"):
        PlannerBudget(candidates=8, elites=4, prior_candidates=9)
    assert PlannerBudget.parse("cpu,prior_candidates=8").prior_candidates == 8


def _tiny_plan(config):
    torch.manual_seed(0)
    tiny = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1, heads=2, ffn=64)
    model = DiffusionTransition(CausalTransition(tiny).eval())
    state = start_state(torch.randn(1, *tiny.latent_shape), torch.tensor([[0.8, 0.04]]), torch.zeros(1, 3),
                        torch.zeros(1, 3))
    return TrackingCEMPlanner.from_world_model(model, config).plan(state)


def test_compiled_passes_fall_back_to_eager_with_a_warning_where_compilation_fails(monkeypatch):
    eager = _tiny_plan(PlannerConfig("cpu", seed=1))

    def failing_compile(fn, **options):
        def compiled(*args, **kwargs):
            raise RuntimeError("no C compiler found")
        return compiled

    monkeypatch.setattr(torch, "compile", failing_compile)
    with pytest.warns(RuntimeWarning, match=r"CausalTransition.denoise failed \(RuntimeError: no C compiler found\)"):
        fallen_back = _tiny_plan(PlannerConfig("cpu", seed=1, compile=True))
    for key in ("action", "plan_actions", "plan_return"):
        assert torch.equal(fallen_back[key], eager[key])


def test_bfloat16_passes_return_float32_close_to_the_float32_ones_and_a_later_choice_replaces_them():
    torch.manual_seed(0)
    config = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=2, heads=2, ffn=64)
    model = DiffusionTransition(CausalTransition(config).eval())
    inputs = random_inputs(config, batch=6)
    z, t = inputs["noisy"], inputs["timestep"]
    state = (inputs["context"], inputs["evidence"], inputs["pose"], inputs["action"])
    with torch.no_grad():
        reference = (model.transition.context(*state), model.transition(**inputs))
        model.prepare_passes(precision="bfloat16")
        step = model.transition.context(*state)
        for ours, theirs in ((model.transition.denoise(z, t, step), model.transition.denoise(z, t, reference[0])),
                             (model.transition(**inputs), reference[1])):
            for name in ("prediction", "evidence", "distance_logit", "head_input"):
                assert getattr(ours, name).dtype == torch.float32, name         # the sampler stays in float32
                torch.testing.assert_close(getattr(ours, name), getattr(theirs, name), atol=0.05, rtol=0.05)
            assert not torch.equal(ours.prediction, theirs.prediction)          # ... though the matmuls ran in bf16
        model.prepare_passes(precision="float32")                               # the last call decides
        assert torch.equal(model.transition(**inputs).prediction, reference[1].prediction)
    bf16, fp32 = _tiny_plan(PlannerConfig("cpu", seed=1, precision="bfloat16")), _tiny_plan(PlannerConfig("cpu", seed=1))
    assert bf16["plan_return"].dtype == torch.float32 and bf16["action"].shape == fp32["action"].shape
    torch.testing.assert_close(bf16["plan_return"], fp32["plan_return"], atol=0.05, rtol=0.05)
    with pytest.raises(ValueError, match=r"precision must be one of \['float32', 'bfloat16'\]"):
        PlannerConfig("cpu", precision="float16")
    with pytest.raises(ValueError, match="precision must be one of"):
        model.prepare_passes(precision="half")


def test_the_compiled_form_of_the_tanh_gelu_is_the_same_function(monkeypatch):
    x = torch.linspace(-8, 8, 4001, dtype=torch.float64)
    gelu = TanhGELU()
    assert torch.equal(gelu(x), torch.nn.functional.gelu(x, approximate="tanh"))     # eager: ATen's kernel
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)                 # the branch inductor traces
    torch.testing.assert_close(gelu(x), torch.nn.functional.gelu(x, approximate="tanh"), rtol=0, atol=1e-12)


def test_compiled_passes_are_traced_with_inductor_freezing_on_unless_a_mode_is_given(monkeypatch):
    from torch._inductor import config as inductor_config
    seen = []

    def recording_compile(fn, **options):  # Dynamo reads the setting while it traces, inside the first call
        def compiled(*args, **kwargs):
            seen.append((options.get("mode"), inductor_config.freezing))
            return fn(*args, **kwargs)
        return compiled

    monkeypatch.setattr(torch, "compile", recording_compile)
    assert inductor_config.freezing is False
    _tiny_plan(PlannerConfig("cpu", seed=1, compile=True))
    assert seen and all(freezing for _, freezing in seen)
    seen.clear()
    torch.manual_seed(0)
    model = DiffusionTransition(CausalTransition(TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1,
                                                                  heads=2, ffn=64)).eval())
    model.prepare_passes(compile=True, mode="reduce-overhead")       # CUDA graphs: the mode's own settings
    inputs = random_inputs(model.config, batch=2)
    with torch.no_grad():
        model.transition(**inputs)
    assert seen == [("reduce-overhead", False)] and inductor_config.freezing is False


@pytest.mark.slow
def test_compiled_passes_plan_what_the_eager_ones_do():
    eager = _tiny_plan(PlannerConfig("cpu", seed=1))
    compiled = _tiny_plan(PlannerConfig("cpu", seed=1, compile=True))   # inductor on this CPU (about a minute)
    torch.testing.assert_close(compiled["plan_return"], eager["plan_return"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(compiled["plan_actions"], eager["plan_actions"], rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------------------------------ objective
# a_{-1} = 0; commands: valid, valid, |vx| > v_max, |omega| > omega_max, |omega| at the limit, a jump > delta_max
ACTIONS = torch.tensor([[0.4, 0.0, 0.0], [0.8, 0.0, 0.0], [1.4, 0.0, 0.0], [1.0, 0.0, 1.3], [1.0, 0.0, 1.2],
                        [0.4, 0.0, 1.2]])
PREVIOUS = torch.cat([torch.zeros(1, 3), ACTIONS[:-1]])


def test_each_penalty_is_counted_on_hand_made_sequences():
    assert invalid_actions(ACTIONS, PREVIOUS, ROBOT).tolist() == [False, False, True, True, False, True]
    displacement = torch.tensor([0.1, 0.3, 0.45, 0.5, 0.0, 0.43])
    assert unsafe_states(displacement, ROBOT, 0.20).tolist() == [False, False, True, True, False, False]
    reward = TrackingReward(RewardConfig(), ROBOT)
    on_target = torch.tensor([1.0, 0.25]).expand(6, 2)  # H_vis 1, sqrt(H_area) = alpha = 0.5
    r = reward(on_target, ACTIONS, PREVIOUS, displacement)
    assert r.shape == (6, 1)
    assert r.squeeze(-1).tolist() == pytest.approx([1, 1, -1, -1, 1, 0])  # 6 - 3 invalid - 2 unsafe = 1 in all
    # the evidence terms: beta_vis H_vis - beta_dist |sqrt(H_area) - alpha|
    one = reward(torch.tensor([[0.5, 0.04]]), torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros(1))
    assert one.item() == pytest.approx(0.5 - abs(0.2 - 0.5))
    weighted = TrackingReward(RewardConfig(vis_weight=2.0, target_scale=0.2, invalid_action_penalty=5.0), ROBOT)
    assert weighted(torch.tensor([[0.5, 0.04]]), torch.zeros(1, 3), torch.full((1, 3), 0.9),
                    torch.zeros(1)).item() == pytest.approx(1.0 - 5.0)
    with pytest.raises(ValueError, match="target_scale"):
        RewardConfig(target_scale=1.5)
    with pytest.raises(ValueError, match="evidence must be"):
        reward(torch.zeros(6, 3), ACTIONS, PREVIOUS, displacement)


def test_projected_samples_are_what_the_platform_executes_and_all_valid():
    env = stub_env(PeakedReward(TARGET), ["latent", "action"])  # TARGET jumps by up to 1.9 between steps
    budget = PlannerBudget(horizon=3, candidates=256, elites=16, iterations=6, sampling_steps=1)
    projected = TrackingCEMPlanner(env, budget, init_std=0.5, min_std=0.01, warm_start=False, seed=3, rate_limit="project")
    g = torch.Generator().manual_seed(0)
    actions = (torch.rand(2, 5, 3, 3, generator=g) * 2 - 1) * 1.2
    previous = (torch.rand(2, 3, generator=g) * 2 - 1) * 1.2
    limited = projected.rate_limited(actions, previous)
    for b in range(2):  # the platform's own limiter, applied step by step, executes exactly these
        for n in range(5):
            executed = previous[b].double().numpy()
            for t in range(3):
                executed, _ = ROBOT.saturate(actions[b, n, t].double().numpy(), executed)
                torch.testing.assert_close(limited[b, n, t], torch.as_tensor(executed, dtype=torch.float32))
    # the paper's penalty leaves an unreachable optimum to the penalty; projection returns a valid plan
    penalised = TrackingCEMPlanner(env, budget, init_std=0.5, min_std=0.01, warm_start=False, seed=3,
                           rate_limit="penalise")(stub_state())["plan_actions"]
    plan = projected(stub_state())["plan_actions"]
    first = torch.zeros(1, 3)
    assert invalid_actions(penalised, torch.cat([first, penalised[:-1]]), ROBOT).any()
    assert not invalid_actions(plan, torch.cat([first, plan[:-1]]), ROBOT).any()
    assert TrackingCEMPlanner(env, budget).rate_limit == "project"  # the default
    with pytest.raises(ValueError, match="rate_limit"):
        TrackingCEMPlanner(env, budget, rate_limit="clip")


# ------------------------------------------------------------------------------------------ real model
def tiny_world_model():
    torch.manual_seed(0)
    config = TransitionConfig(latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64)
    return DiffusionTransition(CausalTransition(config, ROBOT)).eval()


def tiny_state(batch=()):
    g = torch.Generator().manual_seed(1)
    return start_state(torch.randn(*batch, 4, 8, 8, generator=g), torch.tensor([0.8, 0.03]).expand(*batch, 2),
                       torch.zeros(*batch, 3), torch.zeros(*batch, 3))


def test_world_model_env_specs_rollout_and_penalties_through_the_modules():
    model = tiny_world_model()
    env = ImaginedTrackingEnv.from_world_model(model, sampling_steps=2)
    check_env_specs(env)
    start = env.reset(tiny_state())
    assert torch.equal(start["latent"], tiny_state()["latent"])
    rollout = env.rollout(3, auto_reset=False, tensordict=start.expand(5).clone())
    assert rollout["next", "latent"].shape == (5, 3, 4, 8, 8) and rollout["next", "reward"].shape == (5, 3, 1)
    assert rollout["next", "evidence"].min() >= 0 and rollout["next", "evidence"].max() <= 1
    torch.testing.assert_close(rollout["next", "prev_action"], rollout["action"])
    # the A_valid count of the hand-made sequence through the whole chain (evidence terms weighted 0)
    penalties_only = TrackingReward(RewardConfig(vis_weight=0, scale_weight=0), ROBOT)
    planner = TrackingCEMPlanner.from_world_model(model, PlannerBudget(6, 2, 2, 1, 2), reward=penalties_only)
    returns, evidence = planner.rollout_returns(tiny_state((1,)), ACTIONS[None, None])
    assert returns.item() == pytest.approx(-3.0)  # displacements stay under 0.44 m under the kinematics
    assert evidence.shape == (1, 1, 6, 2)
    with pytest.raises(KeyError, match="missing"):
        env.reset(TensorDict(latent=torch.zeros(4, 8, 8)))


def test_swapping_the_reward_module_changes_what_the_planner_optimises():
    class ConstantReward(nn.Module):
        def forward(self, evidence, action, prev_action, displacement):
            return torch.full((*action.shape[:-1], 1), 0.25)

    planner = TrackingCEMPlanner.from_world_model(tiny_world_model(), PlannerBudget(3, 4, 2, 1, 1), reward=ConstantReward())
    assert planner(tiny_state())["plan_return"].item() == pytest.approx(0.75)


def test_torchrl_cem_planner_runs_on_the_env_unchanged():
    from torchrl.modules import CEMPlanner as TorchRLCEMPlanner

    env = ImaginedTrackingEnv.from_world_model(tiny_world_model(), sampling_steps=1)
    action = TorchRLCEMPlanner(env, planning_horizon=2, optim_steps=2, num_candidates=6, top_k=3)(tiny_state())["action"]
    assert action.shape == (3,) and torch.all(action.abs() <= torch.as_tensor(ROBOT.action_high))


def test_planner_outputs_bounds_seeding_and_budget_checks():
    model = tiny_world_model()
    budget = PlannerBudget(horizon=3, candidates=8, elites=2, iterations=2, sampling_steps=2)
    first = TrackingCEMPlanner.from_world_model(model, budget, seed=5)(tiny_state())
    again = TrackingCEMPlanner.from_world_model(model, budget, seed=5)(tiny_state())
    assert first["plan_actions"].shape == (3, 3) and first["plan_evidence"].shape == (3, 2)
    torch.testing.assert_close(first["plan_actions"], again["plan_actions"])
    torch.testing.assert_close(first["plan_evidence"], again["plan_evidence"])
    assert torch.all(first["plan_actions"].abs() <= torch.as_tensor(ROBOT.action_high) + 1e-6)
    assert PlannerBudget.preset("paper") == PlannerBudget(10, 128, 16, 4, 20)
    assert PlannerBudget.preset("robot") == PlannerBudget(4, 24, 8, 2, 10)
    assert PlannerBudget.preset("fast").denoising_passes == 120 and PlannerBudget.preset("paper").denoising_passes == 800
    # the planner's count: M T S passes, or M T for a deterministic transition (one regression per step)
    assert TrackingCEMPlanner.from_world_model(model, budget).denoising_passes == 12
    deterministic = DiffusionTransition(CausalTransition(TransitionConfig(
        latent_size=8, patch_size=2, hidden=32, depth=2, heads=2, ffn=64).variant_of("deterministic"), ROBOT))
    assert TrackingCEMPlanner.from_world_model(deterministic, budget).denoising_passes == 6
    with pytest.raises(ValueError, match="elites must lie"):
        PlannerBudget(candidates=8, elites=1)
    with pytest.raises(ValueError, match="unknown planner budget"):
        PlannerBudget.preset("gpu")
    # a written budget: a preset with fields replaced (a method's @budget, the val sweeps' horizons)
    assert PlannerBudget.parse("cpu,horizon=6,candidates=48") == replace(PlannerBudget(), horizon=6, candidates=48)
    assert PlannerConfig("robot,horizon=6").planner_budget == PlannerBudget(6, 24, 8, 2, 10)
    for bad, message in (("cpu,horizn=6", "'horizn=6' is not FIELD=VALUE with a field of PlannerBudget"),
                         ("cpu,horizon=6.5", "horizon must be an integer, got '6.5'"),
                         ("cpu,horizon=0", "horizon must be an integer >= 1"), ("gpu,horizon=6", "unknown planner")):
        with pytest.raises(ValueError, match=message):
            PlannerConfig(bad)
    env = ImaginedTrackingEnv.from_world_model(model, sampling_steps=4)
    with pytest.raises(ValueError, match="samples 4 DDIM steps"):
        TrackingCEMPlanner(env, budget)
    with pytest.raises(KeyError, match="start state"):
        TrackingCEMPlanner.from_world_model(model, budget)(TensorDict(latent=torch.zeros(4, 8, 8)))


def test_decode_and_detect_readout_swaps_in_for_the_head():
    from cstwm_torchrl.data.detectors import load_detector
    from cstwm_torchrl.planning.world_model_env import DecodedViewEvidence, imagine_candidates
    from cstwm_torchrl.world_model.codec import SHIPPED_CODEC, LatentCodec

    torch.manual_seed(0)
    config = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1, heads=2, ffn=64)
    model = DiffusionTransition(CausalTransition(config, ROBOT)).eval()
    codec, detector = LatentCodec.load(SHIPPED_CODEC), load_detector("learned")
    readout = TensorDictModule(DecodedViewEvidence(codec, detector), in_keys=["latent"], out_keys=["evidence"])
    env = ImaginedTrackingEnv.from_world_model(model, sampling_steps=1, readout=readout)
    state = start_state(torch.randn(1, 4, 16, 16), torch.tensor([[0.8, 0.03]]), torch.zeros(1, 3), torch.zeros(1, 3))
    out = imagine_candidates(env.world_model, state, torch.rand(1, 3, 2, 3) * 0.4, keys=("latent", "evidence"))
    # the evidence state is the detector's reading of the decoded imagined views, not the head's
    latents = out["latent"].reshape(-1, 4, 16, 16)
    expected, _ = detector.detect(codec.decode(latents))
    torch.testing.assert_close(out["evidence"].reshape(-1, 2), expected)


def test_latent_head_readout_swaps_in_for_the_head():
    from cstwm_torchrl.planning.world_model_env import LatentHeadEvidence, imagine_candidates
    from cstwm_torchrl.world_model.diffusion import evidence_from_head
    from cstwm_torchrl.world_model.latent_head import LatentEvidenceHead, LatentHeadConfig

    torch.manual_seed(0)
    config = TransitionConfig(latent_size=16, patch_size=4, hidden=32, depth=1, heads=2, ffn=64)
    model = DiffusionTransition(CausalTransition(config, ROBOT)).eval()
    head = LatentEvidenceHead(LatentHeadConfig(latent_channels=4, latent_size=16, channels=(8, 16, 16), hidden=16)).eval()
    readout = TensorDictModule(LatentHeadEvidence(head), in_keys=["latent"], out_keys=["evidence"])
    env = ImaginedTrackingEnv.from_world_model(model, sampling_steps=1, readout=readout)
    state = start_state(torch.randn(1, 4, 16, 16), torch.tensor([[0.8, 0.03]]), torch.zeros(1, 3), torch.zeros(1, 3))
    out = imagine_candidates(env.world_model, state, torch.rand(1, 3, 2, 3) * 0.4, keys=("latent", "evidence"))
    # the evidence state is the latent head's reading of the imagined latents, in the detector's format
    expected = evidence_from_head(head(out["latent"].reshape(-1, 4, 16, 16)))
    torch.testing.assert_close(out["evidence"].reshape(-1, 2), expected)


@pytest.mark.parametrize("key, value, message", [
    ("pose", torch.tensor([float("nan"), 0.0, 0.0]), "'pose' must be finite"),
    ("prev_action", torch.tensor([0.0, float("inf"), 0.0]), "'prev_action' must be finite"),
    ("prev_action", torch.tensor([2.0, 0.0, 0.0]), r"'prev_action' must lie in \[\[-1.2, -1.2, -1.2\]"),
    ("evidence", torch.tensor([1.5, 0.0]), r"'evidence' must lie in \[\[0.0, 0.0\], \[1.0, 1.0\]\]"),
    ("latent", torch.zeros(1, 2, 1), r"'latent' must be \[\*B, 1, 1, 1\]"),
    ("pose", torch.zeros(3, dtype=torch.int64), "'pose' must be finite floats, got torch.int64"),
])
def test_the_planner_refuses_a_start_state_it_would_plan_a_nan_or_wrong_action_from(key, value, message):
    planner = TrackingCEMPlanner(stub_env(PeakedReward(TARGET), ["latent", "action"]),
                                 PlannerBudget(horizon=3, candidates=8, elites=2, iterations=1))
    planner(stub_state())  # a valid state plans
    state = stub_state()
    state.set(key, value)
    with pytest.raises(ValueError, match=message):
        planner(state)


def test_planner_seeds_must_be_non_negative_integers():
    from cstwm_torchrl.planning.cem import PlannerConfig

    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="seed must be an integer >= 0"):
            PlannerConfig(seed=seed)
