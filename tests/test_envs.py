"""Batched envs and the rollout engine against gymnasium's own envs, step for step."""

import io
from collections.abc import Callable

import gymnasium
import numpy as np
import pytest
from tqdm import tqdm

from icil.envs.acrobot import BatchAcrobot
from icil.envs.batch_env import BatchEnv, GymPoolEnv
from icil.envs.cartpole import BatchCartPole
from icil.envs.registry import TaskInfo, make_batch_env, task_info
from icil.envs.rollout import rollout

Chooser = Callable[[np.ndarray], np.ndarray]  # states [n, S] -> actions int64 [n]


def _lockstep(
    env_id: str, batch: BatchEnv, seeds: np.ndarray, choose: Chooser
) -> tuple[np.ndarray, np.ndarray]:
    """Drive ``batch`` and one gymnasium env per seed with the same actions; assert exact equality.

    Returns (lengths [n] int64, terminated [n] bool) of the gymnasium episodes.
    """
    n = len(seeds)
    gyms = [gymnasium.make(env_id) for _ in range(n)]
    states = batch.reset(seeds)
    last = np.stack([g.reset(seed=int(s))[0] for g, s in zip(gyms, seeds)]).astype(np.float64)
    assert states.dtype == np.float64 and np.array_equal(states, last)
    done = np.zeros(n, dtype=bool)
    lengths = np.zeros(n, dtype=np.int64)
    terminated_ref = np.zeros(n, dtype=bool)
    while not done.all():
        actions = choose(states)
        states, rewards, terminated, truncated = batch.step(actions)
        for i in range(n):
            if done[i]:
                assert np.array_equal(states[i], last[i]) and rewards[i] == 0.0
                continue
            obs, reward, te, tr, _ = gyms[i].step(int(actions[i]))
            last[i] = obs
            lengths[i] += 1
            assert np.array_equal(states[i], last[i]), (i, lengths[i])
            assert (rewards[i], terminated[i], truncated[i]) == (reward, te, tr), (i, lengths[i])
            done[i] = te or tr
            terminated_ref[i] = te
    return lengths, terminated_ref


def _random(n_actions: int, seed: int) -> Chooser:
    """Uniformly random actions from a fixed generator."""
    rng = np.random.default_rng(seed)
    return lambda states: rng.integers(n_actions, size=len(states))


def test_cartpole_matches_gymnasium_random_and_balancing() -> None:
    seeds = np.array([0, 1, 2, 7, 2**31 - 1, 123456789, 3, 4])
    balancing = np.arange(len(seeds)) >= 5
    rand = _random(2, 0)

    def choose(states: np.ndarray) -> np.ndarray:
        balance = (states[:, 2] + 0.5 * states[:, 3] > 0).astype(np.int64)
        return np.where(balancing, balance, rand(states))

    lengths, terminated = _lockstep("CartPole-v1", BatchCartPole(len(seeds)), seeds, choose)
    assert np.all(lengths[balancing] == 500) and not terminated[balancing].any()
    assert np.all(lengths[~balancing] < 500) and terminated[~balancing].all()


def test_acrobot_matches_gymnasium_random_and_swing_up() -> None:
    seeds = np.array([0, 1, 2, 11, 5, 6])
    swinging = np.arange(len(seeds)) >= 4
    rand = _random(3, 1)

    def choose(states: np.ndarray) -> np.ndarray:
        pump = np.where(states[:, 5] > 0, 2, 0)  # torque along joint-2 velocity pumps energy
        return np.where(swinging, pump, rand(states))

    lengths, terminated = _lockstep("Acrobot-v1", BatchAcrobot(len(seeds)), seeds, choose)
    assert np.all(lengths[~swinging] == 500) and not terminated[~swinging].any()
    assert np.all(lengths[swinging] < 500) and terminated[swinging].all()


def test_gym_pool_lunar_lander_matches_gymnasium() -> None:
    seeds = np.array([0, 1, 42])
    pool = GymPoolEnv("LunarLander-v3", len(seeds))
    lengths, _ = _lockstep("LunarLander-v3", pool, seeds, _random(4, 2))
    assert np.all(lengths > 0)
    pool.close()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Acrobot-v1", "LunarLander-v3"])
def test_frozen_slots(env_id: str) -> None:
    env = make_batch_env(env_id, 3)
    env.reset(np.array([3, 4, 5]))
    rand = _random(env.n_actions, 3)
    ended: dict[int, np.ndarray] = {}
    for _ in range(env.max_steps):
        states, rewards, terminated, truncated = env.step(rand(np.zeros((3, 1))))
        for i, state in ended.items():
            assert np.array_equal(states[i], state) and rewards[i] == 0.0
            assert terminated[i] or truncated[i]
        for i in np.flatnonzero(terminated | truncated):
            ended.setdefault(int(i), states[i].copy())
        if len(ended) == 3:
            break
    states, rewards, terminated, truncated = env.step(rand(np.zeros((3, 1))))
    assert np.array_equal(states, np.stack([ended[i] for i in range(3)])) and not rewards.any()
    assert (terminated | truncated).all()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "LunarLander-v3"])
def test_rollout_matches_plain_loop(env_id: str) -> None:
    seeds = np.array([10, 11, 12, 13])
    info = task_info(env_id)
    table = np.random.default_rng(4).integers(info.n_actions, size=(info.max_steps, len(seeds)))
    steps = iter(table)
    progress = tqdm(total=len(seeds), file=io.StringIO())
    env = make_batch_env(env_id, len(seeds))
    out = rollout(env, lambda s, a: next(steps), seeds, record=True, progress=progress)
    assert progress.n == len(seeds)
    assert out.returns.dtype == np.float64 and out.lengths.dtype == np.int64
    assert out.trajectories is not None and len(out.trajectories) == len(seeds)
    for i, seed in enumerate(seeds):
        env = gymnasium.make(env_id)
        obs = [env.reset(seed=int(seed))[0]]
        rewards, t, done, terminated = [], 0, False, False
        while not done:
            o, r, terminated, truncated, _ = env.step(int(table[t, i]))
            obs.append(o)
            rewards.append(r)
            t += 1
            done = terminated or truncated
        traj = out.trajectories[i]
        assert out.lengths[i] == t and out.returns[i] == pytest.approx(sum(rewards), abs=1e-9)
        assert traj.states.shape == (t + 1, info.state_dim) and traj.actions.shape == (t,)
        assert traj.rewards.shape == (t,) and traj.terminated == terminated
        assert np.array_equal(traj.states, np.stack(obs).astype(np.float64))
        assert np.array_equal(traj.actions, table[:t, i]) and np.array_equal(traj.rewards, rewards)
        assert traj.rewards.sum() == pytest.approx(out.returns[i], abs=1e-9)


def test_rollout_without_record_and_registry() -> None:
    out = rollout(make_batch_env("CartPole-v1", 5), lambda s, a: np.zeros(len(s), np.int64), np.arange(5))
    assert out.trajectories is None and np.array_equal(out.returns, out.lengths.astype(np.float64))
    assert isinstance(make_batch_env("Acrobot-v1", 2), BatchAcrobot)
    assert task_info("CartPole-v1") == TaskInfo(4, 2, 500)
    assert task_info("Acrobot-v1") == TaskInfo(6, 3, 500)
    assert task_info("LunarLander-v3") == TaskInfo(8, 4, 1000)
