"""The small result tables a stage writes beside its large outputs, under ``results/`` (git-tracked, so a
fresh clone rebuilds every figure and table from them without retraining)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd


def read_csvs(paths: list[Path]) -> pd.DataFrame:
    """Result tables (an evaluate stage's CSVs), concatenated; a missing one exits naming itself."""
    for path in paths:
        if not path.exists():
            raise SystemExit(f"error: evaluation output not found: {path} (run `dvc repro`)")
    return pd.concat([pd.read_csv(p) for p in paths], ignore_index=True)


def curves_table(iterations: np.ndarray, history: dict[str, np.ndarray], n_traj: Sequence[int],
                 failed: np.ndarray) -> pd.DataFrame:
    """Training curves per N_traj: each logged quantity averaged over the members that did not fail.

    iterations: int [P]; history: name -> float [P, M]; n_traj: [M]; failed: bool [M].
    Returns one row per (iteration, n_traj) with a column per quantity (NaN where every member failed).
    """
    n_traj, ok = np.asarray(n_traj), ~np.asarray(failed, dtype=bool)
    frames = []
    for n in sorted(set(n_traj.tolist())):
        cols = (n_traj == n) & ok
        values = {k: v[:, cols].mean(axis=1) if cols.any() else np.full(len(iterations), np.nan)
                  for k, v in history.items()}
        frames.append(pd.DataFrame({"iteration": iterations, "n_traj": n, **values}))
    return pd.concat(frames, ignore_index=True).round(6)
