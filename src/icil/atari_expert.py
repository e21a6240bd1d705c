"""A resumable SB3 PPO expert for an Atari game (BeamRider), with the RL Zoo's Atari hyperparameters.

Training to the zoo's 10 M agent steps takes most of a day on a 2-core CPU, longer than one sitting,
so it runs in calls: at the first rollout boundary after every ``checkpoint_every`` steps (and at
the end of a call) the model is saved atomically beside a ``progress.json`` (steps, wall time, the
mean game score of the last 100 training episodes), and a new call continues from the last
checkpoint toward the same ``total_timesteps``; ``steps_this_call`` bounds one call. The
learning-rate and clip-range schedules are linear over the whole budget, as in the zoo, whichever
call runs a step (they read the model's step count, not one call's progress).

``python -m icil.atari_expert --env BeamRiderNoFrameskip-v4 --out <folder>`` trains (or continues), on CUDA
when torch sees a GPU (``--device``); ``--threads`` sets torch's CPU threads (1 by default).
``--pin experts/beamrider`` writes the last checkpoint as the pinned demonstrator (:func:`pin`).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ZOO_ATARI_PPO = {"n_steps": 128, "n_epochs": 4, "batch_size": 256, "learning_rate": 2.5e-4, "clip_range": 0.1,
                 "vf_coef": 0.5, "ent_coef": 0.01}
"""RL Zoo's `atari` entry of hyperparams/ppo.yml; learning_rate and clip_range decay linearly to 0."""
ZOO_N_ENVS = 8
ZOO_FRAME_STACK = 4
ZOO_TIMESTEPS = 10_000_000
CHECKPOINT = "checkpoint.zip"
PROGRESS = "progress.json"


@dataclass(frozen=True)
class AtariExpertRun:
    env_id: str
    out: Path
    total_timesteps: int = ZOO_TIMESTEPS
    checkpoint_every: int = 100_000
    steps_this_call: int | None = None  # None: to the end of the budget
    seed: int = 0
    n_envs: int = ZOO_N_ENVS
    device: str = "cpu"  # a torch device name: cpu or cuda
    threads: int = 1  # torch's intra-op threads on the CPU


SCHEDULES = ("learning_rate", "lr_schedule", "clip_range")
"""Held by the trainer, not the checkpoint (they refer to the model)."""


class BudgetSchedule:
    """``start`` times the fraction of ``total`` steps the model has left (SB3's own progress covers
    one call only)."""

    def __init__(self, start: float, total: int) -> None:
        self.start, self.total, self.model = start, total, None

    def __call__(self, _progress_remaining: float) -> float:
        done = self.model.num_timesteps if self.model is not None else 0
        return self.start * max(0.0, 1.0 - done / self.total)


def make_env(env_id: str, n_envs: int, seed: int):
    """The zoo's Atari set-up: SB3's AtariWrapper (frame skip 4, 84 x 84 grey, no-op starts, episodic
    life, fire reset, reward clipping) on ``n_envs`` environments, 4 frames stacked."""
    import ale_py
    import gymnasium as gym
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    gym.register_envs(ale_py)
    return VecFrameStack(make_atari_env(env_id, n_envs=n_envs, seed=seed), n_stack=ZOO_FRAME_STACK)


def _save_atomic(model, folder: Path, progress: dict) -> None:
    """The checkpoint, then its progress record, each through a temp file and a rename."""
    tmp = folder / f".{CHECKPOINT}.tmp.zip"
    model.save(str(tmp), exclude=list(SCHEDULES))
    os.replace(tmp, folder / CHECKPOINT)
    tmp_json = folder / f".{PROGRESS}.tmp"
    tmp_json.write_text(json.dumps(progress, indent=2) + "\n")
    os.replace(tmp_json, folder / PROGRESS)


