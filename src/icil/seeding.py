"""Deterministic seeds for every random choice of the pipeline, derived from the root seed.

A seed depends only on *what* it is for (task, repetition, n_traj, purpose), never on which other
members or methods run beside it, so members are comparable and independent of their batch.
"""

from __future__ import annotations

import zlib

import numpy as np


def _word(text: str) -> int:
    return zlib.crc32(text.encode())


def derive_seed(root: int, *parts: int | str) -> int:
    """A 63-bit seed from the root seed and a path of ints / strings."""
    entropy = [int(root)] + [p if isinstance(p, int) else _word(p) for p in parts]
    return int(np.random.SeedSequence(entropy).generate_state(2, dtype=np.uint64)[0] >> np.uint64(1))


def member_seed(root: int, env: str, n_traj: int, repetition: int) -> int:
    """The seed of one trained member (initialisation, minibatches, method noise)."""
    return derive_seed(root, "member", env, n_traj, repetition)


def held_out_env_seed(root: int, env: str, repetition: int) -> int:
    """The seed of repetition r's test environment: shared by every method and n_traj."""
    return derive_seed(root, "test-env", env, repetition)


def episode_seeds(root: int, *parts: int | str, count: int) -> np.ndarray:
    """``count`` distinct episode reset seeds (int64 [count]) for one purpose."""
    rng = np.random.default_rng(derive_seed(root, "episodes", *parts))
    return rng.choice(2**31 - 1, size=count, replace=False).astype(np.int64)
