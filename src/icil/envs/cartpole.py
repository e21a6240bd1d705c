"""Numpy-batched CartPole-v1, bit-identical to gymnasium 1.4.0's ``CartPoleEnv`` + TimeLimit(500).

Physics state is float64 ``[x, x_dot, theta, theta_dot]`` (as in gymnasium); observations
are that state rounded to float32, returned as float64.
"""

import math

import numpy as np

from icil.envs.batch_env import NumpyBatchEnv

GRAVITY = 9.8
MASSCART = 1.0
MASSPOLE = 0.1
TOTAL_MASS = MASSPOLE + MASSCART
LENGTH = 0.5  # half the pole's length
POLEMASS_LENGTH = MASSPOLE * LENGTH
FORCE_MAG = 10.0
TAU = 0.02
THETA_THRESHOLD = 12 * 2 * math.pi / 360
X_THRESHOLD = 2.4


class BatchCartPole(NumpyBatchEnv):
    """``n`` CartPole-v1 slots advanced by one vectorised Euler step."""

    state_dim = 4
    n_actions = 2
    max_steps = 500

    def _sample_initial(self, rng: np.random.Generator) -> np.ndarray:
        """[4] float64, uniform in (-0.05, 0.05)."""
        return rng.uniform(low=-0.05, high=0.05, size=(4,))

    def _advance(self, phys: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """phys [k, 4], actions [k] -> (phys [k, 4], rewards [k], terminated [k])."""
        x, x_dot, theta, theta_dot = phys.T
        force = np.where(actions == 1, FORCE_MAG, -FORCE_MAG)
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + POLEMASS_LENGTH * np.square(theta_dot) * sintheta) / TOTAL_MASS
        thetaacc = (GRAVITY * sintheta - costheta * temp) / (
            LENGTH * (4.0 / 3.0 - MASSPOLE * np.square(costheta) / TOTAL_MASS)
        )
        xacc = temp - POLEMASS_LENGTH * thetaacc * costheta / TOTAL_MASS
        x = x + TAU * x_dot
        x_dot = x_dot + TAU * xacc
        theta = theta + TAU * theta_dot
        theta_dot = theta_dot + TAU * thetaacc
        terminated = (
            (x < -X_THRESHOLD) | (x > X_THRESHOLD) | (theta < -THETA_THRESHOLD) | (theta > THETA_THRESHOLD)
        )
        return np.stack((x, x_dot, theta, theta_dot), axis=1), np.ones(len(phys)), terminated

    def _observe(self, phys: np.ndarray) -> np.ndarray:
        """phys [k, 4] -> [k, 4] float64 holding the float32 observation."""
        return phys.astype(np.float32).astype(np.float64)
