"""The one place where work is spread over worker processes (``runtime.workers``), or over a Ray cluster
(``runtime.executor: ray``, :mod:`icil.cluster`): the member groups of the train, ebm and MIMIC stages
and the evaluation jobs.

Results must not depend on the split. Member-batched operators give each member the same bits
whatever its neighbours, with one exception among torch's operators: ``bmm`` over a single matrix
with a one-column output takes a matrix-vector kernel that rounds differently from the batched one.
So no group ever holds a single member when there are two or more.

Workers are started with ``spawn`` (a clean interpreter, no forked torch state) and inherit the
parent's environment, so the operator choice made by the stage (:mod:`icil.nn.accel`) holds in them.
They share one tqdm lock and draw their progress bars on lines of their own (``position``), so that
the bars of a stage's workers never overwrite each other.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from icil.nn.allocator import huge_pages_for_workers

if TYPE_CHECKING:
    from icil.config import RuntimeConfig


@dataclass(frozen=True)
class MethodJob:
    """What every job of one method's members carries to a worker (picklable; the subclasses add
    their own fields: :class:`icil.training.TrainJob`, :class:`icil.evaluation.EvalJob`)."""

    FILE_FIELDS: ClassVar[tuple[str, ...]] = ()
    """Fields naming files the job reads (sent with it to a Ray worker, :mod:`icil.cluster`)."""

    method: str
    """The registered method (``methods.registry``), e.g. "bc_irm"."""
    method_config: Any
    task: Any
    """The :class:`icil.methods.base.TaskSpec`."""
    train: Any
    """The :class:`icil.config.TrainConfig`."""

R = TypeVar("R")


def group_count(runtime: RuntimeConfig) -> int:
    """How many groups a stage splits its members into: ``runtime.workers`` (0: one per core here, or
    one per CPU of the Ray cluster)."""
    if runtime.executor == "ray":
        from icil.cluster import cluster_workers

        return cluster_workers(runtime)
    return runtime.n_workers()


def map_jobs(fn: Callable[[Any, int], R], jobs: Sequence[Any], runtime: RuntimeConfig, label: str, *,
             workers: int | None = None, huge_pages: bool = False) -> list[R]:
    """``[fn(job, position) ...]`` on the executor ``runtime.executor`` names: local processes
    (:func:`map_in_processes`, ``workers`` of them, default one per job) or Ray tasks
    (:func:`icil.cluster.map_on_ray`; ``label`` names the stage's work in its progress bar and errors)."""
    if runtime.executor == "ray":
        from icil.cluster import map_on_ray

        return map_on_ray(fn, jobs, runtime, label)
    return map_in_processes(fn, jobs, workers, huge_pages=huge_pages)


def member_groups(n_members: int, workers: int) -> list[np.ndarray]:
    """Contiguous, near-equal index groups [k] covering range(n_members), at most ``workers``
    of them and none of size 1 (unless n_members is 1)."""
    if n_members < 1:
        raise ValueError("member_groups needs at least one member")
    n_groups = max(1, min(workers, n_members // 2))
    return np.array_split(np.arange(n_members), n_groups)


def map_in_processes(fn: Callable[[Any, int], R], jobs: Sequence[Any], workers: int | None = None, *,
                     huge_pages: bool = False) -> list[R]:
    """``[fn(job, position) for position, job in enumerate(jobs)]`` over ``workers`` processes (default:
    one per job; in this process when that is one), in order. ``position`` is the job's progress-bar
    line among the workers. ``huge_pages``: workers run glibc's malloc on transparent huge pages
    (:func:`icil.nn.allocator.huge_pages_for_workers`)."""
    from tqdm.auto import tqdm

    n = min(workers or len(jobs), len(jobs))
    positions = [i % max(n, 1) for i in range(len(jobs))]
    if n <= 1:
        return [fn(job, 0) for job in jobs]
    context = get_context("spawn")
    lock = context.RLock()  # the workers' bars write under one lock (tqdm's own is not spawn-safe)
    tqdm.set_lock(lock)
    with contextlib.ExitStack() as stack:
        if huge_pages:
            stack.enter_context(huge_pages_for_workers())
        pool = stack.enter_context(ProcessPoolExecutor(n, mp_context=context, initializer=start_worker,
                                                       initargs=(lock, os.getpid())))
        return list(pool.map(fn, jobs, positions))


def start_worker(lock: Any, stage_pid: int) -> None:
    """A worker's start: death with the stage (:func:`die_with_parent`; a stage that died before that
    took hold already has another parent, and the worker leaves at once), then the progress-bar lock."""
    from tqdm.auto import tqdm

    die_with_parent()
    if os.getppid() != stage_pid:
        os._exit(1)
    tqdm.set_lock(lock)


PR_SET_PDEATHSIG = 1
SIGKILL = 9


def die_with_parent() -> None:
    """Have the kernel kill this worker when the stage's process dies, by any signal (Linux's
    PR_SET_PDEATHSIG), so that no worker outlives its stage; elsewhere a no-op."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None or not hasattr(ctypes.CDLL(name), "prctl"):
        return
    ctypes.CDLL(name).prctl(PR_SET_PDEATHSIG, SIGKILL, 0, 0, 0)
