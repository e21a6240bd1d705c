"""Stage `ebm`: the energy model of every member's expert observations (appendix B, Algorithm 1) into
``--out``, its diagnostics into ``--diagnostics`` (a small git-tracked result, results/ebm/<task>.json)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from icil.cluster import ClusterError
from icil.config import ConfigError
from icil.data.pooled import pooled_observations
from icil.ebm import NonFiniteEnergyError, fit_parallel, save_energy
from icil.stage import atomic_dir, grid_members, load_demos, parse_args, repo_root, setup, stage_name, write_json
from icil.tracking import ChildRun, flatten, stage_run
from icil.training import MemberData


def main() -> None:
    args = parse_args("Fit the energy model of every member's demonstrations.", "env", "demos", "out",
                      "diagnostics")
    params = setup(args.params, args.set, profile=args.profile, cluster=True)
    cfg = params.ebm
    demos = load_demos(Path(args.demos))
    encoder = params.env(args.env).encoder
    members, stride = grid_members(params, args.env)
    pool = pooled_observations(MemberData.from_demos(demos, members, stride))
    tags = {"env": args.env}
    with stage_run(params.tracking.enabled, repo_root(), "ebm", f"ebm@{args.env}", tags,
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"ebm": cfg, "n_members": len(members)}))
        try:
            fit = fit_parallel(pool, cfg, [m.seed for m in members], params.runtime, args.env, encoder)
        except (NonFiniteEnergyError, ConfigError, ClusterError) as err:
            raise SystemExit(f"error: stage {stage_name(f'ebm@{args.env}')}: {err}") from None
        history, diag = fit.history, fit.diagnostics
        summary = {k: float(np.mean(v)) for k, v in diag.items()}
        with atomic_dir(Path(args.out)) as tmp:
            save_energy(tmp / "model.pt", args.env, members, cfg, pool.obs_shape, fit.state_dict, encoder)
        write_json(Path(args.diagnostics), {"env": args.env, "summary": summary,
                                            "members": [{**m.__dict__, **{k: v[i] for k, v in diag.items()}}
                                                        for i, m in enumerate(members)]})
        tracker.log_metrics({f"energy_{k}": v for k, v in summary.items()})
        steps = np.arange(1, cfg.iterations + 1)
        tracker.log_children([
            ChildRun(f"n{m.n_traj}-r{m.repetition}",
                     {**tags, "n_traj": str(m.n_traj), "repetition": str(m.repetition), "seed": str(m.seed)},
                     {"n_traj": m.n_traj, "repetition": m.repetition, "seed": m.seed},
                     {f"energy_{k}": float(v[i]) for k, v in diag.items()},
                     {"loss": (steps[::10], history.loss[::10, i].numpy()),
                      "energy_pos": (steps[::10], history.energy_pos[::10, i].numpy()),
                      "energy_neg": (steps[::10], history.energy_neg[::10, i].numpy())})
            for i, m in enumerate(members)])
        tracker.log_artifact(Path(args.diagnostics))
    print(f"ebm {args.env}: mean energy expert {summary['expert']:.3f}, random {summary['random']:.3f}, "
          f"samples {summary['samples']:.3f}; expert below random for "
          f"{sum(diag['expert_below_random'])}/{len(members)} members")


if __name__ == "__main__":
    main()
