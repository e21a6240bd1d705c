"""The project's torch files (trained members, energy models): a dict with a ``format_version`` and
the provenance of the stage that wrote it, read back with torch's weights-only loader."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch


def save_versioned(path: Path, version: int, payload: dict[str, Any]) -> None:
    """Write ``payload`` with its format version and this stage's provenance (callers write into a
    temp folder renamed as a whole, :func:`icil.atomic.atomic_dir`)."""
    from icil.nn.device import stage_provenance

    torch.save({"format_version": version, "provenance": stage_provenance(), **payload}, path)


def load_versioned(path: Path, version: int, what: str, producer: str) -> dict[str, Any]:
    """The dict of a version-``version`` file ``what`` (e.g. "energy model"); a missing file says which
    stage writes it (``producer``), a corrupt or foreign one raises ValueError naming it."""
    if not path.exists():
        raise FileNotFoundError(f"{what} not found: {path} (run {producer})")
    try:
        raw = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for corrupt archives
        raise ValueError(f"cannot read {what} {path}: {err}") from None
    if not isinstance(raw, dict) or raw.get("format_version") != version:
        raise ValueError(f"{what} {path} is not a version-{version} icil file")
    return raw
