"""The paper's figures (3 and 6) and markdown tables, built from evaluation outputs only.

Every interval drawn or printed comes from one :class:`icil.stats.Boot` (params.yaml `report`), so
figures, tables and metrics show the same numbers for the same settings.
"""

from __future__ import annotations

import contextlib
import math
import os
import zlib
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402
import seaborn as sns  # noqa: E402
from matplotlib.artist import Artist  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402

from icil.atomic import atomic_file  # noqa: E402
from icil.stats import Boot, format_ci  # noqa: E402

METHOD_LABELS = {
    "bc": "BC",
    "bc_irm": "BC-IRM",
    "rcal": "RCAL",
    "rcal_irm": "RCAL-IRM",
    "edm": "EDM",
    "edm_irm": "EDM-IRM",
    "valuedice": "ValueDICE",
    "valuedice_irm": "VDICE-IRM",
    "icil": "ICIL",
    "icil_released": "ICIL (released code)",
}
ENV_LABELS = {"cartpole": "CartPole", "acrobot": "Acrobot", "lunarlander": "LunarLander", "beamrider": "BeamRider"}

# Fixed (colour, marker) per method: a base method and its IRM variant share a hue
# (dark / light), ICIL is red; unknown methods get a stable hash-picked fallback.
METHOD_STYLES = {
    "bc": ("#1f78b4", "o"),
    "bc_irm": ("#74add1", "s"),
    "rcal": ("#33a02c", "^"),
    "rcal_irm": ("#8fd175", "v"),
    "edm": ("#ff7f00", "D"),
    "edm_irm": ("#fdb863", "d"),
    "valuedice": ("#6a3d9a", "P"),
    "valuedice_irm": ("#b294c7", "X"),
    "icil": ("#e31a1c", "*"),
    # ICIL's ablation variants (Figure 5)
    "icil_no_inv": ("#8c564b", "h"),
    "icil_no_dyn": ("#7f7f7f", "p"),
    "icil_no_mi": ("#bcbd22", "<"),
    "icil_no_energy": ("#e377c2", ">"),
    "icil_released": ("#fb9a99", "*"),
}
_FALLBACK_COLOURS = ("#8c564b", "#7f7f7f", "#bcbd22", "#17becf", "#e377c2", "#000000")
_FALLBACK_MARKERS = ("h", "p", "<", ">", "8", "H")

XLABEL = "Number of trajectories per training environment"
YLABEL_TEST = "Scaled return (test environment)"
DPI = 150
VALUE = "scaled_return"
SPLIT_LINESTYLES = {"test": "-", "train": "--"}


def method_label(method: str, math: bool = False) -> str:
    """Display name of a method; ``<base>_no_<term>`` ablations read "<Base> w/o L_<term>", with the loss
    term as math (matplotlib's mathtext, :math:`\\mathcal{L}_{term}`) when ``math``."""
    if method in METHOD_LABELS:
        return METHOD_LABELS[method]
    base, sep, term = method.partition("_no_")
    if sep and base in METHOD_LABELS:
        loss = rf"$\mathcal{{L}}_{{\mathrm{{{term}}}}}$" if math else f"L_{term}"
        return f"{METHOD_LABELS[base]} w/o {loss}"
    return method


def env_label(env: str) -> str:
    """Display name of an environment (the raw name when unknown)."""
    return ENV_LABELS.get(env, env)


def method_style(method: str) -> tuple[str, str]:
    """(colour, marker) of a method, identical in every figure."""
    if method in METHOD_STYLES:
        return METHOD_STYLES[method]
    h = zlib.crc32(method.encode())
    return _FALLBACK_COLOURS[h % len(_FALLBACK_COLOURS)], _FALLBACK_MARKERS[h % len(_FALLBACK_MARKERS)]


def ordered(values: Iterable[str], fixed: Iterable[str]) -> list[str]:
    """Unique ``values``: those in ``fixed`` in that order, then the rest sorted."""
    present = set(values)
    known = [v for v in fixed if v in present]
    return known + sorted(present - set(known))


def _save_png(fig: Figure, path: Path) -> None:
    """Write ``fig`` as a PNG at ``path`` atomically (temp file in the same folder, then rename)."""
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        fig.savefig(fh, format="png", dpi=DPI, bbox_inches="tight")


