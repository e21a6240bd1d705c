"""Shared fixtures. Tests use real gymnasium, SB3, DVC and MLflow with small budgets."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
torch.set_num_threads(1)

import example_method  # noqa: E402,F401  (registers docs/extending.md's example method for every test)

REPO = Path(__file__).resolve().parents[1]
LONGEST_FIRST = ("test_pipeline.py", "test_pipeline_images_and_mimic.py")
"""With `pytest -n`, the end-to-end modules start first, beside the rest, not after them."""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The longest module first (a stable sort), so that xdist's first worker starts on it."""
    items.sort(key=lambda item: LONGEST_FIRST.index(item.path.name) if item.path.name in LONGEST_FIRST
               else len(LONGEST_FIRST))


@pytest.fixture(scope="session")
def cartpole_energy(cartpole_demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Tiny energy models for every member the engine and contract tests train (by seed)."""
    from helpers import TEST_MEMBERS

    from icil.config import EBMConfig
    from icil.data import demos as demo_io
    from icil.data.pooled import pooled_observations
    from icil.ebm import PCDTrainer, save_energy
    from icil.training import MemberData

    cfg = EBMConfig(iterations=20, langevin_steps=5, buffer_size=200)
    pool = pooled_observations(MemberData.from_demos(demo_io.load(cartpole_demos), TEST_MEMBERS, 3))
    trainer = PCDTrainer(pool, cfg, [m.seed for m in TEST_MEMBERS])
    trainer.train()
    path = tmp_path_factory.mktemp("energy") / "model.pt"
    save_energy(path, "cartpole", TEST_MEMBERS, cfg, pool.obs_shape, trainer.model.state_dict())
    return path


@pytest.fixture(scope="session")
def cartpole_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small real demonstration file: a balancing controller in two spurious CartPole envs."""
    from helpers import scripted_cartpole_demos

    path = tmp_path_factory.mktemp("demos") / "cartpole.npz"
    scripted_cartpole_demos(path, episodes_per_env=6, max_steps=60)
    return path
