"""Time one CartPole slice on the Ray executor against the local one (worker processes), on this machine.

Usage: python benchmarks/ray_overhead.py [--method bc] [--iterations 10000] [--rounds 2] [--address local]

The paper's CartPole grid slice of 50 members (n_traj in {1, 5, 10, 15, 20} x 10 repetitions, the
train stage's seeds) trains on a scripted-controller demonstration file, split into one member group
per core: (a) local: ``train_parallel`` with ``runtime.executor: local`` (spawned worker processes);
(b) ray: the same call with ``runtime.executor: ray`` on the cluster at ``--address`` (``local``: a
private Ray instance on this machine with one CPU per core; joining it is timed once, apart). Each
round runs (a) then (b) back to back; the ratio printed is the median of the rounds' ratios, and the
members' weights of both are checked to be identical. The last line is ``ray_overhead: <ratio>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from icil.cluster import connect
from icil.config import RuntimeConfig, TrainConfig
from icil.envs.registry import task_info
from icil.methods.base import TaskSpec
from icil.methods.registry import method_schema, registered_methods
from icil.nn import accel
from icil.seeding import member_seed
from icil.training import Member, TrainJob, train_parallel

torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import scripted_cartpole_demos  # tests/ is not a package

ENV = "cartpole"
N_TRAJ = (1, 5, 10, 15, 20)
REPETITIONS = 10
POOL_STRIDE = max(N_TRAJ)
MAX_STEPS = 200


def _seconds(job: TrainJob, runtime: RuntimeConfig) -> tuple[float, dict[str, torch.Tensor]]:
    start = time.perf_counter()
    result = train_parallel(job, runtime)
    return time.perf_counter() - start, result.state_dict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="bc", choices=registered_methods())
    parser.add_argument("--iterations", type=int, default=10_000, help="training iterations (the paper's: 10000)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="member groups (one per core)")
    parser.add_argument("--address", default="local", help="runtime.ray_address (local: a private instance)")
    args = parser.parse_args()
    accel.configure(os.environ.get(accel.ENV_VAR) or "auto")
    print(f"machine: python {platform.python_version()}, torch {torch.__version__}, cpu count {os.cpu_count()}, "
          f"cpu_capability {torch.backends.cpu.get_cpu_capability()}, operators {accel.choice()}")
    local = RuntimeConfig(workers=args.workers, progress=False)
    remote = dataclasses.replace(local, executor="ray", ray_address=args.address)
    start = time.perf_counter()
    connect(remote)
    print(f"joining the Ray cluster ({args.address}): {time.perf_counter() - start:.1f} s (once per stage; not in "
          "the ratio)")
    members = [Member(n, r, member_seed(0, ENV, n, r)) for n in N_TRAJ for r in range(REPETITIONS)]
    with tempfile.TemporaryDirectory() as tmp:
        demos_path = Path(tmp) / "demos.npz"
        demos = scripted_cartpole_demos(demos_path, REPETITIONS * POOL_STRIDE, MAX_STEPS)
        task = TaskSpec(demos.obs_dim, task_info("CartPole-v1").n_actions, demos.n_envs)
        job = TrainJob(args.method, method_schema(args.method, f"methods.{args.method}")(), task,
                       dataclasses.replace(TrainConfig(), iterations=args.iterations), demos_path, members,
                       POOL_STRIDE, ENV, progress=False)
        ratios = []
        for r in range(args.rounds):
            here, ours = _seconds(job, local)
            there, theirs = _seconds(job, remote)
            if any(not torch.equal(ours[k], theirs[k]) for k in ours):
                raise SystemExit("the Ray executor's members differ from the local executor's")
            ratios.append(there / here)
            print(f"round {r + 1}: {args.method} slice of {len(members)} members, {args.iterations} iterations, "
                  f"{args.workers} groups: local {here:.1f} s, ray {there:.1f} s, ratio {there / here:.3f} "
                  "(members identical)")
    print(f"ray_overhead: {statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
