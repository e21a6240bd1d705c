"""The resumable Atari expert trainer on the real emulator: a second call continues the first."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

pytest.importorskip("ale_py")

from stable_baselines3 import PPO  # noqa: E402

from icil.atari_expert import CHECKPOINT, PROGRESS, ZOO_ATARI_PPO, AtariExpertRun, pin, train  # noqa: E402


def test_training_resumes_from_its_checkpoint_on_the_whole_budgets_schedule(tmp_path: Path) -> None:
    """Two calls of one 2048-step budget (one rollout of 8 x 128 steps each) end where one call would:
    the second continues the first's checkpoint, and the learning rate falls linearly over both."""
    out = tmp_path / "beamrider"
    run = AtariExpertRun("BeamRiderNoFrameskip-v4", out, total_timesteps=2048, checkpoint_every=1024,
                         steps_this_call=1024)
    first = train(run)
    assert [h["timesteps"] for h in first["history"]] == [1024]
    after_first = PPO.load(str(out / CHECKPOINT), device="cpu")
    assert after_first.policy.optimizer.param_groups[0]["lr"] == pytest.approx(ZOO_ATARI_PPO["learning_rate"] / 2)
    resumed = train(run)
    assert [h["timesteps"] for h in resumed["history"]] == [1024, 2048]
    assert resumed["wall_seconds"] > first["wall_seconds"]
    assert json.loads((out / PROGRESS).read_text()) == resumed
    final = PPO.load(str(out / CHECKPOINT), device="cpu")
    assert final.num_timesteps == 2048 and final.policy.optimizer.param_groups[0]["lr"] == 0.0
    assert train(run)["history"] == resumed["history"]  # the budget is spent: nothing more runs

    # pinned: the same bytes on every pin, a model the experts stage loads, and how it was trained
    first_pin = pin(out, tmp_path / "pinned")
    model_bytes = (tmp_path / "pinned" / "model.zip").read_bytes()
    assert pin(out, tmp_path / "pinned") == first_pin
    assert (tmp_path / "pinned" / "model.zip").read_bytes() == model_bytes
    pinned = PPO.load(str(tmp_path / "pinned" / "model.zip"), device="cpu")
    assert pinned.num_timesteps == 2048
    assert pinned.policy.optimizer.state_dict()["state"] == {}  # Adam's moments are not part of a demonstrator
    trained = PPO.load(str(out / CHECKPOINT), device="cpu")
    pinned_weights = pinned.policy.state_dict()
    for name, weights in trained.policy.state_dict().items():
        assert torch.equal(pinned_weights[name], weights), name
    assert first_pin["training"]["timesteps"] == 2048 and len(first_pin["training"]["history"]) == 2


def test_the_pinned_beamrider_expert_is_its_training_checkpoint_and_acts(tmp_path: Path) -> None:
    """experts/beamrider is the committed training checkpoint pinned (the same bytes again), holds the steps
    its record states and acts on stacked frames as the experts stage uses it."""
    import numpy as np

    from icil.experts import ExpertPolicy

    repo = Path(__file__).resolve().parents[1]
    record = json.loads((repo / "experts/beamrider/training.json").read_text())
    assert pin(repo / "experts/beamrider-training", tmp_path / "pinned") == record
    assert (tmp_path / "pinned/model.zip").read_bytes() == (repo / "experts/beamrider/model.zip").read_bytes()
    expert = ExpertPolicy.load(repo / "experts/beamrider/model.zip")
    assert expert.model.num_timesteps == record["training"]["timesteps"] == record["training"]["history"][-1]["timesteps"]
    assert expert.obs_shape == (4, 84, 84)
    frames = np.random.default_rng(0).integers(0, 256, size=(3, 4, 84, 84), dtype=np.uint8)
    actions = expert.act(frames)
    assert actions.shape == (3,) and ((actions >= 0) & (actions < expert.model.action_space.n)).all()
