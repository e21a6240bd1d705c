"""Frame demonstrations of an Atari task: the demonstration format's frame extension (version 2).

A frame task's observation is a stack of the last ``k`` frames. Stored stacked, 200 episodes of a
few thousand steps per training environment would take k times the memory, so every frame is stored
once, uint8, in episode order, and observations are stacked on load (:meth:`FrameDemonstrations.stack`).

Layout (F frames, N transitions, P episodes, frames H x W):

=====================  ==============  =====================================================
array                  shape / dtype   meaning
=====================  ==============  =====================================================
frames                 [F, H, W] u8    every frame the imitators see (the environment's
                                       rotated view), episode after episode, s_0 .. s_T each
frame_index            [N] i64         the frame of transition n's observation (its newest)
next_frame_index       [N] i64         the frame ``next_state_horizon`` steps later
actions                [N] i64         the expert's action
env_ids                [N] i64         training environment of the transition
episode_ids            [N] i64         index into the episode arrays below
episode_env            [P] i64         training environment of each episode
episode_rank           [P] i64         position of the episode in its environment's pool
episode_returns        [P] f64         the episode's game score
episode_lengths        [P] i64         steps of the episode
episode_first_frame    [P] i64         index of the episode's s_0 in ``frames``
=====================  ==============  =====================================================

``meta`` holds the format version (2), ``kind: frames``, the frame stack k, the task and the
rotation of each training environment. A stack reaching back before its episode's first frame
repeats that frame (as a fresh frame stack does at reset).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icil.config import AtariConfig, ConfigError
from icil.data.demos import DemoFormatError, EpisodeTable, check_arrays, read_archive, write_archive

FRAME_FORMAT_VERSION = 2
ARRAYS: dict[str, tuple[int, str]] = {
    "frames": (3, "u"), "frame_index": (1, "i"), "next_frame_index": (1, "i"), "actions": (1, "i"),
    "env_ids": (1, "i"), "episode_ids": (1, "i"), "episode_env": (1, "i"), "episode_rank": (1, "i"),
    "episode_returns": (1, "f"), "episode_lengths": (1, "i"), "episode_first_frame": (1, "i"),
}
PER_TRANSITION = ("frame_index", "next_frame_index", "actions", "env_ids", "episode_ids")
PER_EPISODE = ("episode_env", "episode_rank", "episode_returns", "episode_lengths", "episode_first_frame")


@dataclass(frozen=True)
class FrameDemonstrations(EpisodeTable):
    """Expert transitions of every training environment of a frame task, frames stored once per step
    (shapes in the module doc)."""

    frames: np.ndarray
    frame_index: np.ndarray
    next_frame_index: np.ndarray
    episode_first_frame: np.ndarray
    meta: dict[str, Any]

    @property
    def frame_stack(self) -> int:
        return int(self.meta["frame_stack"])

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """(k, H, W), one stacked observation."""
        return (self.frame_stack, *self.frames.shape[1:])

    def stack(self, index: np.ndarray) -> np.ndarray:
        """Frames int64 [B] -> stacked observations uint8 [B, k, H, W]: each frame and the k - 1
        before it, the episode's first frame repeated where the stack reaches before it."""
        index = np.asarray(index, dtype=np.int64)
        first = self.episode_first_frame[self._episode_of_frame(index)]
        back = np.arange(self.frame_stack - 1, -1, -1)
        return self.frames[np.maximum(index[:, None] - back[None, :], first[:, None])]

    def observations(self, rows: np.ndarray) -> np.ndarray:
        """Transitions int64 [B] -> their stacked observations uint8 [B, k, H, W]."""
        return self.stack(self.frame_index[rows])

    def next_observations(self, rows: np.ndarray) -> np.ndarray:
        """Transitions int64 [B] -> the stacked observations ``next_state_horizon`` steps later."""
        return self.stack(self.next_frame_index[rows])

    def _episode_of_frame(self, index: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.episode_first_frame, index, side="right") - 1


@dataclass(frozen=True)
class FrameEpisode:
    """One recorded episode: frames [T+1, H, W] uint8 (s_0 .. s_T in the imitators' view), the
    expert's actions [T], its environment, rank in that environment's pool and game score."""

    frames: np.ndarray
    actions: np.ndarray
    env: int
    rank: int
    score: float


