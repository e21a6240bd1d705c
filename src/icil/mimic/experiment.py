"""The healthcare experiment: members, test-environment metrics and the MIMIC table.

Every member (one per repetition) trains on *all* trajectories of both training environments,
as the released code does for MIMIC; repetitions differ only in their seed (initialisation,
minibatches, method noise). Metrics are computed over every step of the test environment.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import torch
from sklearn.metrics import average_precision_score, roc_auc_score

from icil.data import demos as demo_io
from icil.methods.base import Method
from icil.seeding import derive_seed
from icil.stats import Boot
from icil.training import Member

ENV = "mimic"
METRICS = ("accuracy", "roc_auc", "average_precision")


def members(demos: demo_io.Demonstrations, repetitions: int, root_seed: int) -> list[Member]:
    """One member per repetition; ``n_traj`` = trajectories used per training environment (all of the
    smaller environment's), so :class:`icil.training.MemberData` with pool stride 0 takes them all."""
    n_traj = int(demos.episodes_per_env().min())
    return [Member(n_traj, r, derive_seed(root_seed, "member", ENV, r)) for r in range(repetitions)]


def pooled_rows(demos: demo_io.Demonstrations, n_traj: int) -> np.ndarray:
    """Transition indices (int64 [n]) of the first ``n_traj`` episodes of every training environment."""
    return np.concatenate([demos.select(e, range(n_traj)) for e in range(demos.n_envs)])


def test_metrics(actions: np.ndarray, probs: np.ndarray, average_precision: str) -> dict[str, float]:
    """Metrics of one member over every test step: actions int [n], probs [n, 2] (softmax).

    accuracy: mean of 1[argmax probs = action]; roc_auc: binary ROC AUC of probs[:, 1] (equal to
    the macro AUC over both one-hot columns); average_precision: AP per class c of probs[:, c]
    against 1[action = c], averaged over both classes (``macro``), or of class 1 only (``positive``).
    """
    accuracy = float(np.mean(probs.argmax(1) == actions))
    if len(np.unique(actions)) < 2:
        return {"accuracy": accuracy, "roc_auc": math.nan, "average_precision": math.nan}
    roc = float(roc_auc_score(actions, probs[:, 1]))
    classes = (0, 1) if average_precision == "macro" else (1,)
    ap = float(np.mean([average_precision_score(actions == c, probs[:, c]) for c in classes]))
    return {"accuracy": accuracy, "roc_auc": roc, "average_precision": ap}


@torch.inference_mode()
def member_probabilities(method: Method, observations: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """Softmax action probabilities of every member: observations [n, D] -> float64 [M, n, 2]."""
    obs = torch.from_numpy(observations)
    parts = []
    for start in range(0, len(obs), chunk):
        x = obs[start:start + chunk].unsqueeze(0).expand(method.n_members, -1, -1)
        parts.append(torch.softmax(method.policy_logits(x), -1).double())
    return torch.cat(parts, 1).numpy()


def table_markdown(results: pd.DataFrame, synthetic: bool, paper: dict[str, float], boot: Boot,
                   labels: dict[str, str]) -> str:
    """The MIMIC table: one row per method (mean and bootstrap interval over repetitions) and the
    paper's ICIL row. results: method, repetition, failed, and the :data:`METRICS` columns."""
    dataset = "SYNTHETIC cohort in MIMIC-III's schema (not patient data)" if synthetic else "MIMIC-III v1.4"
    pct = f"{boot.confidence:.0%}"
    intro = (f"Test environment, every step; mean over repetitions [{pct} percentile-bootstrap interval]. "
             "ACC = accuracy, AUC = ROC AUC, APR = average precision (definitions: docs/mimic.md).")
    lines = [f"# Healthcare experiment (MIMIC-III ventilation): {dataset}", "", intro, "",
             "| method | dataset | ACC | AUC | APR | repetitions |", "|---|---|---|---|---|---|"]
    summaries = {m: boot.summarise(results, ["method"], m).set_index("method") for m in METRICS}
    order = list(dict.fromkeys(results.method))
    ours = "synthetic (ours)" if synthetic else "MIMIC-III v1.4 (ours)"
    for method in order:
        cells = []
        for m in METRICS:
            row = summaries[m].loc[method]
            cells.append("n/a" if math.isnan(row["mean"]) else f"{row['mean']:.3f} [{row['lo']:.3f}, {row['hi']:.3f}]")
        n = int(summaries[METRICS[0]].loc[method, "n"])
        failed = int(summaries[METRICS[0]].loc[method, "n_failed"])
        lines.append(f"| {labels.get(method, method)} | {ours} | " + " | ".join(cells)
                     + f" | {n}" + (f" ({failed} failed)" if failed else "") + " |")
    lines.append("| ICIL (paper) | real MIMIC-III, the authors' extraction" + (" (a different dataset)" if synthetic else "")
                 + " | " + " | ".join(f"{paper[m]:.3f}" for m in METRICS) + " | — |")
    note = ("The paper's row is as reported in a secondary summary of the paper; the authors' cohort and "
            "covariate list were never published.")
    lines += ["", note]
    if synthetic:
        lines += ["", "**Our rows are on the synthetic cohort and cannot be compared with the paper's row.**"]
    return "\n".join(lines) + "\n"
