"""What every stage script shares: argument parsing, params, threads, atomic outputs."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from icil.config import ConfigError
from icil.params import Params, load_params
from icil.nn import accel
from icil.nn.device import provenance, resolve_device

if TYPE_CHECKING:
    from icil.data.demos import Demonstrations
    from icil.experts import ExpertPolicy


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
          profile: str | None = None) -> Params:
    """Validate the params file (with ``overrides``) and apply the runtime settings: threads, the
    device (``runtime.device`` becomes ``cpu`` or ``cuda``) and the operators (``runtime.operators``,
    or the environment variable ICIL_OPERATORS where set; our CPU operators are built and checked
    once here, see :mod:`icil.nn.accel`); ``setup_name`` applies a set-up of the set-up study and
    ``profile`` a profile of the Atari experiment. Exit naming the key on a bad value."""
    try:
        params = load_params(params_path, overrides, setup_name, profile)
        params.runtime.device = resolve_device(params.runtime.device)
        accel.configure(os.environ.get(accel.ENV_VAR) or params.runtime.operators)
    except (ConfigError, accel.OperatorsUnavailable) as err:
        raise SystemExit(f"error: {err}") from None
    torch.set_num_threads(params.runtime.torch_threads)
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    return params


def provenance_columns(params: Params) -> dict[str, str]:
    """The columns a result table carries to say where its numbers came from: ``run_cpu_capability``,
    ``run_device`` and ``run_operators`` (results agree across them to float rounding, not bit for bit)."""
    info = provenance(params.runtime.device)
    return {f"run_{k}": info[k] for k in ("cpu_capability", "device", "operators")}


def repo_root() -> Path:
    """The repository root (DVC's DVC_ROOT while a stage runs, else the current folder)."""
    return Path(os.environ.get("DVC_ROOT", ".")).resolve()


@contextmanager
def atomic_dir(out: Path) -> Iterator[Path]:
    """Yield a temp folder beside ``out``; on success it replaces ``out`` (the old one is renamed aside
    first and removed after, so that ``out`` is missing only between two renames)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would hide outputs from the user's group
    old = out.parent / f".{out.name}.{tmp.name}.old"
    try:
        yield tmp
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
    finally:
        for leftover in (tmp, old):
            if leftover.is_dir():
                shutil.rmtree(leftover)
            elif leftover.exists():
                leftover.unlink()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file in the same folder and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would hide outputs from the user's group
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_json(path: Path, what: str) -> Any:
    """Read a JSON output of an earlier stage; a missing or corrupt file names itself."""
    if not path.exists():
        raise SystemExit(f"error: {what} not found: {path} (run the stage that makes it)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SystemExit(f"error: {what} {path} is not valid JSON: {err}") from None
