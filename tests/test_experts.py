"""Tests for icil.experts with real SB3 training on tiny budgets."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import Payload, crafted_zip
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from icil.experts import (
    MODEL_FILE,
    VECNORMALIZE_FILE,
    ExpertPolicy,
    ExpertTrainResult,
    build_kwargs,
    train_expert,
)

torch.set_num_threads(1)

PPO_TINY = {"n_steps": 64, "batch_size": 64, "n_epochs": 2, "learning_rate": "lin_1e-3", "clip_range": "lin_0.2",
            "policy_kwargs": {"net_arch": [32, 32]}}


def _train(out_dir: Path, env_id: str = "CartPole-v1", algo: str = "ppo", hyperparams: dict | None = None,
           max_timesteps: int = 1024, target_return: float = 1e9, eval_every: int = 512, seed: int = 0,
           normalize_obs: bool = False) -> ExpertTrainResult:
    return train_expert(env_id, algo, PPO_TINY if hyperparams is None else hyperparams, max_timesteps,
                        target_return, eval_every, eval_episodes=2, seed=seed, n_envs=4,
                        normalize_obs=normalize_obs, out_dir=out_dir, progress=False)


def _states(env_id: str, n: int, seed: int = 123) -> np.ndarray:
    """Raw states [n, S] visited by a random policy."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    return np.asarray(out, dtype=np.float32)


@pytest.fixture(scope="module")
def cartpole_ppo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, ExpertTrainResult]:
    out = tmp_path_factory.mktemp("ppo_cartpole")
    return out, _train(out)


def test_ppo_cartpole_train_and_act(cartpole_ppo: tuple[Path, ExpertTrainResult]) -> None:
    out, result = cartpole_ppo
    assert sorted(p.name for p in out.iterdir()) == [MODEL_FILE]  # no temp files, no vecnormalize
    assert result.timesteps >= 1024 and not result.reached_target
    assert [t for t, _, _ in result.eval_history] == [512, 1024]
    best = max(result.eval_history, key=lambda h: h[1])
    assert result.best_eval_mean == best[1] and result.kept_timesteps == best[0]
    assert result.wall_seconds > 0

    expert = ExpertPolicy.load(out / MODEL_FILE)
    states = _states("CartPole-v1", 300)
    actions = expert.act(states)
    assert actions.dtype == np.int64 and actions.shape == (300,)
    model = PPO.load(out / MODEL_FILE, device="cpu")
    expected = [int(model.predict(s, deterministic=True)[0]) for s in states]
    np.testing.assert_array_equal(actions, expected)


def test_acrobot_normalize_obs_applied(tmp_path: Path) -> None:
    result = _train(tmp_path, env_id="Acrobot-v1", max_timesteps=768, eval_every=768, normalize_obs=True)
    assert result.timesteps == 768
    assert {p.name for p in tmp_path.iterdir()} == {MODEL_FILE, VECNORMALIZE_FILE}

    expert = ExpertPolicy.load(tmp_path / MODEL_FILE, tmp_path / VECNORMALIZE_FILE)
    states = _states("Acrobot-v1", 300)
    actions = expert.act(states)
    vecnorm = VecNormalize.load(str(tmp_path / VECNORMALIZE_FILE), DummyVecEnv([lambda: gym.make("Acrobot-v1")]))
    assert vecnorm.obs_rms.count > 1  # statistics were actually collected
    model = PPO.load(tmp_path / MODEL_FILE, device="cpu")
    expected = [int(model.predict(vecnorm.normalize_obs(s), deterministic=True)[0]) for s in states]
    np.testing.assert_array_equal(actions, expected)
    raw = [int(model.predict(s, deterministic=True)[0]) for s in states]
    assert not np.array_equal(raw, expected)  # the normalisation matters for this check to mean anything


def test_dqn_cartpole_trains_and_loads(tmp_path: Path) -> None:
    hyper = {"learning_starts": 100, "buffer_size": 2000, "train_freq": 16, "gradient_steps": 4,
             "target_update_interval": 50, "policy_kwargs": {"net_arch": [32, 32]}}
    result = _train(tmp_path, algo="dqn", hyperparams=hyper, max_timesteps=800, eval_every=400)
    assert 800 <= result.timesteps <= 800 + 16 * 4  # DQN finishes its train_freq rollout
    actions = ExpertPolicy.load(tmp_path / MODEL_FILE).act(_states("CartPole-v1", 50))
    assert actions.dtype == np.int64 and actions.shape == (50,) and set(actions) <= {0, 1}


def test_early_stop_at_first_evaluation(tmp_path: Path) -> None:
    result = _train(tmp_path, max_timesteps=100_000, target_return=-1e9, eval_every=256)
    assert result.reached_target
    assert result.timesteps == 256 and result.kept_timesteps == 256
    assert len(result.eval_history) == 1 and result.eval_history[0][0] == 256


