"""Small real inputs for unit tests: demonstrations rolled out by a scripted CartPole controller."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

from icil.config import SpuriousConfig, TrainConfig
from icil.data import demos as demo_io
from icil.envs import spurious
from icil.methods.base import TaskSpec
from icil.methods.bc import BCConfig
from icil.training import Member, TrainJob

TEST_MEMBERS = [Member(1, 0, 11), Member(3, 0, 12), Member(2, 1, 13), Member(3, 1, 14),
                Member(1, 0, 21), Member(2, 0, 22), Member(3, 1, 23)]
"""Members the unit tests train; the `cartpole_energy` fixture has an energy model for each."""


def scripted_cartpole_demos(path: Path, episodes_per_env: int = 6, max_steps: int = 60,
                            spec: SpuriousConfig | None = None, seed: int = 0) -> demo_io.Demonstrations:
    """Demonstrations of a balancing controller on CartPole-v1 in two spurious training envs."""
    spec = spec or SpuriousConfig()
    env = gym.make("CartPole-v1")
    cols: dict[str, list] = {k: [] for k in demo_io.ARRAYS}
    episode = 0
    for e in range(len(spec.train_factors)):
        w = spurious.train_matrix(spec, e)
        for rank in range(episodes_per_env):
            s, _ = env.reset(seed=seed + 1000 * e + rank)
            states, actions, total = [np.asarray(s, np.float64)], [], 0.0
            for _ in range(max_steps):
                a = int(s[2] + 0.5 * s[3] > 0)
                s, r, term, trunc, _ = env.step(a)
                states.append(np.asarray(s, np.float64)); actions.append(a); total += r
                if term or trunc:
                    break
            st = np.stack(states)
            obs = spurious.observe(st, w, float(e), spec, None)
            i0, i1 = demo_io.transitions(obs, spec.next_state_horizon)
            cols["observations"].append(obs[i0]); cols["next_observations"].append(obs[i1])
            cols["states"].append(st[i0].astype(np.float32)); cols["actions"].append(np.asarray(actions)[i0])
            cols["env_ids"].append(np.full(len(i0), e)); cols["episode_ids"].append(np.full(len(i0), episode))
            cols["episode_env"].append([e]); cols["episode_rank"].append([rank])
            cols["episode_returns"].append([total]); cols["episode_lengths"].append([len(actions)])
            episode += 1
    arrays = {k: np.concatenate([np.asarray(x) for x in v]) for k, v in cols.items()}
    for k in ("actions", "env_ids", "episode_ids", "episode_env", "episode_rank", "episode_lengths"):
        arrays[k] = arrays[k].astype(np.int64)
    arrays["episode_returns"] = arrays["episode_returns"].astype(np.float64)
    demos = demo_io.Demonstrations(meta={"env": "cartpole", "gym_id": "CartPole-v1"}, **arrays)
    demo_io.save(demos, path)
    return demos


def bc_job(demos_path: Path, members: list[Member], **train) -> TrainJob:
    """A small BC training job of ``members`` on a demonstration file (TrainConfig overrides in ``train``)."""
    demos = demo_io.load(demos_path)
    cfg = TrainConfig(**{"iterations": 40, "log_every": 10, **train})
    return TrainJob("bc", BCConfig(), TaskSpec(demos.obs_dim, 2, demos.n_envs), cfg, demos_path, members,
                    pool_stride=3, env_name="cartpole", progress=False)


class Payload:
    """Unpickling this runs ``touch <marker>``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def crafted_zip(src: Path, dest: Path, key: str, payload: object) -> None:
    """A copy of the SB3 zip ``src`` whose ``data`` entry ``key`` holds ``payload``, pickled."""
    import base64
    import json
    import pickle
    import zipfile

    with zipfile.ZipFile(src) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    data[key] = {":type:": "x", ":serialized:": base64.b64encode(pickle.dumps(payload)).decode()}
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(dest, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
