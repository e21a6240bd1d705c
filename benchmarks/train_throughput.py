"""Time member-batched training against training the same members one at a time.

Usage: python benchmarks/train_throughput.py [--iterations 2000] [--sequential-sample 10] [--rounds 3]
       [--methods bc bc_irm]

For each method, the paper's CartPole grid slice of 50 members (n_traj in {1, 5, 10, 15, 20} x 10
repetitions, the train stage's seeds) trains on a scripted-controller demonstration file:
(a) batched: all members in one ``train_members`` call, in this process;
(b) sequential: one ``train_members`` call per member. By default ``--sequential-sample`` members,
    spread evenly over the grid (two of each n_traj for 10), are timed and the total is extrapolated
    linearly to all members; 50 times every member.
Each of ``--rounds`` rounds runs (a) and then (b) back to back, and the ratio printed for a method is
the median of the rounds' ratios (the machine's speed drifts by several percent within minutes).

Only the training loop is timed. Every ``train_members`` call also loads the demonstration file,
builds the members' data and the method; that setup is measured by an identical call with
``iterations=1`` and subtracted, so a timing covers ``iterations - 1`` iterations and is scaled by
``iterations / (iterations - 1)``. The last line is ``speedup_vs_sequential: <bc's ratio>``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from icil.config import EBMConfig, RuntimeConfig, TrainConfig
from icil.data.demos import Demonstrations
from icil.ebm import EnergyModel, save_energy
from icil.envs.registry import task_info
from icil.methods.base import TaskSpec
from icil.nn import accel
from icil.methods.registry import method_schema, registered_methods
from icil.seeding import member_seed
from icil.training import Member, TrainJob, train_members, train_parallel

torch.set_num_threads(1)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import scripted_cartpole_demos  # tests/ is not a package
from released_icil import RELEASED_XEON_MEMBER_ITERATIONS_PER_S, member_iterations_per_s as released_rate

ENV = "cartpole"
ROOT_SEED = 0
N_TRAJ = (1, 5, 10, 15, 20)
REPETITIONS = 10
POOL_STRIDE = max(N_TRAJ)
EPISODES_PER_ENV = REPETITIONS * POOL_STRIDE  # disjoint repetitions, as the demos/train stages use
MAX_STEPS = 200
DEFAULT_SAMPLE = 10
DEFAULT_ROUNDS = 3
"""The machine's speed drifts by several percent within minutes: each round times both sides back to
back, and the median of the rounds' ratios is reported."""


def _timed(job: TrainJob) -> tuple[float, np.ndarray]:
    """Wall seconds of one ``train_members`` call and its loss history [points, M]."""
    start = time.perf_counter()
    result = train_members(job)
    return time.perf_counter() - start, result.history["loss"]


def _loop_seconds(job: TrainJob, iterations: int) -> tuple[float, float, np.ndarray]:
    """(seconds of ``iterations`` training iterations without setup, setup seconds, loss history).

    setup = a call with iterations=1 (file load, member data, method build, one iteration); the
    difference covers iterations - 1 iterations and is scaled to ``iterations``.
    """
    one = dataclasses.replace(job, train=dataclasses.replace(job.train, iterations=1))
    setup, _ = _timed(one)
    full, loss = _timed(job)
    if full <= setup:
        raise SystemExit(f"[{job.method}] {iterations} iterations of {len(job.members)} member(s) took {full:.3f} s, "
                         f"no longer than the setup call ({setup:.3f} s): too few to time, raise --iterations")
    return (full - setup) * iterations / (iterations - 1), setup, loss


def _job(method: str, demos_path: Path, energy_path: Path, task: TaskSpec, members: list[Member],
         iterations: int) -> TrainJob:
    config = method_schema(method, f"methods.{method}")()
    train = dataclasses.replace(TrainConfig(), iterations=iterations)
    return TrainJob(method, config, task, train, demos_path, members, POOL_STRIDE, ENV, progress=False,
                    torch_threads=1, energy_path=energy_path)


ADAM_BYTES_PER_PARAMETER = 28
"""Adam's memory traffic per parameter and step: reads parameter, gradient and both moments, writes
the parameter and both moments (float32)."""


