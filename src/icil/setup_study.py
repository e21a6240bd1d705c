"""The set-up study's results: reading them, its figure and tables, and the cross-machine comparison.

The study's stages (dvc.yaml `setup_*`, `switch_*`, `test_switch_evaluate`) write one evaluation CSV per
``results/setups/<machine>/<env>/<set-up>/eval/<method>.csv``; :func:`read_study` gathers one machine's
into a table with ``setup`` and ``machine`` columns.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import pandas as pd

from icil import claims, figures
from icil.config import SetupStudyConfig
from icil.stage import PROVENANCE_KEYS
from icil.stats import Boot, format_ci

VALUE = "scaled_return"
CELL = ["env", "setup", "method", "split", "n_traj"]


def study_setups(study: SetupStudyConfig) -> list[str]:
    """Every set-up of the study: the compared ones, then the switches, then the test switches."""
    return [*study.compared, *study.switches, *study.test_switches]


def cells(study: SetupStudyConfig) -> list[tuple[str, str, str]]:
    """Every (env, set-up, method) the study evaluates, compared set-ups first."""
    groups = [(study.compared, study.compared_methods), (study.switches, study.switch_methods),
              (study.test_switches, study.switch_methods)]
    return [(env, setup, method) for env in study.envs for setups, methods in groups
            for setup in setups for method in methods]


def read_study(root: Path, machine: str, study: SetupStudyConfig) -> pd.DataFrame:
    """One machine's evaluation rows of every cell; a missing CSV exits naming it."""
    frames = []
    for env, setup, method in cells(study):
        path = root / machine / env / setup / "eval" / f"{method}.csv"
        if not path.exists():
            raise SystemExit(f"error: set-up study output not found: {path} (run `dvc repro setup_evaluate switch_evaluate test_switch_evaluate`)")
        frames.append(pd.read_csv(path).assign(setup=setup, machine=machine))
    if not frames:
        raise SystemExit("error: params.yaml key 'studies.setup': the study has no cells")
    return pd.concat(frames, ignore_index=True)


def train_test_gaps(df: pd.DataFrame) -> pd.DataFrame:
    """Per member with both splits: train minus test scaled return, as rows with split 'gap'."""
    ok = df[~df["failed"].astype(bool)]
    keys = ["env", "setup", "method", "n_traj", "repetition"]
    train = ok[ok["split"] == "train"].set_index(keys)[VALUE]
    test = ok[ok["split"] == "test"].set_index(keys)[VALUE]
    common = train.index.intersection(test.index)
    gap = (train.loc[common] - test.loc[common]).rename(VALUE).reset_index()
    return gap.assign(split="gap", failed=False)


def plot_study(df: pd.DataFrame, path: str | os.PathLike, setups: list[str], boot: Boot) -> None:
    """Per task two rows of panels, one panel per set-up: scaled test return against N_traj, and the
    train-minus-test gap, one line per method."""
    data = pd.concat([df, train_test_gaps(df)], ignore_index=True)
    summary = boot.summarise(data[data["split"].isin(["test", "gap"])], ["env", "setup", "method", "split", "n_traj"], VALUE)
    envs = figures.ordered(summary["env"], figures.ENV_LABELS)
    rows = [(env, split) for env in envs for split in ("test", "gap")]
    with figures.png_grid(path, len(rows), len(setups), (3.1 * len(setups) + 1.6, 2.6 * len(rows))) as (fig, axes):
        figures.band_caption(fig, summary, boot.confidence)
        for r, (env, split) in enumerate(rows):
            for c, setup in enumerate(setups):
                ax = axes[r][c]
                part = summary[(summary["env"] == env) & (summary["setup"] == setup) & (summary["split"] == split)]
                for method in figures.ordered(part["method"], figures.METHOD_LABELS):
                    figures.draw_band(ax, part[part["method"] == method], method)
                if split == "test":
                    figures.reference_lines(ax)
                    ax.set_title(f"{figures.env_label(env)}: {setup}", fontsize="small")
                else:
                    ax.axhline(0.0, color="0.4", linestyle="--", linewidth=0.9)
                if c == 0:
                    ax.set_ylabel("scaled test return" if split == "test" else "train - test")
                if len(part):
                    ax.set_xticks(sorted(part["n_traj"].unique()))
        fig.supxlabel(figures.XLABEL)
        fig.legend(*figures.legend_entries([a for row in axes for a in row]), loc="outside right center",
                   frameon=False)


