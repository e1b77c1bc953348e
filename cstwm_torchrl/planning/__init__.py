"""Planning with the world model (the paper's Figure 2c): imagine N candidates, score, refit, act.

- :mod:`~cstwm_torchrl.planning.objective`: :class:`TrackingReward`, the paper's objective (Eq. reward) and
  its clearance and centring terms; :class:`RewardConfig` and the named objectives.
- :mod:`~cstwm_torchrl.planning.world_model_env`: :func:`tracking_world_model`, CST-WM as a
  ``torchrl.modules.WorldModel``; :class:`ImaginedTrackingEnv`, its TorchRL ``WorldModelEnv`` (its
  key/shape table); and the evidence read-outs of imagined steps.
- :mod:`~cstwm_torchrl.planning.cem`: :class:`TrackingCEMPlanner`, the paper's CEM as an ``MPCPlannerBase``,
  configured by one :class:`PlannerConfig` (budget, rate limit, covariance, seed).
- :mod:`~cstwm_torchrl.planning.simulator_cem`: the same CEM with the simulator as its world model.
- :mod:`~cstwm_torchrl.planning.belief`: the planner's memories between steps (the target's last-seen point,
  the half-planes where the robot's moves were cut), read by the objective's pursuit and blocked-motion terms.
- :mod:`~cstwm_torchrl.planning.mpc`: :class:`MPCPolicy`, detector + encoder + planner as one policy.
"""

from cstwm_torchrl.planning.cem import RATE_LIMITS, PlannerBudget, PlannerConfig, TrackingCEMPlanner
from cstwm_torchrl.planning.mpc import MPCPolicy
from cstwm_torchrl.planning.objective import RewardConfig, TrackingReward
from cstwm_torchrl.planning.simulator_cem import SimulatorCEMPlanner, SimulatorRollout
from cstwm_torchrl.planning.world_model_env import (ImaginedTrackingEnv, imagine_candidates, start_state,
                                                    tracking_world_model)

__all__ = ["RATE_LIMITS", "TrackingCEMPlanner", "MPCPolicy", "PlannerBudget", "PlannerConfig", "RewardConfig", "SimulatorCEMPlanner",
           "SimulatorRollout", "TrackingReward", "ImaginedTrackingEnv", "imagine_candidates", "start_state",
           "tracking_world_model"]