def test_bad_hyperparameters_name_the_key(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bogus_key"):
        _train(tmp_path, hyperparams={"n_steps": 64, "bogus_key": 1})
    with pytest.raises(ValueError, match="'seed' is set by train_expert"):
        build_kwargs("ppo", {"seed": 3})
    with pytest.raises(ValueError, match="learning_rate"):
        build_kwargs("ppo", {"learning_rate": "lin_fast"})
    with pytest.raises(ValueError, match="a2c"):
        build_kwargs("a2c", {})
    assert build_kwargs("ppo", {"clip_range": "lin_0.2"})["clip_range"](0.5) == pytest.approx(0.1)


def test_load_errors_name_the_file(tmp_path: Path, cartpole_ppo: tuple[Path, ExpertTrainResult]) -> None:
    missing = tmp_path / "nope" / MODEL_FILE
    with pytest.raises(FileNotFoundError, match=str(missing)):
        ExpertPolicy.load(missing)
    corrupt = tmp_path / "corrupt.zip"
    corrupt.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match=str(corrupt)):
        ExpertPolicy.load(corrupt)
    model_path = cartpole_ppo[0] / MODEL_FILE
    with pytest.raises(FileNotFoundError, match="missing.pkl"):
        ExpertPolicy.load(model_path, tmp_path / "missing.pkl")
    bad_pkl = tmp_path / "bad.pkl"
    bad_pkl.write_bytes(b"garbage")
    with pytest.raises(ValueError, match=str(bad_pkl)):
        ExpertPolicy.load(model_path, bad_pkl)
    sac_path = tmp_path / "sac.zip"
    SAC("MlpPolicy", "Pendulum-v1", device="cpu").save(sac_path)
    with pytest.raises(ValueError, match="neither a DQN nor a PPO"):
        ExpertPolicy.load(sac_path)
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        ExpertPolicy.load(model_path).act(np.zeros((3, 6)))


def test_same_seed_same_actions(tmp_path: Path, cartpole_ppo: tuple[Path, ExpertTrainResult]) -> None:
    result = _train(tmp_path)
    assert result.eval_history == cartpole_ppo[1].eval_history
    states = _states("CartPole-v1", 500, seed=7)
    first = ExpertPolicy.load(cartpole_ppo[0] / MODEL_FILE).act(states)
    np.testing.assert_array_equal(ExpertPolicy.load(tmp_path / MODEL_FILE).act(states), first)


def test_failed_save_leaves_no_model(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def half_write(self: PPO, path: Path, **kwargs) -> None:
        Path(path).write_bytes(b"PK half")
        raise KeyboardInterrupt

    (tmp_path / MODEL_FILE).write_bytes(b"stale model from an earlier run")
    monkeypatch.setattr(PPO, "save", half_write)
    with pytest.raises(KeyboardInterrupt):
        _train(tmp_path, max_timesteps=256, eval_every=256)
    assert list(tmp_path.iterdir()) == []


def test_experts_stage_outputs_are_byte_identical(tmp_path: Path) -> None:
    """Two runs of the experts stage training a DQN from scratch (tiny profile, ``pretrained`` set to null):
    every output file has the same bytes (no wall time in the Table 3 file; the model zip without timestamps,
    machine description or memory addresses). With the pinned demonstrator the model is its bytes."""
    import hashlib
    import sys

    from conftest import REPO
    from pipeline_utils import run, stage_env, tiny_params

    params = tmp_path / "params.yaml"
    tiny_params(params)

    def stage(out: Path, *overrides: str) -> dict[str, str]:
        sets = [arg for o in overrides for arg in ("--set", o)]
        run([sys.executable, str(REPO / "stages/experts.py"), "--env", "cartpole", "--out", str(out / "expert"),
             "--table3", str(out / "table3.json"), "--params", str(params), *sets], cwd=REPO,
            env=stage_env(MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path}/m.db"))
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(out.rglob("*")) if p.is_file()}

    scratch = [stage(tmp_path / f"run{i}", "experts.agents.cartpole.pretrained=null") for i in range(2)]
    assert scratch[0] == scratch[1]
    assert set(scratch[0]) == {"model.zip", "table3.json"}
    pinned = stage(tmp_path / "pinned")
    assert pinned["model.zip"] == hashlib.sha256((REPO / "experts/cartpole/model.zip").read_bytes()).hexdigest()


@pytest.mark.parametrize("key", ["lr_schedule", "observation_space", "policy_kwargs", "some_new_entry"])
def test_a_crafted_expert_runs_no_code(tmp_path: Path, key: str) -> None:
    """A payload in a model's data (where SB3's own loader would unpickle it) never runs: training-only
    entries are not read, the others only through the restricted unpickler, unknown ones are refused."""
    from conftest import REPO

    marker = tmp_path / "payload-ran"
    crafted = tmp_path / "model.zip"
    crafted_zip(REPO / "experts/cartpole/model.zip", crafted, key, Payload(marker))
    try:
        ExpertPolicy.load(crafted)
    except ValueError as err:
        assert str(crafted) in str(err)
    assert not marker.exists()


def test_a_crafted_vecnormalize_runs_no_code(tmp_path: Path) -> None:
    import pickle

    from conftest import REPO

    marker = tmp_path / "payload-ran"
    crafted = tmp_path / "vecnormalize.pkl"
    crafted.write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(ValueError, match="vecnormalize.pkl"):
        ExpertPolicy.load(REPO / "experts/acrobot/model.zip", crafted)
    assert not marker.exists()
