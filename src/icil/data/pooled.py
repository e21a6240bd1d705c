"""Each member's observations of every training environment, pooled: the energy model's data.

Vectors are copied per member (:class:`PooledVectors`, [M, Nmax, D]); frames stay in the one table of
stored frames and are stacked when drawn (:class:`PooledFrames`), since a copy per member would
take gigabytes.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import torch

from icil.data.members import FrameRows, MemberData

STATS_CHUNK = 512
"""Observations gathered at once per member for the statistics and mean energies of frames."""


@dataclass(frozen=True)
class PooledVectors:
    """data float32 [M, Nmax, *obs_shape], its first ``counts[m]`` rows member m's; counts int64 [M]."""

    data: torch.Tensor
    counts: torch.Tensor

    @property
    def n_members(self) -> int:
        return self.data.shape[0]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.data.shape[2:])

    def gather(self, index: torch.Tensor) -> torch.Tensor:
        """Per member row positions int64 [M, B] (< counts) -> observations [M, B, *obs_shape]."""
        m, b = index.shape
        offsets = (torch.arange(m, device=index.device) * self.data.shape[1]).reshape(m, 1)
        flat = self.data.reshape(-1, *self.obs_shape)
        return flat[(index + offsets).reshape(-1)].reshape(m, b, *self.obs_shape)

    def _mask(self) -> torch.Tensor:
        rows = torch.arange(self.data.shape[1], device=self.data.device).reshape(1, -1)
        return rows < self.counts.to(self.data.device).reshape(-1, 1)

    def moments(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's mean and variance per element, each [M, 1, *obs_shape]."""
        ones = [1] * len(self.obs_shape)
        mask = self._mask().reshape(*self.data.shape[:2], *ones)
        n = self.counts.to(self.data.device).reshape(-1, 1, *ones).float()
        mean = (self.data * mask).sum(1, keepdim=True) / n
        var = (((self.data - mean) * mask) ** 2).sum(1, keepdim=True) / n
        return mean, var

    def mean_energy(self, energy: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Each member's mean of ``energy`` (x [M, N, *obs_shape] -> [M, N]) over its rows, [M]."""
        return (energy(self.data) * self._mask()).sum(1) / self.counts.to(self.data.device)

    def select(self, members: list[int]) -> "PooledVectors":
        return PooledVectors(self.data[members].clone(), self.counts[members].clone())

    def to(self, device: torch.device) -> "PooledVectors":
        return PooledVectors(self.data.to(device), self.counts)


@dataclass(frozen=True)
class PooledFrames:
    """table: the stored frames (:class:`FrameRows`); rows int64 [M, Nmax]: member m's table rows
    (its first ``counts[m]``); counts int64 [M]."""

    table: FrameRows
    rows: torch.Tensor
    counts: torch.Tensor

    @property
    def n_members(self) -> int:
        return self.rows.shape[0]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return (self.table.stack, *self.table.frames.shape[1:])

    def gather(self, index: torch.Tensor) -> torch.Tensor:
        """Per member row positions int64 [M, B] -> stacked frames float32 [M, B, k, H, W] in [0, 1]."""
        device = self.table.frames.device
        table_rows = self.rows.to(device).gather(1, index.to(device))
        return self.table.gather(table_rows.reshape(-1)).reshape(*index.shape, *self.obs_shape)

    def _chunks(self) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """Every member's rows, :data:`STATS_CHUNK` at a time: (x [M, C, k, H, W], valid float [M, C, 1, 1, 1]);
        a member with fewer rows repeats its last one, masked out."""
        counts, most = self.counts.reshape(-1, 1), int(self.counts.max())
        for first in range(0, most, STATS_CHUNK):
            positions = torch.arange(first, min(first + STATS_CHUNK, most)).reshape(1, -1)
            x = self.gather(torch.minimum(positions, counts - 1))
            valid = (positions < counts).to(x.device, x.dtype)
            yield x, valid.reshape(*valid.shape, *([1] * len(self.obs_shape)))

    def moments(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each member's mean and variance per pixel, each [M, 1, k, H, W] (two passes, in chunks)."""
        n = self.counts.reshape(-1, 1, *([1] * len(self.obs_shape))).float().to(self.table.frames.device)
        mean = sum((x * valid).sum(1, keepdim=True) for x, valid in self._chunks()) / n
        var = sum((((x - mean) ** 2) * valid).sum(1, keepdim=True) for x, valid in self._chunks()) / n
        return mean, var

    def mean_energy(self, energy: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Each member's mean of ``energy`` (x [M, N, k, H, W] -> [M, N]) over its rows, [M]."""
        total = sum((energy(x) * valid.reshape(valid.shape[:2])).sum(1) for x, valid in self._chunks())
        return total / self.counts.to(total.device)

    def select(self, members: list[int]) -> "PooledFrames":
        return PooledFrames(self.table, self.rows[members].clone(), self.counts[members].clone())

    def to(self, device: torch.device) -> "PooledFrames":
        return PooledFrames(self.table.to(device), self.rows, self.counts)


Pooled = PooledVectors | PooledFrames


def pooled_observations(data: MemberData) -> Pooled:
    """Each member's observations of every training environment, pooled (environment 0's rows first)."""
    m = data.n_members
    rows = [torch.cat([torch.arange(data.rows(i, e).start, data.rows(i, e).stop) for e in range(data.n_envs)])
            for i in range(m)]
    counts = torch.tensor([len(r) for r in rows])
    if data.frames is not None:
        index = torch.zeros(m, int(counts.max()), dtype=torch.int64)
        for i, r in enumerate(rows):
            index[i, : len(r)] = r
        return PooledFrames(data.frames, index, counts)
    pooled = torch.zeros(m, int(counts.max()), *data.obs_shape)
    for i, r in enumerate(rows):
        pooled[i, : len(r)] = data.obs[r]
    return PooledVectors(pooled, counts)
