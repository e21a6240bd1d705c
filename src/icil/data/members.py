"""The members' demonstrations on the member axis: one table of distinct transitions
(:class:`MemberData`) and each member's own uniform minibatches from it (:class:`MinibatchSampler`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from icil.data import demos as demo_io
from icil.data.frames import FrameDemonstrations
from icil.methods.base import Batch
from icil.seeding import derive_seed

INDEX_CHUNK = 256
"""Iterations of minibatch indices drawn at once per member."""
GATHER_BYTES = 32 << 20
"""Most bytes of minibatches gathered ahead at once (see :class:`MinibatchSampler`)."""


@dataclass(frozen=True)
class Member:
    """One independently trained model of a grid slice."""

    n_traj: int
    repetition: int
    seed: int


@dataclass(frozen=True)
class FrameRows:
    """The table rows of a frame task, stacked when gathered: frames uint8 [F, H, W] stored once;
    current, following, first: int64 [R], each row's observation frame, the frame of its next
    observation and its episode's first frame (a stack repeats it rather than reach before it)."""

    frames: torch.Tensor
    current: torch.Tensor
    following: torch.Tensor
    first: torch.Tensor
    stack: int

    def gather(self, index: torch.Tensor, following: bool = False) -> torch.Tensor:
        """Rows int64 [n] -> float32 [n, k, H, W] in [0, 1]."""
        newest = (self.following if following else self.current).index_select(0, index)
        back = torch.arange(self.stack - 1, -1, -1, device=newest.device)
        frames = torch.maximum(newest[:, None] - back[None, :], self.first.index_select(0, index)[:, None])
        return self.frames[frames].float() / 255.0

    def to(self, device: torch.device) -> "FrameRows":
        return FrameRows(*(t.to(device) for t in (self.frames, self.current, self.following, self.first)), self.stack)


@dataclass(frozen=True)
class MemberData:
    """The members' demonstrations as one table of distinct transitions.

    Vector tasks: obs, next_obs float32 [R, *obs_shape]; frame tasks: ``frames`` (:class:`FrameRows`,
    the frames stored once and stacked when gathered) and obs, next_obs None. actions: int64 [R];
    start, counts: int64 [M, E]: member m's environment e holds the ``counts[m, e]`` table rows from
    ``start[m, e]`` on. Members whose transitions are a prefix of another member's (one repetition's
    smaller N_traj, or all members when the pool stride is 0) point into the same rows, so the table,
    which every minibatch gathers from at random, stays as small as the distinct data.
    """

    obs: torch.Tensor | None
    next_obs: torch.Tensor | None
    actions: torch.Tensor
    start: torch.Tensor
    counts: torch.Tensor
    frames: FrameRows | None = None

    @classmethod
    def from_demos(cls, demos: "demo_io.Demonstrations | FrameDemonstrations", members: list[Member],
                   pool_stride: int) -> "MemberData":
        """Repetition r with n_traj n takes ranks [r*stride, r*stride + n) of every training environment."""
        n_envs = demos.n_envs
        picks = {(i, e): demos.select(e, range(m.repetition * pool_stride, m.repetition * pool_stride + m.n_traj))
                 for i, m in enumerate(members) for e in range(n_envs)}
        blocks: list[tuple[int, np.ndarray]] = []  # (first table row, transition indices), in table order
        start = np.zeros((len(members), n_envs), np.int64)
        counts = np.zeros_like(start)
        table_rows = 0
        for key in sorted(picks, key=lambda k: -len(picks[k])):  # longest first: shorter ones reuse its rows
            idx = picks[key]
            first = next((f for f, rows in blocks if np.array_equal(rows[: len(idx)], idx)), None)
            if first is None:
                first, table_rows = table_rows, table_rows + len(idx)
                blocks.append((first, idx))
            start[key] = first
            counts[key] = len(idx)
        rows = np.concatenate([idx for _, idx in blocks]) if blocks else np.zeros(0, np.int64)
        actions, start_t, counts_t = (torch.from_numpy(a) for a in (demos.actions[rows], start, counts))
        if isinstance(demos, FrameDemonstrations):
            table = FrameRows(torch.from_numpy(demos.frames), torch.from_numpy(demos.frame_index[rows]),
                              torch.from_numpy(demos.next_frame_index[rows]),
                              torch.from_numpy(demos.episode_first_frame[demos.episode_ids[rows]]), demos.frame_stack)
            return cls(None, None, actions, start_t, counts_t, table)
        return cls(torch.from_numpy(demos.observations[rows]), torch.from_numpy(demos.next_observations[rows]),
                   actions, start_t, counts_t)

    @property
    def n_members(self) -> int:
        return self.start.shape[0]

    @property
    def n_envs(self) -> int:
        return self.start.shape[1]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        if self.frames is not None:
            return (self.frames.stack, *self.frames.frames.shape[1:])
        return tuple(self.obs.shape[1:])

    @property
    def device(self) -> torch.device:
        return self.actions.device

    def gather(self, index: torch.Tensor, following: bool = False) -> torch.Tensor:
        """Table rows int64 [n] -> their observations (``following``: next observations), float32 [n, *obs_shape]."""
        if self.frames is not None:
            return self.frames.gather(index, following)
        return (self.next_obs if following else self.obs).index_select(0, index)

    def to(self, device: torch.device) -> "MemberData":
        """The table on ``device`` (start and counts stay on the CPU: the sampler draws there)."""
        if self.frames is not None:
            return MemberData(None, None, self.actions.to(device), self.start, self.counts, self.frames.to(device))
        return MemberData(self.obs.to(device), self.next_obs.to(device), self.actions.to(device), self.start, self.counts)

    def rows(self, member: int, env: int) -> slice:
        """The table rows of ``member``'s environment ``env``."""
        first = int(self.start[member, env])
        return slice(first, first + int(self.counts[member, env]))


