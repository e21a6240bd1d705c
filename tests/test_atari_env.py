"""BeamRider's rotated environments: the rotation itself on synthetic frames, and the real emulator's
two views (the imitator's rotated frame, the expert's unrotated one)."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
import yaml
from conftest import REPO

from icil.config import AtariConfig, ConfigError
from icil.envs.atari import make_atari_env, require_ale, rotate_frame
from icil.params import load_params


def blob(h: int = 84, w: int = 84, dx: int = 20, dy: int = 0) -> np.ndarray:
    frame = np.zeros((h, w), np.uint8)
    cy, cx = (h - 1) / 2, (w - 1) / 2
    frame[int(round(cy + dy)) - 1:int(round(cy + dy)) + 2, int(round(cx + dx)) - 1:int(round(cx + dx)) + 2] = 255
    return frame


@pytest.mark.parametrize("degrees", [10.0, -10.0, 90.0])
def test_a_rotation_turns_the_frame_about_its_centre_to_the_left(degrees: float) -> None:
    turned = rotate_frame(blob(), degrees, fill=0)
    assert turned.shape == (84, 84) and turned.dtype == np.uint8
    y, x = np.unravel_index(np.argmax(turned), turned.shape)
    cy = cx = 83 / 2
    angle = math.radians(degrees)  # counter-clockwise on screen: image y points down
    expected = (cy - 20 * math.sin(angle), cx + 20 * math.cos(angle))
    assert abs(y - expected[0]) <= 1.5 and abs(x - expected[1]) <= 1.5


def test_uncovered_corners_take_the_fill_and_zero_degrees_is_the_frame() -> None:
    frame = np.full((84, 84), 100, np.uint8)
    turned = rotate_frame(frame, 10.0, fill=7)
    assert turned[0, 0] == 7 and turned[42, 42] == 100
    assert np.array_equal(rotate_frame(frame, 0.0, fill=7), frame)
    rgb = np.full((210, 160, 3), 50, np.uint8)
    assert rotate_frame(rgb, -10.0, fill=3)[0, 0].tolist() == [3, 3, 3]


def test_an_angle_out_of_range_names_the_key(tmp_path) -> None:
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    data["envs"]["beamrider"] = {"gym_id": "BeamRiderNoFrameskip-v4", "atari": {"train_angles": [10.0, -60.0]}}
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"'envs.beamrider.atari.train_angles\[1\]'"):
        load_params(path)
    data["envs"]["beamrider"]["atari"] = {"rotate": "sideways"}
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="'envs.beamrider.atari.rotate'"):
        load_params(path)


def test_a_missing_ale_py_names_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ale_py", None)
    with pytest.raises(RuntimeError, match="ale-py"):
        require_ale()
    with pytest.raises(ConfigError, match=r"'atari.tasks'.*ale-py"):  # the params check, before any work
        load_params(REPO / "params.yaml", ["atari.tasks=[beamrider]"])


@pytest.mark.parametrize("rotate", ["preprocessed", "raw"])
def test_the_emulators_two_views(rotate: str) -> None:
    """The test environment (0 degrees) shows the expert's frame; a training environment shows it
    turned by its angle (exactly, for a rotated grey frame; roughly, for a rotated raw frame: the
    210 x 160 frame turned and then squeezed to 84 x 84 is not the squeezed frame turned)."""
    pytest.importorskip("ale_py")
    config = AtariConfig(rotate=rotate, noop_max=0)
    test_env, train_env = (make_atari_env("BeamRiderNoFrameskip-v4", config, d) for d in (0.0, 10.0))
    try:
        for env in (test_env, train_env):
            env.action_space.seed(0)
        (shown0, info0), (shown, info) = test_env.reset(seed=1), train_env.reset(seed=1)
        for _ in range(30):
            action = int(train_env.action_space.sample())
            shown0, _, _, _, info0 = test_env.step(action)
            shown, _, _, _, info = train_env.step(action)
    finally:
        test_env.close()
        train_env.close()
    assert shown.shape == (84, 84) and shown.dtype == np.uint8
    assert np.array_equal(shown0, info0["expert_obs"])
    assert np.array_equal(info["expert_obs"], info0["expert_obs"])  # same seed, same actions: same game
    turned = rotate_frame(info["expert_obs"], 10.0, config.fill)
    if rotate == "preprocessed":
        assert np.array_equal(shown, turned)
    else:
        inner = (slice(12, 72), slice(12, 72))
        error_turned = np.abs(shown[inner].astype(int) - turned[inner]).mean()
        error_plain = np.abs(shown[inner].astype(int) - info["expert_obs"][inner]).mean()
        assert error_turned < 0.75 * error_plain


@pytest.mark.parametrize("life_restart", ["serve", "none"])
def test_a_lost_life_is_served_again(life_restart: str) -> None:
    """Holding FIRE never serves BeamRider's next life: with the serve of SB3's episodic-life wrappers
    the game goes on to its end (every life lost), without it the game stalls after the first loss."""
    pytest.importorskip("ale_py")
    config = AtariConfig(noop_max=0, life_restart=life_restart, sticky_actions=0.0)
    env = make_atari_env("BeamRiderNoFrameskip-v4", config, 0.0)
    try:
        env.reset(seed=0)
        ale, lost, terminated = env.unwrapped.ale, 0, False
        lives = ale.lives()
        for _ in range(4000):
            _, _, terminated, _, _ = env.step(1)  # FIRE, held
            lost, lives = lost + (ale.lives() < lives), ale.lives()
            if terminated:
                break
    finally:
        env.close()
    assert (terminated, lost) == ((True, 3) if life_restart == "serve" else (False, 1))


def fixed_actions_game(sticky: float, seed: int, steps: int = 600) -> np.ndarray:
    """The expert's frames uint8 [steps, H, W] of one game without no-op starts, under a fixed cycle of actions."""
    env = make_atari_env("BeamRiderNoFrameskip-v4", AtariConfig(noop_max=0, sticky_actions=sticky), 0.0)
    try:
        _, info = env.reset(seed=seed)
        frames = [info["expert_obs"]]
        for t in range(steps - 1):
            _, _, terminated, truncated, info = env.step([1, 3, 1, 4][t % 4])  # FIRE, RIGHT, FIRE, LEFT
            frames.append(info["expert_obs"])
            assert not (terminated or truncated)
    finally:
        env.close()
    return np.stack(frames)


