"""The member-batched training engine.

All members of a grid slice (N_traj x repetitions) train as one batched model: each member has
its own seed, initialisation, demonstrations and minibatch indices, and the loss that is
back-propagated is the sum of the members' own losses, so member m's gradient is exactly its own.
Members can be split over worker processes; a member's result does not depend on the split.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from tqdm.auto import tqdm

from icil.config import RuntimeConfig, TrainConfig
from icil.data import demos as demo_io
from icil.data.members import Member, MemberData, MinibatchSampler
from icil.ebm import load_energy
from icil.methods.base import Method, TaskSpec
from icil.methods.registry import build_method
from icil.nn.allocator import keep_freed_memory
from icil.parallel import MethodJob, group_count, map_jobs, member_groups
from icil.versioned_file import load_versioned, save_versioned

class NonFiniteLossError(RuntimeError):
    """A member's loss (or another of its training terms) became NaN or infinite, or diverged."""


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
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    """The method's per-member diagnostics after training (:meth:`Method.diagnostics`), arrays [M]."""


@dataclass(frozen=True)
class TrainJob(MethodJob):
    """Everything a (possibly remote) worker needs to train a group of members."""

    FILE_FIELDS: ClassVar[tuple[str, ...]] = ("demos_path", "energy_path")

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
    bar = tqdm(range(job.train.iterations), desc=f"train {job.env_name}/{job.method} [worker {position + 1}: {n} members]",
               disable=not job.progress, position=position, mininterval=2.0)
    reference: np.ndarray | None = None  # [M] each member's max(|loss|, 1) at iteration 0 (its initial weights)
    for it in bar:
        metrics = method.train_step(sampler.sample(), it)
        if reference is None:
            reference = np.maximum(np.abs(metrics["loss"].detach().double().cpu().numpy()), 1.0)
        terms = [k for k, v in metrics.items() if v.shape == metrics["loss"].shape]
        finite = torch.isfinite(torch.stack([metrics[k] for k in terms]))  # [terms, M]
        if not bool(finite.all()):
            new = (~finite.all(0)).cpu().numpy() & (failed_at < 0)
            if new.any():
                term = terms[int(np.flatnonzero(~finite[:, int(np.flatnonzero(new)[0])].cpu().numpy())[0])]
                _member_failed(job, new, failed_at, it, f"a non-finite {term}")
        for k, v in metrics.items():
            sums[k] = sums[k] + v if k in sums else v.clone()
        if (it + 1) % job.train.log_every == 0 or it + 1 == job.train.iterations:
            window = (it % job.train.log_every) + 1
            for k, v in sums.items():
                history.setdefault(k, []).append((v / window).double().cpu().numpy())
            logged.append(it + 1)
            sums = {}
            level = np.abs(history["loss"][-1])
            if job.train.divergence_factor > 0:
                diverged = (level > job.train.divergence_factor * reference) & np.isfinite(level) & (failed_at < 0)
                if diverged.any():
                    i = int(np.flatnonzero(diverged)[0])
                    _member_failed(job, diverged, failed_at, it,
                                   f"a diverging loss (mean |loss| {level[i]:.3g} over the last {window} iterations, "
                                   f"over train.divergence_factor {job.train.divergence_factor:g} x its initial "
                                   f"{reference[i]:.3g})")
            ok = failed_at < 0
            if ok.any():
                bar.set_postfix(loss=f"{history['loss'][-1][ok].mean():.4f}")
    bar.close()
    diagnostics = {k: v.double().cpu().numpy() for k, v in method.diagnostics(sampler.diagnostic_batch()).items()}
    return TrainResult(
        state_dict={k: v.detach().cpu().clone() for k, v in method.state_dict().items()},
        history={k: np.stack(v) for k, v in history.items()},
        iterations=np.asarray(logged, np.int64),
        failed=failed_at >= 0,
        failed_at=failed_at,
        wall_seconds=time.perf_counter() - start,
        members=list(job.members),
        diagnostics=diagnostics,
    )


def _member_failed(job: TrainJob, new: np.ndarray, failed_at: np.ndarray, iteration: int, what: str) -> None:
    """Members ``new`` [M] (not failed before) have ``what`` at ``iteration``: stop naming the first
    (``train.on_nonfinite: error``) or mark them failed there."""
    if job.train.on_nonfinite == "error":
        m = job.members[int(np.flatnonzero(new)[0])]
        raise NonFiniteLossError(
            f"method {job.method!r} on {job.env_name}: member n_traj={m.n_traj}, repetition={m.repetition} "
            f"has {what} at iteration {iteration} (lower the learning rate, or set train.on_nonfinite: mark_failed "
            "to go on without it)")
    failed_at[new] = iteration


def split_members(members: list[Member], workers: int) -> list[list[Member]]:
    """Contiguous, near-equal groups of members, one per worker (fewer if there are few members;
    never a group of one, see :mod:`icil.parallel`)."""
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
        diagnostics={k: np.concatenate([p.diagnostics[k] for p in parts]) for k in parts[0].diagnostics},
    )


def train_parallel(job: TrainJob, runtime: RuntimeConfig) -> TrainResult:
    """Train ``job`` with its members split into :func:`icil.parallel.group_count` groups, on the
    executor ``runtime`` names (one local group: in this process)."""
    groups = split_members(job.members, group_count(runtime))
    if len(groups) == 1 and runtime.executor == "local":
        return train_members(job)
    jobs = [dataclasses.replace(job, members=g) for g in groups]
    return merge_results(map_jobs(train_members, jobs, runtime, f"train {job.env_name}/{job.method}", huge_pages=True))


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
    save_versioned(path, CHECKPOINT_VERSION, {
        "method": method, "env": env, "task": task.to_dict(), "members": [m.__dict__ for m in result.members],
        "failed": result.failed.tolist(), "state_dict": result.state_dict})


def load_checkpoint(path: Path) -> Checkpoint:
    """Read a checkpoint; a missing, corrupt or foreign file raises ValueError naming it."""
    raw = load_versioned(path, CHECKPOINT_VERSION, "trained model", "the train stage")
    return Checkpoint(raw["method"], raw["env"], TaskSpec.from_dict(raw["task"]), [Member(**m) for m in raw["members"]],
                      np.asarray(raw["failed"], bool), raw["state_dict"])


def select_state(state_dict: dict[str, torch.Tensor], index: list[int]) -> dict[str, torch.Tensor]:
    """The weights of members ``index`` (every tensor carries the member axis first)."""
    idx = torch.as_tensor(index, dtype=torch.long)
    return {k: v.index_select(0, idx).clone() for k, v in state_dict.items()}
