"""Time random-action episodes: gymnasium one env at a time vs the batched numpy env.

Usage: python benchmarks/rollout_speed.py [--episodes 3000]
Both sides replay the same action table [max_steps, episodes] from the same seeds, so
they run identical episodes; the script checks the returns agree before printing speedups.
"""

import argparse
import time

import gymnasium
import numpy as np

from icil.envs.registry import make_batch_env, task_info
from icil.envs.rollout import rollout


def _gym_loop(env_id: str, seeds: np.ndarray, table: np.ndarray) -> np.ndarray:
    """One gymnasium env, episode after episode; table [max_steps, E] -> returns [E]."""
    env = gymnasium.make(env_id)
    returns = np.zeros(len(seeds))
    for i, seed in enumerate(seeds):
        env.reset(seed=int(seed))
        t, done = 0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(int(table[t, i]))
            returns[i] += reward
            t += 1
            done = terminated or truncated
    env.close()
    return returns


def _batched(env_id: str, seeds: np.ndarray, table: np.ndarray) -> np.ndarray:
    """All episodes in one batched env; table [max_steps, E] -> returns [E]."""
    steps = iter(table)
    return rollout(make_batch_env(env_id, len(seeds)), lambda states, active: next(steps), seeds).returns


def _speedup(env_id: str, episodes: int) -> float:
    """Seconds of the gymnasium loop divided by seconds of the batched rollout."""
    rng = np.random.default_rng(0)
    info = task_info(env_id)
    seeds = rng.integers(0, 2**31, size=episodes)
    table = rng.integers(info.n_actions, size=(info.max_steps, episodes))
    start = time.perf_counter()
    gym_returns = _gym_loop(env_id, seeds, table)
    gym_s = time.perf_counter() - start
    start = time.perf_counter()
    batch_returns = _batched(env_id, seeds, table)
    batch_s = time.perf_counter() - start
    if not np.array_equal(gym_returns, batch_returns):
        raise RuntimeError(f"{env_id}: batched returns differ from gymnasium's")
    print(f"{env_id}: gymnasium {gym_s:.2f} s, batched {batch_s:.3f} s, mean return {gym_returns.mean():.2f}")
    return gym_s / batch_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3000)
    episodes = parser.parse_args().episodes
    print(f"cartpole_speedup: {_speedup('CartPole-v1', episodes):.1f}")
    print(f"acrobot_speedup: {_speedup('Acrobot-v1', episodes):.1f}")


if __name__ == "__main__":
    main()
