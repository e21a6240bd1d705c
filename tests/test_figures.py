"""Tests for icil.stats (bootstrap summaries) and icil.figures (figures, tables, metrics)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from icil import figures, plot_data
from icil.stats import Boot, bootstrap_ci, paired_differences, summarise

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
N_BOOT = 500
N_TRAJS = (1, 5, 10, 15, 20)
FAILED = {("acrobot", "bc_irm", 5, 3), ("acrobot", "bc_irm", 5, 7)}


@pytest.fixture(scope="module")
def df() -> pd.DataFrame:
    """2 envs x 2 methods x 5 n_traj x 10 repetitions x 2 splits, two failed members."""
    rng = np.random.default_rng(0)
    rows = []
    for env in ("acrobot", "cartpole"):
        for method, gap in (("bc", 0.3), ("bc_irm", 0.15)):
            for n_traj in N_TRAJS:
                for rep in range(10):
                    failed = (env, method, n_traj, rep) in FAILED
                    for split, drop in (("train", 0.0), ("test", gap)):
                        score = 1.0 - drop - 0.5 / n_traj + rng.normal(0.0, 0.05)
                        rows.append(
                            dict(
                                env=env, method=method, n_traj=n_traj, repetition=rep, split=split,
                                n_noise=4, mean_return=100 * score, std_return=5.0,
                                scaled_return=-50.0 if failed else score,
                                action_match=float(np.clip(score, 0, 1)), n_episodes=10, failed=failed,
                            )
                        )
    return pd.DataFrame(rows)


def test_bootstrap_ci_deterministic_for_a_seed() -> None:
    x = np.random.default_rng(1).normal(size=20)
    assert bootstrap_ci(x, 1000, 0.95, seed=3) == bootstrap_ci(x, 1000, 0.95, seed=3)
    assert bootstrap_ci(x, 1000, 0.95, seed=3) != bootstrap_ci(x, 1000, 0.95, seed=4)


def test_bootstrap_ci_contains_mean() -> None:
    x = np.random.default_rng(2).exponential(size=10)
    mean, lo, hi = bootstrap_ci(x, 2000, 0.95, seed=0)
    assert mean == pytest.approx(x.mean())
    assert lo < mean < hi


def test_bootstrap_ci_width_shrinks_with_more_samples() -> None:
    x = np.random.default_rng(3).normal(size=1000)
    _, lo_small, hi_small = bootstrap_ci(x[:10], 2000, 0.95, seed=0)
    _, lo_big, hi_big = bootstrap_ci(x, 2000, 0.95, seed=0)
    assert hi_big - lo_big < hi_small - lo_small


def test_bootstrap_ci_wider_with_higher_confidence() -> None:
    x = np.random.default_rng(4).normal(size=30)
    _, lo90, hi90 = bootstrap_ci(x, 2000, 0.90, seed=0)
    _, lo99, hi99 = bootstrap_ci(x, 2000, 0.99, seed=0)
    assert lo99 <= lo90 and hi90 <= hi99


def test_bootstrap_ci_single_and_empty() -> None:
    assert bootstrap_ci(np.array([0.7]), 100, 0.95, seed=0) == (0.7, 0.7, 0.7)
    assert all(math.isnan(v) for v in bootstrap_ci(np.array([]), 100, 0.95, seed=0))


@pytest.mark.parametrize("n_boot, confidence", [(0, 0.95), (10, 0.0), (10, 1.0)])
def test_bootstrap_ci_rejects_bad_arguments(n_boot: int, confidence: float) -> None:
    with pytest.raises(ValueError):
        bootstrap_ci(np.ones(3), n_boot, confidence, seed=0)


def test_summarise_excludes_and_counts_failed() -> None:
    df = pd.DataFrame(
        dict(
            method=["a", "a", "a", "b", "b"],
            scaled_return=[0.2, 0.4, 99.0, 0.5, 99.0],
            failed=[False, False, True, False, True],
        )
    )
    s = summarise(df, ["method"], "scaled_return", 200, 0.95, seed=0).set_index("method")
    assert list(s.columns) == ["mean", "lo", "hi", "n", "n_failed"]
    assert s.loc["a", "mean"] == pytest.approx(0.3)
    assert (s.loc["a", "n"], s.loc["a", "n_failed"]) == (2, 1)
    assert (s.loc["b", "mean"], s.loc["b", "lo"], s.loc["b", "hi"]) == (0.5, 0.5, 0.5)
    assert (s.loc["b", "n"], s.loc["b", "n_failed"]) == (1, 1)


def test_summarise_all_failed_group_is_nan() -> None:
    df = pd.DataFrame(dict(method=["a"], scaled_return=[1.0], failed=[True]))
    s = summarise(df, ["method"], "scaled_return", 100, 0.95, seed=0)
    assert math.isnan(s.loc[0, "mean"]) and (s.loc[0, "n"], s.loc[0, "n_failed"]) == (0, 1)


def test_summarise_independent_of_other_groups(df: pd.DataFrame) -> None:
    by = ["env", "method", "n_traj"]
    full = summarise(df, by, "scaled_return", N_BOOT, 0.95, seed=0)
    alone = summarise(df[df["env"] == "cartpole"], by, "scaled_return", N_BOOT, 0.95, seed=0)
    pd.testing.assert_frame_equal(full[full["env"] == "cartpole"].reset_index(drop=True), alone)


def _assert_png(path: Path) -> None:
    assert path.exists()
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    assert path.stat().st_size > 20_000
    assert [p.name for p in path.parent.iterdir() if p.name.startswith(".")] == []


def test_plot_scaled_return_vs_ntraj(df: pd.DataFrame, tmp_path: Path) -> None:
    path = tmp_path / "figs" / "figure3.png"
    figures.plot_scaled_return_vs_ntraj(df, path, Boot(N_BOOT, 0.95, 0))
    _assert_png(path)


def test_plot_train_vs_test_skips_absent_methods(df: pd.DataFrame, tmp_path: Path) -> None:
    path = tmp_path / "figure6.png"
    figures.plot_train_vs_test(df, path, "cartpole", ["bc", "icil", "bc_irm"], Boot(N_BOOT, 0.95, 0))
    _assert_png(path)


def test_plot_train_vs_test_label_goes_in_the_title(df: pd.DataFrame, tmp_path: Path) -> None:
    """A label (BeamRider's profile) changes the figure; without one it is the same figure each time."""
    boot = Boot(N_BOOT, 0.95, 0)
    paths = {name: tmp_path / f"{name}.png" for name in ("plain", "again", "labelled")}
    figures.plot_train_vs_test(df, paths["plain"], "cartpole", ["bc"], boot)
    figures.plot_train_vs_test(df, paths["again"], "cartpole", ["bc"], boot)
    figures.plot_train_vs_test(df, paths["labelled"], "cartpole", ["bc"], boot, label="profile reduced")
    _assert_png(paths["labelled"])
    assert paths["plain"].read_bytes() == paths["again"].read_bytes()
    assert paths["labelled"].read_bytes() != paths["plain"].read_bytes()


def test_the_ablation_has_a_panel_and_a_plot_data_block_per_task(df: pd.DataFrame, tmp_path: Path) -> None:
    path = tmp_path / "figure5.png"
    figures.plot_ablation(df, path, ["acrobot", "cartpole"], ["bc", "bc_irm"], Boot(N_BOOT, 0.95, 0))
    _assert_png(path)
    data = plot_data.figure5(df, ["acrobot", "cartpole"], ["bc", "bc_irm"], Boot(N_BOOT, 0.95, 0))
    assert set(data["panel"]) == {"Acrobot", "CartPole"} and len(data) == 2 * 2 * len(N_TRAJS)


def test_plot_train_vs_test_without_data_raises(df: pd.DataFrame, tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        figures.plot_train_vs_test(df, tmp_path / "x.png", "cartpole", ["icil"], Boot(N_BOOT, 0.95, 0))
    assert not (tmp_path / "x.png").exists()


def test_labels_and_styles() -> None:
    assert figures.method_label("valuedice_irm") == "VDICE-IRM"
    assert figures.method_label("new_method") == "new_method"
    assert figures.env_label("lunarlander") == "LunarLander"
    styles = [figures.method_style(m) for m in figures.METHOD_LABELS]
    assert len(set(styles)) == len(styles)
    assert figures.method_style("new_method") == figures.method_style("new_method")


def test_table3_markdown() -> None:
    row = dict(
        env="cartpole", gym_id="CartPole-v1", obs_dim=4, n_actions=2, expert_algo="PPO",
        expert_mean=500.0, expert_std=0.0, untrained_net_mean=9.3512, untrained_net_std=0.714,
        uniform_mean=22.456, uniform_std=11.004, episodes=1000, paper_random="19.12 ± 1.77", paper_expert="500.00 ± 0.00",
    )
    md = figures.table3_markdown([row])
    assert md.splitlines()[0] == "| " + " | ".join(figures.TABLE3_HEADER) + " |"
    assert "Random (untrained net, ours)" in md and "Demonstrator (paper)" in md
    expected = ("CartPole", "`CartPole-v1`", "| 4 | 2 | PPO |", "9.35 ± 0.71", "22.46 ± 11.00", "500.00 ± 0.00 | 1000 |")
    for text in (*expected, "19.12 ± 1.77"):
        assert text in md


def test_summary_markdown(df: pd.DataFrame) -> None:
    md = figures.summary_markdown(df, Boot(N_BOOT, 0.95, 0))
    assert md.index("### CartPole") < md.index("### Acrobot")
    header = "| Method | " + " | ".join(f"n_traj={k}" for k in N_TRAJS) + " | Action match (n_traj=20) |"
    assert md.count(header) == 2
    s = summarise(df[df["split"] == "test"], ["env", "method", "n_traj"], "scaled_return", N_BOOT, 0.95, 0)
    for r in s.itertuples(index=False):
        assert f"{r.mean:.3f} [{r.lo:.3f}, {r.hi:.3f}]" in md
    assert "| BC-IRM |" in md
    assert "Failed members (excluded): BC-IRM n_traj=5: 2 of 10." in md
    assert md.count("Failed members") == 1


def test_summary_metrics_are_two_headline_numbers_per_slice(df: pd.DataFrame) -> None:
    metrics = figures.summary_metrics(df)
    json.dumps(metrics, allow_nan=False)
    assert {k for e in metrics.values() for v in e.values() for k in v} == {"test_return", "test_return_ntraj20"}
    test = df[(df["split"] == "test") & ~df["failed"]]
    bc = test[(test.env == "cartpole") & (test.method == "bc")]
    assert metrics["cartpole"]["bc"] == {"test_return": round(bc.scaled_return.mean(), 4),
                                         "test_return_ntraj20": round(bc[bc.n_traj == 20].scaled_return.mean(), 4)}
    table = figures.summary_table(df, Boot(N_BOOT, 0.95, 0))
    s = summarise(df[df["split"] == "test"], ["env", "method", "n_traj"], "scaled_return", N_BOOT, 0.95, 0)
    pd.testing.assert_frame_equal(table, s)


def test_summary_metrics_all_failed_slice_is_none(df: pd.DataFrame) -> None:
    broken = df.assign(failed=df["failed"] | ((df["env"] == "cartpole") & (df["n_traj"] == 20)))
    leaf = figures.summary_metrics(broken)["cartpole"]["bc"]
    assert leaf["test_return_ntraj20"] is None and leaf["test_return"] is not None
    assert "n/a" in figures.summary_markdown(broken, Boot(N_BOOT, 0.95, 0))


def test_paired_differences_pair_members_and_drop_failed_pairs(df: pd.DataFrame) -> None:
    """bc_irm's test gap is 0.15 below train, bc's 0.3: bc_irm - bc is 0.15 plus paired noise."""
    test = df[df["split"] == "test"]
    diffs = paired_differences(test, "bc_irm", "scaled_return", n_boot=N_BOOT).set_index("env")
    assert list(diffs["method"]) == ["bc", "bc"]
    assert diffs.loc["acrobot", "n_pairs"] == 48 and diffs.loc["cartpole", "n_pairs"] == 50
    ok = test[~test["failed"]].set_index(["env", "method", "n_traj", "repetition"])["scaled_return"]
    pairs = [(n, r) for n in N_TRAJS for r in range(10) if ("acrobot", "bc_irm", n, r) not in FAILED]
    expected = np.mean([ok["acrobot", "bc_irm", n, r] - ok["acrobot", "bc", n, r] for n, r in pairs])
    assert diffs.loc["acrobot", "diff"] == pytest.approx(expected)
    for env in ("acrobot", "cartpole"):
        assert 0.0 < diffs.loc[env, "lo"] < diffs.loc[env, "diff"] < diffs.loc[env, "hi"]
    table = figures.comparison_markdown(df, "bc_irm", Boot(n_boot=N_BOOT))
    assert table.count("| BC-IRM higher |") == 2


def test_energy_term_markdown_lists_each_variant() -> None:
    from icil import figures

    rows = [{"env": "cartpole", "method": "icil", "prefers": 0.31, "prefers_min": 0.27, "prefers_max": 0.38,
             "gap_over_spread": 0.004, "test_return": 0.5},
            {"env": "cartpole", "method": "icil_no_energy", "prefers": 0.5, "prefers_min": 0.4, "prefers_max": 0.6,
             "gap_over_spread": 0.01, "test_return": float("nan")}]
    text = figures.energy_term_markdown(rows)
    assert "0.310 [0.270, 0.380]" in text and "icil_no_energy" in text and "n/a" in text
