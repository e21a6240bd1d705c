"""Stage `demos`: expert demonstrations in every training environment of one task."""

from __future__ import annotations

from pathlib import Path

from icil.data.collect import collect_demonstrations
from icil.data.demos import save
from icil.stage import load_expert, parse_args, repo_root, setup
from icil.tracking import flatten, stage_run


def main() -> None:
    args = parse_args("Collect expert demonstrations in the training environments.", "env", "experts", "out",
                      setups=True)
    params = setup(args.params, args.set, args.setup)
    gym_id = params.env(args.env).gym_id
    expert = load_expert(Path(args.experts))
    with stage_run(params.tracking.enabled, repo_root(), "demos", f"demos@{args.env}", {"env": args.env},
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"spurious": params.spurious, "demos": params.demos, "seed": params.grid.seed}))
        demos = collect_demonstrations(args.env, gym_id, expert.act, params.spurious,
                                       params.demos.trajectories_per_env, params.grid.seed)
        save(demos, Path(args.out))
        per_env = {f"return_env{e}": float(demos.episode_returns[demos.episode_env == e].mean())
                   for e in range(demos.n_envs)}
        tracker.log_metrics({"transitions": len(demos.actions), **per_env})
        print(f"{args.env}: {len(demos.episode_env)} episodes, {len(demos.actions)} transitions, "
              + ", ".join(f"{k} {v:.2f}" for k, v in per_env.items()))


if __name__ == "__main__":
    main()
