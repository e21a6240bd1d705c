"""Stage `mimic_report`: the MIMIC table and the data card under reports/ (aggregates only)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

from icil.figures import method_label
from icil.mimic.datacard import render
from icil.mimic.experiment import METRICS, table_markdown
from icil.stats import Boot
from icil.stage import atomic_write_text, read_json, repo_root, setup, write_json
from icil.tracking import stage_run


def main() -> None:
    parser = argparse.ArgumentParser(description="Write the MIMIC table and data card.")
    parser.add_argument("--eval", required=True, help="the mimic_evaluate folder (<method>.csv per method)")
    parser.add_argument("--demos", required=True, help="the mimic_extract output folder (datacard.json)")
    parser.add_argument("--out", required=True, help="the reports folder")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--set", action="append", default=[])
    args = parser.parse_args()
    params = setup(args.params, args.set)
    card = read_json(Path(args.demos) / "datacard.json", "MIMIC data card")
    paths = [Path(args.eval) / f"{m}.csv" for m in params.mimic.methods]
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise SystemExit(f"error: MIMIC evaluation not found: {missing[0]} (run the mimic_evaluate stage)")
    results = pd.concat([pd.read_csv(p) for p in paths], ignore_index=True)
    rep = params.report
    labels = {m: method_label(m) for m in results.method.unique()}
    table = table_markdown(results, card["synthetic"], params.mimic.paper_icil, Boot(rep.n_boot, rep.confidence, rep.seed),
                           labels)
    out = Path(args.out)
    atomic_write_text(out / "mimic_table.md", table)
    atomic_write_text(out / "mimic_datacard.md", render(card))
    means = results[~results.failed].groupby("method")[list(METRICS)].mean()
    summary = {"dataset": "synthetic" if card["synthetic"] else "mimic-iii-v1.4",
               "methods": {m: {k: float(v) for k, v in row.items()} for m, row in means.iterrows()}}
    write_json(out / "mimic_metrics.json", summary)
    tags = {"dataset": summary["dataset"], "synthetic": str(card["synthetic"]).lower()}
    with stage_run(params.tracking.enabled, repo_root(), "mimic_report", "mimic_report", tags,
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_metrics({f"{m}_{k}": v for m, row in summary["methods"].items() for k, v in row.items()})
        for name in ("mimic_table.md", "mimic_datacard.md", "mimic_metrics.json"):
            tracker.log_artifact(out / name)
    print(f"mimic_report ({summary['dataset']}): {out / 'mimic_table.md'}")


if __name__ == "__main__":
    main()
