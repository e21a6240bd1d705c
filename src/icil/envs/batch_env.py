"""The batched-environment protocol, a base for numpy-vectorised envs, and a gymnasium pool.

Every slot of a batched env runs exactly one episode per ``reset``. Once a slot's
episode has ended it is frozen: its state no longer changes, its reward is 0, and its
``terminated`` / ``truncated`` flags keep the values the episode ended with.
"""

from abc import ABC, abstractmethod
from typing import Protocol

import gymnasium
import numpy as np
from gymnasium.utils import seeding

StepResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def _check_seeds(seeds: np.ndarray, n: int) -> np.ndarray:
    """seeds [n] -> int64 [n]; raises ValueError on a wrong count."""
    seeds = np.asarray(seeds, dtype=np.int64)
    if seeds.shape != (n,):
        raise ValueError(f"expected {n} seeds, got shape {seeds.shape}")
    return seeds


class BatchEnv(Protocol):
    """``n`` independent single-episode slots of one task, stepped together."""

    n: int
    state_dim: int
    n_actions: int
    max_steps: int

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """seeds int64 [n] -> raw states float64 [n, state_dim]; slot i as ``env.reset(seed=seeds[i])``."""
        ...

    def step(self, actions: np.ndarray) -> StepResult:
        """actions int64 [n] -> (states [n, S] float64, rewards [n] float64, terminated [n], truncated [n]).

        terminated / truncated are bool [n] and sticky: a frozen slot keeps the flags it ended with.
        """
        ...


class NumpyBatchEnv(ABC):
    """Bookkeeping shared by envs whose dynamics advance all active slots in one numpy call.

    Subclasses hold a physics state ``[n, D]`` float64 and define sampling, dynamics and
    observation; all active slots have taken the same number of steps, so one counter
    drives the time-limit truncation.
    """

    state_dim: int
    n_actions: int
    max_steps: int

    def __init__(self, n: int) -> None:
        self.n = n
        self._phys = np.zeros((n, 0))  # set by reset
        self._obs = np.zeros((n, self.state_dim))
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)
        self._t = 0

    @abstractmethod
    def _sample_initial(self, rng: np.random.Generator) -> np.ndarray:
        """One slot's initial physics state [D], drawn exactly as gymnasium's ``reset`` draws it."""

    @abstractmethod
    def _advance(self, phys: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """phys [k, D], actions int64 [k] -> (next phys [k, D], rewards [k] float64, terminated [k] bool)."""

    @abstractmethod
    def _observe(self, phys: np.ndarray) -> np.ndarray:
        """phys [k, D] -> observations [k, S] float64 holding gymnasium's float32 values."""

    def _initial_observation(self, phys: np.ndarray) -> np.ndarray:
        """phys [n, D] -> observations [n, S] right after reset (same as ``_observe`` unless overridden)."""
        return self._observe(phys)

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """seeds int64 [n] -> states float64 [n, S]."""
        seeds = _check_seeds(seeds, self.n)
        initial = [self._sample_initial(seeding.np_random(int(s))[0]) for s in seeds]
        self._phys = np.stack(initial).astype(np.float64)
        self._obs = self._initial_observation(self._phys)
        self._terminated = np.zeros(self.n, dtype=bool)
        self._truncated = np.zeros(self.n, dtype=bool)
        self._t = 0
        return self._obs.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """actions int64 [n] -> (states [n, S], rewards [n], terminated [n], truncated [n]).

        Actions of inactive slots are ignored.
        """
        rewards = np.zeros(self.n)
        idx = np.flatnonzero(~(self._terminated | self._truncated))
        if idx.size:
            self._t += 1
            phys, rewards[idx], terminated = self._advance(self._phys[idx], np.asarray(actions)[idx])
            self._phys[idx] = phys
            self._obs[idx] = self._observe(phys)
            self._terminated[idx] = terminated
            self._truncated[idx] = self._t >= self.max_steps
        return self._obs.copy(), rewards, self._terminated.copy(), self._truncated.copy()


class GymPoolEnv:
    """A pool of ``gymnasium.make(env_id)`` envs stepped in a Python loop, only on active slots."""

    def __init__(self, env_id: str, n: int) -> None:
        self.n = n
        self._envs = [gymnasium.make(env_id) for _ in range(n)]
        first = self._envs[0]
        self.state_dim = int(first.observation_space.shape[0])
        self.n_actions = int(first.action_space.n)
        self.max_steps = int(first.spec.max_episode_steps)
        self._obs = np.zeros((n, self.state_dim))
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """seeds int64 [n] -> states float64 [n, S]."""
        seeds = _check_seeds(seeds, self.n)
        for i, (env, seed) in enumerate(zip(self._envs, seeds)):
            self._obs[i] = env.reset(seed=int(seed))[0]
        self._terminated[:] = False
        self._truncated[:] = False
        return self._obs.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """actions int64 [n] -> (states [n, S], rewards [n], terminated [n], truncated [n])."""
        rewards = np.zeros(self.n)
        for i in np.flatnonzero(~(self._terminated | self._truncated)):
            obs, reward, terminated, truncated, _ = self._envs[i].step(int(actions[i]))
            self._obs[i] = obs
            rewards[i] = reward
            self._terminated[i] = terminated
            self._truncated[i] = truncated
        return self._obs.copy(), rewards, self._terminated.copy(), self._truncated.copy()

    def close(self) -> None:
        """Close every env of the pool."""
        for env in self._envs:
            env.close()
