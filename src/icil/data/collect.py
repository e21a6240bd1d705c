"""Roll the expert out in each training environment and store the demonstrations."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from icil.config import SpuriousConfig
from icil.data.demos import Demonstrations, transitions
from icil.envs import spurious
from icil.envs.registry import make_batch_env
from icil.envs.rollout import rollout
from icil.seeding import derive_seed, episode_seeds


def collect_demonstrations(env_name: str, env_id: str, expert: Callable[[np.ndarray], np.ndarray],
                           spec: SpuriousConfig, per_env: int, root_seed: int) -> Demonstrations:
    """``per_env`` expert episodes in every training environment of ``spec``.

    ``expert`` maps raw states [n, S] to actions [n]; it never sees the spurious variables.
    """
    cols: dict[str, list[np.ndarray]] = {}
    episode = 0
    for e in range(len(spec.train_factors)):
        seeds = episode_seeds(root_seed, env_name, "demos", e, count=per_env)
        batch = rollout(make_batch_env(env_id, per_env), lambda s, active: expert(s), seeds, record=True)
        w = spurious.train_matrix(spec, e)
        noise_rng = np.random.default_rng(derive_seed(root_seed, env_name, "demo-state-noise", e))
        for rank, traj in enumerate(batch.trajectories):
            obs = spurious.observe(traj.states, w, spurious.env_index_value(spec, e), spec, noise_rng)
            start, target = transitions(obs, spec.next_state_horizon)
            n = len(start)
            for key, value in (
                ("observations", obs[start]), ("next_observations", obs[target]),
                ("states", traj.states[start].astype(np.float32)), ("actions", traj.actions[start]),
                ("env_ids", np.full(n, e)), ("episode_ids", np.full(n, episode)),
                ("episode_env", np.array([e])), ("episode_rank", np.array([rank])),
                ("episode_returns", np.array([traj.rewards.sum()])), ("episode_lengths", np.array([len(traj.actions)])),
            ):
                cols.setdefault(key, []).append(value)
            episode += 1
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    for k in ("actions", "env_ids", "episode_ids", "episode_env", "episode_rank", "episode_lengths"):
        arrays[k] = arrays[k].astype(np.int64)
    arrays["episode_returns"] = arrays["episode_returns"].astype(np.float64)
    meta = {"env": env_name, "gym_id": env_id, "spurious": spec.__dict__,
            "train_matrices": [spurious.train_matrix(spec, e).tolist() for e in range(len(spec.train_factors))]}
    return Demonstrations(meta=meta, **arrays)
