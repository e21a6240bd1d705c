"""Atari tasks (BeamRider, appendix E.1): SB3's Atari preprocessing, with two views of every step.

The environment steps the emulator as SB3's ``AtariWrapper`` does (no-op starts, ``frame_skip``
frames per action with the last two max-pooled, FIRE on reset where the game has it, and the serve
of each new life that its episodic-life wrapper makes, ``life_restart``; no episodic life and no
reward clipping, so an episode is a whole game and its return the game score), with ALE's sticky
actions (``sticky_actions``, drawn from the episode's seed; with the no-op start alone a greedy
expert's games are nearly all the same) and
returns the frame an imitator sees, rotated by the environment's angle, while ``info["expert_obs"]``
holds the unrotated frame the expert acts on. Both are [screen, screen] uint8, grey, made by SB3's
``WarpFrame`` (the expert's training preprocessing); stacking ``frame_stack`` of them is the
caller's (the demonstrations store one frame per step).

``rotate: preprocessed`` turns the grey frame; ``rotate: raw`` turns the RGB frame before it is
preprocessed. The corners a rotation uncovers take the grey level ``fill``.

:class:`AtariPoolEnv` runs ``n`` such environments as a :class:`~icil.envs.batch_env.BatchEnv`
whose states are the expert's stacked frames [n, k, H, W] uint8; :meth:`AtariPoolEnv.shown` gives
the imitators' stacked (rotated) frames of the same steps.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from icil.config import AtariConfig
from icil.envs.batch_env import StepResult


def rotate_frame(frame: np.ndarray, degrees: float, fill: int) -> np.ndarray:
    """``frame`` [H, W] or [H, W, C] uint8 turned by ``degrees`` about its centre (positive = to the
    left, counter-clockwise), bilinear, uncovered pixels ``fill``; the same shape and dtype."""
    import cv2

    if degrees == 0.0:
        return frame.copy()
    h, w = frame.shape[:2]
    matrix = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), degrees, 1.0)
    border = (fill,) * (frame.shape[2] if frame.ndim == 3 else 1)
    return cv2.warpAffine(frame, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=border)


def require_ale() -> None:
    """Register the ALE environments; a missing ale-py stops with the package to install."""
    try:
        import ale_py
    except ImportError:
        raise RuntimeError("Atari tasks need the package ale-py (pinned in constraints.txt: "
                           "pip install -c constraints.txt ale-py opencv-python-headless)") from None
    gym.register_envs(ale_py)


class ServeAfterLifeLoss(gym.Wrapper):
    """After a life is lost and the game goes on, step NOOP, FIRE and UP, as SB3's ``EpisodicLifeEnv``
    and ``FireResetEnv`` do at each life of an expert's training (and of the zoo's evaluation): games
    like BeamRider wait for a new press of FIRE to serve the next life, which a policy trained under
    those wrappers never learnt to make (holding FIRE does not serve). Those steps' rewards are kept."""

    SERVE = (0, 1, 2)
    """NOOP, FIRE, UP: EpisodicLifeEnv's no-op step, then FireResetEnv's two steps."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._lives = 0

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(**kwargs)
        self._lives = self.env.unwrapped.ale.lives()
        return obs, info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = self.env.unwrapped.ale.lives()
        if 0 < lives < self._lives and not (terminated or truncated):
            for serve in self.SERVE:
                obs, more, terminated, truncated, info = self.env.step(serve)
                reward += more
                if terminated or truncated:
                    break
        self._lives = lives
        return obs, reward, terminated, truncated, info


class RotatedViews(gym.Wrapper):
    """Preprocessed frames of a max-pooled, frame-skipped Atari env: the imitator's view rotated by
    ``degrees`` as the observation, the expert's unrotated view in ``info["expert_obs"]``."""

    def __init__(self, env: gym.Env, config: AtariConfig, degrees: float) -> None:
        from stable_baselines3.common.atari_wrappers import WarpFrame

        super().__init__(env)
        self.config, self.degrees = config, float(degrees)
        self._warp = WarpFrame(env, config.screen_size, config.screen_size)
        size = config.screen_size
        self.observation_space = gym.spaces.Box(0, 255, (size, size), np.uint8)

    def _views(self, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        expert = self._warp.observation(raw)[:, :, 0]
        if cfg.rotate == "raw":
            shown = self._warp.observation(rotate_frame(raw, self.degrees, cfg.fill))[:, :, 0]
        else:
            shown = rotate_frame(expert, self.degrees, cfg.fill)
        return shown, expert

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        raw, info = self.env.reset(**kwargs)
        shown, info["expert_obs"] = self._views(raw)
        return shown, info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        raw, reward, terminated, truncated, info = self.env.step(action)
        shown, info["expert_obs"] = self._views(raw)
        return shown, reward, terminated, truncated, info


def make_atari_env(gym_id: str, config: AtariConfig, degrees: float) -> gym.Env:
    """One environment of an Atari task whose frames are turned by ``degrees`` (see the module)."""
    from stable_baselines3.common.atari_wrappers import FireResetEnv, MaxAndSkipEnv, NoopResetEnv

    require_ale()
    env = gym.make(gym_id, repeat_action_probability=config.sticky_actions)
    if config.noop_max > 0:
        env = NoopResetEnv(env, noop_max=config.noop_max)
    if config.frame_skip > 1:
        env = MaxAndSkipEnv(env, skip=config.frame_skip)
    if "FIRE" in env.unwrapped.get_action_meanings():
        env = FireResetEnv(env)
        if config.life_restart == "serve":
            env = ServeAfterLifeLoss(env)
    return RotatedViews(env, config, degrees)


class AtariPoolEnv:
    """``n`` single-episode slots of one Atari environment (frames turned by ``degrees``), stepped in a
    Python loop on the active slots; frozen slots keep their frames and flags (the BatchEnv rules)."""

    def __init__(self, gym_id: str, config: AtariConfig, degrees: float, n: int) -> None:
        self.n, self.config = n, config
        self._envs = [gym.wrappers.TimeLimit(make_atari_env(gym_id, config, degrees), config.max_episode_steps)
                      for _ in range(n)]
        self.n_actions = int(self._envs[0].action_space.n)
        self.max_steps = config.max_episode_steps
        k, size = config.frame_stack, config.screen_size
        self.frame_shape = (k, size, size)
        self._expert = np.zeros((n, k, size, size), np.uint8)
        self._shown = np.zeros((n, k, size, size), np.uint8)
        self._terminated = np.zeros(n, dtype=bool)
        self._truncated = np.zeros(n, dtype=bool)

    def _push(self, i: int, shown: np.ndarray, expert: np.ndarray, fresh: bool) -> None:
        """Append slot ``i``'s newest frames to its stacks (a fresh episode fills the stack with them)."""
        for stack, frame in ((self._shown, shown), (self._expert, expert)):
            if fresh:
                stack[i] = frame
            else:
                stack[i, :-1] = stack[i, 1:]
                stack[i, -1] = frame

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """seeds int64 [n] -> the expert's stacked frames uint8 [n, k, H, W]."""
        seeds = np.asarray(seeds, dtype=np.int64)
        if seeds.shape != (self.n,):
            raise ValueError(f"expected {self.n} seeds, got shape {seeds.shape}")
        for i, (env, seed) in enumerate(zip(self._envs, seeds)):
            env.action_space.seed(int(seed))
            shown, info = env.reset(seed=int(seed))
            self._push(i, shown, info["expert_obs"], fresh=True)
        self._terminated[:] = False
        self._truncated[:] = False
        return self._expert.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        """actions int64 [n] -> (expert frames [n, k, H, W], rewards [n], terminated [n], truncated [n])."""
        rewards = np.zeros(self.n)
        for i in np.flatnonzero(~(self._terminated | self._truncated)):
            shown, reward, terminated, truncated, info = self._envs[i].step(int(actions[i]))
            self._push(i, shown, info["expert_obs"], fresh=False)
            rewards[i] = reward
            self._terminated[i] = terminated
            self._truncated[i] = truncated
        return self._expert.copy(), rewards, self._terminated.copy(), self._truncated.copy()

    def shown(self) -> np.ndarray:
        """The imitators' stacked (rotated) frames of the current step, uint8 [n, k, H, W]."""
        return self._shown.copy()

    def close(self) -> None:
        for env in self._envs:
            env.close()
