"""What `dvc repro` would run, asked of a clone that lacks DVC's cached outputs (a fresh clone).

`dvc repro --dry` cannot answer there: before a dry run DVC looks each stage to run up in its run
cache, which hashes every input, and an input that is another stage's absent output raises `No such
file or directory` (open upstream: treeverse/dvc#9818). This module asks DVC only through two
documented commands, `dvc status --json` (what changed in each stage) and `dvc dag --dot` (which
stage feeds which), and reads `dvc.lock` (the hashes each stage last read and wrote). It lists the
stages that `dvc repro --allow-missing` would run, in order, each with its reason: a stage runs when
its command, parameters, code or inputs changed (an absent input counts when the lock records another
hash for it than this stage last read), or when a stage upstream of it runs; absent data alone is not
a change (it is what a fresh clone lacks). Plain `dvc repro` on a fresh clone runs those stages too.

    python -m icil.repro_plan                       # the whole pipeline
    python -m icil.repro_plan report cross_machine  # these stages and what they depend on
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from graphlib import TopologicalSorter
from pathlib import Path

from omegaconf import OmegaConf

ABSENT = {"deleted", "not in cache"}
"""Statuses of a dependency or output that only say its data is not in the workspace or cache."""

SHOWN = 3
"""Reasons printed per stage; the rest are counted."""

EDGE = re.compile(r'^\s*"(?P<src>[^"]+)"\s*->\s*"(?P<dst>[^"]+)"')
NODE = re.compile(r'^\s*"(?P<name>[^"]+)"\s*;?\s*$')


@dataclass(frozen=True)
class Plan:
    reasons: dict[str, str]  # stage -> why it runs, for the stages `dvc repro --allow-missing` runs, upstream first
    absent_only: list[str]  # stages with absent outputs or inputs and nothing else changed


def dvc_command() -> str:
    """The `dvc` beside this interpreter (a virtual environment's), else the one on PATH."""
    beside = Path(sys.executable).parent / "dvc"
    found = str(beside) if beside.exists() else shutil.which("dvc")
    if found is None:
        raise SystemExit("dvc is not installed in this environment (`make install`, then `source .venv/bin/activate`)")
    return found


def _dvc(*args: str, cwd: Path) -> str:
    proc = subprocess.run([dvc_command(), *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"`dvc {' '.join(args)}` failed in {cwd}:\n{proc.stderr.strip()}")
    return proc.stdout


def parse_dag(dot: str) -> dict[str, set[str]]:
    """`dvc dag --dot` -> stage -> the stages it reads outputs of."""
    upstream: dict[str, set[str]] = {}
    for line in dot.splitlines():
        if edge := EDGE.match(line):
            upstream.setdefault(edge["dst"], set()).add(edge["src"])
            upstream.setdefault(edge["src"], set())
        elif node := NODE.match(line):
            upstream.setdefault(node["name"], set())
    return upstream


def stale_inputs(lock: dict) -> dict[str, set[str]]:
    """dvc.lock's contents -> stage -> the inputs it last read with another hash than the lock now records
    for the stage that writes them (an upstream stage re-ran, this one did not yet)."""
    written = {out["path"]: out.get("md5") for entry in lock.get("stages", {}).values()
               for out in entry.get("outs", [])}
    return {stage: stale for stage, entry in lock.get("stages", {}).items()
            if (stale := {dep["path"] for dep in entry.get("deps", [])
                          if dep["path"] in written and dep.get("md5") != written[dep["path"]]})}


def change_reason(entries: list, stale: set[str] = frozenset()) -> str | None:
    """One stage's `dvc status --json` entries -> why it would run, or None when only data is absent.
    An absent input in ``stale`` is a change (DVC's `--allow-missing` rule)."""
    reasons = []
    for entry in entries:
        if isinstance(entry, str):  # "changed command", "always changed"
            reasons.append(entry)
            continue
        for items in entry.values():  # "changed deps" | "changed outs" -> path -> status
            for path, status in items.items():
                if isinstance(status, dict):  # a params file: key -> status
                    reasons += [f"{path}: {key} {what}" for key, what in status.items()]
                elif status not in ABSENT:
                    reasons.append(f"{path} {status}")
                elif path in stale:
                    reasons.append(f"{path} modified upstream")
    if len(reasons) > SHOWN:
        reasons = [*reasons[:SHOWN], f"and {len(reasons) - SHOWN} more"]
    return "; ".join(reasons) or None


def make_plan(status: dict[str, list], upstream: dict[str, set[str]], targets: list[str],
              stale: dict[str, set[str]]) -> Plan:
    """The stages to run (changed ones and everything downstream of them), within ``targets`` and their
    ancestors when targets are given; ``stale`` as from `stale_inputs`."""
    unknown = [t for t in targets if t not in upstream]
    if unknown:
        raise SystemExit(f"not a stage of dvc.yaml: {', '.join(unknown)} (`dvc stage list` names them)")
    scope = set(upstream)
    if targets:
        scope, todo = set(), list(targets)
        while todo:
            stage = todo.pop()
            if stage not in scope:
                scope.add(stage)
                todo += upstream[stage]
    order = list(TopologicalSorter({s: upstream[s] & scope for s in scope}).static_order())
    reasons: dict[str, str] = {}
    absent_only = []
    for stage in order:
        own = change_reason(status.get(stage, []), stale.get(stage, set()))
        runs_above = sorted(u for u in upstream[stage] if u in reasons)
        if own:
            reasons[stage] = own
        elif runs_above:
            reasons[stage] = "upstream runs: " + ", ".join(runs_above)
        elif stage in status:
            absent_only.append(stage)
    return Plan(reasons, absent_only)


def plan_text(plan: Plan) -> str:
    lines = [f"`dvc repro --allow-missing` would run {len(plan.reasons)} stage(s):"]
    lines += [f"  {stage}: {reason}" for stage, reason in plan.reasons.items()]
    if plan.absent_only:
        lines.append(f"{len(plan.absent_only)} more stage(s) only lack their data here (a fresh clone has no DVC "
                     "cache); plain `dvc repro` would run them too.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="List what `dvc repro --allow-missing` would run, and why, "
                                     "without hashing absent outputs (works on a fresh clone).")
    parser.add_argument("targets", nargs="*", help="stages (default: the whole pipeline)")
    parser.add_argument("--repo", type=Path, default=Path.cwd(), help="the repository (default: here)")
    args = parser.parse_args(argv)
    upstream = parse_dag(_dvc("dag", "--dot", cwd=args.repo))
    status = json.loads(_dvc("status", "--json", cwd=args.repo) or "{}")
    lock_file = args.repo / "dvc.lock"
    lock = OmegaConf.to_container(OmegaConf.load(lock_file), resolve=False) if lock_file.exists() else {}
    print(plan_text(make_plan(status, upstream, args.targets, stale_inputs(lock))))


if __name__ == "__main__":
    main()
