"""Training throughput of the convolutional members (BeamRider's networks, appendix E.2) on this machine.

Usage: python benchmarks/cnn_throughput.py [--methods bc icil] [--members 4] [--iterations 20]
       [--device cpu|cuda] [--batch-size 32]

Every method trains ``--members`` members on synthetic frame demonstrations of BeamRider's shape
(4 stacked 84x84 frames, 9 actions, 2 training environments) with the task's encoder and decoder
from params.yaml, (a) all members in one batched model and (b) one member alone; only the training
loop is timed (after a warm-up call, a call with one iteration, the setup, is subtracted). It prints, per method,
``cnn_member_iterations_per_s[<method>]`` for (a) and (b) and their ratio, and the seconds of one
member-iteration, from which a profile's training time is members x iterations x that (x the
methods). Frames are random: the timing does not depend on the pixels.
"""

from __future__ import annotations

import argparse
import os
import dataclasses
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from icil.config import EBMConfig, TrainConfig
from icil.data.frames import FrameEpisode, build, save
from icil.ebm import EnergyModel, save_energy
from icil.methods.base import TaskSpec
from icil.methods.registry import method_schema
from icil.nn import accel
from icil.params import load_params
from icil.seeding import member_seed
from icil.training import Member, TrainJob, train_members

REPO = Path(__file__).resolve().parents[1]
TASK = "beamrider"
N_ACTIONS = 9
EPISODES_PER_ENV = 4
EPISODE_STEPS = 120


def synthetic_demos(path: Path, screen: int, stack: int) -> None:
    """Random uint8 frames in BeamRider's shape, ``EPISODES_PER_ENV`` episodes per training environment."""
    rng = np.random.default_rng(0)
    episodes = [FrameEpisode(rng.integers(0, 256, (EPISODE_STEPS + 1, screen, screen), dtype=np.uint8),
                             rng.integers(0, N_ACTIONS, EPISODE_STEPS), env, rank, 0.0)
                for env in range(2) for rank in range(EPISODES_PER_ENV)]
    save(build(episodes, stack, 1, {"env": TASK, "gym_id": "BeamRiderNoFrameskip-v4"}), path)


def loop_seconds(job: TrainJob) -> float:
    """Seconds of ``job``'s training loop: the full call minus a one-iteration call (the setup)."""
    def timed(j: TrainJob) -> float:
        start = time.perf_counter()
        train_members(j)
        return time.perf_counter() - start

    one = dataclasses.replace(job, train=dataclasses.replace(job.train, iterations=1))
    timed(one)  # warm-up: the first call also builds the convolution kernels of these shapes
    setup = timed(one)
    return (timed(job) - setup) * job.train.iterations / (job.train.iterations - 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--methods", nargs="+", default=["bc", "icil"])
    parser.add_argument("--members", type=int, default=4)
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    accel.configure(os.environ.get(accel.ENV_VAR) or "auto")
    params = load_params(REPO / "params.yaml")
    env = params.env(TASK)
    frame = (env.atari.frame_stack, env.atari.screen_size, env.atari.screen_size)
    task = TaskSpec(frame, N_ACTIONS, 2, env.encoder, env.decoder, TASK)
    members = [Member(1 + i // 2, i % 2, member_seed(0, TASK, 1 + i // 2, i % 2)) for i in range(args.members)]
    train = dataclasses.replace(TrainConfig(), iterations=args.iterations, batch_size=args.batch_size)
    print(f"machine: {platform.processor() or platform.machine()}, device {args.device}, "
          f"cpu_capability {torch.backends.cpu.get_cpu_capability()}, operators {accel.choice()}, "
          f"torch {torch.__version__}, 1 thread")
    print(f"frames {list(frame)}, {args.members} members, batch {args.batch_size}, {args.iterations} iterations")
    with tempfile.TemporaryDirectory() as tmp:
        demos, energy = Path(tmp) / "demos.npz", Path(tmp) / "energy.pt"
        synthetic_demos(demos, frame[1], frame[0])
        seeds = [m.seed for m in members]
        model = EnergyModel(frame, EBMConfig(), seeds, env.encoder)
        save_energy(energy, TASK, members, EBMConfig(), frame, model.state_dict(), env.encoder)
        for method in args.methods:
            job = TrainJob(method, method_schema(method, f"methods.{method}")(), task, train, demos, members,
                           EPISODES_PER_ENV // 2, TASK, progress=False, torch_threads=1, energy_path=energy,
                           device=args.device)
            batched = loop_seconds(job)
            alone = loop_seconds(dataclasses.replace(job, members=members[:1]))
            rate_batched = args.members * args.iterations / batched
            rate_alone = args.iterations / alone
            print(f"[{method}] cnn_member_iterations_per_s[{method}]: {rate_batched:.2f} batched, "
                  f"{rate_alone:.2f} alone (ratio {rate_batched / rate_alone:.2f}); "
                  f"{1 / rate_batched:.3f} s per member-iteration")


if __name__ == "__main__":
    main()
