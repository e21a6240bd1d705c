"""Choose the fastest exact batched env for a gymnasium task id."""

from dataclasses import dataclass

import gymnasium
import numpy as np

from icil.envs.acrobot import BatchAcrobot
from icil.envs.batch_env import BatchEnv, GymPoolEnv
from icil.envs.cartpole import BatchCartPole

_NUMPY_ENVS: dict[str, type[BatchCartPole] | type[BatchAcrobot]] = {
    "CartPole-v1": BatchCartPole,
    "Acrobot-v1": BatchAcrobot,
}


@dataclass(frozen=True)
class TaskInfo:
    """Sizes of a discrete-action task: observation size (elements), action count, time limit (0: none)."""

    state_dim: int
    n_actions: int
    max_steps: int


def make_batch_env(env_id: str, n: int) -> BatchEnv:
    """A BatchEnv of ``n`` slots: numpy dynamics where available, else a gymnasium pool."""
    if env_id in _NUMPY_ENVS:
        return _NUMPY_ENVS[env_id](n)
    return GymPoolEnv(env_id, n)


def task_info(env_id: str) -> TaskInfo:
    """TaskInfo of ``env_id``, building at most one gymnasium env."""
    if env_id in _NUMPY_ENVS:
        cls = _NUMPY_ENVS[env_id]
        return TaskInfo(cls.state_dim, cls.n_actions, cls.max_steps)
    if env_id not in gymnasium.registry:  # an Atari id: registered by ale-py
        from icil.envs.atari import require_ale

        require_ale()
    env = gymnasium.make(env_id)
    try:
        return TaskInfo(
            state_dim=int(np.prod(env.observation_space.shape)),
            n_actions=int(env.action_space.n),
            max_steps=int(env.spec.max_episode_steps or 0),
        )
    finally:
        env.close()