def test_sticky_actions_draw_from_the_seed() -> None:
    """Without no-op starts or sticky actions two seeds play the same game under the same actions; with
    sticky actions the seeds' games differ, and one seed replays its game exactly."""
    pytest.importorskip("ale_py")
    assert np.array_equal(fixed_actions_game(0.0, seed=0), fixed_actions_game(0.0, seed=1))
    sticky = fixed_actions_game(0.25, seed=0)
    assert np.array_equal(sticky, fixed_actions_game(0.25, seed=0))
    assert not np.array_equal(sticky, fixed_actions_game(0.25, seed=1))


def test_a_pool_stacks_both_views_and_freezes_ended_slots() -> None:
    pytest.importorskip("ale_py")
    from icil.envs.atari import AtariPoolEnv

    env = AtariPoolEnv("BeamRiderNoFrameskip-v4", AtariConfig(max_episode_steps=20, noop_max=0), 10.0, 2)
    try:
        states = env.reset(np.array([3, 4]))
        assert states.shape == (2, 4, 84, 84) and states.dtype == np.uint8
        assert np.array_equal(env.shown(), np.stack([[rotate_frame(f, 10.0, 0) for f in s] for s in states]))
        assert all(np.array_equal(states[i, 0], states[i, 3]) for i in range(2))  # a fresh stack: one frame
        previous = states
        for t in range(20):
            states, rewards, terminated, truncated = env.step(np.array([1, 2]))
            if t < 19:
                assert np.array_equal(states[:, :3], previous[:, 1:])  # the stack moves on by one frame
            previous = states
        assert truncated.all() and not terminated.any()
        frozen, rewards, _, truncated = env.step(np.array([1, 2]))
        assert np.array_equal(frozen, states) and not rewards.any() and truncated.all()
    finally:
        env.close()


def test_table3_and_an_image_expert_on_stacked_frames(tmp_path) -> None:
    pytest.importorskip("ale_py")
    from stable_baselines3 import PPO

    from icil.atari_expert import make_env
    from icil.config import EncoderConfig, NetworkConfig
    from icil.experts import ExpertPolicy
    from icil.table3 import atari_table3_row

    venv = make_env("BeamRiderNoFrameskip-v4", 1, 0)
    PPO("CnnPolicy", venv, n_steps=8, device="cpu").save(str(tmp_path / "model.zip"))
    venv.close()
    expert = ExpertPolicy.load(tmp_path / "model.zip")
    assert expert.obs_shape == (4, 84, 84)
    actions = expert.act(np.zeros((3, 4, 84, 84), np.uint8))
    assert actions.shape == (3,) and actions.dtype == np.int64
    with pytest.raises(ValueError, match="frames must have shape"):
        expert.act(np.zeros((3, 84, 84, 4), np.uint8))
    config = AtariConfig(max_episode_steps=30, noop_max=0)
    row = atari_table3_row("BeamRiderNoFrameskip-v4", config, lambda f, a: expert.act(f), 4, 2,
                           NetworkConfig([64], "relu"), EncoderConfig(), 0)
    assert set(row) == {"expert", "untrained_network", "uniform"}
    assert all(r["episodes"] == 4 and r["mean"] >= 0 for r in row.values())


def test_the_experts_stage_measures_an_atari_task_from_a_pinned_model(tmp_path) -> None:
    """Table 3 of an Atari task through the stage script: the expert and the random rows, the paper's
    strings, and the model copied in."""
    pytest.importorskip("ale_py")
    import json
    import subprocess

    from stable_baselines3 import PPO

    from icil.atari_expert import make_env

    venv = make_env("BeamRiderNoFrameskip-v4", 1, 0)
    PPO("CnnPolicy", venv, n_steps=8, device="cpu").save(str(tmp_path / "pinned.zip"))
    venv.close()
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    data["envs"]["beamrider"] = {"gym_id": "BeamRiderNoFrameskip-v4", "encoder": {},
                                 "atari": {"max_episode_steps": 25, "noop_max": 0}}
    data["experts"]["agents"]["beamrider"] = {"algo": "ppo", "pretrained": str(tmp_path / "pinned.zip"),
                                              "table3_episodes": 2, "paper_expert": "1623.80 ± 482.27"}
    data["experts"]["untrained_nets"] = 2
    data["tracking"] = {"enabled": False}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(data))
    out = tmp_path / "experts"
    proc = subprocess.run([sys.executable, str(REPO / "stages" / "experts.py"), "--env", "beamrider", "--out", str(out),
                           "--table3", str(tmp_path / "table3.json"), "--params", str(tmp_path / "params.yaml")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    table3 = json.loads((tmp_path / "table3.json").read_text())
    assert {"expert", "untrained_network", "uniform"} <= set(table3) and table3["expert"]["episodes"] == 2
    assert table3["paper_expert"] == "1623.80 ± 482.27" and (out / "model.zip").exists()
