"""Evaluation of trained members by vectorised rollouts.

Every member runs its episodes at once: slots are laid out member-major, ``[M * episodes]``; the
raw states are turned into each member's observations with its own factor matrix, the batched
policy acts for all members in one forward pass, and the expert's action on the raw state gives
the action match.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch
from tqdm.auto import tqdm

from icil.config import AtariConfig, SpuriousConfig
from icil.envs import spurious
from icil.envs.registry import make_batch_env
from icil.envs.rollout import rollout
from icil.methods.base import Method
from icil.parallel import MethodJob


@dataclass(frozen=True)
class MemberReturns:
    """Per-member results of one evaluation: arrays [M]."""

    mean_return: np.ndarray
    std_return: np.ndarray
    action_match: np.ndarray
    mean_length: np.ndarray


@dataclass(frozen=True)
class EvalEnv:
    """The environment a member is evaluated in: factor matrix W [k, n_noise] and index feature."""

    matrix: np.ndarray
    index_value: float


def scaled_return(value: np.ndarray | float, random: float, expert: float) -> np.ndarray:
    """Return scaled to 0 (random policy) and 1 (expert)."""
    return (np.asarray(value, dtype=np.float64) - random) / (expert - random)


def evaluate_members(method: Method, env_id: str, envs: list[EvalEnv],
                     spec: SpuriousConfig, expert: Callable[[np.ndarray], np.ndarray], seeds: list[np.ndarray],
                     noise_seed: int, progress: bool = True, position: int = 0) -> MemberReturns:
    """Roll out every member of ``method``: member k runs ``len(seeds[k])`` episodes in ``envs[k]``
    with reset seeds ``seeds[k]`` [episodes]. Results are per member, arrays [M]."""
    k = method.n_members
    episodes = len(seeds[0])
    w = np.stack([e.matrix for e in envs])  # [K, k_src, n_noise]
    index_values = np.array([e.index_value for e in envs]).reshape(k, 1, 1)
    noise_rng = np.random.default_rng(noise_seed)
    env = make_batch_env(env_id, k * episodes)
    matches = np.zeros(k)
    steps = np.zeros(k)
    bar = tqdm(total=env.max_steps, desc=f"rollout [worker {position + 1}: {k} members x {episodes} episodes]",
               disable=not progress, leave=False,
               mininterval=2.0, position=position)

    @torch.inference_mode()
    def act(states: np.ndarray, active: np.ndarray) -> np.ndarray:
        per_member = states.reshape(k, episodes, -1)
        obs = spurious.observe(per_member, w, index_values, spec, noise_rng)
        actions = method.policy_logits(torch.from_numpy(obs).to(method.device)).argmax(-1).reshape(-1).cpu().numpy()
        expert_actions = expert(states[active])
        hit = np.zeros(len(states))
        hit[active] = expert_actions == actions[active]
        matches[:] += hit.reshape(k, episodes).sum(1)
        steps[:] += active.reshape(k, episodes).sum(1)
        bar.update(1)
        return actions

    result = rollout(env, act, np.concatenate(seeds))
    bar.close()
    returns = result.returns.reshape(k, episodes)
    return MemberReturns(returns.mean(1), returns.std(1), matches / np.maximum(steps, 1),
                         result.lengths.reshape(k, episodes).mean(1))


def evaluate_atari_members(method: Method, gym_id: str, config: AtariConfig, angle: float,
                           expert: Callable[[np.ndarray], np.ndarray], seeds: list[np.ndarray],
                           progress: bool = True, position: int = 0) -> MemberReturns:
    """Roll out every member of ``method`` on an Atari task whose frames are turned by ``angle``: member k
    plays ``len(seeds[k])`` games, ``config.pool`` slots at a time; the members see the turned frames, the
    expert's action on the unturned ones gives the action match."""
    from icil.envs.atari import AtariPoolEnv

    k, episodes = method.n_members, len(seeds[0])
    returns, lengths = np.zeros((k, episodes)), np.zeros((k, episodes))
    matches, steps = np.zeros(k), np.zeros(k)
    bar = tqdm(total=k * episodes, desc=f"games [worker {position + 1}: {k} members x {episodes}]",
               disable=not progress, leave=False,
               mininterval=2.0, position=position)
    for first in range(0, episodes, config.pool):
        chunk = range(first, min(first + config.pool, episodes))
        env = AtariPoolEnv(gym_id, config, angle, k * len(chunk))
        try:
            @torch.inference_mode()
            def act(states: np.ndarray, active: np.ndarray) -> np.ndarray:
                shown = torch.from_numpy(env.shown()).to(method.device).float().div_(255.0)
                logits = method.policy_logits(shown.reshape(k, len(chunk), *shown.shape[1:]))
                actions = logits.argmax(-1).reshape(-1).cpu().numpy()
                hit = np.zeros(len(states))
                hit[active] = expert(states[active]) == actions[active]
                matches[:] += hit.reshape(k, -1).sum(1)
                steps[:] += active.reshape(k, -1).sum(1)
                return actions

            result = rollout(env, act, np.concatenate([s[list(chunk)] for s in seeds]), progress=bar)
        finally:
            env.close()
        returns[:, list(chunk)] = result.returns.reshape(k, -1)
        lengths[:, list(chunk)] = result.lengths.reshape(k, -1)
    bar.close()
    return MemberReturns(returns.mean(1), returns.std(1), matches / np.maximum(steps, 1), lengths.mean(1))


@dataclass(frozen=True)
class EvalJob(MethodJob):
    """One group of members to evaluate in one split."""

    FILE_FIELDS: ClassVar[tuple[str, ...]] = ("expert_model", "expert_vecnormalize")

    members: list
    state_dict: dict
    env_id: str
    envs: list[EvalEnv]
    seeds: list[np.ndarray]
    spec: SpuriousConfig
    expert_model: str
    expert_vecnormalize: str | None
    noise_seed: int
    torch_threads: int = 1
    progress: bool = True
    device: str = "cpu"
    atari: AtariConfig | None = None
    """An Atari task: ``envs`` and ``spec`` are unused, the frames are turned by ``angle``."""
    angle: float = 0.0


def run_eval_job(job: EvalJob, position: int = 0) -> MemberReturns:
    """Rebuild the job's members and expert, then :func:`evaluate_members`."""
    from pathlib import Path

    from icil.experts import ExpertPolicy
    from icil.training import load_method

    torch.set_num_threads(job.torch_threads)
    method = load_method(job.method, job.method_config, job.task, job.train, job.members, job.state_dict).to(job.device)
    expert = ExpertPolicy.load(Path(job.expert_model),
                               Path(job.expert_vecnormalize) if job.expert_vecnormalize else None)
    if job.atari is not None:
        return evaluate_atari_members(method, job.env_id, job.atari, job.angle, expert.act, job.seeds,
                                      job.progress, position)
    return evaluate_members(method, job.env_id, job.envs, job.spec, expert.act, job.seeds, job.noise_seed,
                            job.progress, position)
