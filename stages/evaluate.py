"""Stage `evaluate`: every member of one (task, method) in its test environment and in training env 0."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from icil.envs import spurious
from icil.evaluation import EvalEnv, EvalJob, run_eval_job, scaled_return
from icil.parallel import map_jobs
from icil.seeding import derive_seed, episode_seeds, held_out_env_seed
from icil.cluster import ClusterError
from icil.stage import (
    atomic_write_text,
    check_members_trained,
    expert_files,
    parse_args,
    provenance_columns,
    read_json,
    repo_root,
    setup,
    stage_name,
    write_json,
)
from icil.tracking import ChildRun, Link, file_digest, flatten, stage_run
from icil.training import load_checkpoint, select_state


def slice_metrics(table: pd.DataFrame) -> dict[str, float]:
    """The slice's DVC metrics: mean scaled return per environment and the test action match, over
    the members that did not fail (4 decimals)."""
    ok = table[~table.failed]
    out = {f"{split}_return": round(float(part.scaled_return.mean()), 4) for split, part in ok.groupby("split")}
    out["test_action_match"] = round(float(ok[ok.split == "test"].action_match.mean()), 4)
    return out


def results_table(env: str, method: str, ckpt, keys: list, results: list, splits: dict[str, int], n_noise: int,
                  random_ret: float, expert_ret: float) -> pd.DataFrame:
    """One row per member and split: its returns, scaled return and action match (failed members: NaN
    rows marked ``failed``), sorted by split, N_traj and repetition."""
    rows = []
    for (split, chunk), res in zip(keys, results):
        for j, i in enumerate(chunk):
            m = ckpt.members[i]
            rows.append({"env": env, "method": method, "n_traj": m.n_traj, "repetition": m.repetition,
                         "seed": m.seed, "split": split, "n_noise": n_noise,
                         "mean_return": res.mean_return[j], "std_return": res.std_return[j],
                         "scaled_return": float(scaled_return(res.mean_return[j], random_ret, expert_ret)),
                         "action_match": res.action_match[j], "mean_length": res.mean_length[j],
                         "n_episodes": splits[split], "failed": False})
    for i in np.flatnonzero(ckpt.failed):
        m = ckpt.members[i]
        for split, episodes in splits.items():
            if episodes:
                rows.append({"env": env, "method": method, "n_traj": m.n_traj,
                             "repetition": m.repetition, "seed": m.seed, "split": split, "n_noise": n_noise,
                             "mean_return": np.nan, "std_return": np.nan, "scaled_return": np.nan,
                             "action_match": np.nan, "mean_length": np.nan, "n_episodes": 0, "failed": True})
    return pd.DataFrame(rows).sort_values(["split", "n_traj", "repetition"]).reset_index(drop=True)


def main() -> None:
    args = parse_args("Evaluate every member of one (task, method) slice.", "env", "method", "model", "experts",
                      "table3", "out", setups=True, optional=("metrics",))
    params = setup(args.params, args.set, args.setup, args.profile, cluster=True)
    gym_id = params.env(args.env).gym_id
    spec = params.spurious
    try:
        ckpt = load_checkpoint(Path(args.model) / "model.pt")
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    if ckpt.method != args.method or ckpt.env != args.env:
        raise SystemExit(f"error: {args.model} holds {ckpt.env}/{ckpt.method}, not {args.env}/{args.method}")
    experts = Path(args.experts)
    table3 = read_json(Path(args.table3), "Table 3 measurements")
    random_ret = table3[params.experts.random_baseline]["mean"]
    expert_ret = table3["expert"]["mean"]
    model_file, vecnorm = expert_files(experts)
    root = params.grid.seed
    atari = params.env(args.env).atari
    train_episodes = params.evaluate.train_episodes if args.env in params.evaluate.train_split_envs else 0
    splits = {"test": params.evaluate.test_episodes, "train": train_episodes}
    ok = [i for i, failed in enumerate(ckpt.failed) if not failed]
    stage = stage_name(f"evaluate@{args.env}-{args.method}")
    check_members_trained(stage, ckpt.members, ckpt.failed, [-1] * len(ckpt.members))
    jobs, keys = [], []
    for split, episodes in splits.items():
        if episodes == 0:
            continue
        per_chunk = max(1, params.evaluate.chunk_slots // episodes)
        for start in range(0, len(ok), per_chunk):
            chunk = ok[start:start + per_chunk]
            members = [ckpt.members[i] for i in chunk]
            if atari is not None:  # the frames turned by the test angle, or by training environment 0's
                envs = []
            elif split == "test":
                envs = [EvalEnv(spurious.test_matrix(spec, held_out_env_seed(root, args.env, m.repetition)),
                                spurious.env_index_value(spec, None)) for m in members]
            else:
                envs = [EvalEnv(spurious.train_matrix(spec, 0), spurious.env_index_value(spec, 0)) for _ in members]
            seeds = [episode_seeds(root, args.env, "eval", split, m.repetition, count=episodes) for m in members]
            jobs.append(EvalJob(params.method_kind(args.method), params.method(args.method), ckpt.task, params.train, members,
                                select_state(ckpt.state_dict, chunk), gym_id, envs, seeds, spec,
                                str(model_file), str(vecnorm) if vecnorm else None,
                                derive_seed(root, args.env, "eval-state-noise", split, start),
                                params.runtime.torch_threads, params.runtime.progress, params.runtime.device,
                                atari, 0.0 if atari is None else
                                atari.test_angle if split == "test" else atari.train_angles[0]))
            keys.append((split, chunk))
    tags = {"env": args.env, "method": args.method}
    links = {"train": Link("train", "model.sha256", file_digest(Path(args.model) / "model.pt"))}
    with stage_run(params.tracking.enabled, repo_root(), "evaluate", f"evaluate@{args.env}-{args.method}", tags,
                   params.tracking.experiment_prefix, links) as tracker:
        tracker.log_params({"test_episodes": splits["test"], "train_episodes": splits["train"],
                            "random_baseline": params.experts.random_baseline, "random_return": random_ret,
                            "expert_return": expert_ret, **flatten({"spurious": spec})})
        try:
            results = map_jobs(run_eval_job, jobs, params.runtime, f"evaluate {args.env}/{args.method}",
                               workers=params.runtime.n_workers())
        except ClusterError as err:
            raise SystemExit(f"error: stage {stage}: {err}") from None
        table = results_table(args.env, args.method, ckpt, keys, results, splits, spec.n_noise, random_ret,
                              expert_ret).assign(**provenance_columns(params))
        broken = table[~table.failed & ~np.isfinite(table[["mean_return", "action_match"]]).all(axis=1)]
        if len(broken):
            r = broken.iloc[0]
            raise SystemExit(f"error: stage {stage}: member n{r.n_traj}-r{r.repetition} has a non-finite "
                             f"{'return' if not np.isfinite(r.mean_return) else 'action match'} in the {r.split} "
                             "environments (its policy acts on non-finite observations or scores)")
        out = Path(args.out)
        atomic_write_text(out, table.to_csv(index=False))
        if args.metrics:
            write_json(Path(args.metrics), slice_metrics(table))
        summary = table[~table.failed].groupby(["split", "n_traj"]).scaled_return.mean()
        tracker.log_metrics({f"scaled_{s}_n{n}": v for (s, n), v in summary.items()})
        children = []
        for (n_traj, rep, seed), grp in table.groupby(["n_traj", "repetition", "seed"]):
            metrics = {f"{r.split}_{k}": getattr(r, k) for r in grp.itertuples()
                       for k in ("mean_return", "scaled_return", "action_match")}
            children.append(ChildRun(f"n{n_traj}-r{rep}",
                                     {**tags, "n_traj": str(n_traj), "repetition": str(rep), "seed": str(seed),
                                      "failed": str(bool(grp.failed.any())).lower()},
                                     {"n_traj": n_traj, "repetition": rep, "seed": seed}, metrics))
        tracker.log_children(children)
        tracker.log_artifact(out)
    test = table[(table.split == "test") & ~table.failed]
    print(f"evaluate {args.env}/{args.method}: scaled test return by n_traj "
          + ", ".join(f"{n}: {v:.3f}" for n, v in test.groupby("n_traj").scaled_return.mean().items()))


if __name__ == "__main__":
    main()
