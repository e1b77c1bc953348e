"""Building blocks of the data pipeline: seeded episode schedules, the expert as a TorchRL
policy, TorchRL collectors writing whole episodes into a memory-mapped replay buffer."""

import functools

import torch
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import StepCounter, TransformedEnv

from cstwm_envs.robot import RobotConfig
from cstwm_torchrl import ExpertActor, make_env

STEPS = 10


def tiny_env(seeds, **options):
    env = make_env("hall", "val", max_episode_steps=STEPS, image_size=32, num_distractors=0, episode_seeds=seeds,
                   **options)
    return TransformedEnv(env, StepCounter())


def segments(values):
    """The values of consecutive runs of equal entries."""
    out = []
    for v in values:
        if not out or out[-1] != v:
            out.append(v)
    return out


def test_episode_seed_schedule_is_followed_then_continued():
    env = tiny_env([7, 3])
    td = env.rollout(3 * STEPS - 5, ExpertActor(RobotConfig()), break_when_any_done=False)
    # the episodes 7 and 3 in order, then the continuation last + 1 = 4
    assert segments(td["episode_seed"].reshape(-1).tolist()) == [7, 3, 4]
    env.close()


def test_expert_actor_is_the_command_kept_valid_and_the_noise_is_seeded():
    env = tiny_env([5])
    robot = RobotConfig()
    clean = env.rollout(6, ExpertActor(robot))
    for a, command, prev in zip(clean["action"], clean["expert_action"], clean["prev_action"]):
        limited, _ = robot.saturate(command.double().numpy(), prev.double().numpy())
        assert torch.equal(a, torch.as_tensor(limited, dtype=torch.float32))   # the command, kept valid
    assert not clean["next", "action_limited"].any()
    env.close()
    noisy = [tiny_env([5], expert_noise_std=0.3, expert_burst_prob=0.2).rollout(6, ExpertActor(robot))
             for _ in range(2)]
    assert torch.equal(noisy[0]["action"], noisy[1]["action"])           # same episode seed, same noise
    assert not torch.equal(noisy[0]["action"], clean["action"])


def test_collector_writes_whole_episodes_to_a_memmap_buffer_and_slices_stay_inside_them(tmp_path):
    collector = Collector(functools.partial(tiny_env, [3, 4, 5]), ExpertActor(RobotConfig()),
                          frames_per_batch=STEPS, total_frames=-1, trajs_per_batch=1, traj_format="cat")
    buffer = TensorDictReplayBuffer(
        storage=LazyMemmapStorage(1000, scratch_dir=tmp_path / "storage"),
        sampler=SliceSampler(slice_len=4, traj_key=("collector", "traj_ids")), batch_size=16)
    for i, episode in enumerate(collector):
        seeds = episode["episode_seed"].reshape(-1)
        assert torch.all(seeds == seeds[0]) and bool(episode["next", "done"][-1])   # one whole episode
        assert episode["step_count"].reshape(-1).tolist() == list(range(len(seeds)))
        buffer.extend(episode)
        if i == 2:
            break
    collector.shutdown()
    assert len(buffer) == 3 * STEPS and (tmp_path / "storage" / "rgb.memmap").exists()
    sample = buffer.sample()
    for piece_seed, piece_step in zip(sample["episode_seed"].reshape(4, 4), sample["step_count"].reshape(4, 4)):
        assert torch.all(piece_seed == piece_seed[0])                               # never across episodes
        assert torch.equal(piece_step - piece_step[0], torch.arange(4))             # consecutive steps


def test_two_spawned_workers_collect_disjoint_planned_episodes():
    collector = MultiSyncCollector([functools.partial(tiny_env, [0, 2]), functools.partial(tiny_env, [1, 3])],
                                   ExpertActor(RobotConfig()), frames_per_batch=2 * STEPS, total_frames=-1,
                                   trajs_per_batch=1, traj_format="cat")
    seen = []
    for episode in collector:
        seen.append(int(episode["episode_seed"].reshape(-1)[0]))
        if len(seen) == 4:
            break
    collector.shutdown()
    assert sorted(seen) == [0, 1, 2, 3]
