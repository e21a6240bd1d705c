"""What every stage script shares: argument parsing, params, threads, atomic outputs."""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from icil.atomic import atomic_dir, atomic_write_text  # noqa: F401  (the stage scripts import them from here)
from icil.cluster import ClusterError, connect
from icil.config import ConfigError
from icil.params import Params, load_params
from icil.tracking import stage_name, tag_this_process  # noqa: F401  (the stage scripts import stage_name from here)
from icil.nn import accel
from icil.nn.device import provenance, resolve_device

if TYPE_CHECKING:
    from icil.data.demos import Demonstrations
    from icil.data.members import Member
    from icil.experts import ExpertPolicy
    from icil.training import TrainJob, TrainResult


def expert_files(folder: Path) -> tuple[Path, Path | None]:
    """The expert stage's model file and (if the expert normalises observations) its statistics."""
    from icil.experts import MODEL_FILE, VECNORMALIZE_FILE

    model = folder / MODEL_FILE
    if not model.exists():
        raise SystemExit(f"error: expert model not found: {model} (run `dvc repro experts`)")
    vecnorm = folder / VECNORMALIZE_FILE
    return model, vecnorm if vecnorm.exists() else None


def load_expert(folder: Path) -> "ExpertPolicy":
    """The expert saved by the experts stage in ``folder``; a bad file exits naming it."""
    from icil.experts import ExpertPolicy

    model, vecnorm = expert_files(folder)
    try:
        return ExpertPolicy.load(model, vecnorm)
    except (OSError, ValueError) as err:
        raise SystemExit(f"error: {err}") from None


def load_demos(path: Path) -> Demonstrations:
    """A demonstration file written by a demos or extract stage; a bad file exits naming it."""
    from icil.data import demos as demo_io

    try:
        return demo_io.load(path)
    except demo_io.DemoFormatError as err:
        raise SystemExit(f"error: {err}") from None


def parse_args(description: str, *flags: str, argv: list[str] | None = None, setups: bool = False,
               optional: tuple[str, ...] = ()) -> argparse.Namespace:
    """``flags`` are required ``--name value`` options, ``optional`` ones default to None; ``--params``
    defaults to params.yaml; with ``setups``, ``--setup NAME`` applies a set-up of the set-up study to
    ``spurious``; ``--profile NAME`` runs with a profile of the Atari experiment (``atari.profiles``)."""
    parser = argparse.ArgumentParser(description=description)
    for flag in flags:
        parser.add_argument(f"--{flag}", required=True)
    for flag in optional:
        parser.add_argument(f"--{flag}", default=None)
    if setups:
        parser.add_argument("--setup", default=None, metavar="NAME",
                            help="a set-up of studies.setup.setups whose overrides replace spurious keys")
    parser.add_argument("--profile", default=None, metavar="NAME",
                        help="a profile of atari.profiles whose overrides apply (the Atari experiment's stages)")
    parser.add_argument("--params", default="params.yaml", help="the params file (default: params.yaml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a params key for this run (a study's axis), e.g. spurious.n_noise=9")
    return parser.parse_args(argv)


def setup(params_path: str, overrides: list[str] | None = None, setup_name: str | None = None,
          profile: str | None = None, cluster: bool = False) -> Params:
    """Validate the params file (with ``overrides``) and apply the runtime settings: threads, the
    device (``runtime.device`` becomes ``cpu`` or ``cuda``; with ``runtime.executor: ray``, for a stage
    whose member groups go to the cluster (``cluster``), the cluster's, after :func:`icil.cluster.connect`
    checked it; other stages run here) and the operators (``runtime.operators``,
    or the environment variable ICIL_OPERATORS where set; our CPU operators are built and checked
    once here, see :mod:`icil.nn.accel`); ``setup_name`` applies a set-up of the set-up study and
    ``profile`` a profile of the Atari experiment. Exit naming the key on a bad value."""
    try:
        params = load_params(params_path, overrides, setup_name, profile)
        if profile is not None:
            tag_this_process({"profile": profile})  # every MLflow run of an Atari stage names its profile
        accel.configure(os.environ.get(accel.ENV_VAR) or params.runtime.operators)
        if params.runtime.executor == "ray" and cluster:
            params.runtime.device = resolve_device(connect(params.runtime), local=False)
        else:
            params.runtime.executor = "local"
            params.runtime.device = resolve_device(params.runtime.device)
    except (ConfigError, accel.OperatorsUnavailable, ClusterError) as err:
        raise SystemExit(f"error: {err}") from None
    torch.set_num_threads(params.runtime.torch_threads)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    exit_on_termination()
    return params


