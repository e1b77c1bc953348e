"""CEM with the simulator as its world model: the ceiling of planning on this objective.

:class:`SimulatorCEMPlanner` is :class:`~cstwm_torchrl.planning.cem.TrackingCEMPlanner` (the same
sampling, elites, warm start, budget and best-sequence rule) whose candidates are not
imagined but executed: :class:`SimulatorRollout` restores the live simulator to the
current state before each candidate (:meth:`cstwm_envs.TrackingEnv.set_state_dict`,
bit-exact), steps it through the candidate's T actions, reads the evidence of every
simulated view with the planner's detector and restores the state again. The objective
is the same :class:`~cstwm_torchrl.planning.objective.TrackingReward`, fed the simulated evidence and
the simulated displacement instead of the imagined ones.

So it answers one question for any learned transition: how well would this planner, budget
and objective track if the world model imagined exactly what the simulator renders? The
gap between it and a world-model planner is what the transition costs; what it still
misses is the objective's or the budget's. An objective's clearance term reads the true
clearance of every simulated state (privileged: the ceiling of a learned clearance head), its
centring term the detected box of every simulated view.

It is privileged (it reads and rewinds the simulator) and slow (N M T simulator steps per
planning step: 256 at the ``cpu`` budget), a reference, not a deployable method. The
benchmark runs it as ``sim-cem`` (:mod:`cstwm_torchrl.evaluation`): ``run_episode`` hands
the policy the episode's task with :meth:`SimulatorCEMPlanner.attach`.

Decisions: candidate actions reach the simulator as sampled (inside the velocity box); the
platform rate-limits them as it does every command, and the objective's A_valid penalty is
taken on the sampled action, as for the imagined candidates. Near the episode's step limit
only the steps that remain are simulated and scored (the rest would be equal for every
candidate); their evidence repeats the last simulated step's.

Example:
    >>> planner = SimulatorCEMPlanner(load_detector("learned"), TrackingReward(RewardConfig(), robot), "cpu")
    >>> planner.attach(task_of(env))          # the live ManiSkill task of a make_env env
    >>> out = planner(start_state(z0, h0, x0, a_prev))
    >>> out["action"].shape, out["plan_evidence"].shape
    (torch.Size([3]), torch.Size([4, 2]))
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictSequential

from cstwm_torchrl.data.detectors import EvidenceDetector
from cstwm_torchrl.planning.belief import TargetMotion
from cstwm_torchrl.planning.cem import DEFAULT_BUDGET, PlannerBudget, PlannerConfig, TrackingCEMPlanner
from cstwm_torchrl.planning.objective import TrackingReward, box_offset
from cstwm_torchrl.planning.world_model_env import ImaginedTrackingEnv, objective_modules


class SimulatorRollout:
    """Executes candidate action sequences in a live task from its current state, then restores it.

    Args:
        detector: reads the evidence of the simulated views (``rgb``, or the segmentation
            labels ``evidence_any`` / ``box_any`` for the privileged reference).

    Call :meth:`attach` with the task (``task_of(make_env(...))``) before the first rollout.

    Example:
        >>> rollout = SimulatorRollout(load_detector("learned"))
        >>> rollout.attach(task_of(env))
        >>> out = rollout(torch.zeros(8, 4, 3))
        >>> out["evidence"].shape, out["pose"].shape, out["steps"]
        (torch.Size([8, 4, 2]), torch.Size([8, 4, 3]), 4)
    """

    INFO_KEYS = ("evidence_any", "box_any", "evidence_target", "box_target")

    def __init__(self, detector: EvidenceDetector):
        self.detector = detector
        self.task = None

    def attach(self, task) -> None:
        """The task (a :class:`cstwm_envs.TrackingEnv`) whose current state the next rollouts start from."""
        for method in ("get_state_dict", "set_state_dict", "step"):
            if not callable(getattr(task, method, None)):
                raise TypeError(f"the simulator rollout needs a task with {method}(), got {type(task).__name__}")
        self.task = task

    @torch.no_grad()
    def __call__(self, actions: torch.Tensor) -> dict:
        """Simulate every candidate from the task's current state.

        Args:
            actions: [N, T, 3] commands (vx, vy, omega).

        Returns:
            ``evidence`` [N, T, 2] (the detector's reading of each simulated view), ``pose`` [N, T, 3]
            (odometry after each step), ``contact`` [N, T] bool, ``clearance`` [N, T] (the robot disc's
            true clearance after each step, m: :meth:`cstwm_envs.world.PlanarWorld.clearance`),
            ``target_offset`` [N, T] (the detected box's horizontal offset,
            :func:`~cstwm_torchrl.planning.objective.box_offset`), and ``steps``: how many of the T steps
            were simulated (fewer near the episode's step limit; later entries repeat the last one).
        """
        if self.task is None:
            raise RuntimeError("attach(task) the simulator before planning on it")
        if actions.ndim != 3 or actions.shape[-1] != 3:
            raise ValueError(f"actions must be [N, T, 3], got {tuple(actions.shape)}")
        task = self.task
        n, t = actions.shape[:2]
        steps = min(t, task.max_episode_steps - task.world.step_count)
        if steps < 1:
            raise RuntimeError("the episode is over: nothing left to simulate")
        commands = actions.detach().cpu().numpy().astype(np.float32)
        state = task.get_state_dict()
        frames, poses, contacts, clearances, labels = [], [], [], [], {k: [] for k in self.INFO_KEYS}
        try:
            for sequence in commands:
                task.set_state_dict(state)
                for action in sequence[:steps]:
                    obs, _, _, _, info = task.step(action)
                    frames.append(obs["rgb"][0].cpu())
                    poses.append(obs["pose"][0].cpu())
                    contacts.append(bool(info["contact"].reshape(-1)[0]))
                    clearances.append(float(info["clearance"].reshape(-1)[0]))
                    for key in self.INFO_KEYS:
                        labels[key].append(info[key].reshape(-1).cpu())
        finally:
            task.set_state_dict(state)
        views = TensorDict({"rgb": torch.stack(frames), **{k: torch.stack(v) for k, v in labels.items()}},
                           batch_size=[n * steps])
        evidence, box = self.detector.read(views)
        out = {"evidence": evidence.reshape(n, steps, 2).float(), "pose": torch.stack(poses).reshape(n, steps, 3),
               "contact": torch.tensor(contacts).reshape(n, steps),
               "clearance": torch.tensor(clearances, dtype=torch.float32).reshape(n, steps),
               "target_offset": box_offset(box.float()).reshape(n, steps)}
        if steps < t:  # past the step limit: repeat the last simulated step
            out = {k: torch.cat([v, v[:, -1:].expand(n, t - steps, *v.shape[2:])], 1) for k, v in out.items()}
        out["steps"] = steps
        return out


class SimulatorCEMPlanner(TrackingCEMPlanner):
    """:class:`~cstwm_torchrl.planning.cem.TrackingCEMPlanner` whose candidates run in the simulator (module docstring).

    Args:
        detector: reads the simulated views' evidence (usually the detector the policy reads H_0 with).
        reward: the objective, a :class:`~cstwm_torchrl.planning.objective.TrackingReward` (its robot is the task's).
        config: a :class:`~cstwm_torchrl.planning.cem.PlannerConfig`, or a budget for the default one
            (its S is unused).
        latent_shape: (C, h, w) of the start state's ``latent`` (read, unused: the policy chain is the
            world-model planners' one, detector -> encoder -> planner).
        **options: :class:`~cstwm_torchrl.planning.cem.PlannerConfig` fields that replace ``config``'s
            (``seed=``, ``init_std=`` ...).

    Plans one start state at a time (batch () or [1]): there is one simulator.
    """

    def __init__(self, detector: EvidenceDetector, reward: TrackingReward,
                 config: PlannerConfig | PlannerBudget | str = DEFAULT_BUDGET, latent_shape=(4, 16, 16), **options):
        # the env gives the planner its action spec; its world model is the objective's part of
        # ImaginedTrackingEnv's (kinematics, reward): the transition is the simulator, in rollout_returns
        env = ImaginedTrackingEnv(TensorDictSequential(*objective_modules(reward.robot, reward)), latent_shape, reward.robot)
        super().__init__(env, config, **options)
        self.reward = reward
        self.simulator = SimulatorRollout(detector)

    def attach(self, task) -> None:
        """The live task to plan on (the benchmark's ``run_episode`` calls this before each episode)."""
        self.simulator.attach(task)

    @property
    def denoising_passes(self) -> int:
        """0: nothing is denoised (a planning step runs N M T simulator steps instead)."""
        return 0

    @torch.no_grad()
    def rollout_returns(self, state: TensorDictBase, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Simulate every candidate and sum the objective over its simulated steps.

        Args:
            state: the start state, batch [1] (``pose`` [1, 3] and ``prev_action`` [1, 3] are read, and
                ``target_belief`` [1, 6] and ``blocked_planes`` [1, J, 5] for an objective that reads them).
            actions: [1, N, T, 3].

        Returns:
            (returns [1, N], simulated evidence [1, N, T, 2]).
        """
        if actions.ndim != 4 or actions.shape[0] != 1 or state.shape[0] != 1:
            raise ValueError(f"the simulator plans one start state at a time: actions [1, N, T, 3] from a state of "
                             f"batch [1], got actions {tuple(actions.shape)} and state {tuple(state.shape)}")
        candidates = actions[0]
        n, t = candidates.shape[:2]
        sim = self.simulator(candidates)
        start_pose = state.get("pose")[0].to(sim["pose"]).expand(n, 1, 3)
        poses = torch.cat([start_pose, sim["pose"]], 1)
        displacement = (poses[:, 1:, :2] - poses[:, :-1, :2]).norm(dim=-1)
        previous = torch.cat([state.get("prev_action")[0].to(candidates).expand(n, 1, 3), candidates[:, :-1]], 1)
        memories = {key: state.get(key)[0].to(candidates).expand(n, t, *state.get(key).shape[1:])
                    for key in self.carried_keys}
        if "target_belief" in memories:  # the target's point k + 1 steps on at step k, as imagination moves it
            ahead = torch.arange(1, t + 1, dtype=candidates.dtype, device=candidates.device)
            memories["target_belief"] = TargetMotion(self.reward.robot)(memories["target_belief"], ahead)
        reward = self.reward(sim["evidence"], candidates, previous, displacement, clearance=sim["clearance"],
                             target_offset=sim["target_offset"], pose=sim["pose"].to(candidates),
                             **memories)[..., 0]  # [N, T]
        reward[:, sim["steps"]:] = 0.0  # unsimulated steps past the episode's limit score alike
        return reward.sum(1)[None], sim["evidence"][None]