def study_markdown(df: pd.DataFrame, setups: list[str], boot: Boot) -> str:
    """Per task: set-up x method, test and train scaled return and their gap, pooled over N_traj."""
    data = pd.concat([df, train_test_gaps(df)], ignore_index=True)
    summary = boot.summarise(data, ["env", "setup", "method", "split"], VALUE)
    lines = [f"Scaled return pooled over N_traj, mean [lo, hi], {boot.confidence:.0%} percentile bootstrap "
             f"({boot.n_boot} resamples); `train - test` pairs each member's two environments.", ""]
    for env in figures.ordered(summary["env"], figures.ENV_LABELS):
        body = []
        for setup in setups:
            part = summary[(summary["env"] == env) & (summary["setup"] == setup)]
            for method in figures.ordered(part["method"], figures.METHOD_LABELS):
                row = part[part["method"] == method].set_index("split")
                body.append([setup, figures.method_label(method),
                             *(format_ci(*row.loc[s, ["mean", "lo", "hi"]]) if s in row.index else "–"
                               for s in ("test", "train", "gap"))])
        lines += [f"### {figures.env_label(env)}", "",
                  *figures.markdown_table(["Set-up", "Method", "Test", "Train (env 0)", "Train - test"], body), ""]
    return "\n".join(lines)


def study_verdicts(df: pd.DataFrame, setups: list[str], near_expert: float, boot: Boot) -> list[claims.Verdict]:
    """Claims 1-3 under every set-up of the study, where its methods were trained (claim 3 needs the
    ablation variants in ``compared_methods``)."""
    out = []
    for env in figures.ordered(df["env"], figures.ENV_LABELS):
        for setup in setups:
            part = df[(df["env"] == env) & (df["setup"] == setup)]
            if part.empty:
                continue
            found = [claims.icil_above_baselines(part, env, setup, boot),
                     claims.bc_train_high_test_low(part, env, setup, near_expert, boot),
                     claims.inv_removal_hurts_most(part, env, setup, boot)]
            out += [v for v in found if v.verdict != "not measured"]
    return out


def compare_machines(a: pd.DataFrame, b: pd.DataFrame, boot: Boot) -> pd.DataFrame:
    """Cell by cell (env, set-up, method, split, N_traj): each machine's mean and interval and whether
    the two intervals overlap."""
    sa, sb = (boot.summarise(d, CELL, VALUE) for d in (a, b))
    both = sa.merge(sb, on=CELL, suffixes=("_a", "_b"))
    return both.assign(overlap=(both["lo_a"] <= both["hi_b"]) & (both["lo_b"] <= both["hi_a"]),
                       difference=both["mean_b"] - both["mean_a"])


def where_it_ran(df: pd.DataFrame) -> str:
    """One machine's evaluation rows -> each (CPU capability, operators, device) they record, with its
    share of the slices (env, set-up, method): e.g. ``AVX512, operators ours, cpu (48 of 48 slices)``."""
    columns = [f"run_{key}" for key in PROVENANCE_KEYS]
    if not set(columns) <= set(df.columns):
        return "not recorded"
    slices = ["env", "setup", "method"]
    counts = df.drop_duplicates([*slices, *columns]).groupby(columns).size().sort_values(ascending=False, kind="stable")
    total = len(df.drop_duplicates(slices))
    return "; ".join(f"{capability}, operators {operators}, {device} ({n} of {total} slices)"
                     for (capability, device, operators), n in counts.items())  # PROVENANCE_KEYS' order


