"""The member-batched training engine.

All members of a grid slice (N_traj x repetitions) train as one batched model: each member has
its own seed, initialisation, demonstrations and minibatch indices, and the loss that is
back-propagated is the sum of the members' own losses, so member m's gradient is exactly its own.
Members can be split over worker processes; a member's result does not depend on the split.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from icil.config import TrainConfig
from icil.data import demos as demo_io
from icil.ebm import load_energy
from icil.methods.base import Batch, Method, TaskSpec
from icil.methods.registry import build_method
from icil.nn.allocator import huge_pages_for_workers, keep_freed_memory
from icil.nn.groups import member_groups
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


class NonFiniteLossError(RuntimeError):
    """A member's loss became NaN or infinite."""


@dataclass(frozen=True)
class MemberData:
    """The members' demonstrations as one table of distinct transitions.

    obs, next_obs: float32 [R, *obs_shape]; actions: int64 [R]; start, counts: int64 [M, E]: member m's
    environment e holds the ``counts[m, e]`` table rows from ``start[m, e]`` on. Members whose
    transitions are a prefix of another member's (one repetition's smaller N_traj, or all members
    when the pool stride is 0) point into the same rows, so the table, which every minibatch gathers
    from at random, stays as small as the distinct data.
    """

    obs: torch.Tensor
    next_obs: torch.Tensor
    actions: torch.Tensor
    start: torch.Tensor
    counts: torch.Tensor

    @classmethod
    def from_demos(cls, demos: demo_io.Demonstrations, members: list[Member], pool_stride: int) -> "MemberData":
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
        return cls(torch.from_numpy(demos.observations[rows]), torch.from_numpy(demos.next_observations[rows]),
                   torch.from_numpy(demos.actions[rows]), torch.from_numpy(start), torch.from_numpy(counts))

    @property
    def n_members(self) -> int:
        return self.start.shape[0]

    @property
    def n_envs(self) -> int:
        return self.start.shape[1]

    def to(self, device: torch.device) -> "MemberData":
        """The table on ``device`` (start and counts stay on the CPU: the sampler draws there)."""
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
        row_bytes = data.obs[0].numel() * data.obs.element_size() * (2 if with_next else 1) + 8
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
        index = chunk.reshape(-1).to(data.obs.device)
        shape = data.obs.shape[1:]
        self._gathered = (data.obs.index_select(0, index).reshape(*chunk.shape, *shape),
                          data.actions.index_select(0, index).reshape(chunk.shape),
                          data.next_obs.index_select(0, index).reshape(*chunk.shape, *shape) if self.with_next else None)
        self._gathered_from, self._gathered_to = self._pos, self._pos + len(chunk)

    def sample(self) -> Batch:
        if self._pos == INDEX_CHUNK:
            self._refill()
        if not self._gathered_from <= self._pos < self._gathered_to:
            self._gather()
        k = self._pos - self._gathered_from
        self._pos += 1
        obs, actions, next_obs = self._gathered
        return Batch(obs[k], actions[k], None if next_obs is None else next_obs[k])


@dataclass
class TrainResult:
    """The trained members and their curves.

    history: metric -> float64 [n_points, M], means over each ``log_every`` window;
    iterations: int64 [n_points] (the last iteration of each window); failed: bool [M];
    failed_at: int64 [M] (first non-finite iteration, -1 if none).
    """

    state_dict: dict[str, torch.Tensor]
    history: dict[str, np.ndarray]
    iterations: np.ndarray
    failed: np.ndarray
    failed_at: np.ndarray
    wall_seconds: float
    members: list[Member] = field(default_factory=list)


@dataclass(frozen=True)
class TrainJob:
    """Everything a (possibly remote) worker needs to train a group of members."""

    method: str
    method_config: Any
    task: TaskSpec
    train: TrainConfig
    demos_path: Path
    members: list[Member]
    pool_stride: int
    env_name: str
    progress: bool = True
    torch_threads: int = 1
    energy_path: Path | None = None
    device: str = "cpu"


