"""Helpers for tests that run the real pipeline in a temporary git repository."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from conftest import REPO
from omegaconf import OmegaConf

PROFILE = REPO / "tests" / "profiles" / "tiny.yaml"


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True).stdout
    return [line for line in out.splitlines()
            if line and not line.startswith(("reports/", "results/", "metrics/")) and line != "dvc.lock"]


def tiny_params(dest: Path) -> None:
    """params.yaml with the tiny profile merged on top."""
    merged = OmegaConf.merge(OmegaConf.load(REPO / "params.yaml"), OmegaConf.load(PROFILE))
    OmegaConf.save(merged, dest)


def stage_env(**extra: str) -> dict[str, str]:
    """The environment stage commands need: this interpreter's bin first on PATH."""
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env.pop("MLFLOW_TRACKING_URI", None)
    env.update({"DVC_NO_ANALYTICS": "1", "MLFLOW_DISABLE_TELEMETRY": "true", "MPLBACKEND": "Agg", **extra})
    return env


def make_repo(dest: Path) -> Path:
    """A fresh git + DVC repository holding the project's tracked files and the tiny params."""
    for rel in tracked_files():
        src = REPO / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    tiny_params(dest / "params.yaml")
    run(["git", "init", "-q"], dest)
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "add", "-A"], dest)
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "init"], dest)
    return dest


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: int = 900) -> str:
    proc = subprocess.run(cmd, cwd=cwd, env=env or stage_env(), capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}")
    return proc.stdout + proc.stderr


def dvc(*args: str, cwd: Path, timeout: int = 900) -> str:
    return run([str(Path(sys.executable).parent / "dvc"), *args], cwd, timeout=timeout)
