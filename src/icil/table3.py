"""Table 3: the expert's and the random policies' average returns on the raw state.

The paper's "random" row matches greedy *untrained policy networks* (freshly initialised 2x64
MLPs), not uniform random actions; both are measured, and ``experts.random_baseline`` picks the
one that defines scaled return 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch

from icil.config import AtariConfig, EncoderConfig, NetworkConfig
from icil.envs.registry import make_batch_env, task_info
from icil.envs.rollout import rollout
from icil.nn.batched import BatchedMLP, member_generators
from icil.nn.factory import MemberNetwork
from icil.seeding import derive_seed, episode_seeds

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ReturnStats:
    """Mean and standard deviation of episode returns, and the std of per-policy means."""

    mean: float
    std: float
    std_of_policy_means: float
    episodes: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def _stats(returns: np.ndarray, n_policies: int) -> ReturnStats:
    per_policy = returns.reshape(n_policies, -1).mean(1)
    return ReturnStats(float(returns.mean()), float(returns.std()), float(per_policy.std()), len(returns))


def measure(env_id: str, policy: Policy, episodes: int, seeds: np.ndarray, n_policies: int = 1) -> ReturnStats:
    """Average return of ``policy`` (raw states [n, S] -> actions [n]) over ``episodes`` slots."""
    env = make_batch_env(env_id, episodes)
    result = rollout(env, policy, seeds)
    return _stats(result.returns, n_policies)


def untrained_network_policy(env_id: str, n_nets: int, per_net: int, hidden: list[int], activation: str,
                             seed: int) -> Policy:
    """Greedy actions of ``n_nets`` freshly initialised policy networks, ``per_net`` slots each."""
    info = task_info(env_id)
    seeds = [derive_seed(seed, "untrained-net", i) for i in range(n_nets)]
    nets = BatchedMLP(info.state_dim, info.n_actions, hidden, activation, member_generators(seeds))

    @torch.inference_mode()
    def act(states: np.ndarray, active: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(states, dtype=torch.float32).reshape(n_nets, per_net, -1)
        return nets(x).argmax(-1).reshape(-1).numpy()

    return act


def uniform_policy(n_actions: int, seed: int) -> Policy:
    rng = np.random.default_rng(seed)

    def act(states: np.ndarray, active: np.ndarray) -> np.ndarray:
        return rng.integers(n_actions, size=len(states))

    return act


def table3_row(env_id: str, expert: Policy, episodes: int, n_nets: int, hidden: list[int], activation: str,
               seed: int) -> dict[str, dict[str, float]]:
    """Expert, untrained-network and uniform-action returns, each over ``episodes`` episodes."""
    if episodes % n_nets:
        raise ValueError(f"experts.table3_episodes={episodes} must be a multiple of experts.untrained_nets={n_nets}")
    seeds = episode_seeds(seed, env_id, "table3", count=episodes)
    info = task_info(env_id)
    return {
        "expert": measure(env_id, expert, episodes, seeds).as_dict(),
        "untrained_network": measure(
            env_id, untrained_network_policy(env_id, n_nets, episodes // n_nets, hidden, activation, seed),
            episodes, seeds, n_nets).as_dict(),
        "uniform": measure(env_id, uniform_policy(info.n_actions, derive_seed(seed, "uniform")),
                           episodes, seeds).as_dict(),
    }


def untrained_frame_policy(n_actions: int, frame_shape: tuple[int, int, int], n_nets: int, per_net: int,
                           network: NetworkConfig, encoder: EncoderConfig, seed: int) -> Policy:
    """Greedy actions of ``n_nets`` freshly initialised frame policies (the task's convolutional encoder,
    then ``network``), ``per_net`` slots each; frames uint8 [n, k, H, W] are scaled to [0, 1]."""
    seeds = [derive_seed(seed, "untrained-net", i) for i in range(n_nets)]
    nets = MemberNetwork(frame_shape, (n_actions,), network, member_generators(seeds), encoder=encoder)

    @torch.inference_mode()
    def act(frames: np.ndarray, active: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(frames, dtype=torch.float32).reshape(n_nets, per_net, *frame_shape) / 255.0
        return nets(x).argmax(-1).reshape(-1).numpy()

    return act


def atari_table3_row(gym_id: str, config: AtariConfig, expert: Policy, episodes: int, n_nets: int,
                     network: NetworkConfig, encoder: EncoderConfig, seed: int) -> dict[str, dict[str, float]]:
    """Table 3 for an Atari task: expert, untrained-network and uniform-action game scores, each over
    ``episodes`` whole games in the unrotated (expert's) view."""
    from icil.envs.atari import AtariPoolEnv

    if episodes % n_nets:
        raise ValueError(f"experts.table3_episodes={episodes} must be a multiple of experts.untrained_nets={n_nets}")
    seeds = episode_seeds(seed, gym_id, "table3", count=episodes)
    env = AtariPoolEnv(gym_id, config, 0.0, episodes)
    try:
        shape = env.frame_shape
        policies = {
            "expert": (expert, 1),
            "untrained_network": (untrained_frame_policy(env.n_actions, shape, n_nets, episodes // n_nets, network,
                                                         encoder, seed), n_nets),
            "uniform": (uniform_policy(env.n_actions, derive_seed(seed, "uniform")), 1)}
        return {who: _stats(rollout(env, policy, seeds).returns, n).as_dict() for who, (policy, n) in policies.items()}
    finally:
        env.close()
