"""Stage `report`: every figure and table, from the small result tables under ``results/`` only
(never from MLflow, never from the trained models)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from icil import claims, figures, plot_data, setup_study
from icil.stats import Boot
from icil.envs.registry import task_info
from icil.params import Params
from icil.results import read_csvs
from icil.stage import (
    atomic_write_text,
    parse_args,
    read_json,
    repo_root,
    setup,
    write_json,
)
from icil.tracking import stage_run

OUTPUTS = ("figure3_scaled_test_return.png", "figure5_ablation.png", "figure6_train_vs_test.png",
           "figure7_noise_size.png", "figure_setup_study.png", "table3.md", "summary.md", "ebm_diagnostics.md",
           "setup_study.md", "claims.md", "metrics.json", "summary.csv")
PLOT_DATA = ("figure3.csv", "figure5.csv", "figure6.csv", "figure7.csv")
"""reports/plots/: the figures' data, DVC plots (dvc.yaml `plots:`)."""


def table3_rows(folder: Path, envs: list[str], params: Params) -> list[dict]:
    """Table 3's rows: the control tasks ``envs``, then every other task measured in ``folder`` (an image
    task's ``atari_experts`` stage writes there too, and its committed row stays when the task is off)."""
    others = sorted(path.stem for path in folder.glob("*.json") if path.stem not in envs)
    rows = []
    for env in [*envs, *others]:
        if env not in params.envs:
            raise SystemExit(f"error: {folder / env}.json: Table 3 of a task that params.yaml's `envs` does not have")
        t3 = read_json(folder / f"{env}.json", "Table 3 measurements")
        info, atari = task_info(t3["gym_id"]), params.env(env).atari
        obs = info.state_dim if atari is None else atari.frame_shape
        rows.append(figures.table3_markdown_row(t3, obs, info.n_actions))
    return rows


def ebm_rows(folder: Path, envs: list[str]) -> list[dict]:
    rows = []
    for env in envs:
        diag = read_json(folder / f"{env}.json", "energy-model diagnostics")
        members = diag["members"]
        rows.append({"env": env, "expert": float(np.mean([m["expert"] for m in members])),
                     "random": float(np.mean([m["random"] for m in members])),
                     "samples": float(np.mean([m["samples"] for m in members])),
                     "below": sum(m["expert_below_random"] for m in members), "members": len(members)})
    return rows


def energy_term_rows(train: Path, envs: list[str], methods: list[str], scaled: pd.DataFrame) -> list[dict]:
    """Per task and ICIL variant trained there (methods whose members' table has the energy diagnostics): how
    often the energy term prefers the expert's action, its action gap against its spread, and the
    variant's mean scaled test return."""
    rows = []
    for env in envs:
        for method in methods:
            path = train / env / f"{method}.csv"
            if not path.exists():
                continue
            table = pd.read_csv(path)
            if "energy_prefers_expert" not in table:
                continue
            ok = ~table.failed.astype(bool)
            test = scaled[(scaled.env == env) & (scaled.method == method) & (scaled.split == "test")]
            rows.append({"env": env, "method": method, "prefers": float(table.energy_prefers_expert[ok].mean()),
                         "prefers_min": float(table.energy_prefers_expert[ok].min()),
                         "prefers_max": float(table.energy_prefers_expert[ok].max()),
                         "gap_over_spread": float((table.energy_action_gap / table.energy_spread)[ok].mean()),
                         "test_return": float(test.scaled_return.mean()) if len(test) else float("nan")})
    return rows


