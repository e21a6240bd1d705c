"""The member-batched energy model (appendix B): independence, determinism, and that it works."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from icil.config import EBMConfig
from icil.data import demos as demo_io
from icil.ebm import (
    PCDTrainer,
    diagnostics,
    fit_members,
    fit_parallel,
    load_energy,
    pooled_observations,
    save_energy,
)
from icil.training import Member, MemberData

MEMBERS = [Member(1, 0, 31), Member(3, 0, 32), Member(2, 1, 33), Member(1, 1, 34)]
CFG = EBMConfig(iterations=40, langevin_steps=20, buffer_size=500)


def member_data(demos_path: Path, members: list[Member]) -> tuple[torch.Tensor, torch.Tensor]:
    return pooled_observations(MemberData.from_demos(demo_io.load(demos_path), members, pool_stride=3))


def trained(demos_path: Path, members: list[Member], cfg: EBMConfig = CFG) -> PCDTrainer:
    data, counts = member_data(demos_path, members)
    trainer = PCDTrainer(data, counts, cfg, [m.seed for m in members])
    trainer.train()
    return trainer


def test_members_do_not_depend_on_their_batch(cartpole_demos: Path) -> None:
    """Bit for bit: members 2 and 3 among four equal the same two fitted as a pair."""
    together = trained(cartpole_demos, MEMBERS).model.state_dict()
    pair = trained(cartpole_demos, MEMBERS[2:]).model.state_dict()
    for key, value in together.items():
        assert torch.equal(value[2:], pair[key]), key


def test_training_is_deterministic(cartpole_demos: Path) -> None:
    a = trained(cartpole_demos, MEMBERS[:2]).model.state_dict()
    b = trained(cartpole_demos, MEMBERS[:2]).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_expert_observations_get_lower_energy_than_random(cartpole_demos: Path) -> None:
    trainer = trained(cartpole_demos, MEMBERS, EBMConfig(iterations=150, langevin_steps=20, buffer_size=500))
    diag = diagnostics(trainer)
    assert all(diag["expert_below_random"])
    assert all(e < r for e, r in zip(diag["expert"], diag["random"]))


@pytest.mark.parametrize("ascent", [False, True])
def test_langevin_direction(cartpole_demos: Path, ascent: bool) -> None:
    trainer = trained(cartpole_demos, MEMBERS[:1], EBMConfig(iterations=100, langevin_steps=20, buffer_size=500,
                                                              released_langevin_ascent=ascent))
    start = torch.rand(1, 256, trainer.data.shape[-1]) * 2 - 1
    end = trainer.sample(start, torch.zeros(trainer.cfg.langevin_steps, 1, 256, trainer.data.shape[-1]))
    with torch.no_grad():
        before, after = trainer.model.energy_scaled(start).mean(), trainer.model.energy_scaled(end).mean()
    assert (after > before) if ascent else (after < before)


def test_checkpoint_selects_members_by_seed(cartpole_demos: Path, tmp_path: Path) -> None:
    trainer = trained(cartpole_demos, MEMBERS)
    path = tmp_path / "model.pt"
    save_energy(path, "cartpole", MEMBERS, CFG, trainer.data.shape[-1], trainer.model.state_dict())
    picked = load_energy(path, [33, 31])
    x = torch.randn(2, 5, trainer.data.shape[-1])
    with torch.no_grad():
        full = trainer.model(torch.stack([x[1], torch.zeros_like(x[0]), x[0], torch.zeros_like(x[0])]))
        torch.testing.assert_close(picked(x), torch.stack([full[2], full[0]]))
    with pytest.raises(ValueError, match="seed 99"):
        load_energy(path, [99])
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        load_energy(tmp_path / "nowhere.pt", [31])


def test_worker_split_does_not_change_results(cartpole_demos: Path) -> None:
    data, counts = member_data(cartpole_demos, MEMBERS)
    seeds = [m.seed for m in MEMBERS]
    cfg = EBMConfig(iterations=10, langevin_steps=5, buffer_size=200)
    single, split = fit_members(data, counts, cfg, seeds), fit_parallel(data, counts, cfg, seeds, workers=2)
    for key, value in single.state_dict.items():
        assert torch.equal(value, split.state_dict[key]), key
    for key, value in single.diagnostics.items():
        np.testing.assert_array_equal(value, split.diagnostics[key])


def test_a_diverging_energy_model_stops_naming_the_member() -> None:
    """A learning rate far too large makes the energies non-finite: the fit stops, naming seed and iteration."""
    from icil.config import EBMConfig
    from icil.ebm import NonFiniteEnergyError, PCDTrainer

    data = torch.randn(2, 40, 5, generator=torch.Generator().manual_seed(0))
    cfg = EBMConfig(iterations=50, langevin_steps=5, buffer_size=100, learning_rate=1e30, grad_clip=0.0)
    trainer = PCDTrainer(data, torch.tensor([40, 30]), cfg, [7, 8])
    with pytest.raises(NonFiniteEnergyError, match=r"seed (7|8) became non-finite at iteration \d+.*ebm.learning_rate"):
        trainer.train(label="cartpole")
