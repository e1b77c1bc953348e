"""Offline diagnostics of a transition on paired interventions (the paper's offline evaluation).

- :mod:`~cstwm_torchrl.diagnostics.interventions`: one simulator start state replayed under many
  action sequences (the bank of paired interventions), and the robot-only "held still" bank.
- :mod:`~cstwm_torchrl.diagnostics.measures`: ranking agreement with the simulator, rollout fidelity,
  |dE/da|, action-swap invariance and the evidence read-outs.
"""

from cstwm_torchrl.diagnostics.interventions import (InterventionConfig, collect_held_still, collect_interventions,
                                                     load_interventions)
from cstwm_torchrl.diagnostics.measures import (action_swap_invariance, evidence_readout, jacobian_distribution,
                                                ranking_agreement, rollout_fidelity)

__all__ = ["InterventionConfig", "action_swap_invariance", "collect_held_still", "collect_interventions",
           "evidence_readout", "jacobian_distribution", "load_interventions", "ranking_agreement",
           "rollout_fidelity"]
