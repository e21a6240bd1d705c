"""The data behind Figures 3, 5, 6 and 7: mean scaled return with its interval per method and x value.

The report stage draws the PNGs from these tables and writes them as ``reports/plots/<figure>.csv``,
DVC plots (``dvc.yaml`` ``plots:``, template ``.dvc/plots/band.json``), so that ``dvc plots show``
and ``dvc plots diff <experiment>`` compare runs in the browser. Columns: ``panel`` (a facet),
``method`` (its label), the x column (``n_traj`` or ``n_noise``), ``mean``, ``lo``, ``hi`` (the
interval), ``n`` (members averaged) and ``n_failed``.
"""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd

from icil.figures import env_label, method_label
from icil.stats import Boot

VALUE = "scaled_return"
SPLIT_PANELS = {"test": "test environment", "train": "training environment 0"}


def _labelled(summary: pd.DataFrame, panel: pd.Series | str) -> pd.DataFrame:
    out = summary.assign(panel=panel, method=summary["method"].map(method_label))
    cols = ["panel", "method", *[c for c in summary.columns if c not in ("panel", "method", "env", "split")]]
    return out[cols].round({"mean": 4, "lo": 4, "hi": 4})


def figure3(df: pd.DataFrame, boot: Boot) -> pd.DataFrame:
    """Scaled test return against N_traj, a panel per task and a line per method."""
    test = df[df["split"] == "test"]
    summary = boot.summarise(test, ["env", "method", "n_traj"], VALUE)
    return _labelled(summary, summary["env"].map(env_label))


def figure5(df: pd.DataFrame, envs: Sequence[str], methods: Sequence[str], boot: Boot) -> pd.DataFrame:
    """Scaled test return against N_traj for ICIL, its ablated variants and BC on each ablation task."""
    rows = df[df["env"].isin(envs) & df["method"].isin(methods) & (df["split"] == "test")]
    return pd.concat([_labelled(boot.summarise(rows[rows["env"] == env], ["method", "n_traj"], VALUE), env_label(env))
                      for env in envs], ignore_index=True)


def figure6(df: pd.DataFrame, env: str, methods: Sequence[str], boot: Boot) -> pd.DataFrame:
    """Scaled return against N_traj for one task, a panel per environment (test, training)."""
    rows = df[(df["env"] == env) & df["method"].isin(methods)]
    summary = boot.summarise(rows, ["method", "split", "n_traj"], VALUE)
    return _labelled(summary, summary["split"].map(SPLIT_PANELS))


def figure7(df: pd.DataFrame, boot: Boot) -> pd.DataFrame:
    """Scaled test return against the number of noise variables, a line per method."""
    rows = df[df["split"] == "test"]
    summary = boot.summarise(rows, ["env", "method", "n_noise"], VALUE)
    return _labelled(summary, summary["env"].map(env_label))
