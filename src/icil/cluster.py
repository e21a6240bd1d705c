"""The Ray executor (``runtime.executor: ray``): a stage's member groups and evaluation jobs as Ray
tasks on a cluster, gathered into the same outputs as the local executor's.

What moves through Ray, not through a shared file system: each job (its arrays and configs), the
files it names (demonstrations, energy models, expert files: read by the driver, put into Ray's
object store once each and written into a temporary folder on the worker) and the results (the
trained members' weights, returns). Workers need the same pinned packages and the same ``icil``
source as the driver; :func:`connect` checks it on every node before any work. Workers draw no
progress bars and log nothing to MLflow: the driver counts finished groups and logs the runs.

A worker that dies is retried by Ray ``runtime.ray_retries`` times; a job that raises, or whose
retries are spent, stops the stage naming its member group. Member independence (see
:mod:`icil.parallel`) makes the results those of the local executor on the same kind of machine.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata
import os
import platform
import socket
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

from icil.config import ConfigError, RuntimeConfig

R = TypeVar("R")

PACKAGES = ("torch", "numpy", "gymnasium", "stable-baselines3", "ray", "box2d", "ale-py")
"""Packages whose version must match between the driver and every worker node."""

WORKER_ENV = ("ICIL_OPERATORS", "ATEN_CPU_CAPABILITY")
"""Environment variables that choose the arithmetic: passed from the driver to every worker."""

CONNECT_TIMEOUT_S = 5.0


class ClusterError(RuntimeError):
    """The cluster cannot run this stage (unreachable, wrong versions, missing GPUs, a failed group)."""


def source_digest() -> str:
    """sha256 over the ``icil`` package's source files (names and bytes): the code a node would run."""
    root = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".cpp", ".h")):
        digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def package_versions() -> dict[str, str]:
    """What a node runs: Python, the pinned packages of :data:`PACKAGES` and the ``icil`` source digest."""
    versions = {"python": platform.python_version(), "icil": source_digest()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


def version_mismatches(driver: dict[str, str], nodes: dict[str, dict[str, str]]) -> list[str]:
    """One line per (node, package) whose version differs from the driver's."""
    return [f"node {node}: {name} {theirs.get(name, 'absent')} (driver: {ours})"
            for node, theirs in nodes.items() for name, ours in driver.items() if theirs.get(name, "absent") != ours]


def _check_reachable(address: str) -> None:
    """A TCP connection to ``host:port`` (or ``ray://host:port``) within seconds, or ClusterError."""
    hostport = address.removeprefix("ray://")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"params.yaml key 'runtime.ray_address': {address!r} is not host:port, ray://host:port, "
                          "auto or local")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as err:
        raise ClusterError(f"params.yaml key 'runtime.ray_address': nothing answers at {address} ({err}); start the "
                           "cluster's head (`ray start --head`) or set runtime.executor: local") from None


def connect(runtime: RuntimeConfig) -> str:
    """Join the cluster at ``runtime.ray_address`` (``local``: a private Ray instance on this machine),
    check every node's packages against this one's and the GPUs ``runtime.device`` asks for; returns
    the device the jobs run on (``auto``: ``cuda`` when the cluster has GPUs)."""
    try:
        import ray
    except ImportError:
        raise ClusterError("runtime.executor: ray needs Ray: pip install -e '.[cluster]'") from None
    address = runtime.ray_address
    if address not in ("auto", "local"):
        _check_reachable(address)
    env = {k: os.environ[k] for k in WORKER_ENV if k in os.environ}
    options: dict[str, Any] = {"log_to_driver": False, "logging_level": "ERROR", "include_dashboard": False,
                               "runtime_env": {"env_vars": env} if env else None}
    if not ray.is_initialized():
        try:
            if address == "local":
                ray.init(num_cpus=os.cpu_count(), object_store_memory=256 * 1024**2, **options)
            else:
                ray.init(address=address, **options)
        except ConnectionError as err:
            raise ClusterError(f"params.yaml key 'runtime.ray_address': no Ray cluster at {address!r} ({err}); "
                               "start one (`ray start --head`) or set runtime.executor: local") from None
    _check_versions(ray)
    gpus = ray.cluster_resources().get("GPU", 0)
    if runtime.device == "cuda" and gpus < 1:
        raise ClusterError(f"params.yaml key 'runtime.device': cuda, but the Ray cluster at {address} has no GPU "
                           "(set runtime.device: cpu or auto, or add GPU nodes)")
    if runtime.device == "auto":
        return "cuda" if gpus >= 1 else "cpu"
    return runtime.device


