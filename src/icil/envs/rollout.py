"""Run one episode in every slot of a BatchEnv under a batched policy."""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from icil.envs.batch_env import BatchEnv

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Trajectory:
    """One recorded episode of T steps."""

    states: np.ndarray  # [T+1, S] float64, raw states s_0..s_T (s_T is the final state)
    actions: np.ndarray  # [T] int64
    rewards: np.ndarray  # [T] float64
    terminated: bool  # True if ended by termination, False if truncated by the time limit


@dataclass(frozen=True)
class EpisodeBatch:
    """Per-slot outcome of one ``rollout``."""

    returns: np.ndarray  # [n] float64, undiscounted episode return per slot
    lengths: np.ndarray  # [n] int64
    trajectories: list[Trajectory] | None  # only when record=True


def rollout(
    env: BatchEnv,
    policy: Policy,
    seeds: np.ndarray,
    record: bool = False,
    progress: tqdm | None = None,
) -> EpisodeBatch:
    """Reset slot i with ``seeds[i]`` and step every slot until all episodes end.

    ``policy(states [n, S], active bool [n]) -> actions int64 [n]`` sees all slots each step
    (actions of inactive slots are ignored); ``progress`` is advanced by one per finished episode.
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    states = env.reset(seeds)
    n = env.n
    returns = np.zeros(n)
    lengths = np.zeros(n, dtype=np.int64)
    ended_by_termination = np.zeros(n, dtype=bool)
    active = np.ones(n, dtype=bool)
    state_log, action_log, reward_log = [states], [], []
    while active.any():
        actions = np.array(policy(states, active), dtype=np.int64)
        states, rewards, terminated, truncated = env.step(actions)
        returns += rewards
        lengths += active
        if record:
            state_log.append(states)
            action_log.append(actions)
            reward_log.append(rewards)
        ended = active & (terminated | truncated)
        ended_by_termination |= ended & terminated
        active = active & ~ended
        if progress is not None:
            progress.update(int(np.count_nonzero(ended)))
    trajectories = None
    if record:
        logs = np.stack(state_log), np.stack(action_log), np.stack(reward_log)
        trajectories = _split(*logs, lengths, ended_by_termination)
    return EpisodeBatch(returns=returns, lengths=lengths, trajectories=trajectories)


def _split(
    states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, lengths: np.ndarray, terminated: np.ndarray
) -> list[Trajectory]:
    """Step-major logs states [T+1, n, S], actions [T, n], rewards [T, n] -> one Trajectory per slot."""
    return [
        Trajectory(
            states=np.ascontiguousarray(states[: t + 1, i]),
            actions=np.ascontiguousarray(actions[:t, i]),
            rewards=np.ascontiguousarray(rewards[:t, i]),
            terminated=bool(terminated[i]),
        )
        for i, t in enumerate(lengths)
    ]
