"""Run one tracking episode with a policy and log what the metrics need (and a video).

Shared by the episode recipe, the demo, the tests and the benchmarks.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cstwm_envs.metrics import EpisodeLog


def _scalar(value):
    return np.asarray(value).reshape(-1)[0].item()


def run_episode(env, policy, seed: int, video_path: str | Path | None = None) -> tuple[EpisodeLog, dict]:
    """Roll ``policy`` out on the gymnasium task ``env`` from ``reset(seed=seed)``.

    Args:
        env: a ``gym.make("CSTWM-Track-v0", ...)`` env (batch-1 ManiSkill outputs).
        policy: an object with ``reset(seed)`` and ``act(obs, info) -> [3]``; if it has a
            ``plan_evidence`` attribute (a planner's imagined evidence [T, 2]), videos show it.
        seed: the episode seed.
        video_path: if given, an mp4 of the egocentric view beside the top-down map and
            the current evidence is written there.

    Returns:
        (log, extra): the :class:`~cstwm_envs.metrics.EpisodeLog` and a dict with the
        episode's scene seed, protocol events, actions [L, 3], the any-humanoid
        evidence [L, 2] and the fraction of steps whose command the platform limited.
    """
    task = env.unwrapped
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    writer = trail = None
    if video_path is not None:
        from cstwm_envs.visualize import VideoWriter, frame_for_env

        writer = VideoWriter(video_path, fps=int(round(1.0 / task.robot_config.dt)))
        trail = [task.world.robot_pose[:2].copy()]
        show_plan = hasattr(policy, "plan_evidence")
        writer.write(frame_for_env(env, np.array(trail), caption=f"{policy.name} seed {seed} t=0", show_plan=show_plan))
    steps, actions, evidence, limited = [], [], [], []
    try:
        while True:
            action = policy.act(obs, info)
            obs, _, terminated, truncated, info = env.step(action)
            steps.append({k: _scalar(info[k]) for k in ("distance", "target_pixel_fraction", "contact", "target_finished")})
            actions.append(np.asarray(action, dtype=np.float64).reshape(3))
            evidence.append(np.asarray(info["evidence_any"]).reshape(2))
            limited.append(bool(_scalar(info["action_limited"])))
            if writer is not None:
                trail.append(task.world.robot_pose[:2].copy())
                writer.write(frame_for_env(env, np.array(trail), caption=f"{policy.name} seed {seed} t={len(steps)}",
                                           show_plan=show_plan, plan_evidence=getattr(policy, "plan_evidence", None)))
            if bool(_scalar(terminated)) or bool(_scalar(truncated)):
                break
    finally:
        if writer is not None:
            writer.close()
    ended_by = "collision" if _scalar(info["contact"]) else ("lost" if _scalar(info["lost"]) else "step_limit")
    spec = task.spec_episode
    log = EpisodeLog.from_steps(steps, terminated_by=ended_by, reference_length=task.max_episode_steps,
                                event_windows=list(spec.events))
    extra = {"seed": int(seed), "scene_seed": int(spec.scene_seed), "protocol": spec.protocol,
             "events": [list(e) for e in spec.events], "actions": np.array(actions), "evidence_any": np.array(evidence),
             "action_limited_rate": float(np.mean(limited)) if limited else 0.0}
    return log, extra