def _adam_traffic(job: TrainJob, members: int) -> str:
    """A line on the method's parameters per member and the bytes Adam streams per step for ``members``."""
    from icil.methods.registry import build_method

    model = build_method(job.method, job.method_config, job.task, job.train, [job.members[0].seed])
    per_member = sum(p.numel() for p in model.parameters())
    mb = per_member * members * ADAM_BYTES_PER_PARAMETER / 1e6
    return (f"[{job.method}] {per_member} parameters per member; Adam streams {mb:.1f} MB per step for "
            f"{members} members ({ADAM_BYTES_PER_PARAMETER} bytes per parameter)")


def _spread(n: int, sample: int) -> list[int]:
    """Indices of ``sample`` of ``n`` members spread evenly over the grid's order (n_traj-major), so
    that every n_traj is timed (its data size changes a one-member run's cache behaviour)."""
    return [i * n // sample for i in range(sample)]


def _round(job: TrainJob, iterations: int, timed: list[int]) -> tuple[float, float, list[float], float, float]:
    """One round: the batched call, then the ``timed`` members one by one, back to back.

    Returns (batched loop s, batched setup s, sequential loop s per timed member, mean sequential
    setup s, max |loss_sequential - loss_batched|)."""
    batched, setup, batched_loss = _loop_seconds(job, iterations)
    loops, setups, max_diff = [], [], 0.0
    for i in timed:
        loop, one_setup, loss = _loop_seconds(dataclasses.replace(job, members=[job.members[i]]), iterations)
        loops.append(loop)
        setups.append(one_setup)
        max_diff = max(max_diff, float(np.abs(loss[:, 0] - batched_loss[:, i]).max()))
    return batched, setup, loops, float(np.mean(setups)), max_diff


def _bench(method: str, demos_path: Path, energy_path: Path, task: TaskSpec, members: list[Member],
           iterations: int, sample: int, rounds: int) -> float:
    """Print one method's timings; returns the median over rounds of sequential / batched seconds."""
    job = _job(method, demos_path, energy_path, task, members, iterations)
    n = len(members)
    # Warm-up (lazy torch initialisation, allocator, file cache); not timed.
    train_members(dataclasses.replace(job, train=dataclasses.replace(job.train, iterations=5)))
    timed = _spread(n, sample)
    extrapolated = len(timed) < n
    print(f"[{method}] {n} members x {iterations} iterations (setup excluded: file load + data + model build "
          f"+ 1 iteration, measured by an iterations=1 call and subtracted); {rounds} round(s), each the batched "
          f"call then {len(timed)} members one by one, back to back")
    ratios, per_member, max_diff = [], {i: [] for i in timed}, 0.0
    for r in range(rounds):
        batched, setup, loops, seq_setup, diff = _round(job, iterations, timed)
        max_diff = max(max_diff, diff)
        for i, loop in zip(timed, loops):
            per_member[i].append(loop)
        measured = float(np.sum(loops))
        sequential = measured * n / len(timed)
        ratios.append(sequential / batched)
        how = (f"EXTRAPOLATED linearly to {n} members from {len(timed)} timed one by one (spread over the grid)"
               if extrapolated else f"MEASURED: all {n} members timed one by one")
        print(f"[{method}] round {r + 1}: batched {batched:6.2f} s ({n * iterations / batched:7.0f} member-iterations/s, "
              f"setup {setup:.3f} s excluded); sequential {sequential:6.2f} s {how} ({measured / len(timed):.3f} s/member, "
              f"min {min(loops):.3f} max {max(loops):.3f}; setup {seq_setup:.3f} s per call excluded); "
              f"ratio {ratios[-1]:.2f}")
    by_n: dict[int, list[float]] = {}
    for i, loops in per_member.items():
        by_n.setdefault(members[i].n_traj, []).extend(loops)
    print(f"[{method}] sequential s/member by n_traj (timed members, all rounds): "
          + ", ".join(f"n_traj={k}: {np.mean(v):.3f}" for k, v in sorted(by_n.items())))
    print(_adam_traffic(job, n))
    print(f"[{method}] same results check: max |loss_sequential - loss_batched| over {len(timed)} members "
          f"= {max_diff:.2e}")
    speedup = float(np.median(ratios))
    print(f"speedup_vs_sequential[{method}]: {speedup:.2f} (median of {rounds} round(s): "
          + ", ".join(f"{x:.2f}" for x in ratios) + ")")
    return speedup


def _gemm_gflops(size: int = 2048, repeats: int = 5) -> float:
    """Single-precision GEMM throughput of one core (GFLOP/s), best of ``repeats``."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    best = min(_seconds(lambda: a @ b) for _ in range(repeats))
    return 2 * size**3 / best / 1e9


def _seconds(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def _icil_flops_per_member_iteration(job: TrainJob) -> float:
    """Floating-point operations of one ICIL iteration of one member, counted from the layer shapes
    (every matmul of the forward and backward passes; elementwise work is not counted). torch's
    counter sees torch's own products only, so the layers run as those (same numbers) while it counts."""
    from torch.utils.flop_counter import FlopCounterMode

    from icil.data import demos as demo_io
    from icil.ebm import load_energy
    from icil.methods.registry import build_method
    from icil.nn import accel
    from icil.training import MemberData, MinibatchSampler

    members = job.members[:1]
    method = build_method("icil", job.method_config, job.task, job.train, [m.seed for m in members])
    method.set_energy_model(load_energy(job.energy_path, [m.seed for m in members]))
    data = MemberData.from_demos(demo_io.load(job.demos_path), members, job.pool_stride)
    batch = MinibatchSampler(data, members, job.train.batch_size // job.task.n_envs).sample()
    with FlopCounterMode(display=False) as counter, accel.torch_operators():
        method.train_step(batch, 0)
    return float(counter.get_total_flops())


def _bench_icil(demos_path: Path, energy_path: Path, task: TaskSpec, members: list[Member], iterations: int,
                workers: int, demos: Demonstrations) -> None:
    """ICIL on the whole machine: all members batched, split over ``workers`` processes, against the
    released code's update (its stand-in, :mod:`released_icil`: one member, one process) in this run."""
    released = released_rate(demos.observations, demos.actions, demos.next_observations, demos.env_ids,
                             task.n_actions, iterations)
    job = _job("icil", demos_path, energy_path, task, members, iterations)
    one = dataclasses.replace(job, train=dataclasses.replace(job.train, iterations=1))
    setup = _seconds(lambda: train_parallel(one, RuntimeConfig(workers=workers)))
    full = _seconds(lambda: train_parallel(job, RuntimeConfig(workers=workers)))
    loop = max(full - setup, 1e-9) * iterations / (iterations - 1)
    rate = len(members) * iterations / loop
    flops = _icil_flops_per_member_iteration(job)
    peak = _gemm_gflops() * 1e9 * workers
    print(f"[icil] {len(members)} members x {iterations} iterations over {workers} processes: {loop:.2f} s "
          f"(process start-up and setup excluded: {setup:.2f} s measured by an iterations=1 call)")
    print(f"[icil] {flops / 1e6:.2f} MFLOP per member-iteration (matmuls, forward + backward); "
          f"GEMM peak {peak / 1e9:.1f} GFLOP/s ({workers} cores x one 2048^3 sgemm each)")
    print(_adam_traffic(job, -(-len(members) // workers)) + " (one process)")
    print(f"[icil] released code's update (benchmarks/released_icil.py, one member, one process): "
          f"{released:.0f} member-iterations/s here; its original measured {RELEASED_XEON_MEMBER_ITERATIONS_PER_S:.0f} "
          f"on an Intel Xeon vCPU (ratio to that: {rate / RELEASED_XEON_MEMBER_ITERATIONS_PER_S:.2f})")
    print(f"icil_member_iterations_per_s: {rate:.0f}")
    print(f"icil_speedup_vs_released: {rate / released:.2f}")
    print(f"icil_fraction_of_gemm_peak: {flops * rate / peak:.3f}")


def _bench_cuda(method: str, demos_path: Path, energy_path: Path, task: TaskSpec, members: list[Member],
                iterations: int) -> None:
    """All members batched on the GPU (the paper's CartPole slice); prints member-iterations per second."""
    job = dataclasses.replace(_job(method, demos_path, energy_path, task, members, iterations), device="cuda")
    train_members(dataclasses.replace(job, train=dataclasses.replace(job.train, iterations=5)))  # warm-up
    torch.cuda.synchronize()
    loop, setup, _ = _loop_seconds(job, iterations)
    print(f"[{method}] cuda ({torch.cuda.get_device_name(0)}): {len(members)} members x {iterations} iterations "
          f"in {loop:.2f} s (setup {setup:.2f} s excluded)")
    print(f"cuda_member_iterations_per_s[{method}]: {len(members) * iterations / loop:.0f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=2000, help="training iterations per member (>= 2)")
    parser.add_argument("--sequential-sample", type=int, default=DEFAULT_SAMPLE,
                        help="members timed one by one, spread evenly over the grid; the sequential total is "
                             "extrapolated from them (50 times every member)")
    parser.add_argument("--rounds", type=int, default=DEFAULT_ROUNDS,
                        help="rounds of (batched call, members one by one); the ratio printed is their median")
    parser.add_argument("--methods", nargs="+", default=registered_methods(), choices=registered_methods())
    parser.add_argument("--icil-iterations", type=int, default=1000, help="iterations of the whole-machine ICIL run")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes of the ICIL run")
    parser.add_argument("--operators", choices=accel.MODES, default="auto",
                        help="our CPU operators or torch's (as runtime.operators; ICIL_OPERATORS overrides)")
    parser.add_argument("--cuda-iterations", type=int, default=500,
                        help="iterations of the CUDA throughput runs (where torch sees a GPU)")
    args = parser.parse_args()
    if args.iterations < 2:
        parser.error("--iterations must be >= 2 (one iteration is the setup measurement)")
    n_members = len(N_TRAJ) * REPETITIONS
    if not 1 <= args.sequential_sample <= n_members:
        parser.error(f"--sequential-sample must be in 1..{n_members}")
    if args.rounds < 1:
        parser.error("--rounds must be >= 1")

    accel.configure(os.environ.get(accel.ENV_VAR) or args.operators)
    print(f"machine: python {platform.python_version()}, torch {torch.__version__}, "
          f"torch threads {torch.get_num_threads()}, cpu count {os.cpu_count()}, {platform.machine()} "
          f"(the engine flushes denormals on both sides)")
    print(f"cpu_capability: {torch.backends.cpu.get_cpu_capability()}")
    print(f"operators: {accel.choice()} ({accel.reason()}; both sides of every ratio run the same operators)")
    members = [Member(n, r, member_seed(ROOT_SEED, ENV, n, r)) for n in N_TRAJ for r in range(REPETITIONS)]
    with tempfile.TemporaryDirectory() as tmp:
        demos_path = Path(tmp) / "demos.npz"
        start = time.perf_counter()
        demos = scripted_cartpole_demos(demos_path, EPISODES_PER_ENV, MAX_STEPS)
        print(f"demonstrations: scripted CartPole, {EPISODES_PER_ENV} episodes x {demos.n_envs} envs "
              f"(<= {MAX_STEPS} steps), {len(demos.actions)} transitions, built in "
              f"{time.perf_counter() - start:.1f} s (not timed below)")
        task = TaskSpec(demos.obs_dim, task_info("CartPole-v1").n_actions, demos.n_envs)
        energy_path = Path(tmp) / "energy.pt"  # untrained: timing only
        energy = EnergyModel(demos.obs_dim, EBMConfig(), [m.seed for m in members])  # on the CPU; jobs move it
        save_energy(energy_path, ENV, members, EBMConfig(), demos.obs_dim, energy.state_dict())
        if "icil" in args.methods:
            _bench_icil(demos_path, energy_path, task, members, args.icil_iterations, args.workers, demos)
        speedups = {m: _bench(m, demos_path, energy_path, task, members, args.iterations, args.sequential_sample,
                              args.rounds)
                    for m in args.methods}
        if torch.cuda.is_available():
            for method in ("bc", "icil"):
                _bench_cuda(method, demos_path, energy_path, task, members, args.cuda_iterations)
    if "bc" in speedups:
        print(f"speedup_vs_sequential: {speedups['bc']:.2f}")


if __name__ == "__main__":
    main()