def main() -> None:
    args = parse_args("Draw the figures and tables.", "eval", "noise", "ebm", "train", "table3", "setups",
                      "out")
    params = setup(args.params, args.set)
    cfg, grid, studies = params.report, params.grid, params.studies
    boot = Boot(cfg.n_boot, cfg.confidence, cfg.seed)
    evals = Path(args.eval)
    df = read_csvs([evals / env / f"{m}.csv" for env in grid.envs for m in grid.methods])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    figures.plot_scaled_return_vs_ntraj(df, out / "figure3_scaled_test_return.png", boot)
    figures.plot_train_vs_test(df, out / "figure6_train_vs_test.png", cfg.figure6_env, cfg.figure6_methods, boot)
    ablation = ["icil", *studies.ablation_methods, "bc"]
    ablation_df = read_csvs([evals / env / f"{m}.csv" for env in studies.ablation_envs for m in studies.ablation_methods])
    with_ablation = pd.concat([df, ablation_df], ignore_index=True)
    figures.plot_ablation(with_ablation, out / "figure5_ablation.png", studies.ablation_envs, ablation, boot)
    noise_df = read_csvs([Path(args.noise) / str(n) / "eval" / f"{m}.csv"
                          for n in studies.noise_sizes for m in studies.noise_methods])
    figures.plot_noise_size(noise_df, out / "figure7_noise_size.png", boot)
    t3_rows = table3_rows(Path(args.table3), grid.envs, params)
    image_note = ("\nImage tasks (" + ", ".join(figures.env_label(r["env"]) for r in t3_rows[len(grid.envs):])
                  + "): game scores from the opt-in `atari_*` stages; the profile they ran under, with its game "
                  "length cap, is in `reports/<task>.md`.\n") if len(t3_rows) > len(grid.envs) else ""
    atomic_write_text(out / "table3.md", "# Table 3: environments, demonstrators and random policies\n\n"
                      + figures.table3_markdown(t3_rows) + image_note)
    n_traj = studies.noise_n_traj
    atomic_write_text(out / "summary.md", "# Scaled return in the test environment\n\n"
                      + figures.summary_markdown(with_ablation, boot)
                      + f"\n\n### Noise size ({figures.env_label(studies.noise_env)}, N_traj = {n_traj}, Figure 7)\n\n"
                      + figures.noise_markdown(noise_df, boot)
                      + "\n\n## Every method against ICIL\n\n" + figures.comparison_markdown(df, "icil", boot) + "\n")
    atomic_write_text(out / "ebm_diagnostics.md", "# Energy models of the expert observations\n\n"
                      "Mean energy over every member (lower = more expert-like).\n\n"
                      + figures.ebm_markdown(ebm_rows(Path(args.ebm), grid.envs))
                      + "\n\n## What the energy term can teach ICIL\n\n"
                      + figures.energy_term_markdown(energy_term_rows(
                          Path(args.train), grid.envs, ["icil", *studies.ablation_methods], with_ablation)) + "\n")
    study, intervals = studies.setup, boot
    setups = setup_study.study_setups(study)
    study_df = setup_study.read_study(Path(args.setups), study.reference_machine, study)
    setup_study.plot_study(study_df, out / "figure_setup_study.png", setups, intervals)
    atomic_write_text(out / "setup_study.md", f"# The set-up study (machine `{study.reference_machine}`)\n\n"
                      + setup_study.study_markdown(study_df, setups, intervals) + "\n")
    verdicts = (claims.grid_verdicts(df, with_ablation, noise_df, studies.ablation_envs, studies.noise_env,
                                     cfg.near_expert, intervals)
                + setup_study.study_verdicts(study_df, setups, cfg.near_expert, intervals))
    atomic_write_text(out / "claims.md", "# The paper's claims, decided by our runs\n\n"
                      "`grid` is the main grid (every method, the paper's set-up as in `spurious`); the other set-ups "
                      f"are the set-up study's (machine `{study.reference_machine}`). Intervals: {cfg.confidence:.0%} "
                      f"percentile bootstrap ({cfg.n_boot} resamples), members pooled over N_traj and paired by "
                      "(N_traj, repetition); see `src/icil/claims.py` for each test.\n\n"
                      + claims.verdicts_markdown(verdicts, figures.env_label))
    plots = {"figure3.csv": plot_data.figure3(df, boot),
             "figure5.csv": plot_data.figure5(with_ablation, studies.ablation_envs, ablation, boot),
             "figure6.csv": plot_data.figure6(df, cfg.figure6_env, cfg.figure6_methods, boot),
             "figure7.csv": plot_data.figure7(noise_df, boot)}
    for name, table in plots.items():
        atomic_write_text(out / "plots" / name, table.to_csv(index=False))
    write_json(out / "metrics.json", figures.summary_metrics(df))
    atomic_write_text(out / "summary.csv", figures.summary_table(with_ablation, boot).to_csv(index=False))
    with stage_run(params.tracking.enabled, repo_root(), "report", "report", {},
                   params.tracking.experiment_prefix) as tracker:
        for name in OUTPUTS:
            tracker.log_artifact(out / name)
    print(f"report: {len(df) + len(ablation_df) + len(noise_df)} evaluation rows -> {out}")


if __name__ == "__main__":
    main()
