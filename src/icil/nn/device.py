"""Where a stage runs: the device (``runtime.device``) and what the numbers came from.

Every stage records :func:`provenance` in its outputs' metadata and its MLflow tags, so a reader
knows the CPU capability, device and operators behind a number (results agree across them to
float rounding, not bit for bit).
"""

from __future__ import annotations

import platform

import torch

from icil.config import ConfigError
from icil.nn import accel


_stage_device = "cpu"


def resolve_device(name: str, local: bool = True) -> str:
    """``runtime.device`` as a torch device name (auto = ``cuda`` when torch sees a GPU, else ``cpu``);
    it becomes this process's stage device (:func:`stage_provenance`). ``local=False``: ``name`` is
    already resolved for the workers of a cluster (this machine may have no GPU)."""
    global _stage_device
    _stage_device = _resolve(name) if local else name
    return _stage_device


def _resolve(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("params.yaml key 'runtime.device': cuda, but torch sees no GPU on this machine "
                          "(set runtime.device: auto or cpu)")
    if name not in ("cpu", "cuda"):
        raise ConfigError(f"params.yaml key 'runtime.device': {name!r} is not one of ['auto', 'cpu', 'cuda']")
    return name


def provenance(device: str) -> dict[str, str]:
    """What a stage's numbers came from: CPU, its vector capability as torch uses it, the device
    (with the GPU's name) and the operators (``ours`` or ``torch``)."""
    info = {"cpu": platform.processor() or platform.machine(), "machine": platform.machine(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "device": device,
            "operators": accel.choice() if device == "cpu" else "torch", "torch": str(torch.__version__)}
    if device == "cuda":
        info["gpu"] = torch.cuda.get_device_name(0)
    return info


def stage_provenance() -> dict[str, str]:
    """:func:`provenance` of this process's stage device (cpu until :func:`resolve_device`)."""
    return provenance(_stage_device)
