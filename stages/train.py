"""Stage `train`: every member (N_traj x repetition) of one (task, method) as one batched model into
``--out``; the members' table into ``--summary`` and the curves per N_traj into ``--curves`` (small
git-tracked results, :mod:`icil.results`)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

from icil.envs.registry import task_info
from icil.methods.base import TaskSpec
from icil.model_artifact import CONFIG, model_config
from icil.results import curves_table
from icil.stage import (
    atomic_dir,
    atomic_write_text,
    grid_members,
    load_demos,
    parse_args,
    provenance_columns,
    repo_root,
    setup,
    stage_name,
    train_slice,
    write_json,
)
from icil.tracking import file_digest, flatten, stage_run, training_children
from icil.training import TrainJob, save_checkpoint


def main() -> None:
    args = parse_args("Train every member of one (task, method) slice.", "env", "method", "demos", "ebm", "out",
                      "summary", "curves")
    params = setup(args.params, args.set, profile=args.profile, cluster=True)
    method_cfg = params.method(args.method)
    demos_path = Path(args.demos)
    demos = load_demos(demos_path)
    env_cfg = params.env(args.env)
    task = TaskSpec(demos.obs_shape, task_info(demos.meta["gym_id"]).n_actions, demos.n_envs,
                    env_cfg.encoder, env_cfg.decoder, args.env)
    members, stride = grid_members(params, args.env)
    job = TrainJob(params.method_kind(args.method), method_cfg, task, params.train, demos_path, members,
                   stride, args.env, params.runtime.progress,
                   params.runtime.torch_threads, Path(args.ebm) / "model.pt", params.runtime.device)
    tags = {"env": args.env, "method": args.method}
    with stage_run(params.tracking.enabled, repo_root(), "train", f"train@{args.env}-{args.method}", tags,
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"train": params.train, "method": method_cfg, "n_members": len(members)}))
        result = train_slice(stage_name(f"train@{args.env}-{args.method}"), job, params)
        table = pd.DataFrame({
            "env": args.env, "method": args.method,
            "n_traj": [m.n_traj for m in members], "repetition": [m.repetition for m in members],
            "seed": [m.seed for m in members], "failed": result.failed, "failed_at": result.failed_at,
            **{f"final_{k}": v[-1] for k, v in result.history.items()},
            **result.diagnostics,
            **provenance_columns(params),
        })
        with atomic_dir(Path(args.out)) as tmp:
            save_checkpoint(tmp / "model.pt", args.method, args.env, task, result)
            np.savez(tmp / "history.npz", iterations=result.iterations, **result.history)
        atomic_write_text(Path(args.summary), table.to_csv(index=False))
        curves = curves_table(result.iterations, result.history, [m.n_traj for m in members], result.failed)
        atomic_write_text(Path(args.curves), curves.to_csv(index=False))
        tracker.log_metrics({"wall_seconds": result.wall_seconds, "failed_members": int(result.failed.sum()),
                             "final_loss_mean": float(np.nanmean(result.history["loss"][-1]))})
        model = Path(args.out) / "model.pt"
        tracker.log_tags({"model.sha256": file_digest(model)})
        tracker.log_artifact(model, "model")
        with tempfile.TemporaryDirectory() as tmp:  # model.json beside model.pt in the run's artifacts only
            write_json(Path(tmp) / CONFIG, model_config(params.method_kind(args.method), method_cfg, params.train))
            tracker.log_artifact(Path(tmp) / CONFIG, "model")
        tracker.log_children(training_children(lambda m: f"n{m.n_traj}-r{m.repetition}", tags, members,
                                               ("n_traj", "repetition", "seed"), result.history, result.iterations,
                                               result.failed))
    print(f"train {args.env}/{args.method}: {len(members)} members in {result.wall_seconds:.1f} s, "
          f"{int(result.failed.sum())} failed")


if __name__ == "__main__":
    main()