def _check_versions(ray: Any) -> None:
    """Every alive node runs :func:`package_versions` (pinned to it); any difference stops the stage."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    report = ray.remote(num_cpus=0, max_retries=0)(package_versions)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    refs = {n["NodeManagerAddress"] + "/" + n["NodeID"][:8]: report.options(
        scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)).remote() for n in nodes}
    found = dict(zip(refs, ray.get(list(refs.values()))))
    wrong = version_mismatches(package_versions(), found)
    if wrong:
        raise ClusterError("the Ray cluster's workers run other packages than this driver (install the same pinned "
                           "packages and the same commit on every node):\n  " + "\n  ".join(wrong))


def describe(job: Any, index: int, total: int) -> str:
    """``member group 2/3 (n1-r0 .. n5-r9)``: which members a job holds."""
    members = getattr(job, "members", None)
    if members:
        names = [f"n{m.n_traj}-r{m.repetition}" for m in members]
        return f"member group {index + 1}/{total} ({names[0]} .. {names[-1]}, {len(names)} members)"
    seeds = getattr(job, "seeds", None)
    if seeds is not None and len(seeds) and isinstance(seeds[0], int):
        return f"member group {index + 1}/{total} (seeds {seeds[0]} .. {seeds[-1]})"
    return f"job {index + 1}/{total}"


def _input_files(job: Any) -> dict[str, Path]:
    """The job's file fields (``FILE_FIELDS`` of its class) that name a file."""
    return {name: Path(getattr(job, name)) for name in getattr(type(job), "FILE_FIELDS", ())
            if getattr(job, name) is not None}


def run_job(fn: Callable[[Any, int], R], job: Any, files: dict[str, tuple[str, Any]]) -> R:
    """On a worker: write the job's files from the object store into a temporary folder, point the job
    at them and run ``fn(job, 0)``."""
    import ray

    with tempfile.TemporaryDirectory(prefix="icil-job-") as tmp:
        local = {}
        for name, (filename, ref) in files.items():
            path = Path(tmp) / name / filename
            path.parent.mkdir()
            path.write_bytes(ray.get(ref))
            local[name] = path if isinstance(getattr(job, name), Path) else str(path)
        return fn(dataclasses.replace(job, **local), 0)


def map_on_ray(fn: Callable[[Any, int], R], jobs: Sequence[Any], runtime: RuntimeConfig, label: str) -> list[R]:
    """``[fn(job, 0) for job in jobs]`` as Ray tasks (one CPU per torch thread, one GPU on ``cuda``),
    in order; one progress bar counts finished jobs. A failed job stops the stage naming it."""
    import ray
    from tqdm.auto import tqdm

    stored: dict[Path, Any] = {}
    refs = []
    task = ray.remote(run_job).options(num_cpus=runtime.torch_threads,
                                       num_gpus=1 if getattr(jobs[0], "device", "cpu") == "cuda" else 0,
                                       max_retries=runtime.ray_retries, retry_exceptions=False)
    for job in jobs:
        files = {}
        for name, path in _input_files(job).items():
            if path not in stored:
                stored[path] = ray.put(path.read_bytes())
            files[name] = (path.name, stored[path])
        quiet = dataclasses.replace(job, progress=False) if hasattr(job, "progress") else job
        refs.append(task.remote(fn, quiet, files))
    results: list[Any] = [None] * len(jobs)
    pending = {ref: i for i, ref in enumerate(refs)}
    with tqdm(total=len(jobs), desc=f"{label} [ray: {len(jobs)} groups]", unit="group",
              disable=not runtime.progress) as bar:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(done[0])
            try:
                results[i] = ray.get(done[0])
            except ray.exceptions.RayError as err:
                for ref in pending:
                    ray.cancel(ref, force=True)
                cause = str(err).strip().splitlines()[-1] if str(err).strip() else type(err).__name__
                raise ClusterError(f"{label}: {describe(jobs[i], i, len(jobs))} failed on the Ray cluster "
                                   f"({runtime.ray_address}; retried up to {runtime.ray_retries} times if its worker "
                                   f"died): {cause}") from None
            bar.update()
    return results


def cluster_workers(runtime: RuntimeConfig) -> int:
    """How many groups to split a stage's members into on the cluster: ``runtime.workers``, or one per
    CPU the cluster has for a job of ``runtime.torch_threads`` threads."""
    import ray

    return runtime.workers or max(1, int(ray.cluster_resources().get("CPU", 1)) // runtime.torch_threads)
