"""Stage `report`: every figure and table, from the evaluation outputs only (never from MLflow)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from icil import figures
from icil.envs.registry import task_info
from icil.stage import (
    atomic_write_text,
    parse_args,
    read_json,
    repo_root,
    setup,
    write_json,
)
from icil.tracking import stage_run


def load_evaluations(folder: Path, envs: list[str], methods: list[str]) -> pd.DataFrame:
    """The evaluate stage's CSVs of the grid's (env, method) cells, concatenated."""
    frames = []
    for env in envs:
        for method in methods:
            path = folder / env / f"{method}.csv"
            if not path.exists():
                raise SystemExit(f"error: evaluation output not found: {path} (run `dvc repro evaluate`)")
            frames.append(pd.read_csv(path))
    return pd.concat(frames, ignore_index=True)


def main() -> None:
    args = parse_args("Draw the figures and tables.", "eval", "experts", "out")
    params = setup(args.params)
    cfg = params.report
    boot = {"n_boot": cfg.n_boot, "confidence": cfg.confidence, "seed": cfg.seed}
    df = load_evaluations(Path(args.eval), params.grid.envs, params.grid.methods)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures.plot_scaled_return_vs_ntraj(df, out / "figure3_scaled_test_return.png", **boot)
    figures.plot_train_vs_test(df, out / "figure6_train_vs_test.png", cfg.figure6_env, cfg.figure6_methods, **boot)
    rows = []
    for env in params.grid.envs:
        t3 = read_json(Path(args.experts) / env / "table3.json", "Table 3 measurements")
        info = task_info(t3["gym_id"])
        rows.append({"env": env, "gym_id": t3["gym_id"], "obs_dim": info.state_dim, "n_actions": info.n_actions,
                     "expert_algo": t3["algo"].upper(), "expert_mean": t3["expert"]["mean"],
                     "expert_std": t3["expert"]["std"], "untrained_net_mean": t3["untrained_network"]["mean"],
                     "untrained_net_std": t3["untrained_network"]["std"], "uniform_mean": t3["uniform"]["mean"],
                     "uniform_std": t3["uniform"]["std"], "paper_random": t3["paper_random"],
                     "paper_expert": t3["paper_expert"]})
    atomic_write_text(out / "table3.md", "# Table 3: environments, demonstrators and random policies\n\n"
                      + figures.table3_markdown(rows) + "\n")
    atomic_write_text(out / "summary.md", "# Scaled return in the test environment\n\n"
                      + figures.summary_markdown(df, **boot) + "\n")
    write_json(out / "metrics.json", figures.summary_metrics(df, **boot))
    with stage_run(params.tracking.enabled, repo_root(), "report", "report", {}, params.tracking.experiment_prefix) as tracker:
        for name in ("figure3_scaled_test_return.png", "figure6_train_vs_test.png", "table3.md", "summary.md",
                     "metrics.json"):
            tracker.log_artifact(out / name)
    print(f"report: {len(df)} evaluation rows -> {out}")


if __name__ == "__main__":
    main()
