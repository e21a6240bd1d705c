"""Stage `mimic_evaluate`: accuracy, ROC AUC and average precision of every member on the test environment."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from icil.data import demos as demo_io
from icil.mimic.experiment import ENV, METRICS, member_probabilities, test_metrics
from icil.stage import atomic_write_text, check_members_trained, parse_args, repo_root, setup, stage_name
from icil.tracking import ChildRun, stage_run
from icil.training import load_checkpoint, load_method, select_state


def main() -> None:
    args = parse_args("Evaluate every member of one method on the MIMIC test environment.", "method", "model",
                      "test", "out")
    params = setup(args.params, args.set)
    try:
        ckpt = load_checkpoint(Path(args.model) / "model.pt")
        test = demo_io.load(Path(args.test))
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None
    if ckpt.method != args.method or ckpt.env != ENV:
        raise SystemExit(f"error: {args.model} holds {ckpt.env}/{ckpt.method}, not {ENV}/{args.method}")
    ok = [i for i, failed in enumerate(ckpt.failed) if not failed]
    stage = stage_name(f"mimic_evaluate@{args.method}")
    check_members_trained(stage, ckpt.members, ckpt.failed, [-1] * len(ckpt.members))
    rows = []
    method = load_method(params.method_kind(args.method), params.method(args.method), ckpt.task,
                         params.mimic_train, [ckpt.members[i] for i in ok], select_state(ckpt.state_dict, ok))
    probs = member_probabilities(method, test.observations)
    if not np.isfinite(probs).all():
        bad = ckpt.members[ok[int(np.flatnonzero(~np.isfinite(probs).reshape(len(ok), -1).all(1))[0])]]
        raise SystemExit(f"error: stage {stage}: member r{bad.repetition} gives non-finite action probabilities on "
                         f"{args.test}")
    dataset = "synthetic" if test.meta["synthetic"] else "mimic-iii-v1.4"
    for i, m in enumerate(ckpt.members):
        scores = (test_metrics(test.actions, probs[ok.index(i)], params.mimic.evaluate.average_precision)
                  if i in ok else dict.fromkeys(METRICS, np.nan))
        rows.append({"env": ENV, "method": args.method, "dataset": dataset, "repetition": m.repetition,
                     "seed": m.seed, "failed": i not in ok, "n_steps": len(test.actions), **scores})
    table = pd.DataFrame(rows)
    out = Path(args.out)
    atomic_write_text(out, table.to_csv(index=False))
    tags = {"env": ENV, "method": args.method, "dataset": dataset, "synthetic": str(test.meta["synthetic"]).lower()}
    with stage_run(params.tracking.enabled, repo_root(), "mimic_evaluate", f"mimic_evaluate@{args.method}", tags,
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params({"average_precision": params.mimic.evaluate.average_precision, "n_steps": len(test.actions)})
        tracker.log_metrics({f"{k}_mean": float(table[k].mean()) for k in METRICS})
        tracker.log_children([ChildRun(f"r{r.repetition}",
                                       {**tags, "repetition": str(r.repetition), "seed": str(r.seed)},
                                       {"repetition": r.repetition, "seed": r.seed},
                                       {k: getattr(r, k) for k in METRICS}) for r in table.itertuples()])
        tracker.log_artifact(out)
    print(f"mimic_evaluate {args.method} ({dataset}): " + ", ".join(f"{k} {table[k].mean():.3f}" for k in METRICS))


if __name__ == "__main__":
    main()
