"""Numpy-batched Acrobot-v1, bit-identical to gymnasium 1.4.0's ``AcrobotEnv`` + TimeLimit(500).

Physics state is ``[theta1, theta2, dtheta1, dtheta2]``: float32 values right after reset
(gymnasium casts the sampled state to float32), float64 after every RK4 step. Observations
are ``[cos t1, sin t1, cos t2, sin t2, dt1, dt2]`` rounded to float32, returned as float64.
"""

from math import pi

import numpy as np

from icil.envs.batch_env import NumpyBatchEnv

DT = 0.2
LINK_LENGTH_1 = 1.0
LINK_MASS_1 = 1.0
LINK_MASS_2 = 1.0
LINK_COM_POS_1 = 0.5
LINK_COM_POS_2 = 0.5
LINK_MOI = 1.0
MAX_VEL_1 = 4 * pi
MAX_VEL_2 = 9 * pi
GRAVITY = 9.8


def _dsdt(y: np.ndarray, a: np.ndarray) -> np.ndarray:
    """y [k, 4], torque a [k] -> dy/dt [k, 4] ("book" dynamics, same operation order as gymnasium).

    gymnasium squares numpy float64 *scalars* with ``**``, which calls libm ``pow`` and can differ
    from ``x * x`` by one ulp; ``np.float_power(x, 2)`` reproduces it, ``x**2`` on arrays does not.
    """
    m1, m2, l1 = LINK_MASS_1, LINK_MASS_2, LINK_LENGTH_1
    lc1, lc2, I1, I2, g = LINK_COM_POS_1, LINK_COM_POS_2, LINK_MOI, LINK_MOI, GRAVITY
    theta1, theta2, dtheta1, dtheta2 = y.T
    cos2, sin2 = np.cos(theta2), np.sin(theta2)
    d1 = m1 * lc1**2 + m2 * (l1**2 + lc2**2 + 2 * l1 * lc2 * cos2) + I1 + I2
    d2 = m2 * (lc2**2 + l1 * lc2 * cos2) + I2
    phi2 = m2 * lc2 * g * np.cos(theta1 + theta2 - pi / 2.0)
    phi1 = (
        -m2 * l1 * lc2 * np.float_power(dtheta2, 2) * sin2
        - 2 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin2
        + (m1 * lc1 + m2 * l1) * g * np.cos(theta1 - pi / 2)
        + phi2
    )
    ddtheta2 = (a + d2 / d1 * phi1 - m2 * l1 * lc2 * np.float_power(dtheta1, 2) * sin2 - phi2) / (
        m2 * lc2**2 + I2 - np.float_power(d2, 2) / d1
    )
    ddtheta1 = -(d2 * ddtheta2 + phi1) / d1
    return np.stack((dtheta1, dtheta2, ddtheta1, ddtheta2), axis=1)


def _rk4_step(y0: np.ndarray, a: np.ndarray) -> np.ndarray:
    """One RK4 step of length DT: y0 [k, 4] float64, torque a [k] -> y [k, 4]."""
    dt = DT
    dt2 = dt / 2.0
    k1 = _dsdt(y0, a)
    k2 = _dsdt(y0 + dt2 * k1, a)
    k3 = _dsdt(y0 + dt2 * k2, a)
    k4 = _dsdt(y0 + dt * k3, a)
    return y0 + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _wrap(x: np.ndarray, m: float, M: float) -> np.ndarray:
    """x [k] -> x wrapped into [m, M] by whole periods, as gymnasium's scalar ``wrap``."""
    diff = M - m
    while (above := x > M).any():
        x = np.where(above, x - diff, x)
    while (below := x < m).any():
        x = np.where(below, x + diff, x)
    return x


class BatchAcrobot(NumpyBatchEnv):
    """``n`` Acrobot-v1 slots advanced by one vectorised RK4 step."""

    state_dim = 6
    n_actions = 3
    max_steps = 500

    def _sample_initial(self, rng: np.random.Generator) -> np.ndarray:
        """[4] float32, uniform in (-0.1, 0.1) then cast to float32 like gymnasium."""
        return rng.uniform(low=-0.1, high=0.1, size=(4,)).astype(np.float32)

    def _advance(self, phys: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """phys [k, 4], actions [k] in {0, 1, 2} -> (phys [k, 4], rewards [k], terminated [k])."""
        torque = np.asarray(actions, dtype=np.float64) - 1.0
        ns = _rk4_step(phys, torque)
        ns[:, 0] = _wrap(ns[:, 0], -pi, pi)
        ns[:, 1] = _wrap(ns[:, 1], -pi, pi)
        ns[:, 2] = np.clip(ns[:, 2], -MAX_VEL_1, MAX_VEL_1)
        ns[:, 3] = np.clip(ns[:, 3], -MAX_VEL_2, MAX_VEL_2)
        terminated = -np.cos(ns[:, 0]) - np.cos(ns[:, 1] + ns[:, 0]) > 1.0
        return ns, np.where(terminated, 0.0, -1.0), terminated

    def _observe(self, phys: np.ndarray) -> np.ndarray:
        """phys [k, 4] -> [k, 6] float64 holding the float32 observation (trig in phys's dtype)."""
        t1, t2, dt1, dt2 = phys.T
        ob = np.stack((np.cos(t1), np.sin(t1), np.cos(t2), np.sin(t2), dt1, dt2), axis=1)
        return ob.astype(np.float32).astype(np.float64)

    def _initial_observation(self, phys: np.ndarray) -> np.ndarray:
        """phys [n, 4] -> [n, 6]; gymnasium's reset state is float32, so its trig runs in float32."""
        return self._observe(phys.astype(np.float32))
