"""The frame demonstration format: one uint8 frame per step, observations stacked on load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from icil.config import ConfigError
from icil.data.demos import DemoFormatError
from icil.data.frames import FrameEpisode, build, check_memory, load, save


def episode(length: int, env: int, rank: int, start: int) -> FrameEpisode:
    """Frames whose every pixel is its global number (start + t), so a stack shows which frames it took."""
    frames = (start + np.arange(length + 1, dtype=np.uint8))[:, None, None] * np.ones((1, 6, 5), np.uint8)
    return FrameEpisode(frames, np.arange(length, dtype=np.int64) % 3, env, rank, float(10 * length))


@pytest.fixture()
def demos():
    return build([episode(5, 0, 0, 0), episode(3, 1, 0, 100)], frame_stack=4, horizon=1,
                 meta={"env": "beamrider", "angles": [10.0, -10.0]})


def test_stacks_take_the_last_frames_and_repeat_the_first_at_an_episodes_start(demos) -> None:
    assert demos.frames.shape == (6 + 4, 6, 5) and demos.frames.dtype == np.uint8
    assert len(demos.actions) == 5 + 3 and demos.obs_shape == (4, 6, 5)
    obs = demos.observations(np.arange(len(demos.actions)))[:, :, 0, 0]
    assert obs[0].tolist() == [0, 0, 0, 0] and obs[4].tolist() == [1, 2, 3, 4]
    assert obs[5].tolist() == [100, 100, 100, 100]  # the second episode never borrows the first's frames
    assert obs[7].tolist() == [100, 100, 101, 102]
    nxt = demos.next_observations(np.arange(len(demos.actions)))[:, :, 0, 0]
    assert nxt[4].tolist() == [2, 3, 4, 5] and nxt[7].tolist() == [100, 101, 102, 103]


def test_a_horizon_keeps_every_hth_step() -> None:
    demos = build([episode(6, 0, 0, 0)], frame_stack=2, horizon=2, meta={})
    assert demos.frame_index.tolist() == [0, 2, 4] and demos.next_frame_index.tolist() == [2, 4, 6]
    assert demos.actions.tolist() == [0, 2, 1]


def test_save_and_load_round_trip_and_bad_files_are_named(demos, tmp_path: Path) -> None:
    path = tmp_path / "beamrider.npz"
    save(demos, path)
    back = load(path)
    assert np.array_equal(back.frames, demos.frames) and back.meta["kind"] == "frames"
    assert np.array_equal(back.observations(np.arange(8)), demos.observations(np.arange(8)))
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DemoFormatError, match="bad.npz"):
        load(tmp_path / "bad.npz")
    np.savez(tmp_path / "vector.npz", meta=np.array('{"format_version": 1}'))
    with pytest.raises(DemoFormatError, match="not a frame demonstration file"):
        load(tmp_path / "vector.npz")


def test_the_memory_bound_names_the_key() -> None:
    assert check_memory(400, 2000, 84, 24.0, "demos.trajectories_per_env") == 400 * 2001 * 84 * 84
    with pytest.raises(ConfigError, match="'demos.trajectories_per_env'.*over the bound of 24.0 GiB"):
        check_memory(400, 200_000, 84, 24.0, "demos.trajectories_per_env")


def test_collection_on_the_emulator_records_each_environments_rotated_frames() -> None:
    pytest.importorskip("ale_py")
    from icil.config import AtariConfig
    from icil.data.frames import collect
    from icil.envs.atari import rotate_frame

    config = AtariConfig(max_episode_steps=12, noop_max=0, train_angles=[10.0, -10.0])
    seen = []

    def expert(stacks: np.ndarray) -> np.ndarray:
        seen.append(stacks.shape[1:])
        return np.ones(len(stacks), np.int64)

    demos = collect("BeamRiderNoFrameskip-v4", config, expert, episodes_per_env=3, seed=0, horizon=1, pool_size=2,
                    meta={"env": "beamrider"})
    assert set(seen) == {(4, 84, 84)}
    assert demos.episode_env.tolist() == [0, 0, 0, 1, 1, 1] and demos.episode_rank.tolist() == [0, 1, 2] * 2
    assert demos.episode_lengths.tolist() == [12] * 6 and len(demos.frames) == 6 * 13
    assert set(demos.actions.tolist()) == {1} and demos.meta["train_angles"] == [10.0, -10.0]
    # an episode's first recorded frame is its environment's rotated view of the reset with that seed
    from icil.envs.atari import AtariPoolEnv
    from icil.seeding import episode_seeds

    for e, angle in enumerate(config.train_angles):
        env = AtariPoolEnv("BeamRiderNoFrameskip-v4", config, angle, 1)
        try:
            expert_view = env.reset(episode_seeds(0, "BeamRiderNoFrameskip-v4", "demos", e, count=3)[:1])
            assert np.array_equal(demos.frames[demos.episode_first_frame[3 * e]], env.shown()[0, -1])
            assert np.array_equal(env.shown()[0, -1], rotate_frame(expert_view[0, -1], angle, config.fill))
        finally:
            env.close()


def test_members_gather_stacked_frames_on_the_fly() -> None:
    """Frame demonstrations on the member axis: the table keeps one uint8 frame per step, and a
    minibatch holds each sampled row's stack, as floats in [0, 1], with the right next observation."""
    import torch

    from icil.data.members import Member, MemberData, MinibatchSampler

    eps = [episode(5, env, rank, start=40 * env + 10 * rank) for env in (0, 1) for rank in (0, 1)]
    demos = build(eps, frame_stack=4, horizon=1, meta={})
    members = [Member(1, 0, 11), Member(2, 0, 12)]
    data = MemberData.from_demos(demos, members, pool_stride=2)
    assert data.obs is None and data.frames.frames.dtype == torch.uint8 and data.obs_shape == (4, 6, 5)
    batch = MinibatchSampler(data, members, per_env=3).sample()
    assert batch.obs.shape == (2, 2, 3, 4, 6, 5) and batch.obs.dtype == torch.float32
    newest = batch.obs[..., -1, 0, 0] * 255
    assert torch.equal(batch.next_obs[..., -1, 0, 0] * 255, newest + 1)  # s_{t+1} follows s_t
    # member 0 (n_traj 1) sees only the rank-0 episode of each environment: frames 0-5 and 40-45
    assert bool(((newest[0, 0] >= 0) & (newest[0, 0] < 5)).all())
    assert bool(((newest[0, 1] >= 40) & (newest[0, 1] < 45)).all())