def build(episodes: list[FrameEpisode], frame_stack: int, horizon: int, meta: dict[str, Any]) -> FrameDemonstrations:
    """The demonstration arrays of ``episodes``: transition t pairs s_t with s_{t+horizon}, every
    ``horizon``-th step kept (as :func:`icil.data.demos.transitions`)."""
    from icil.data.demos import transitions

    frames, first, index, target, actions, env_ids, episode_ids = [], [], [], [], [], [], []
    offset = 0
    for e, episode in enumerate(episodes):
        starts, targets = transitions(episode.frames, horizon)
        first.append(offset)
        frames.append(episode.frames)
        index.append(offset + starts)
        target.append(offset + targets)
        actions.append(episode.actions[starts])
        env_ids.append(np.full(len(starts), episode.env))
        episode_ids.append(np.full(len(starts), e))
        offset += len(episode.frames)
    def cat(parts: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(parts).astype(np.int64)

    return FrameDemonstrations(
        frames=np.concatenate(frames).astype(np.uint8), frame_index=cat(index), next_frame_index=cat(target),
        actions=cat(actions), env_ids=cat(env_ids), episode_ids=cat(episode_ids),
        episode_env=np.array([ep.env for ep in episodes], np.int64),
        episode_rank=np.array([ep.rank for ep in episodes], np.int64),
        episode_returns=np.array([ep.score for ep in episodes], np.float64),
        episode_lengths=np.array([len(ep.actions) for ep in episodes], np.int64),
        episode_first_frame=np.array(first, np.int64), meta={**meta, "frame_stack": frame_stack})


def frame_bytes(n_frames: int, screen: int) -> int:
    """Memory of ``n_frames`` stored frames of ``screen`` x ``screen`` bytes."""
    return n_frames * screen * screen


def check_memory(episodes: int, max_steps: int, screen: int, bound_gb: float, key: str) -> int:
    """The worst-case bytes of a demonstration pool (``episodes`` of up to ``max_steps`` steps, one
    frame per step and one per episode); raises ConfigError naming ``key`` above ``bound_gb``."""
    worst = frame_bytes(episodes * (max_steps + 1), screen)
    if worst > bound_gb * 2**30:
        raise ConfigError(f"params.yaml key '{key}': {episodes} episodes of up to {max_steps} steps take up to "
                          f"{worst / 2**30:.1f} GiB of frames, over the bound of {bound_gb} GiB")
    return worst


def save(demos: FrameDemonstrations, path: Path) -> None:
    """Write ``demos`` to ``path`` atomically (temp file in the same folder, then rename)."""
    write_archive(path, {**demos.meta, "format_version": FRAME_FORMAT_VERSION, "kind": "frames"},
                  {k: getattr(demos, k) for k in ARRAYS})


def load(path: Path) -> FrameDemonstrations:
    """Read and check a frame demonstration file; any problem raises DemoFormatError naming it."""
    return checked(path, *read_archive(path))


def checked(path: Path, contents: dict[str, np.ndarray], meta: dict[str, Any]) -> FrameDemonstrations:
    """The frame demonstrations read from ``path`` once their format and arrays pass the checks."""
    if meta.get("format_version") != FRAME_FORMAT_VERSION or meta.get("kind") != "frames":
        raise DemoFormatError(f"demonstration file {path} is not a frame demonstration file of version "
                              f"{FRAME_FORMAT_VERSION} (meta: version {meta.get('format_version')}, "
                              f"kind {meta.get('kind')}); re-run the demos stage")
    check_arrays(path, contents, ARRAYS, (PER_TRANSITION, PER_EPISODE))
    n_frames = len(contents["frames"])
    for name in ("frame_index", "next_frame_index", "episode_first_frame"):
        if contents[name].size and (contents[name].min() < 0 or contents[name].max() >= n_frames):
            raise DemoFormatError(f"demonstration file {path}: {name} points outside the {n_frames} frames")
    return FrameDemonstrations(meta=meta, **contents)


def collect(gym_id: str, config: AtariConfig, expert_act: Callable[[np.ndarray], np.ndarray], episodes_per_env: int,
            seed: int, horizon: int, pool_size: int, meta: dict[str, Any]) -> FrameDemonstrations:
    """Expert episodes in every training environment (one per ``config.train_angles``): the expert acts
    on its unrotated stacked frames [n, k, H, W], the imitators' rotated frames are recorded, up to
    ``pool_size`` episodes played side by side."""
    from icil.envs.atari import AtariPoolEnv
    from icil.seeding import episode_seeds

    episodes: list[FrameEpisode] = []
    for e, angle in enumerate(config.train_angles):
        seeds = episode_seeds(seed, gym_id, "demos", e, count=episodes_per_env)
        for start in range(0, episodes_per_env, pool_size):
            chunk = seeds[start:start + pool_size]
            env = AtariPoolEnv(gym_id, config, angle, len(chunk))
            try:
                states = env.reset(chunk)
                frames = [[frame] for frame in env.shown()[:, -1]]
                actions: list[list[int]] = [[] for _ in chunk]
                scores, active = np.zeros(len(chunk)), np.ones(len(chunk), dtype=bool)
                while active.any():
                    act = np.zeros(len(chunk), dtype=np.int64)
                    act[active] = expert_act(states[active])
                    states, rewards, terminated, truncated = env.step(act)
                    shown = env.shown()[:, -1]
                    for i in np.flatnonzero(active):
                        frames[i].append(shown[i])
                        actions[i].append(int(act[i]))
                    scores += rewards
                    active &= ~(terminated | truncated)
            finally:
                env.close()
            episodes += [FrameEpisode(np.stack(frames[i]), np.array(actions[i], np.int64), e, start + i, float(scores[i]))
                         for i in range(len(chunk))]
    return build(episodes, config.frame_stack, horizon,
                 {**meta, "gym_id": gym_id, "train_angles": list(config.train_angles), "rotate": config.rotate})
