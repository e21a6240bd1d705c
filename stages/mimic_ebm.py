"""Stage `mimic_ebm`: the energy model of the MIMIC expert observations (appendix B, `ebm_mimic`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from icil.cluster import ClusterError
from icil.data.pooled import PooledVectors
from icil.ebm import NonFiniteEnergyError, fit_parallel, save_energy
from icil.mimic.experiment import ENV, members, pooled_rows
from icil.stage import atomic_dir, load_demos, parse_args, repo_root, setup, stage_name, write_json
from icil.tracking import ChildRun, flatten, stage_run


def main() -> None:
    args = parse_args("Fit the energy model of the MIMIC training demonstrations.", "demos", "out")
    params = setup(args.params, args.set, cluster=True)
    cfg = params.ebm_mimic
    demos = load_demos(Path(args.demos))
    group = members(demos, params.mimic.repetitions, params.grid.seed)
    rows = torch.from_numpy(demos.observations[pooled_rows(demos, group[0].n_traj)])
    data = rows.unsqueeze(0).expand(len(group), -1, -1)  # every member sees every training transition
    counts = torch.full((len(group),), len(rows))
    dataset = "synthetic" if demos.meta["synthetic"] else "mimic-iii-v1.4"
    tags = {"env": ENV, "dataset": dataset, "synthetic": str(demos.meta["synthetic"]).lower()}
    with stage_run(params.tracking.enabled, repo_root(), "mimic_ebm", "mimic_ebm", tags,
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"ebm_mimic": cfg, "n_members": len(group)}))
        try:
            fit = fit_parallel(PooledVectors(data, counts), cfg, [m.seed for m in group], params.runtime, ENV)
        except (NonFiniteEnergyError, ClusterError) as err:
            raise SystemExit(f"error: stage {stage_name('mimic_ebm')}: {err}") from None
        summary = {k: float(np.mean(v)) for k, v in fit.diagnostics.items()}
        with atomic_dir(Path(args.out)) as tmp:
            save_energy(tmp / "model.pt", ENV, group, cfg, demos.obs_dim, fit.state_dict)
            write_json(tmp / "diagnostics.json", {"env": ENV, "dataset": dataset, "summary": summary})
        tracker.log_metrics({f"energy_{k}": v for k, v in summary.items()})
        tracker.log_children([
            ChildRun(f"r{m.repetition}", {**tags, "repetition": str(m.repetition), "seed": str(m.seed)},
                     {"repetition": m.repetition, "seed": m.seed},
                     {f"energy_{k}": float(v[i]) for k, v in fit.diagnostics.items()})
            for i, m in enumerate(group)])
    print(f"mimic_ebm ({dataset}): mean energy expert {summary['expert']:.3f}, random {summary['random']:.3f}")


if __name__ == "__main__":
    main()
