"""The machines of the cross-machine reproduction: a CPU capability and an operator choice.

A machine is named ``native`` (the CPU's best capability, operators ``auto``) or
``<capability>-<operators>``: ``lower-torch`` is one capability below this CPU's best (AVX-512 ->
AVX2 -> none) with torch's operators. The capability is lowered through the settings each library
documents for it: ``ATEN_CPU_CAPABILITY`` (torch's own kernels), ``MKL_ENABLE_INSTRUCTIONS``
(MKL's matrix products) and ``ONEDNN_MAX_CPU_ISA`` (oneDNN); the operators through ICIL_OPERATORS.

``python -m icil.machine <machine> <script> [args...]`` runs a stage script as that machine (the
set-up study's stages in dvc.yaml do), since these settings must be in place before torch loads.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

from icil.config import MACHINE_CAPABILITIES, ConfigError

OPERATOR_CHOICES = ("auto", "ours", "torch")
CAPABILITY_ORDER = ("default", "avx2", "avx512")
"""x86 capabilities from lowest to highest; on other CPUs `lower` means `default`."""

LIBRARY_SETTINGS = {
    "default": {"ATEN_CPU_CAPABILITY": "default", "MKL_ENABLE_INSTRUCTIONS": "SSE4_2", "ONEDNN_MAX_CPU_ISA": "SSE41"},
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_ENABLE_INSTRUCTIONS": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"},
}
"""The environment that caps each library at a capability (`avx512` is never a cap: it is the top)."""


@dataclass(frozen=True)
class Machine:
    capability: str  # one of MACHINE_CAPABILITIES
    operators: str  # one of OPERATOR_CHOICES


def parse_machine(name: str, key: str = "machine") -> Machine:
    """``native`` or ``<capability>-<operators>``; a bad name raises ConfigError naming ``key``."""
    if name == "native":
        return Machine("native", "auto")
    capability, _, operators = name.rpartition("-")
    if capability not in MACHINE_CAPABILITIES or operators not in OPERATOR_CHOICES:
        raise ConfigError(f"params.yaml key '{key}': {name!r} is not `native` or <capability>-<operators> "
                          f"with a capability of {list(MACHINE_CAPABILITIES)} and operators of "
                          f"{list(OPERATOR_CHOICES)} (e.g. lower-torch)")
    return Machine(capability, operators)


def target_capability(machine: Machine, best: str) -> str:
    """The capability ``machine`` runs at on a CPU whose best is ``best`` (torch's name)."""
    if machine.capability == "native":
        return best
    if machine.capability == "lower":
        rank = CAPABILITY_ORDER.index(best) if best in CAPABILITY_ORDER else 0
        return CAPABILITY_ORDER[max(rank - 1, 0)]
    ranks = {c: i for i, c in enumerate(CAPABILITY_ORDER)}
    if best in ranks and ranks[machine.capability] > ranks[best]:
        raise ConfigError(f"machine {machine.capability}-{machine.operators} needs {machine.capability}; "
                          f"this CPU's best is {best}")
    return machine.capability


def environment(machine: Machine, best: str, base: dict[str, str]) -> dict[str, str]:
    """``base`` with the settings that make this process tree run as ``machine``."""
    env = {k: v for k, v in base.items() if k not in LIBRARY_SETTINGS["default"]}
    capability = target_capability(machine, best)
    if capability != best:
        env.update(LIBRARY_SETTINGS[capability])
    env["ICIL_OPERATORS"] = machine.operators
    return env


def best_capability() -> str:
    """This CPU's best capability as torch sees it without ATEN_CPU_CAPABILITY (a fresh process)."""
    import subprocess

    env = {k: v for k, v in os.environ.items() if k != "ATEN_CPU_CAPABILITY"}
    probe = "import torch; print(torch.backends.cpu.get_cpu_capability().lower())"
    out = subprocess.run([sys.executable, "-c", probe], env=env, check=True, capture_output=True, text=True)
    return out.stdout.strip()


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit("usage: python -m icil.machine <machine> <script> [args...]")
    name, script, *args = argv
    try:
        machine = parse_machine(name)
        best = best_capability() if machine.capability != "native" else "native"
        env = environment(machine, best, dict(os.environ))
    except ConfigError as err:
        raise SystemExit(f"error: {err}") from None
    sys.stdout.flush()
    os.execve(sys.executable, [sys.executable, script, *args], env)


if __name__ == "__main__":
    main(sys.argv[1:])