def train(run: AtariExpertRun) -> dict:
    """Train or continue; returns the final progress record."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from icil.experts import quiet_logger, safe_custom_objects

    torch.set_num_threads(run.threads)
    run.out.mkdir(parents=True, exist_ok=True)
    env = make_env(run.env_id, run.n_envs, run.seed)
    checkpoint, progress_file = run.out / CHECKPOINT, run.out / PROGRESS
    progress = json.loads(progress_file.read_text()) if progress_file.exists() else {
        "env_id": run.env_id, "total_timesteps": run.total_timesteps, "hyperparams": ZOO_ATARI_PPO,
        "n_envs": run.n_envs, "frame_stack": ZOO_FRAME_STACK, "seed": run.seed, "wall_seconds": 0.0, "history": []}
    lr = BudgetSchedule(ZOO_ATARI_PPO["learning_rate"], run.total_timesteps)
    clip = BudgetSchedule(ZOO_ATARI_PPO["clip_range"], run.total_timesteps)
    if checkpoint.exists():
        # a resumed checkpoint runs no code it carries

        model = PPO.load(str(checkpoint), env=env, device=run.device, learning_rate=lr, clip_range=clip,
                         custom_objects=safe_custom_objects(checkpoint, PPO))
    else:
        model = PPO("CnnPolicy", env, seed=run.seed, device=run.device, verbose=0,
                    **{**ZOO_ATARI_PPO, "learning_rate": lr, "clip_range": clip})
    lr.model = clip.model = model
    model.set_logger(quiet_logger())
    started = time.perf_counter()
    wall_before = progress["wall_seconds"]

    class Checkpoints(BaseCallback):
        """Saves at rollout boundaries (after the update), so a checkpoint holds every step it counts."""

        def __init__(self) -> None:
            super().__init__()
            self.next = (model.num_timesteps // run.checkpoint_every + 1) * run.checkpoint_every

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= self.next:
                self.next += run.checkpoint_every
                record(model)

        def _on_step(self) -> bool:
            return True

    def record(m) -> None:
        returns = [float(info["r"]) for info in m.ep_info_buffer]
        progress["wall_seconds"] = wall_before + time.perf_counter() - started
        progress["history"].append({"timesteps": int(m.num_timesteps), "wall_seconds": progress["wall_seconds"],
                                    "train_return_last100": float(np.mean(returns)) if returns else None})
        _save_atomic(m, run.out, progress)
        print(f"{run.env_id}: {m.num_timesteps} steps, {progress['wall_seconds'] / 3600:.2f} h, "
              f"game score of the last 100 training episodes {progress['history'][-1]['train_return_last100']}",
              flush=True)

    remaining = run.total_timesteps - model.num_timesteps
    if run.steps_this_call is not None:
        remaining = min(remaining, run.steps_this_call)
    if remaining > 0:
        model.learn(total_timesteps=remaining, callback=Checkpoints(), reset_num_timesteps=False)
        if not progress["history"] or progress["history"][-1]["timesteps"] != model.num_timesteps:
            record(model)
    env.close()
    return progress


def pin(folder: Path, dest: Path) -> dict:
    """The last checkpoint of the training ``folder`` as a pinned demonstrator in ``dest``: ``model.zip``
    (:func:`icil.experts.save_model`: its bytes depend on the weights and settings only) and
    ``training.json`` (how it was trained, from ``progress.json``). Returns the training record."""
    import platform

    import stable_baselines3
    from stable_baselines3 import PPO

    from icil.experts import MODEL_FILE, safe_custom_objects, save_model

    checkpoint, progress_file = folder / CHECKPOINT, folder / PROGRESS
    for path in (checkpoint, progress_file):
        if not path.exists():
            raise SystemExit(f"error: {path} not found (train with `python -m icil.atari_expert --out {folder}`)")
    progress = json.loads(progress_file.read_text())
    model = PPO.load(str(checkpoint), device="cpu", custom_objects=safe_custom_objects(checkpoint, PPO))
    last = progress["history"][-1]
    record = {"gym_id": progress["env_id"],
              "trained_by": f"python -m icil.atari_expert (RL Zoo Atari PPO) on {platform.machine()}, torch "
                            f"{torch.__version__}, stable-baselines3 {stable_baselines3.__version__}",
              "trained_with": {"algo": "ppo", "hyperparams": progress["hyperparams"], "n_envs": progress["n_envs"],
                               "frame_stack": progress["frame_stack"], "seed": progress["seed"],
                               "schedule_timesteps": progress["total_timesteps"]},
              "training": {"timesteps": int(model.num_timesteps), "wall_hours": round(last["wall_seconds"] / 3600, 2),
                           "train_return_last100": last["train_return_last100"], "history": progress["history"]}}
    if record["training"]["timesteps"] != last["timesteps"]:
        raise SystemExit(f"error: {checkpoint} holds {model.num_timesteps} steps, {progress_file} "
                         f"{last['timesteps']}: not the same run")
    # A demonstrator acts and is never trained further here: a fresh optimizer drops Adam's moments
    # (two thirds of the checkpoint), so the committed file holds the weights and settings only.
    policy = model.policy
    policy.optimizer = policy.optimizer_class(policy.parameters(), lr=policy.optimizer.param_groups[0]["lr"],
                                              **policy.optimizer_kwargs)
    dest.mkdir(parents=True, exist_ok=True)
    tmp = dest / f".{MODEL_FILE}.tmp"
    save_model(model, tmp)
    os.replace(tmp, dest / MODEL_FILE)
    tmp_json = dest / ".training.json.tmp"
    tmp_json.write_text(json.dumps(record, indent=2, sort_keys=True) + "\n")
    os.replace(tmp_json, dest / "training.json")
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="BeamRiderNoFrameskip-v4")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--timesteps", type=int, default=ZOO_TIMESTEPS)
    parser.add_argument("--checkpoint-every", type=int, default=100_000)
    parser.add_argument("--steps-this-call", type=int, default=None, help="stop this call after about this many")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"),
                        help="auto: cuda when torch sees a GPU, else cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch's intra-op threads on the CPU")
    parser.add_argument("--pin", type=Path, default=None, metavar="DEST",
                        help="train nothing: write --out's last checkpoint to DEST as a pinned demonstrator")
    args = parser.parse_args()
    if args.pin is not None:
        record = pin(args.out, args.pin)
        print(f"pinned {args.out / CHECKPOINT} ({record['training']['timesteps']} steps) -> {args.pin}")
        return
    if args.device == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: torch sees no GPU on this machine")
    device = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    train(AtariExpertRun(args.env, args.out, args.timesteps, args.checkpoint_every, args.steps_this_call, args.seed,
                         device=device, threads=args.threads))


if __name__ == "__main__":
    main()
