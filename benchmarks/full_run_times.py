"""Wall time of the full run's parts, summed from its stage log (`docs/full_run_stage_times.tsv`).

Usage: python benchmarks/full_run_times.py [TSV]

Each row of the log is a stage, its start (UTC) and its wall seconds, DVC's overhead included; `#`
lines note pauses and shared cores, which the sums include. A stage that ran more than once (re-run
after a code change) counts once, with its last run, the one that wrote its committed outputs.
Prints `full_run_hours[<part>]: <h>` for the grid (experts to evaluation, also per task), the
ablations, the noise study, the MIMIC stages and the set-up study per machine and per task, then
`reruns_hours` for the earlier runs left out.
"""

from __future__ import annotations

import re
import sys
from collections import Counter
from pathlib import Path

LOG = Path(__file__).resolve().parents[1] / "docs" / "full_run_stage_times.tsv"
TASKS = ("acrobot", "cartpole", "lunarlander")


def part_of(stage: str) -> str:
    """A stage name -> the part of the run it belongs to."""
    kind, _, item = stage.partition("@")
    if kind in ("experts", "demos", "ebm", "train", "evaluate"):
        return f"grid {next(t for t in TASKS if item == t or item.startswith(f'{t}-'))}"
    if kind.startswith(("setup_", "switch_", "test_switch_")):
        machine = re.match(r'native|[a-z0-9]+-[a-z]+', item)[0]
        return f"setup study {machine} {item[len(machine) + 1:].split('-')[0]}"
    return kind.split("_")[0].replace("ablation", "ablations").replace("noise", "noise study")


def main() -> None:
    log = Path(sys.argv[1]) if len(sys.argv) > 1 else LOG
    last_run: dict[str, int] = {}
    reruns = 0
    for line in log.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            stage, _, wall = line.split("\t")
            reruns += last_run.get(stage, 0)
            last_run[stage] = int(wall)
    seconds: Counter[str] = Counter()
    for stage, wall in last_run.items():
        seconds[part_of(stage)] += wall
    seconds["grid"] = sum(v for k, v in seconds.items() if k.startswith("grid "))
    for machine in {k.split()[2] for k in seconds if k.startswith("setup study ")}:
        seconds[f"setup study {machine}"] = sum(v for k, v in seconds.items() if k.startswith(f"setup study {machine} "))
    for part in sorted(seconds):
        print(f"full_run_hours[{part}]: {seconds[part] / 3600:.2f}")
    print(f"reruns_hours: {reruns / 3600:.2f}")


if __name__ == "__main__":
    main()
