"""Three disjoint random patient sets (two training environments, one test environment), their
spurious channels, and the demonstration files in the control tasks' format.

Training file (``train.npz``): environments 0 and 1; each trajectory of T hours gives T - 1
transitions (o_t, a_t, o_{t+1}). Test file (``test.npz``): one environment (id 0, ``meta.split =
"test"``); every hour of a trajectory is a row (T rows), and the last row's next observation
repeats its own observation (evaluation reads observations and actions only).
"""

from __future__ import annotations

import numpy as np

from icil.data import demos as demo_io


def scaled_sizes(sizes: list[int], available: int) -> list[int]:
    """``sizes`` shrunk proportionally (floor) so that their sum fits ``available`` stays."""
    total = sum(sizes)
    if available >= total:
        return list(sizes)
    return [max(0, available * s // total) for s in sizes]


def split_patients(n_stays: int, sizes: list[int], rng: np.random.Generator) -> np.ndarray:
    """int64 [n_stays]: environment 0, 1, 2 of each stay (a random disjoint draw), -1 = unused."""
    env = np.full(n_stays, -1, np.int64)
    order = rng.permutation(n_stays)
    start = 0
    for e, size in enumerate(sizes):
        env[order[start:start + size]] = e
        start += size
    return env


def spurious_channels(actions: np.ndarray, p: float, n_channels: int, otherwise: str,
                      rng: np.random.Generator) -> np.ndarray:
    """float32 [n, n_channels]: each channel independently equals the action (int [n]) with
    probability ``p``, else the opposite action (``otherwise="opposite"``) or a fair random bit."""
    a = actions[:, None].astype(np.int64)
    same = rng.random((len(actions), n_channels)) < p
    if otherwise == "opposite":
        other = 1 - a
    else:
        other = (rng.random((len(actions), n_channels)) < 0.5).astype(np.int64)
    return np.where(same, a, other).astype(np.float32)


def demonstrations(obs: np.ndarray, actions: np.ndarray, lengths: np.ndarray, env_of: np.ndarray,
                   env_ids: list[int], p: list[float], n_channels: int, otherwise: str,
                   rng: np.random.Generator, transitions: bool, meta: dict) -> demo_io.Demonstrations:
    """Demonstrations of the stays in environments ``env_ids`` (renumbered 0, 1, ...).

    obs float32 [n, hours, W] (the covariate windows, stored as ``states``), actions int64
    [n, hours], lengths [n], env_of [n]; channel probability ``p[i]`` for ``env_ids[i]``."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in demo_io.ARRAYS}
    episode = 0
    for new_id, (env, prob) in enumerate(zip(env_ids, p)):
        for rank, i in enumerate(np.flatnonzero(env_of == env)):
            t_len = int(lengths[i])
            a = actions[i, :t_len]
            full = np.concatenate([obs[i, :t_len], spurious_channels(a, prob, n_channels, otherwise, rng)], 1)
            rows = np.arange(t_len - 1) if transitions else np.arange(t_len)
            nxt = np.minimum(rows + 1, t_len - 1)
            cols["observations"].append(full[rows])
            cols["next_observations"].append(full[nxt])
            cols["states"].append(obs[i, rows])
            cols["actions"].append(a[rows])
            cols["env_ids"].append(np.full(len(rows), new_id))
            cols["episode_ids"].append(np.full(len(rows), episode))
            cols["episode_env"].append(np.array([new_id]))
            cols["episode_rank"].append(np.array([rank]))
            cols["episode_returns"].append(np.array([0.0]))
            cols["episode_lengths"].append(np.array([t_len]))
            episode += 1
    dtypes = {"observations": np.float32, "next_observations": np.float32, "states": np.float32,
              "episode_returns": np.float64}
    width = obs.shape[2]
    empty = {"observations": (0, width + n_channels), "next_observations": (0, width + n_channels),
             "states": (0, width)}
    arrays = {k: (np.concatenate(v) if v else np.zeros(empty.get(k, (0,)))).astype(dtypes.get(k, np.int64))
              for k, v in cols.items()}
    return demo_io.Demonstrations(meta=meta, **arrays)