class MinibatchSampler:
    """Uniform minibatch indices per member and environment, from each member's own generator.

    Indices are drawn :data:`INDEX_CHUNK` iterations at a time; the minibatches of as many
    iterations as fit in :data:`GATHER_BYTES` are then gathered at once, while the table is in
    cache (one iteration's random rows, gathered after a training step has evicted the table, cost
    a cache miss each). ``with_next`` False leaves ``Batch.next_obs`` None (for methods that never
    read it)."""

    def __init__(self, data: MemberData, members: list[Member], per_env: int, with_next: bool = True):
        self.data = data
        self.per_env = per_env
        self.with_next = with_next
        self.generators = [torch.Generator().manual_seed(derive_seed(m.seed, "minibatch")) for m in members]
        self.offsets = data.start.reshape(1, data.n_members, data.n_envs, 1)
        row_bytes = 4 * int(np.prod(data.obs_shape)) * (2 if with_next else 1) + 8
        self.ahead = max(1, min(INDEX_CHUNK, GATHER_BYTES // (row_bytes * data.start.numel() * per_env)))
        self._chunk: torch.Tensor | None = None
        self._pos = INDEX_CHUNK
        self._gathered: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None
        self._gathered_from = self._gathered_to = 0

    def _refill(self) -> None:
        m, e = self.data.counts.shape
        draws = torch.stack([torch.rand(INDEX_CHUNK, e, self.per_env, generator=g) for g in self.generators], 1)
        local = (draws * self.data.counts.reshape(1, m, e, 1)).long()
        self._chunk = local + self.offsets
        self._pos = 0
        self._gathered_from = self._gathered_to = 0  # nothing of the new chunk gathered yet

    def _gather(self) -> None:
        """The minibatches of iterations [pos, pos + ahead) of the index chunk."""
        chunk = self._chunk[self._pos:self._pos + self.ahead]  # [n, M, E, b]
        data = self.data
        index = chunk.reshape(-1).to(data.device)
        shape = data.obs_shape
        self._gathered = (data.gather(index).reshape(*chunk.shape, *shape),
                          data.actions.index_select(0, index).reshape(chunk.shape),
                          data.gather(index, following=True).reshape(*chunk.shape, *shape) if self.with_next else None)
        self._gathered_from, self._gathered_to = self._pos, self._pos + len(chunk)

    def diagnostic_batch(self, per_env: int = 256) -> Batch:
        """Each member's first ``per_env`` transitions of every training environment (cycled where it has
        fewer), a fixed batch for after-training diagnostics that depends on the member alone, not on
        which members share its group."""
        data = self.data
        offsets = torch.arange(per_env) % data.counts.unsqueeze(-1)  # [M, E, per_env]
        index = (data.start.unsqueeze(-1) + offsets).reshape(-1).to(data.device)  # [M*E*per_env]
        shape = (*data.start.shape, per_env)
        return Batch(data.gather(index).reshape(*shape, *data.obs_shape),
                     data.actions.index_select(0, index).reshape(shape),
                     data.gather(index, following=True).reshape(*shape, *data.obs_shape))

    def sample(self) -> Batch:
        if self._pos == INDEX_CHUNK:
            self._refill()
        if not self._gathered_from <= self._pos < self._gathered_to:
            self._gather()
        k = self._pos - self._gathered_from
        self._pos += 1
        obs, actions, next_obs = self._gathered
        return Batch(obs[k], actions[k], None if next_obs is None else next_obs[k])
