"""Stage `mimic_train`: every repetition of one method on the two MIMIC training environments."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from icil.methods.base import TaskSpec
from icil.mimic.experiment import ENV, members
from icil.stage import atomic_dir, load_demos, parse_args, repo_root, setup, stage_name, train_slice
from icil.tracking import flatten, stage_run, training_children
from icil.training import TrainJob, save_checkpoint


def main() -> None:
    args = parse_args("Train every repetition of one method on MIMIC.", "method", "demos", "ebm", "out")
    params = setup(args.params, args.set, cluster=True)
    method_cfg = params.method(args.method)
    demos_path = Path(args.demos)
    demos = load_demos(demos_path)
    task = TaskSpec(demos.obs_dim, int(demos.meta["n_actions"]), demos.n_envs)
    group = members(demos, params.mimic.repetitions, params.grid.seed)
    job = TrainJob(params.method_kind(args.method), method_cfg, task, params.mimic_train, demos_path, group, 0, ENV,
                   params.runtime.progress, params.runtime.torch_threads, Path(args.ebm) / "model.pt", params.runtime.device)
    dataset = "synthetic" if demos.meta["synthetic"] else "mimic-iii-v1.4"
    tags = {"env": ENV, "method": args.method, "dataset": dataset, "synthetic": str(demos.meta["synthetic"]).lower()}
    with stage_run(params.tracking.enabled, repo_root(), "mimic_train", f"mimic_train@{args.method}", tags,
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"mimic_train": params.mimic_train, "method": method_cfg, "n_members": len(group)}))
        result = train_slice(stage_name(f"mimic_train@{args.method}"), job, params)
        table = pd.DataFrame({
            "env": ENV, "method": args.method, "dataset": dataset, "n_traj": [m.n_traj for m in group],
            "repetition": [m.repetition for m in group], "seed": [m.seed for m in group],
            "failed": result.failed, "failed_at": result.failed_at,
            **{f"final_{k}": v[-1] for k, v in result.history.items()}})
        with atomic_dir(Path(args.out)) as tmp:
            save_checkpoint(tmp / "model.pt", args.method, ENV, task, result)
            np.savez(tmp / "history.npz", iterations=result.iterations, **result.history)
            table.to_csv(tmp / "members.csv", index=False)
        tracker.log_metrics({"wall_seconds": result.wall_seconds, "failed_members": int(result.failed.sum())})
        tracker.log_children(training_children(lambda m: f"{ENV}-{args.method}-r{m.repetition}", tags, group,
                                               ("repetition", "seed"), result.history, result.iterations,
                                               result.failed))
    print(f"mimic_train {args.method} ({dataset}): {len(group)} members in {result.wall_seconds:.1f} s, "
          f"{int(result.failed.sum())} failed")


if __name__ == "__main__":
    main()
