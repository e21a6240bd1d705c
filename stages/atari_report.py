"""Stage `atari_report`: an Atari task's table (in the shape of the paper's) and figure, labelled with
the profile its stages ran under, from its small results under ``results/atari/<task>/`` and its Table 3 file only."""

from __future__ import annotations

from pathlib import Path

from icil import figures
from icil.envs.registry import task_info
from icil.results import read_csvs
from icil.stats import Boot
from icil.stage import atomic_write_text, parse_args, read_json, repo_root, setup
from icil.tracking import stage_run


def main() -> None:
    args = parse_args("The table and figure of an Atari task.", "env", "results", "table3", "out")
    params = setup(args.params, args.set, profile=args.profile)
    profile, atari = args.profile, params.env(args.env).atari
    results, out = Path(args.results), Path(args.out)
    df = read_csvs([results / "eval" / f"{m}.csv" for m in params.atari.methods])
    rep = params.report
    boot = Boot(rep.n_boot, rep.confidence, rep.seed)
    label = figures.env_label(args.env)
    figure = out / f"figure_{args.env}.png"
    figures.plot_train_vs_test(df, figure, args.env, params.atari.methods, boot, label=f"profile {profile}")
    t3 = read_json(Path(args.table3), "Table 3 measurements")
    n_members = len(params.grid.n_traj) * params.grid.repetitions
    text = (f"# {label} (profile `{profile}`)\n\n"
            f"Every method on {label}, profile `{profile}` (`atari.profiles.{profile}`: {n_members} members per "
            f"method, {params.train.iterations} iterations, {params.evaluate.test_episodes} test games per member, "
            f"games cut at {atari.max_episode_steps} steps, Table 3's too). "
            f"Training environments' frames turned by {atari.train_angles} degrees, the test environment's by "
            f"{atari.test_angle}; the expert plays the unturned frames.\n\n"
            "## Table 3 row\n\n" + figures.table3_markdown([figures.table3_markdown_row(t3, atari.frame_shape,
                                                                task_info(t3["gym_id"]).n_actions)]) + "\n"
            "## Scaled return in the test environment\n\n" + figures.summary_markdown(df, boot) + "\n"
            f"![{label}]({figure.name})\n")
    atomic_write_text(out / f"{args.env}.md", text)
    with stage_run(params.tracking.enabled, repo_root(), "atari_report", f"atari_report@{args.env}",
                   {"env": args.env}, params.tracking.experiment_prefix) as tracker:
        for path in (out / f"{args.env}.md", figure):
            tracker.log_artifact(path)
    print(f"atari_report {args.env} (profile {profile}): {len(df)} evaluation rows -> {out}")


if __name__ == "__main__":
    main()
