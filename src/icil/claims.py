"""The paper's four claims, each decided from evaluation outputs with bootstrap intervals.

Every test pools the members of a (task, set-up) over N_traj and pairs members that share
demonstrations and test environment (same N_traj and repetition). A verdict is ``holds`` when the
intervals say so, ``fails`` when they say the opposite, ``inconclusive`` when an interval straddles
the line, and ``not measured`` when the runs it needs are absent.

1. ``icil_above_baselines``: ICIL's scaled test return is above every baseline's (ICIL minus each
   baseline, interval above 0). ICIL's own variants (``icil_*``) are not baselines.
2. ``bc_train_high_test_low``: BC is near the demonstrator in training environment 0 (mean scaled
   return >= ``near_expert``) and lower in the test environment (test minus train below 0).
3. ``inv_removal_hurts_most``: of ICIL's ablation variants (``icil_no_<term>``), removing L_inv
   lowers the test return most (ICIL minus ``icil_no_inv`` above 0 and above every other drop).
4. ``icil_degrades_least``: as the noise variables grow from the fewest to the most, ICIL's test
   return falls less than every other method's (their fall minus ICIL's above 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from icil.stats import Boot, format_ci

VALUE = "scaled_return"
PAIR = ["n_traj", "repetition"]
CLAIMS = {
    "icil_above_baselines": "ICIL is above every baseline in the test environment",
    "bc_train_high_test_low": "BC is near the demonstrator in training and lower in the test environment",
    "inv_removal_hurts_most": "Removing L_inv hurts ICIL most",
    "icil_degrades_least": "ICIL degrades least as the noise variables grow",
}


@dataclass(frozen=True)
class Verdict:
    claim: str  # a key of CLAIMS
    env: str
    setup: str
    verdict: str  # holds | fails | inconclusive | not measured
    evidence: str  # the numbers behind it, "mean [lo, hi]"


def _decide(lo: float, hi: float) -> str:
    return "holds" if lo > 0 else "fails" if hi < 0 else "inconclusive"


def _worst(verdicts: list[str]) -> str:
    """All hold -> holds; any fails -> fails; else inconclusive."""
    if "fails" in verdicts:
        return "fails"
    return "holds" if all(v == "holds" for v in verdicts) else "inconclusive"


def _ok(df: pd.DataFrame) -> pd.DataFrame:
    return df[~df["failed"].astype(bool)]


def icil_above_baselines(df: pd.DataFrame, env: str, setup: str, boot: Boot) -> Verdict:
    """Claim 1 on one task's test rows ``df`` (columns method, n_traj, repetition, scaled_return, failed)."""
    test = df[(df["split"] == "test")].assign(env=env)
    baselines = sorted(m for m in test["method"].unique() if not str(m).startswith("icil"))
    if "icil" not in set(test["method"]) or not baselines:
        return Verdict("icil_above_baselines", env, setup, "not measured", "needs ICIL and a baseline")
    diffs = boot.paired_differences(test[test["method"].isin([*baselines, "icil"])], "icil", VALUE)
    if diffs.empty:
        return Verdict("icil_above_baselines", env, setup, "not measured", "no paired members")
    verdicts = [_decide(r.lo, r.hi) for r in diffs.itertuples()]
    closest = diffs.loc[diffs["diff"].idxmin()]
    evidence = (f"ICIL {closest.reference_mean:.3f}; closest baseline {closest.method} {closest.method_mean:.3f}, "
                f"ICIL minus it {format_ci(closest['diff'], closest.lo, closest.hi)}; "
                f"{verdicts.count('holds')} of {len(verdicts)} baselines clearly below ICIL")
    return Verdict("icil_above_baselines", env, setup, _worst(verdicts), evidence)


def bc_train_high_test_low(df: pd.DataFrame, env: str, setup: str, near_expert: float, boot: Boot) -> Verdict:
    """Claim 2 on one task's rows of both splits."""
    bc = _ok(df[df["method"] == "bc"])
    train = bc[bc["split"] == "train"].set_index(PAIR)[VALUE]
    test = bc[bc["split"] == "test"].set_index(PAIR)[VALUE]
    common = train.index.intersection(test.index)
    if common.empty:
        return Verdict("bc_train_high_test_low", env, setup, "not measured", "needs BC in both environments")
    train_ci = boot.ci(train.loc[common].to_numpy())
    test_ci = boot.ci(test.loc[common].to_numpy())
    gap = boot.ci((train.loc[common] - test.loc[common]).to_numpy())
    near = train_ci[0] >= near_expert
    lower = _decide(gap[1], gap[2])
    verdict = "fails" if not near else lower
    evidence = (f"train {format_ci(*train_ci)}, test {format_ci(*test_ci)}, train minus test {format_ci(*gap)} "
                f"(near the demonstrator: train mean >= {near_expert})")
    return Verdict("bc_train_high_test_low", env, setup, verdict, evidence)


