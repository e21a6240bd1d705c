"""Stage `demos`: expert demonstrations in every training environment of one task."""

from __future__ import annotations

from pathlib import Path

from icil.config import ConfigError
from icil.data import frames
from icil.data.collect import collect_demonstrations
from icil.data.demos import save
from icil.params import Params
from icil.stage import load_expert, parse_args, repo_root, setup
from icil.tracking import flatten, stage_run


def main() -> None:
    args = parse_args("Collect expert demonstrations in the training environments.", "env", "experts", "out",
                      setups=True)
    params = setup(args.params, args.set, args.setup, args.profile)
    gym_id = params.env(args.env).gym_id
    atari = params.env(args.env).atari
    if atari is not None:
        try:
            frames.check_memory(len(atari.train_angles) * params.demos.trajectories_per_env, atari.max_episode_steps,
                                atari.screen_size, atari.memory_gb, "demos.trajectories_per_env")
        except ConfigError as err:
            raise SystemExit(f"error: {err}") from None
    expert = load_expert(Path(args.experts))
    with stage_run(params.tracking.enabled, repo_root(), "demos", f"demos@{args.env}", {"env": args.env},
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"spurious": params.spurious, "demos": params.demos, "seed": params.grid.seed}))
        if atari is None:
            demos = collect_demonstrations(args.env, gym_id, expert.act, params.spurious,
                                           params.demos.trajectories_per_env, params.grid.seed)
            save(demos, Path(args.out))
        else:
            demos = collect_frames(args.env, params, expert.act)
            frames.save(demos, Path(args.out))
        per_env = {f"return_env{e}": float(demos.episode_returns[demos.episode_env == e].mean())
                   for e in range(demos.n_envs)}
        tracker.log_metrics({"transitions": len(demos.actions), **per_env})
        print(f"{args.env}: {len(demos.episode_env)} episodes, {len(demos.actions)} transitions, "
              + ", ".join(f"{k} {v:.2f}" for k, v in per_env.items()))


def collect_frames(env: str, params: Params, act) -> frames.FrameDemonstrations:
    """The expert's episodes in every rotated training environment of an Atari task."""
    atari = params.env(env).atari
    return frames.collect(params.env(env).gym_id, atari, act, params.demos.trajectories_per_env, params.grid.seed,
                          params.spurious.next_state_horizon, atari.pool, {"env": env})


if __name__ == "__main__":
    main()
