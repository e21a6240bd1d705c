"""Percentile-bootstrap intervals of the mean (``scipy.stats.bootstrap``) and grouped summaries of
evaluation outputs."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

N_BOOT = 10_000
CONFIDENCE = 0.95
SEED = 0
SUMMARY_COLUMNS = ["mean", "lo", "hi", "n", "n_failed"]


def bootstrap_ci(
    values: np.ndarray, n_boot: int = N_BOOT, confidence: float = CONFIDENCE, seed: int = SEED
) -> tuple[float, float, float]:
    """Return (mean, lo, hi): the sample mean and its percentile-bootstrap interval
    (``scipy.stats.bootstrap``, ``method="percentile"``, ``n_boot`` resamples).

    Deterministic for a seed. One value gives the degenerate interval (v, v, v);
    no values give (nan, nan, nan).
    """
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    x = np.asarray(values, dtype=float).ravel()
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(x.mean())
    if x.size == 1:
        return mean, mean, mean
    if np.all(x == x[0]):  # every resample has the same mean
        return mean, mean, mean
    res = stats.bootstrap((x,), np.mean, n_resamples=n_boot, confidence_level=confidence, method="percentile",
                          vectorized=True, rng=np.random.default_rng(seed))
    return mean, float(res.confidence_interval.low), float(res.confidence_interval.high)


def summarise(
    df: pd.DataFrame,
    by: list[str],
    value: str,
    n_boot: int = N_BOOT,
    confidence: float = CONFIDENCE,
    seed: int = SEED,
) -> pd.DataFrame:
    """Bootstrap the mean of ``value`` within each ``by`` group, leaving failed members out.

    Returns columns ``by + [mean, lo, hi, n, n_failed]``, sorted by ``by``; ``n`` counts the
    members averaged and ``n_failed`` those excluded. Every group is resampled with the same
    seed, so a group's interval does not depend on which other groups are present.
    """
    rows = []
    for key, group in df.groupby(by, sort=True, dropna=False):
        failed = group["failed"].astype(bool).to_numpy()
        mean, lo, hi = bootstrap_ci(group.loc[~failed, value].to_numpy(), n_boot, confidence, seed)
        keys = key if isinstance(key, tuple) else (key,)
        rows.append((*keys, mean, lo, hi, int((~failed).sum()), int(failed.sum())))
    return pd.DataFrame(rows, columns=[*by, *SUMMARY_COLUMNS])


def format_ci(mean: float, lo: float, hi: float) -> str:
    """``mean [lo, hi]`` with three decimals, ``n/a`` when nothing was averaged."""
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.3f} [{lo:.3f}, {hi:.3f}]"


PAIR_KEYS = ["env", "n_traj", "repetition"]
"""Members of two methods with these keys share demonstrations and test environment."""


def paired_differences(
    df: pd.DataFrame,
    reference: str,
    value: str,
    n_boot: int = N_BOOT,
    confidence: float = CONFIDENCE,
    seed: int = SEED,
) -> pd.DataFrame:
    """Per env and method, ``reference``'s ``value`` minus the method's, paired by (n_traj, repetition)
    and pooled over n_traj, with a percentile-bootstrap interval of the mean difference.

    Returns columns ``env, method, method_mean, reference_mean, diff, lo, hi, n_pairs``; a pair is
    dropped when either member failed. Methods absent from an env, and the reference itself, get no row.
    """
    ok = df[~df["failed"].astype(bool)]
    ref = ok[ok["method"] == reference].set_index(PAIR_KEYS)[value]
    rows = []
    for (env, method), group in ok[ok["method"] != reference].groupby(["env", "method"], sort=True):
        mine = group.set_index(PAIR_KEYS)[value]
        common = mine.index.intersection(ref.index)
        if common.empty:
            continue
        diff, lo, hi = bootstrap_ci((ref.loc[common] - mine.loc[common]).to_numpy(), n_boot, confidence, seed)
        rows.append((env, method, float(mine.loc[common].mean()), float(ref.loc[common].mean()), diff, lo, hi,
                     len(common)))
    return pd.DataFrame(rows, columns=["env", "method", "method_mean", "reference_mean", "diff", "lo", "hi",
                                       "n_pairs"])


@dataclass(frozen=True)
class Boot:
    """How every interval of a figure, table or verdict is drawn (params.yaml `report`): the sample
    mean with its ``confidence`` percentile-bootstrap interval over ``n_boot`` resamples, seeded by ``seed``."""

    n_boot: int = N_BOOT
    confidence: float = CONFIDENCE
    seed: int = SEED

    def ci(self, values: np.ndarray) -> tuple[float, float, float]:
        """(mean, lo, hi) of ``values`` (:func:`bootstrap_ci`)."""
        return bootstrap_ci(values, self.n_boot, self.confidence, self.seed)

    def summarise(self, df: pd.DataFrame, by: list[str], value: str) -> pd.DataFrame:
        """:func:`summarise` with these settings."""
        return summarise(df, by, value, self.n_boot, self.confidence, self.seed)

    def paired_differences(self, df: pd.DataFrame, reference: str, value: str) -> pd.DataFrame:
        """:func:`paired_differences` with these settings."""
        return paired_differences(df, reference, value, self.n_boot, self.confidence, self.seed)
