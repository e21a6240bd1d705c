"""The convolutional members' training with glibc's malloc allowed to mmap large blocks (as the engine
leaves it) and not (``MALLOC_MMAP_MAX_=0``, documented in mallopt(3)), timed alternately in one run.

Usage: python benchmarks/malloc_mmap.py [--methods icil] [--iterations 20] [--rounds 2]

Frame tensors are larger than glibc's mmap threshold can be set (32 MiB at most), so each is mapped on
allocation and unmapped on free, and the next iteration page-faults it in again. Each round runs
``benchmarks/cnn_throughput.py`` once per setting in a fresh process (the variable is read at a
process's start), back to back; a setting's figure is the median over rounds of the batched
``cnn_member_iterations_per_s``, with the child's minor page faults and kernel seconds (whole process).
The last line per method is ``mmap_off_speedup[<method>]``: median rate without mmap / with it.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import statistics
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent / "cnn_throughput.py"
SETTINGS = {"mmap allowed (as now)": {}, "mmap off (MALLOC_MMAP_MAX_=0)": {"MALLOC_MMAP_MAX_": "0"}}


def run_once(method: str, iterations: int, extra_env: dict[str, str]) -> tuple[float, int, float]:
    """(batched member-iterations/s, minor page faults, kernel seconds) of one cnn_throughput process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run([sys.executable, str(SCRIPT), "--methods", method, "--iterations", str(iterations)],
                         env={**os.environ, **extra_env}, capture_output=True, text=True, check=True).stdout
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    match = re.search(rf"cnn_member_iterations_per_s\[{method}\]: ([0-9.]+) batched", out)
    if match is None:
        raise SystemExit(f"no cnn_member_iterations_per_s[{method}] line in {SCRIPT.name}'s output:\n{out}")
    return float(match.group(1)), after.ru_minflt - before.ru_minflt, after.ru_stime - before.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["icil"])
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    for method in args.methods:
        rates: dict[str, list[float]] = {name: [] for name in SETTINGS}
        for round_ in range(args.rounds):
            for name, extra in SETTINGS.items():
                rate, faults, kernel = run_once(method, args.iterations, extra)
                rates[name].append(rate)
                print(f"[{method}] round {round_ + 1}, {name}: {rate:.2f} member-iterations/s batched; "
                      f"process: {faults} minor page faults, {kernel:.1f} s in the kernel")
        on, off = (statistics.median(rates[name]) for name in SETTINGS)
        print(f"mmap_off_speedup[{method}]: {off / on:.2f} (medians {off:.2f} / {on:.2f})")


if __name__ == "__main__":
    main()