def cross_machine_markdown(cells_table: pd.DataFrame, verdicts: dict[str, list[claims.Verdict]],
                           machines: tuple[str, str], boot: Boot, ran: dict[str, str],
                           left_out: Sequence[str] = ()) -> str:
    """The cross-machine reproduction: where each machine's rows ran (``ran``: machine -> `where_it_ran`),
    interval overlap per cell and each claim's verdict on both; ``left_out``: the study's tasks not compared."""
    a, b = machines
    n, overlap = len(cells_table), int(cells_table["overlap"].sum())
    lines = [f"# Cross-machine reproduction: `{a}` against `{b}`", "",
             f"The set-up study ran twice, as `{a}` and as `{b}` (`studies.setup.machines`, `python -m "
             "icil.machine`: CPU capability and operator choice). Each cell is one (task, set-up, method, "
             f"environment, N_traj) over its repetitions; intervals are {boot.confidence:.0%} percentile bootstrap "
             f"intervals of the mean scaled return ({boot.n_boot} resamples).", "",
             "Where the rows ran, as each evaluation recorded it (torch's CPU capability, our operators or "
             "torch's, device; a slice is one task, set-up and method):", "",
             *[f"- `{m}`: {ran[m]}" for m in machines], "",
             *([f"Tasks of the study not compared here (`studies.setup.compare_envs` names the compared ones): "
                f"{', '.join(figures.env_label(e) for e in left_out)}.", ""] if left_out else []),
             f"**{overlap} of {n} cells' intervals overlap**; largest difference of means "
             f"{cells_table['difference'].abs().max():.3g}.", ""]
    apart = cells_table[~cells_table["overlap"]]
    if len(apart):
        body = [[figures.env_label(r.env), r.setup, figures.method_label(r.method), r.split, str(r.n_traj),
                 format_ci(r.mean_a, r.lo_a, r.hi_a), format_ci(r.mean_b, r.lo_b, r.hi_b)]
                for r in apart.itertuples()]
        lines += ["Cells whose intervals do not overlap:", "",
                  *figures.markdown_table(["Task", "Set-up", "Method", "Environment", "N_traj", a, b], body), ""]
    va, vb = ({(v.claim, v.env, v.setup): v for v in verdicts[m]} for m in machines)
    keys = [k for k in va if k in vb]
    same = same_verdicts(verdicts[a], verdicts[b])
    body = [[claims.CLAIMS[c], figures.env_label(e), s, va[(c, e, s)].verdict, vb[(c, e, s)].verdict,
             "yes" if va[(c, e, s)].verdict == vb[(c, e, s)].verdict else "**no**"] for c, e, s in keys]
    lines += ["## The claims' verdicts on both", "", f"**{same} of {len(keys)} verdicts are the same.**", "",
              *figures.markdown_table(["Claim", "Task", "Set-up", a, b, "Same"], body), ""]
    differ = [k for k in keys if va[k].verdict != vb[k].verdict]
    if differ:
        lines += ["## Where the verdicts differ", "",
                  "A verdict holds or fails when its interval excludes 0 and is inconclusive when it spans 0; "
                  "the numbers behind each verdict that differs, on both:", ""]
        for c, e, s in differ:
            lines += [f"- {claims.CLAIMS[c]}, {figures.env_label(e)}, set-up `{s}`:",
                      *[f"  - `{m}` {v[(c, e, s)].verdict}: {v[(c, e, s)].evidence}" for m, v in ((a, va), (b, vb))]]
        lines.append("")
    return "\n".join(lines)


def same_verdicts(a: list[claims.Verdict], b: list[claims.Verdict]) -> int:
    """How many (claim, task, set-up) verdicts both lists reach alike."""
    other = {(v.claim, v.env, v.setup): v.verdict for v in b}
    return sum(other.get((v.claim, v.env, v.setup)) == v.verdict for v in a)
