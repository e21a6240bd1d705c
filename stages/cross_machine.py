"""Stage `cross_machine`: the set-up study on two machines, cell by cell and claim by claim."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from icil import setup_study
from icil.stats import Boot
from icil.stage import atomic_write_text, parse_args, repo_root, setup, write_json
from icil.tracking import stage_run


def main() -> None:
    args = parse_args("Compare the set-up study's runs on two machines.", "setups", "out")
    params = setup(args.params, args.set)
    study, cfg = params.studies.setup, params.report
    if len(study.machines) < 2:
        raise SystemExit("error: params.yaml key 'studies.setup.machines': the comparison needs two machines, "
                         f"got {study.machines}")
    machines = (study.reference_machine, next(m for m in study.machines if m != study.reference_machine))
    boot = Boot(cfg.n_boot, cfg.confidence, cfg.seed)
    setups = setup_study.study_setups(study)
    compared = dataclasses.replace(study, envs=study.compare_envs or study.envs)
    left_out = [env for env in study.envs if env not in compared.envs]
    tables = {m: setup_study.read_study(Path(args.setups), m, compared) for m in machines}
    cells = setup_study.compare_machines(tables[machines[0]], tables[machines[1]], boot)
    verdicts = {m: setup_study.study_verdicts(t, setups, cfg.near_expert, boot) for m, t in tables.items()}
    out = Path(args.out)
    ran = {m: setup_study.where_it_ran(t) for m, t in tables.items()}
    atomic_write_text(out / "cross_machine.md",
                      setup_study.cross_machine_markdown(cells, verdicts, machines, boot, ran, left_out))
    same = setup_study.same_verdicts(verdicts[machines[0]], verdicts[machines[1]])
    summary = {"machines": list(machines), "ran_on": ran, "envs": compared.envs, "cells": len(cells),
               "cells_overlapping": int(cells["overlap"].sum()),
               "max_abs_difference": float(cells["difference"].abs().max()),
               "verdicts": len(verdicts[machines[0]]), "verdicts_same": same}
    write_json(out / "cross_machine.json", summary)
    with stage_run(params.tracking.enabled, repo_root(), "cross_machine", "cross_machine", {},
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_metrics({k: v for k, v in summary.items() if k not in ("machines", "ran_on", "envs")})
        tracker.log_artifact(out / "cross_machine.md")
    print(f"cross_machine {machines[0]} vs {machines[1]}: {summary['cells_overlapping']} of {len(cells)} cells "
          f"overlap, {same} of {summary['verdicts']} verdicts the same")


if __name__ == "__main__":
    main()