def exit_on_termination() -> None:
    """SIGTERM and SIGHUP (a closed terminal, a scheduler's stop) end the stage as an exception would:
    its temps are removed, its worker processes end and its MLflow run is marked failed."""
    import signal

    def stop(signum: int, _frame: Any) -> None:
        raise SystemExit(f"error: stopped by {signal.Signals(signum).name}")

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, stop)


PROVENANCE_KEYS = ("cpu_capability", "device", "operators")
"""Where a number came from, as result tables record it (columns ``run_<key>``) and MLflow tags it."""


def provenance_columns(params: Params) -> dict[str, str]:
    """The columns a result table carries to say where its numbers came from: ``run_cpu_capability``,
    ``run_device`` and ``run_operators`` (results agree across them to float rounding, not bit for bit)."""
    info = provenance(params.runtime.device)
    return {f"run_{k}": info[k] for k in PROVENANCE_KEYS}


def grid_members(params: Params, env: str) -> tuple[list["Member"], int]:
    """The members of task ``env``'s grid (every N_traj x repetition, each with its own seed) and the
    pool stride: how many trajectories per environment each repetition owns."""
    from icil.data.members import Member
    from icil.seeding import member_seed

    grid = params.grid
    members = [Member(n, r, member_seed(grid.seed, env, n, r)) for n in grid.n_traj for r in range(grid.repetitions)]
    return members, params.demos.trajectories_per_env // grid.repetitions


def train_slice(stage: str, job: "TrainJob", params: Params) -> "TrainResult":
    """Train ``job``'s members for stage ``stage`` (:func:`icil.training.train_parallel`); a non-finite or
    diverging loss, a cluster failure or a slice whose members all failed exits naming the stage."""
    from icil.training import NonFiniteLossError, train_parallel

    try:
        result = train_parallel(job, params.runtime)
    except (NonFiniteLossError, ClusterError) as err:
        raise SystemExit(f"error: stage {stage}: {err}") from None
    check_members_trained(stage, job.members, result.failed, result.failed_at)
    return result


def check_members_trained(stage: str, members: list[Any], failed: Any, failed_at: Any) -> None:
    """Warn naming the members that failed in training (``train.on_nonfinite: mark_failed``); exit when
    every member failed, so that a slice of failures never passes as a result."""
    import warnings

    names = [f"n{m.n_traj}-r{m.repetition}" + (f" (iteration {int(at)})" if at >= 0 else "")
             for m, f, at in zip(members, failed, failed_at) if f]
    if len(names) == len(members):
        raise SystemExit(f"error: stage {stage}: every member failed in training ({', '.join(names[:5])}"
                         f"{', ...' if len(names) > 5 else ''}): nothing to keep")
    if names:
        warnings.warn(f"icil: stage {stage}: {len(names)} of {len(members)} members failed in training and are marked "
                      f"failed (left out of every figure and table): {', '.join(names)}", stacklevel=2)


def repo_root() -> Path:
    """The repository root (DVC's DVC_ROOT while a stage runs, else the current folder)."""
    return Path(os.environ.get("DVC_ROOT", ".")).resolve()


def write_json(path: Path, data: Any) -> None:
    """``data`` as JSON (NaN and infinities, which JSON has not, written as null), atomically."""
    atomic_write_text(path, json.dumps(_json_safe(data), indent=2, sort_keys=True, allow_nan=False) + "\n")


def _json_safe(data: Any) -> Any:
    if isinstance(data, float) and not math.isfinite(data):
        return None
    if isinstance(data, dict):
        return {k: _json_safe(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_json_safe(v) for v in data]
    return data


def read_json(path: Path, what: str) -> Any:
    """Read a JSON output of an earlier stage; a missing or corrupt file names itself."""
    if not path.exists():
        raise SystemExit(f"error: {what} not found: {path} (run the stage that makes it)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SystemExit(f"error: {what} {path} is not valid JSON: {err}") from None
