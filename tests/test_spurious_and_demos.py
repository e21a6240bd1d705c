"""Spurious observations (appendix E.1), test factors, and the demonstration format."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from icil.config import SpuriousConfig
from icil.data import demos as demo_io
from icil.data.collect import collect_demonstrations
from icil.envs import spurious
from icil.seeding import held_out_env_seed, member_seed


def test_noise_variables_are_factors_times_the_last_state_variables() -> None:
    spec = SpuriousConfig(n_noise=6)
    states = np.arange(8, dtype=np.float64).reshape(2, 4)  # CartPole-shaped
    obs = spurious.observe(states, spurious.train_matrix(spec, 1), 1.0, spec, None)
    assert obs.shape == (2, 4 + 6) and obs.dtype == np.float32
    np.testing.assert_array_equal(obs[:, :4], states)
    np.testing.assert_array_equal(obs[:, 4:7], 2.0 * states[:, 1:])   # 2x factor, last 3 variables
    np.testing.assert_array_equal(obs[:, 7:10], 2.0 * states[:, 1:])  # variables 4-6 cycle over them again


def test_test_factors_depend_only_on_env_and_repetition() -> None:
    spec = SpuriousConfig()
    a = spurious.test_matrix(spec, held_out_env_seed(0, "cartpole", 3))
    b = spurious.test_matrix(spec, held_out_env_seed(0, "cartpole", 3))
    c = spurious.test_matrix(spec, held_out_env_seed(0, "cartpole", 4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    factors = a[np.arange(3) % 3, np.arange(3)]
    assert np.all((factors >= -1) & (factors <= 1)) and np.count_nonzero(a) == 3


def test_member_seeds_are_distinct_and_stable() -> None:
    seeds = {member_seed(0, "cartpole", n, r) for n in (1, 5, 10, 15, 20) for r in range(10)}
    assert len(seeds) == 50 and member_seed(0, "cartpole", 5, 2) == member_seed(0, "cartpole", 5, 2)


def test_released_code_options() -> None:
    spec = SpuriousConfig(orthogonal_test_matrix=True, env_index_feature=True, state_noise_std=0.001)
    w = spurious.test_matrix(spec, 7)
    np.testing.assert_allclose(w.T @ w, np.eye(3), atol=1e-12)
    states = np.ones((5, 4))
    obs = spurious.observe(states, w, spurious.env_index_value(spec, None), spec, np.random.default_rng(0))
    assert obs.shape == (5, 4 + 3 + 1)
    assert np.all(obs[:, -1] == 3.0)  # the released code's test index
    assert np.all(obs[:, 0] == 1.0) and not np.all(obs[:, 1:4] == 1.0)  # noise only on the copied variables


def expert_balance(states: np.ndarray) -> np.ndarray:
    return (states[:, 2] + 0.5 * states[:, 3] > 0).astype(np.int64)


def test_collect_and_round_trip(tmp_path: Path) -> None:
    spec = SpuriousConfig()
    demos = collect_demonstrations("cartpole", "CartPole-v1", expert_balance, spec, per_env=3, root_seed=0)
    assert demos.episodes_per_env().tolist() == [3, 3]
    assert np.all(demos.episode_returns == 500.0)  # the controller balances for the whole episode
    assert demos.observations.shape == (6 * 500, 7) and demos.next_observations.shape == (6 * 500, 7)
    np.testing.assert_array_equal(demos.actions, expert_balance(demos.states.astype(np.float64)))
    env1 = demos.env_ids == 1
    np.testing.assert_allclose(demos.observations[env1, 4:], 2 * demos.states[env1, 1:], rtol=1e-6)
    path = tmp_path / "d.npz"
    demo_io.save(demos, path)
    back = demo_io.load(path)
    for name in demo_io.ARRAYS:
        np.testing.assert_array_equal(getattr(back, name), getattr(demos, name))
    assert back.meta["format_version"] == demo_io.FORMAT_VERSION
    assert not list(tmp_path.glob(".*.tmp"))


def test_released_next_state_horizon(tmp_path: Path) -> None:
    spec = SpuriousConfig(next_state_horizon=5)
    demos = collect_demonstrations("cartpole", "CartPole-v1", expert_balance, spec, per_env=1, root_seed=0)
    assert len(demos.actions) == 2 * 100  # every 5th step of two 500-step episodes
    first = demos.episode_ids == 0
    np.testing.assert_array_equal(demos.next_observations[first][:-1], demos.observations[first][1:])


def test_bad_demonstration_files_name_themselves(tmp_path: Path, cartpole_demos: Path) -> None:
    with pytest.raises(demo_io.DemoFormatError, match="nowhere.npz"):
        demo_io.load(tmp_path / "nowhere.npz")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(cartpole_demos.read_bytes()[:200])
    with pytest.raises(demo_io.DemoFormatError, match="corrupt.npz"):
        demo_io.load(corrupt)
    with np.load(cartpole_demos) as archive:
        arrays = {k: archive[k] for k in archive.files}
    meta = json.loads(str(arrays["meta"]))
    old = tmp_path / "old.npz"
    np.savez(old, **{**arrays, "meta": np.array(json.dumps({**meta, "format_version": 0}))})
    with pytest.raises(demo_io.DemoFormatError, match="format version 0"):
        demo_io.load(old)
    short = tmp_path / "short.npz"
    np.savez(short, **{k: v for k, v in arrays.items() if k != "actions"})
    with pytest.raises(demo_io.DemoFormatError, match="actions"):
        demo_io.load(short)
    demos = demo_io.load(cartpole_demos)
    with pytest.raises(demo_io.DemoFormatError, match="ranks"):
        demos.select(0, range(0, 99))