def train_members(job: TrainJob, position: int = 0) -> TrainResult:
    """Train ``job.members`` as one batched model."""
    torch.set_num_threads(job.torch_threads)
    # Tiny gradients of well-fitted members turn denormal and slow every batched matmul ~2x.
    torch.set_flush_denormal(True)
    keep_freed_memory()
    start = time.perf_counter()
    demos = demo_io.load(job.demos_path)
    device = torch.device(job.device)
    data = MemberData.from_demos(demos, job.members, job.pool_stride).to(device)
    method = build_method(job.method, job.method_config, job.task, job.train, [m.seed for m in job.members]).to(device)
    if method.needs_energy_model:
        if job.energy_path is None:
            raise ValueError(f"method {job.method!r} needs the energy model of the `ebm` stage")
        method.set_energy_model(load_energy(job.energy_path, [m.seed for m in job.members]).to(device))
    sampler = MinibatchSampler(data, job.members, job.train.batch_size // job.task.n_envs, method.uses_next_obs)
    n = len(job.members)
    failed_at = np.full(n, -1, np.int64)
    sums: dict[str, torch.Tensor] = {}
    history: dict[str, list[np.ndarray]] = {}
    logged: list[int] = []
    bar = tqdm(range(job.train.iterations), desc=f"train {job.env_name}/{job.method} [{n} members]",
               disable=not job.progress, position=position, mininterval=2.0)
    for it in bar:
        metrics = method.train_step(sampler.sample(), it)
        bad = ~torch.isfinite(metrics["loss"])
        if bool(bad.any()):
            _handle_nonfinite(job, bad.cpu().numpy(), failed_at, it)
        for k, v in metrics.items():
            sums[k] = sums[k] + v if k in sums else v.clone()
        if (it + 1) % job.train.log_every == 0 or it + 1 == job.train.iterations:
            window = (it % job.train.log_every) + 1
            for k, v in sums.items():
                history.setdefault(k, []).append((v / window).double().cpu().numpy())
            logged.append(it + 1)
            sums = {}
            ok = failed_at < 0
            if ok.any():
                bar.set_postfix(loss=f"{history['loss'][-1][ok].mean():.4f}")
    bar.close()
    return TrainResult(
        state_dict={k: v.detach().cpu().clone() for k, v in method.state_dict().items()},
        history={k: np.stack(v) for k, v in history.items()},
        iterations=np.asarray(logged, np.int64),
        failed=failed_at >= 0,
        failed_at=failed_at,
        wall_seconds=time.perf_counter() - start,
        members=list(job.members),
    )


def _handle_nonfinite(job: TrainJob, bad: np.ndarray, failed_at: np.ndarray, iteration: int) -> None:
    new = bad & (failed_at < 0)
    if job.train.on_nonfinite == "error":
        i = int(np.flatnonzero(bad)[0])
        m = job.members[i]
        raise NonFiniteLossError(
            f"method {job.method!r} on {job.env_name}: member n_traj={m.n_traj}, repetition={m.repetition} "
            f"has a non-finite loss at iteration {iteration} (set train.on_nonfinite: mark_failed to continue)")
    failed_at[new] = iteration


def split_members(members: list[Member], workers: int) -> list[list[Member]]:
    """Contiguous, near-equal groups of members, one per worker (fewer if there are few members;
    never a group of one, see :mod:`icil.nn.groups`)."""
    return [[members[i] for i in g] for g in member_groups(len(members), workers)]


def merge_results(parts: list[TrainResult]) -> TrainResult:
    """Concatenate results of member groups along the member axis, in order."""
    if len(parts) == 1:
        return parts[0]
    return TrainResult(
        state_dict={k: torch.cat([p.state_dict[k] for p in parts]) for k in parts[0].state_dict},
        history={k: np.concatenate([p.history[k] for p in parts], axis=1) for k in parts[0].history},
        iterations=parts[0].iterations,
        failed=np.concatenate([p.failed for p in parts]),
        failed_at=np.concatenate([p.failed_at for p in parts]),
        wall_seconds=max(p.wall_seconds for p in parts),
        members=[m for p in parts for m in p.members],
    )


def train_parallel(job: TrainJob, workers: int) -> TrainResult:
    """Train ``job`` with its members split over ``workers`` processes (1: in this process)."""
    groups = split_members(job.members, workers)
    if len(groups) == 1:
        return train_members(job)
    jobs = [TrainJob(**{**job.__dict__, "members": g}) for g in groups]
    with huge_pages_for_workers(), ProcessPoolExecutor(len(jobs), mp_context=get_context("spawn")) as pool:
        parts = list(pool.map(train_members, jobs, range(len(jobs))))
    return merge_results(parts)


def load_method(name: str, config: Any, task: TaskSpec, train: TrainConfig, members: list[Member],
                state_dict: dict[str, torch.Tensor]) -> Method:
    """Rebuild a trained method from its saved weights."""
    method = build_method(name, config, task, train, [m.seed for m in members])
    method.load_state_dict(state_dict)
    return method.eval()


CHECKPOINT_VERSION = 2


@dataclass(frozen=True)
class Checkpoint:
    """A trained (task, method) slice as saved by the train stage."""

    method: str
    env: str
    task: TaskSpec
    members: list[Member]
    failed: np.ndarray
    state_dict: dict[str, torch.Tensor]


def save_checkpoint(path: Path, method: str, env: str, task: TaskSpec, result: TrainResult) -> None:
    """Write the checkpoint to ``path`` (callers write into a temp folder renamed as a whole)."""
    from icil.nn.device import stage_provenance

    torch.save({"format_version": CHECKPOINT_VERSION, "method": method, "env": env, "task": task.to_dict(),
                "provenance": stage_provenance(),
                "members": [m.__dict__ for m in result.members], "failed": result.failed.tolist(),
                "state_dict": result.state_dict}, path)


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint; a missing, corrupt or foreign file raises ValueError naming it."""
    if not path.exists():
        raise FileNotFoundError(f"trained model not found: {path} (run the train stage)")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt archives
        raise ValueError(f"cannot read trained model {path}: {err}") from None
    if not isinstance(raw, dict) or raw.get("format_version") != CHECKPOINT_VERSION:
        raise ValueError(f"trained model {path} is not a version-{CHECKPOINT_VERSION} icil checkpoint")
    return Checkpoint(raw["method"], raw["env"], TaskSpec.from_dict(raw["task"]), [Member(**m) for m in raw["members"]],
                      np.asarray(raw["failed"], bool), raw["state_dict"])


def select_state(state_dict: dict[str, torch.Tensor], index: list[int]) -> dict[str, torch.Tensor]:
    """The weights of members ``index`` (every tensor carries the member axis first)."""
    idx = torch.as_tensor(index, dtype=torch.long)
    return {k: v.index_select(0, idx).clone() for k, v in state_dict.items()}