def inv_removal_hurts_most(df: pd.DataFrame, env: str, setup: str, boot: Boot) -> Verdict:
    """Claim 3 on one task's test rows with ICIL and its ``icil_no_<term>`` variants."""
    test = df[(df["split"] == "test") & df["method"].astype(str).str.startswith("icil")].assign(env=env)
    variants = sorted(m for m in test["method"].unique() if str(m).startswith("icil_no_"))
    if "icil" not in set(test["method"]) or "icil_no_inv" not in variants:
        return Verdict("inv_removal_hurts_most", env, setup, "not measured", "needs ICIL and icil_no_inv")
    drops = boot.paired_differences(test[test["method"].isin(["icil", *variants])], "icil", VALUE).set_index("method")
    inv = drops.loc["icil_no_inv"]
    others = drops.drop(index="icil_no_inv")
    largest_other = others["diff"].max() if len(others) else -np.inf
    if inv.lo > 0 and inv["diff"] >= largest_other:
        verdict = "holds" if not len(others) or inv.lo > others["hi"].max() else "inconclusive"
    elif inv.hi < 0 or (len(others) and inv.hi < others["lo"].max()):
        verdict = "fails"
    else:
        verdict = "inconclusive"
    rest = ", ".join(f"{m} {format_ci(r['diff'], r.lo, r.hi)}" for m, r in others.iterrows())
    evidence = f"ICIL minus icil_no_inv {format_ci(inv['diff'], inv.lo, inv.hi)}; minus the others: {rest or 'none'}"
    return Verdict("inv_removal_hurts_most", env, setup, verdict, evidence)


def icil_degrades_least(df: pd.DataFrame, env: str, setup: str, boot: Boot) -> Verdict:
    """Claim 4 on the noise study's test rows (column n_noise), members paired by repetition."""
    test = _ok(df[df["split"] == "test"])
    sizes = sorted(test["n_noise"].unique()) if len(test) else []
    if "icil" not in set(test["method"]) or len(sizes) < 2 or test["method"].nunique() < 2:
        return Verdict("icil_degrades_least", env, setup, "not measured", "needs ICIL, a baseline, two noise sizes")
    lo_n, hi_n = sizes[0], sizes[-1]

    def fall(method: str) -> pd.Series:
        rows = test[test["method"] == method]
        few = rows[rows["n_noise"] == lo_n].set_index(PAIR)[VALUE]
        many = rows[rows["n_noise"] == hi_n].set_index(PAIR)[VALUE]
        common = few.index.intersection(many.index)
        return few.loc[common] - many.loc[common]

    icil = fall("icil")
    verdicts, parts = [], [f"ICIL falls {icil.mean():.3f} from {lo_n} to {hi_n} noise variables"]
    for method in sorted(m for m in test["method"].unique() if m != "icil"):
        other = fall(method)
        common = other.index.intersection(icil.index)
        if common.empty:
            continue
        diff = boot.ci((other.loc[common] - icil.loc[common]).to_numpy())
        verdicts.append(_decide(diff[1], diff[2]))
        parts.append(f"{method} falls {other.mean():.3f} (minus ICIL's fall {format_ci(*diff)})")
    if not verdicts:
        return Verdict("icil_degrades_least", env, setup, "not measured", "no paired members")
    return Verdict("icil_degrades_least", env, setup, _worst(verdicts), "; ".join(parts))


def grid_verdicts(grid: pd.DataFrame, ablation: pd.DataFrame, noise: pd.DataFrame, ablation_envs: list[str],
                  noise_env: str, near_expert: float, boot: Boot) -> list[Verdict]:
    """The claims on the main grid (set-up ``grid``): 1 and 2 on every task of ``grid``, 3 on each
    ablation task's rows (with ICIL and its variants), 4 on the noise study's."""
    out = []
    for env in sorted(grid["env"].unique()):
        part = grid[grid["env"] == env]
        out += [icil_above_baselines(part, env, "grid", boot),
                bc_train_high_test_low(part, env, "grid", near_expert, boot)]
    out += [inv_removal_hurts_most(ablation[ablation["env"] == env], env, "grid", boot) for env in ablation_envs]
    out.append(icil_degrades_least(noise, noise_env, "grid (noise study)", boot))
    return out


def verdicts_markdown(verdicts: list[Verdict], env_label=str) -> str:
    """One section per claim: a table of task, set-up, verdict and evidence."""
    lines = []
    for claim, text in CLAIMS.items():
        rows = [v for v in verdicts if v.claim == claim]
        if not rows:
            continue
        lines += [f"### {text}", "", "| Task | Set-up | Verdict | Evidence |", "|---|---|---|---|"]
        lines += [f"| {env_label(v.env)} | {v.setup} | **{v.verdict}** | {v.evidence} |" for v in rows]
        lines.append("")
    return "\n".join(lines)
