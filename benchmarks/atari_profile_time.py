"""Time one Atari profile end to end: every `atari_*` stage of a task, in a fresh copy of the repository.

Usage: python benchmarks/atari_profile_time.py [--task beamrider] [--profile reduced] [--overlay FILE]
       [--workdir DIR]

The repository's tracked files are copied into a fresh git repository (``--workdir``, else a temporary
folder that is removed afterwards) with this checkout's ``params.yaml``, the task turned on
(``atari.tasks=[<task>]``, ``atari.profile=<profile>``) and ``--overlay`` merged on top if given (e.g.
``tests/profiles/tiny.yaml`` for a smoke run in minutes). Then ``dvc repro atari_report@<task>`` runs every
stage of the task from its expert (``experts.agents.<task>.pretrained`` when set, else trained) to its report.
Each stage's wall time is timed here, from DVC's ``Running stage`` line to the next (so it includes the
stage's start-up and DVC's own bookkeeping), and the last line is ``atari_profile_wall_s[<profile>]: <s>``.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from omegaconf import OmegaConf

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # tests/ is not a package
from pipeline_utils import tracked_files


def copy_repository(dest: Path, overrides: dict, overlay: Path | None) -> None:
    """The tracked (and not ignored) files of this checkout in a fresh git repository at ``dest``."""
    for rel in tracked_files():  # as the pipeline tests copy it: without committed results and dvc.lock
        if not (REPO / rel).is_file():
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, dest / rel)
    params = OmegaConf.load(REPO / "params.yaml")
    if overlay is not None:
        params = OmegaConf.merge(params, OmegaConf.load(overlay))
    OmegaConf.save(OmegaConf.merge(params, OmegaConf.create(overrides)), dest / "params.yaml")
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"],
                ["git", "-c", "user.email=b@b", "-c", "user.name=b", "commit", "-qm", "benchmark"]):
        subprocess.run(cmd, cwd=dest, check=True, capture_output=True)


def timed_repro(root: Path, target: str) -> list[tuple[str, float]]:
    """Run ``dvc repro target`` in ``root``; (stage, seconds) in the order DVC ran them."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "DVC_NO_ANALYTICS": "1", "MLFLOW_DISABLE_TELEMETRY": "true", "MPLBACKEND": "Agg"}
    env.pop("MLFLOW_TRACKING_URI", None)
    proc = subprocess.Popen([str(Path(sys.executable).parent / "dvc"), "repro", target], cwd=root, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    stages: list[tuple[str, float]] = []
    current, since = None, time.perf_counter()
    tail: list[str] = []
    for line in proc.stdout:
        tail = (tail + [line])[-40:]
        if line.startswith("Running stage '"):
            now = time.perf_counter()
            if current is not None:
                stages.append((current, now - since))
                print(f"  {current}: {now - since:.1f} s", flush=True)
            current, since = line.split("'")[1], now
    if proc.wait() != 0:
        raise SystemExit(f"error: dvc repro {target} failed in {root}:\n{''.join(tail)}")
    if current is not None:
        stages.append((current, time.perf_counter() - since))
        print(f"  {current}: {stages[-1][1]:.1f} s", flush=True)
    return stages


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="beamrider")
    parser.add_argument("--profile", default=None, help="an atari.profiles entry (default: params' atari.profile)")
    parser.add_argument("--overlay", type=Path, default=None, help="a params file merged on top (e.g. the tiny profile)")
    parser.add_argument("--workdir", type=Path, default=None, help="where the copy runs (kept); default a temp folder")
    args = parser.parse_args()
    base = OmegaConf.load(REPO / "params.yaml")
    if args.overlay is not None:
        base = OmegaConf.merge(base, OmegaConf.load(args.overlay))
    profile = args.profile or str(base.atari.profile)
    if profile not in base.atari.profiles:
        raise SystemExit(f"error: params.yaml key 'atari.profiles.{profile}': unknown profile "
                         f"(have {sorted(base.atari.profiles)})")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="atari_profile_"))
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        copy_repository(workdir, {"atari": {"tasks": [args.task], "profile": profile}}, args.overlay)
        print(f"{args.task}, profile {profile}, in {workdir}: dvc repro atari_report@{args.task}", flush=True)
        started = time.perf_counter()
        stages = timed_repro(workdir, f"atari_report@{args.task}")
        total = time.perf_counter() - started
    finally:
        if args.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    by_kind: dict[str, float] = {}
    for name, seconds in stages:
        kind = name.split("@")[0]
        by_kind[kind] = by_kind.get(kind, 0.0) + seconds
    for kind, seconds in by_kind.items():
        print(f"{kind}: {seconds:.1f} s")
    print(f"atari_profile_wall_s[{profile}]: {total:.1f}")


if __name__ == "__main__":
    main()
