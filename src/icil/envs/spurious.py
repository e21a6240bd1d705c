"""Appendix E.1: observations with spurious noise variables.

The observation is the raw state followed by ``n_noise`` variables; variable j is
``W[j mod k, j] * s[-k + (j mod k)]`` with k = ``source_dims``, i.e. ``noise = s[-k:] @ W`` for a
[k, n_noise] factor matrix W. Training environment e uses W filled with its factor (1x, 2x); a
test environment uses factors drawn from U(low, high) (or, as in the released code, a random
orthogonal matrix).
"""

from __future__ import annotations

import numpy as np

from icil.config import SpuriousConfig

TEST_ENV_INDEX_OFFSET = 1
"""The released code indexes its test environment 3 after training environments 0 and 1."""


def factor_matrix(factors: np.ndarray, source_dims: int) -> np.ndarray:
    """Factors [n_noise] -> W [source_dims, n_noise] with W[j mod k, j] = factors[j]."""
    n_noise = len(factors)
    w = np.zeros((source_dims, n_noise))
    w[np.arange(n_noise) % source_dims, np.arange(n_noise)] = factors
    return w


def train_matrix(spec: SpuriousConfig, env_index: int) -> np.ndarray:
    """W [source_dims, n_noise] of training environment ``env_index``."""
    factor = spec.train_factors[env_index]
    return factor_matrix(np.full(spec.n_noise, factor), spec.source_dims)


def test_matrix(spec: SpuriousConfig, seed: int) -> np.ndarray:
    """W [source_dims, n_noise] of a test environment, drawn from its own seed."""
    rng = np.random.default_rng(seed)
    if spec.orthogonal_test_matrix:
        # Released code: eigenvectors of a random symmetric positive-definite matrix, tiled if wider.
        a = rng.uniform(0.0, 1.0, size=(spec.source_dims, spec.source_dims))
        _, vecs = np.linalg.eigh((a + a.T) / 2 + 3 * np.eye(spec.source_dims))
        cols = np.arange(spec.n_noise) % spec.source_dims
        return vecs[:, cols]
    factors = rng.uniform(spec.test_factor_low, spec.test_factor_high, size=spec.n_noise)
    return factor_matrix(factors, spec.source_dims)


def env_index_value(spec: SpuriousConfig, env_index: int | None) -> float:
    """The index feature of a training environment, or of the test environment (None)."""
    if env_index is None:
        return float(len(spec.train_factors) + TEST_ENV_INDEX_OFFSET)
    return float(env_index)


def obs_dim(state_dim: int, spec: SpuriousConfig) -> int:
    return state_dim + spec.n_noise + int(spec.env_index_feature)


def observe(states: np.ndarray, w: np.ndarray, index_value: float | np.ndarray, spec: SpuriousConfig,
            rng: np.random.Generator | None) -> np.ndarray:
    """Raw states [..., S] and W [k, n_noise] (or batched [M, k, n_noise] with states [M, n, S])
    -> float32 observations [..., S + n_noise (+1)]. ``index_value`` broadcasts against [..., 1].

    The released code's N(0, std^2) noise is added to the copied state variables only.
    """
    k = spec.source_dims
    if k > states.shape[-1]:
        raise ValueError(f"spurious.source_dims={k} exceeds the state dimension {states.shape[-1]}")
    source = states[..., -k:]
    noise = np.matmul(source, w)
    shown = states
    if spec.state_noise_std > 0:
        if rng is None:
            raise ValueError("state noise needs a random generator")
        shown = states.copy()
        shown[..., -k:] += rng.normal(0.0, spec.state_noise_std, size=source.shape)
    parts = [shown, noise]
    if spec.env_index_feature:
        parts.append(np.broadcast_to(np.asarray(index_value, np.float64), (*states.shape[:-1], 1)))
    return np.concatenate(parts, axis=-1).astype(np.float32)
