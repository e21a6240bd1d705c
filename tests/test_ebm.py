"""The member-batched energy model (appendix B): independence, determinism, and that it works."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from icil.config import ConfigError, EBMConfig, EncoderConfig, RuntimeConfig
from icil.data import demos as demo_io
from icil.data.members import FrameRows
from icil.data.pooled import Pooled, PooledFrames, PooledVectors, pooled_observations
from icil.ebm import (
    PCDTrainer,
    diagnostics,
    fit_members,
    fit_parallel,
    load_energy,
    save_energy,
)
from icil.training import Member, MemberData

MEMBERS = [Member(1, 0, 31), Member(3, 0, 32), Member(2, 1, 33), Member(1, 1, 34)]
CFG = EBMConfig(iterations=40, langevin_steps=20, buffer_size=500)


def member_data(demos_path: Path, members: list[Member]) -> Pooled:
    return pooled_observations(MemberData.from_demos(demo_io.load(demos_path), members, pool_stride=3))


def trained(demos_path: Path, members: list[Member], cfg: EBMConfig = CFG) -> PCDTrainer:
    trainer = PCDTrainer(member_data(demos_path, members), cfg, [m.seed for m in members])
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
    start = torch.rand(1, 256, *trainer.shape) * 2 - 1
    end = trainer.sample(start, torch.zeros(trainer.cfg.langevin_steps, 1, 256, *trainer.shape))
    with torch.no_grad():
        before, after = trainer.model.energy_scaled(start).mean(), trainer.model.energy_scaled(end).mean()
    assert (after > before) if ascent else (after < before)


def test_checkpoint_selects_members_by_seed(cartpole_demos: Path, tmp_path: Path) -> None:
    trainer = trained(cartpole_demos, MEMBERS)
    path = tmp_path / "model.pt"
    save_energy(path, "cartpole", MEMBERS, CFG, trainer.shape, trainer.model.state_dict())
    picked = load_energy(path, [33, 31])
    x = torch.randn(2, 5, *trainer.shape)
    with torch.no_grad():
        full = trainer.model(torch.stack([x[1], torch.zeros_like(x[0]), x[0], torch.zeros_like(x[0])]))
        torch.testing.assert_close(picked(x), torch.stack([full[2], full[0]]))
    with pytest.raises(ValueError, match="seed 99"):
        load_energy(path, [99])
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        load_energy(tmp_path / "nowhere.pt", [31])


def test_worker_split_does_not_change_results(cartpole_demos: Path) -> None:
    pool = member_data(cartpole_demos, MEMBERS)
    seeds = [m.seed for m in MEMBERS]
    cfg = EBMConfig(iterations=10, langevin_steps=5, buffer_size=200)
    single, split = fit_members(pool, cfg, seeds), fit_parallel(pool, cfg, seeds, RuntimeConfig(workers=2, progress=False, device="cpu"))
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
    trainer = PCDTrainer(PooledVectors(data, torch.tensor([40, 30])), cfg, [7, 8])
    with pytest.raises(NonFiniteEnergyError, match=r"seed (7|8) became non-finite at iteration \d+.*ebm.learning_rate"):
        trainer.train(label="cartpole")


# Frames (BeamRider's energy model): tiny synthetic frames, no emulator.
FRAME_ENCODER = EncoderConfig(channels=[4, 8], kernels=[4, 3], strides=[2, 1], features=16)
FRAME_CFG = EBMConfig(iterations=30, langevin_steps=5, buffer_size=64, batch_size=8,
                      network=EBMConfig().network)


def frame_pool(counts: list[int], stack: int = 2, size: int = 12) -> PooledFrames:
    """Members whose frames are bright squares at a fixed place on a dark screen, plus noise."""
    gen = torch.Generator().manual_seed(5)
    n = sum(counts) + 1
    frames = (torch.rand(n, size, size, generator=gen) * 40).to(torch.uint8)
    frames[:, 3:7, 3:7] = 220
    index = torch.arange(n - 1)
    table = FrameRows(frames, index, index + 1, torch.zeros(n - 1, dtype=torch.int64), stack)
    rows = torch.zeros(len(counts), max(counts), dtype=torch.int64)
    first = 0
    for m, c in enumerate(counts):
        rows[m, :c] = torch.arange(first, first + c)
        first += c
    return PooledFrames(table, rows, torch.tensor(counts))


def frame_trainer(pool: PooledFrames, seeds: list[int], cfg: EBMConfig = FRAME_CFG) -> PCDTrainer:
    trainer = PCDTrainer(pool, cfg, seeds, encoder=FRAME_ENCODER)
    trainer.train()
    return trainer


def test_frame_pool_moments_and_mean_energy_match_a_direct_computation() -> None:
    pool = frame_pool([30, 17])
    mean, var = pool.moments()
    for m, count in enumerate([30, 17]):
        x = pool.gather(torch.arange(count).reshape(1, -1).expand(2, -1))[m]
        torch.testing.assert_close(mean[m, 0], x.mean(0))
        torch.testing.assert_close(var[m, 0], x.var(0, unbiased=False))
    energy = pool.mean_energy(lambda x: x.mean((2, 3, 4)))
    torch.testing.assert_close(energy, torch.stack([mean[m, 0].mean() for m in range(2)]))


def test_frame_energy_model_trains_per_member_and_separates_data_from_noise() -> None:
    """Frames go through the convolutional encoder; a member's fit does not depend on its batch (to
    float rounding: grouped convolutions choose their kernels by the batch's shape); the fitted energy
    of the expert's frames is below that of U(-1, 1) draws."""
    pool = frame_pool([20, 24, 16])
    together = frame_trainer(pool, [1, 2, 3])
    alone = frame_trainer(pool.select([2]), [3])
    for key, value in together.model.state_dict().items():
        torch.testing.assert_close(value[2:], alone.model.state_dict()[key], rtol=1e-4, atol=1e-5, msg=key)
    diag = diagnostics(together)
    assert all(diag["expert_below_random"])


def test_frame_energy_model_round_trips_with_its_encoder(tmp_path: Path) -> None:
    trainer = frame_trainer(frame_pool([20, 24]), [1, 2])
    path = tmp_path / "model.pt"
    save_energy(path, "beamrider", [Member(1, 0, 1), Member(1, 1, 2)], FRAME_CFG, trainer.shape,
                trainer.model.state_dict(), FRAME_ENCODER)
    loaded = load_energy(path, [2])
    x = torch.rand(1, 3, *trainer.shape)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x)[0], trainer.model(x.expand(2, -1, -1, -1, -1))[1])


def test_a_replay_buffer_over_the_memory_bound_names_the_key() -> None:
    with pytest.raises(ConfigError, match="ebm.buffer_size"):
        PCDTrainer(frame_pool([20]), EBMConfig(buffer_size=10_000_000), [1], encoder=FRAME_ENCODER)


def test_each_worker_draws_its_own_labelled_progress_bar(cartpole_demos: Path, capfd: pytest.CaptureFixture) -> None:
    """Two workers' bars carry their worker number and member count (each on a line of its own)."""
    pool = member_data(cartpole_demos, MEMBERS)
    fit_parallel(pool, EBMConfig(iterations=3, langevin_steps=2, buffer_size=50), [m.seed for m in MEMBERS],
                 RuntimeConfig(workers=2, progress=True, device="cpu"), "cartpole")
    err = capfd.readouterr().err
    assert "ebm cartpole [worker 1: 2 members]" in err and "ebm cartpole [worker 2: 2 members]" in err
