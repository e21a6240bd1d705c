"""Stage `mimic_extract`: a MIMIC-III v1.4 folder (the synthetic one by default) -> demonstrations."""

from __future__ import annotations

import sys
from pathlib import Path

from icil.data import demos as demo_io
from icil.mimic.extract import extract
from icil.mimic.reader import MemoryBoundError
from icil.mimic.schema import MimicInputError
from icil.stage import atomic_dir, parse_args, repo_root, setup, write_json
from icil.tracking import flatten, stage_run


def main() -> None:
    args = parse_args("Extract the MIMIC-III ventilation demonstrations.", "source", "out")
    params = setup(args.params, args.set)
    cfg = params.mimic
    try:
        result = extract(Path(args.source), cfg, params.runtime.progress, lambda msg: print(msg, file=sys.stderr))
    except (MimicInputError, MemoryBoundError) as err:
        raise SystemExit(f"error: {err}") from None
    card = result.card
    dataset = "synthetic" if card["synthetic"] else "mimic-iii-v1.4"
    with atomic_dir(Path(args.out)) as tmp:
        demo_io.save(result.train, tmp / "train.npz")
        demo_io.save(result.test, tmp / "test.npz")
        write_json(tmp / "datacard.json", card)
    with stage_run(params.tracking.enabled, repo_root(), "mimic_extract", "mimic_extract",
                   {"dataset": dataset, "synthetic": str(card["synthetic"]).lower()},
                   params.tracking.experiment_prefix) as tracker:
        tracker.log_params(flatten({"cohort": cfg.cohort, "features": cfg.features, "environments": cfg.environments}))
        tracker.log_metrics({f"{e['name']}_ventilated_hour_fraction": e["ventilated_hour_fraction"]
                             for e in card["environments"]})
        tracker.log_artifact(Path(args.out) / "datacard.json")
    envs = ", ".join(f"{e['name']} {e['patients']} patients ({e['ventilated_hour_fraction']:.1%} hours ventilated)"
                     for e in card["environments"])
    print(f"mimic_extract ({dataset}): {card['cohort'][-1]['stays']} cohort stays; {envs}; "
          f"{card['observation_dim']} values per step")


if __name__ == "__main__":
    main()