@contextlib.contextmanager
def png_grid(
    path: str | os.PathLike, nrows: int, ncols: int, figsize: tuple[float, float]
) -> Iterator[tuple[Figure, list[list[Axes]]]]:
    """A grid of panels under the seaborn "whitegrid" theme, saved to ``path`` on exit, always closed."""
    theme = {**sns.axes_style("whitegrid"), **sns.plotting_context("notebook")}
    with matplotlib.rc_context(theme):
        fig, axes = plt.subplots(nrows, ncols, figsize=figsize, squeeze=False, layout="constrained")
        try:
            yield fig, [list(row) for row in axes]
            _save_png(fig, Path(path))
        finally:
            plt.close(fig)


@contextlib.contextmanager
def _png_figure(
    path: str | os.PathLike, ncols: int, figsize: tuple[float, float]
) -> Iterator[tuple[Figure, list[Axes]]]:
    """A one-row figure (see :func:`png_grid`)."""
    with png_grid(path, 1, ncols, figsize) as (fig, axes):
        yield fig, axes[0]


REFERENCE_LEVELS = ((1.0, "demonstrator (1)", "--"), (0.0, "random policy (0)", ":"))


def reference_lines(ax: Axes) -> None:
    """Grey lines at the demonstrator (1, dashed) and random (0, dotted) levels, named in the legend
    (a label on the axes would sit on the curves that reach them); call after the data."""
    for level, text, style in REFERENCE_LEVELS:
        ax.axhline(level, color="0.45", linestyle=style, linewidth=0.9, zorder=1, label=text)
    lo, hi = ax.get_ylim()
    ax.set_ylim(min(lo, -0.08), max(hi, 1.08))


def band_caption(fig: Figure, summary: pd.DataFrame, confidence: float) -> None:
    """The line under a figure that says what its bands are."""
    n = int(summary["n"].max()) if len(summary) else 0
    fig.text(0.5, -0.01, f"Lines: mean over members; bands: {confidence:.0%} percentile-bootstrap interval of the "
             f"mean over the {n} repetitions of each point.", ha="center", va="top", fontsize="small", color="0.3")


def draw_band(ax: Axes, summary: pd.DataFrame, method: str, linestyle: str = "-", x: str = "n_traj") -> None:
    """Mean line with markers and its bootstrap band, one point per value of ``x``."""
    s = summary.sort_values(x)
    colour, marker = method_style(method)
    label = method_label(method, math=True)
    ax.plot(s[x], s["mean"], color=colour, marker=marker, linestyle=linestyle, label=label)
    ax.fill_between(s[x], s["lo"], s["hi"], color=colour, alpha=0.2, linewidth=0)


def legend_entries(axes: Sequence[Axes]) -> tuple[list[Artist], list[str]]:
    """Handles and labels across ``axes``, each label once (its first handle), in drawing order."""
    entries: dict[str, Artist] = {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            entries.setdefault(label, handle)
    return list(entries.values()), list(entries.keys())


def _finish_panel(fig: Figure, ax: Axes, title: str, xticks: Iterable, xlabel: str, ylabel: str) -> None:
    """Reference lines, title, axis labels and the outside legend of a one-panel figure."""
    reference_lines(ax)
    ax.set_title(title)
    ax.set_xticks(sorted(xticks))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    fig.legend(*legend_entries([ax]), loc="outside right center", frameon=False)


def test_split_rows(df: pd.DataFrame, purpose: str) -> pd.DataFrame:
    """The test-split rows of ``df``; none raises ValueError saying what they were ``purpose`` (for)."""
    rows = df[df["split"] == "test"]
    if rows.empty:
        raise ValueError(f"no test-split rows {purpose}")
    return rows


def plot_scaled_return_vs_ntraj(df: pd.DataFrame, path: str | os.PathLike, boot: Boot = Boot()) -> None:
    """Figure 3: scaled test return against ``n_traj``, one panel per env, one line per method."""
    summary = boot.summarise(test_split_rows(df, "to plot"), ["env", "method", "n_traj"], VALUE)
    envs = ordered(summary["env"], ENV_LABELS)
    methods = ordered(summary["method"], METHOD_LABELS)
    with _png_figure(path, len(envs), (4.0 * len(envs) + 1.6, 3.8)) as (fig, axes):
        band_caption(fig, summary, boot.confidence)
        for ax, env in zip(axes, envs):
            env_summary = summary[summary["env"] == env]
            for method in methods:
                part = env_summary[env_summary["method"] == method]
                if not part.empty:
                    draw_band(ax, part, method)
            reference_lines(ax)
            ax.set_title(env_label(env))
            ax.set_xticks(sorted(env_summary["n_traj"].unique()))
        axes[0].set_ylabel(YLABEL_TEST)
        fig.supxlabel(XLABEL)
        fig.legend(*legend_entries(axes), loc="outside right center", frameon=False)


def plot_train_vs_test(df: pd.DataFrame, path: str | os.PathLike, env: str, methods: Sequence[str],
                       boot: Boot = Boot(), label: str | None = None) -> None:
    """Figure 6: scaled return against ``n_traj`` for one env; solid = test, dashed = train.

    Methods absent from ``df`` are skipped; ``label`` (e.g. the profile) goes in the title after the env.
    """
    rows = df[(df["env"] == env) & df["method"].isin(methods)]
    if rows.empty:
        raise ValueError(f"no rows for env {env!r} and methods {list(methods)}")
    summary = boot.summarise(rows, ["method", "split", "n_traj"], VALUE)
    with _png_figure(path, 1, (6.4, 4.0)) as (fig, (ax,)):
        band_caption(fig, summary, boot.confidence)
        for method in dict.fromkeys(methods):
            for split, linestyle in SPLIT_LINESTYLES.items():
                part = summary[(summary["method"] == method) & (summary["split"] == split)]
                if not part.empty:
                    draw_band(ax, part, method, linestyle)
        reference_lines(ax)
        ax.set_title(f"{env_label(env)}{f' ({label})' if label else ''}: train vs test environments")
        ax.set_xticks(sorted(summary["n_traj"].unique()))
        ax.set_xlabel(XLABEL)
        ax.set_ylabel("Scaled return")
        handles, labels = legend_entries([ax])
        handles += [Line2D([], [], color="0.3", linestyle=ls) for ls in SPLIT_LINESTYLES.values()]
        labels += [f"{split} environment" for split in SPLIT_LINESTYLES]
        fig.legend(handles, labels, loc="outside right center", frameon=False)


def plot_ablation(df: pd.DataFrame, path: str | os.PathLike, envs: Sequence[str], methods: Sequence[str],
                  boot: Boot = Boot()) -> None:
    """Figure 5: scaled test return against ``n_traj`` for ICIL, each ablated variant and BC, one panel per env."""
    rows = df[df["env"].isin(envs) & df["method"].isin(methods) & (df["split"] == "test")]
    if rows.empty:
        raise ValueError(f"no test rows for envs {list(envs)} and methods {list(methods)}")
    summary = boot.summarise(rows, ["env", "method", "n_traj"], VALUE)
    panels = ordered(summary["env"], ENV_LABELS)
    with _png_figure(path, len(panels), (4.0 * len(panels) + 1.6, 3.8)) as (fig, axes):
        band_caption(fig, summary, boot.confidence)
        for ax, env in zip(axes, panels):
            env_summary = summary[summary["env"] == env]
            for method in dict.fromkeys(methods):
                part = env_summary[env_summary["method"] == method]
                if not part.empty:
                    draw_band(ax, part, method)
            reference_lines(ax)
            ax.set_title(f"{env_label(env)}: ablation of ICIL's loss")
            ax.set_xticks(sorted(env_summary["n_traj"].unique()))
        axes[0].set_ylabel(YLABEL_TEST)
        fig.supxlabel(XLABEL)
        fig.legend(*legend_entries(axes), loc="outside right center", frameon=False)


def plot_noise_size(df: pd.DataFrame, path: str | os.PathLike, boot: Boot = Boot()) -> None:
    """Figure 7: scaled test return against the number of noise variables, one line per method."""
    rows = test_split_rows(df, "for the noise-size study")
    summary = boot.summarise(rows, ["method", "n_noise"], VALUE)
    envs = sorted(rows["env"].unique())
    n_traj = sorted(rows["n_traj"].unique())
    with _png_figure(path, 1, (6.4, 4.0)) as (fig, (ax,)):
        band_caption(fig, summary, boot.confidence)
        for method in ordered(summary["method"], METHOD_LABELS):
            draw_band(ax, summary[summary["method"] == method], method, x="n_noise")
        _finish_panel(fig, ax, f"{', '.join(env_label(e) for e in envs)}: N_traj = {', '.join(map(str, n_traj))}",
                      summary["n_noise"].unique(), "Number of noise variables", YLABEL_TEST)


def noise_markdown(df: pd.DataFrame, boot: Boot = Boot()) -> str:
    """Figure 7's numbers: rows = methods, columns = numbers of noise variables, "mean [lo, hi]"."""
    summary = boot.summarise(df[df["split"] == "test"], ["method", "n_noise"], VALUE)
    sizes = sorted(summary["n_noise"].unique())
    body = []
    for method in ordered(summary["method"], METHOD_LABELS):
        part = summary[summary["method"] == method].set_index("n_noise")
        body.append([method_label(method)] + [format_ci(*part.loc[n, ["mean", "lo", "hi"]]) if n in part.index else "–"
                                              for n in sizes])
    return "\n".join(markdown_table(["Method", *(f"{n} noise variables" for n in sizes)], body))


def ebm_markdown(rows: list[dict]) -> str:
    """Energy-model diagnostics: mean energy of expert observations, U(-1, 1) draws and final
    samples per env, and how many members rank expert observations below random ones."""
    header = ["Environment", "E(expert)", "E(random)", "E(final samples)", "expert < random"]
    body = [[env_label(r["env"]), f"{r['expert']:.3f}", f"{r['random']:.3f}", f"{r['samples']:.3f}",
             f"{r['below']} of {r['members']}"] for r in rows]
    return "\n".join(markdown_table(header, body))


def energy_term_markdown(rows: list[dict]) -> str:
    """For each trained ICIL variant: how often the lowest-energy predicted next observation is the
    expert's action's (chance = 1 / number of actions), the energy's action gap against its spread, and
    the variant's mean scaled test return (compare ICIL with ICIL without the energy term)."""
    header = ["Environment", "Method", "energy prefers the expert's action (mean [min, max] over members)",
              "action gap / energy spread", "scaled test return"]
    body = [[env_label(r["env"]), r["method"], f"{r['prefers']:.3f} [{r['prefers_min']:.3f}, {r['prefers_max']:.3f}]",
             f"{r['gap_over_spread']:.4f}", "n/a" if math.isnan(r["test_return"]) else f"{r['test_return']:.3f}"]
            for r in rows]
    note = ("On each member's own demonstrations (up to 256 transitions per training environment), after training: "
            "for every action the energy model scores the next observation ICIL's dynamics predict. A gap far "
            "below the spread means the energy barely tells the actions apart.")
    return note + "\n\n" + "\n".join(markdown_table(header, body))


def _pm(mean: float, std: float) -> str:
    """``mean ± std`` with two decimals."""
    return f"{mean:.2f} ± {std:.2f}"


def markdown_table(header: Sequence[str], body: Iterable[Sequence[str]]) -> list[str]:
    """Lines of a GitHub-flavoured markdown table."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return lines


TABLE3_HEADER = [
    "Environment",
    "Obs.",
    "Actions",
    "Demonstrator",
    "Random (untrained net, ours)",
    "Random (uniform actions, ours)",
    "Demonstrator (ours)",
    "Episodes (ours)",
    "Random (paper)",
    "Demonstrator (paper)",
]


def table3_markdown_row(t3: dict, obs: int | str, n_actions: int) -> dict:
    """One row of :func:`table3_markdown` from a task's Table 3 file (``results/table3/<task>.json``);
    ``obs`` is its observation's size (or shape, for frames)."""
    return {"env": t3["env"], "gym_id": t3["gym_id"], "obs_dim": obs, "n_actions": n_actions,
            "expert_algo": t3["algo"].upper(), "expert_mean": t3["expert"]["mean"], "expert_std": t3["expert"]["std"],
            "untrained_net_mean": t3["untrained_network"]["mean"], "untrained_net_std": t3["untrained_network"]["std"],
            "uniform_mean": t3["uniform"]["mean"], "uniform_std": t3["uniform"]["std"],
            "episodes": t3["expert"]["episodes"], "paper_random": t3["paper_random"], "paper_expert": t3["paper_expert"]}


def table3_markdown(rows: list[dict]) -> str:
    """Table 3 (environment details): ours next to the paper's random and demonstrator returns."""
    body = [
        [
            f"{env_label(r['env'])} (`{r['gym_id']}`)",
            str(r["obs_dim"]),
            str(r["n_actions"]),
            str(r["expert_algo"]),
            _pm(r["untrained_net_mean"], r["untrained_net_std"]),
            _pm(r["uniform_mean"], r["uniform_std"]),
            _pm(r["expert_mean"], r["expert_std"]),
            str(r["episodes"]),
            str(r["paper_random"]),
            str(r["paper_expert"]),
        ]
        for r in rows
    ]
    return "\n".join(markdown_table(TABLE3_HEADER, body)) + "\n"


def _test_summary(df: pd.DataFrame, value: str, boot: Boot) -> pd.DataFrame:
    """Bootstrap summary of ``value`` on the test split by env, method and n_traj."""
    return boot.summarise(df[df["split"] == "test"], ["env", "method", "n_traj"], value)


def _cell(summary: pd.DataFrame, env: str, method: str, n_traj: int) -> str:
    """Formatted ``mean [lo, hi]`` of one (env, method, n_traj) cell, ``–`` when absent."""
    row = summary[(summary["env"] == env) & (summary["method"] == method) & (summary["n_traj"] == n_traj)]
    return "–" if row.empty else format_ci(*row.iloc[0][["mean", "lo", "hi"]])


def summary_markdown(
    df: pd.DataFrame, boot: Boot = Boot()
) -> str:
    """One markdown table per env: scaled test return ``mean [lo, hi]`` by method and n_traj.

    A last column gives the test action match at the env's largest n_traj; failed members
    (excluded from every cell) are listed under the table.
    """
    ret = _test_summary(df, VALUE, boot)
    match = _test_summary(df, "action_match", boot)
    lines = [
        "Scaled test return (0 = random, 1 = demonstrator): mean [lo, hi] over repetitions, "
        f"{boot.confidence:.0%} percentile bootstrap ({boot.n_boot} resamples, seed {boot.seed}); failed members excluded.",
        "",
    ]
    for env in ordered(ret["env"], ENV_LABELS):
        env_ret = ret[ret["env"] == env]
        n_trajs = sorted(env_ret["n_traj"].unique())
        methods = ordered(env_ret["method"], METHOD_LABELS)
        header = ["Method", *(f"n_traj={k}" for k in n_trajs), f"Action match (n_traj={n_trajs[-1]})"]
        body = [
            [method_label(m), *(_cell(ret, env, m, k) for k in n_trajs), _cell(match, env, m, n_trajs[-1])]
            for m in methods
        ]
        failed = env_ret[env_ret["n_failed"] > 0]
        lines += [f"### {env_label(env)}", "", *markdown_table(header, body), ""]
        if not failed.empty:
            notes = [
                f"{method_label(r.method)} n_traj={r.n_traj}: {r.n_failed} of {r.n + r.n_failed}"
                for r in failed.itertuples(index=False)
            ]
            lines += ["Failed members (excluded): " + "; ".join(notes) + ".", ""]
    return "\n".join(lines)


def comparison_markdown(
    df: pd.DataFrame, reference: str = "icil", boot: Boot = Boot()
) -> str:
    """Every method against ``reference`` on the test split, one table per env: both means over all
    N_traj and the paired difference (reference - method) with its interval and a verdict."""
    test = df[df["split"] == "test"]
    diffs = boot.paired_differences(test, reference, VALUE)
    if diffs.empty:
        return f"No method shares members with {method_label(reference)}."
    ref = method_label(reference)
    lines = [f"{ref} minus each method, scaled test return paired by (N_traj, repetition) and pooled over "
             f"N_traj; {boot.confidence:.0%} percentile bootstrap of the mean difference. \"{ref} higher\" means the "
             "interval lies above 0.", ""]
    for env in ordered(diffs["env"], ENV_LABELS):
        body = []
        for r in diffs[diffs["env"] == env].set_index("method").loc[
                ordered(diffs.loc[diffs["env"] == env, "method"], METHOD_LABELS)].itertuples():
            verdict = f"{ref} higher" if r.lo > 0 else (f"{method_label(r.Index)} higher" if r.hi < 0 else "no clear difference")
            body.append([method_label(r.Index), f"{r.method_mean:.3f}", f"{r.reference_mean:.3f}",
                         format_ci(r.diff, r.lo, r.hi), str(r.n_pairs), verdict])
        lines += [f"### {env_label(env)}", "",
                  *markdown_table(["Method", "Its mean", f"{ref} mean", f"{ref} - method", "Pairs", "Verdict"], body), ""]
    return "\n".join(lines)


def summary_metrics(df: pd.DataFrame) -> dict:
    """DVC's headline metrics ``{env: {method: {"test_return": ..., "test_return_ntraj<k>": ...}}}``:
    the mean scaled test return over every member of the slice and at its largest N_traj (4 decimals,
    ``None`` where every member failed). The cells with their intervals: :func:`summary_table`."""
    out: dict = {}
    test = df[df["split"] == "test"]
    for (env, method), part in test.groupby(["env", "method"]):
        largest = int(part["n_traj"].max())
        ok = part[~part["failed"].astype(bool)]
        out.setdefault(str(env), {})[str(method)] = {
            "test_return": _rounded(ok[VALUE].mean()),
            f"test_return_ntraj{largest}": _rounded(ok.loc[ok["n_traj"] == largest, VALUE].mean())}
    return out


def summary_table(
    df: pd.DataFrame, boot: Boot = Boot()
) -> pd.DataFrame:
    """Every (env, method, n_traj) cell of the test split: mean scaled return, its interval, members."""
    return _test_summary(df, VALUE, boot)


def _rounded(value: float) -> float | None:
    return None if math.isnan(value) else round(float(value), 4)
