"""Peak memory and throughput of the MIMIC extraction on a synthetic CHARTEVENTS of >= 5 million rows.

Usage: python benchmarks/mimic_memory.py [--subjects 11000] [--memory-limit-mb N] [--folder DIR]
Generates the synthetic cohort (or reuses ``--folder``), runs the extraction in a fresh child
process, and prints its peak resident memory (the child's own ru_maxrss, imports included) and the
rows of CHARTEVENTS + LABEVENTS read per second. Exits 1 if the peak exceeds the bound
(default: ``mimic.reader.memory_limit_mb`` of params.yaml).
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import TypeVar

from icil.config import MimicSyntheticConfig
from icil.params import load_params
from icil.mimic.synthetic import MARKER, generate

MIN_CHART_ROWS = 5_000_000
T = TypeVar("T")


def _generate(folder: str, subjects: int) -> None:
    """Write the synthetic cohort (in a child, so that the measuring parent stays small)."""
    generate(Path(folder), MimicSyntheticConfig(n_subjects=subjects))


def _extract(folder: str, memory_limit_mb: int) -> tuple[float, float]:
    """Run the extraction in a fresh child; returns (wall seconds, the child's peak RSS in MB)."""
    from icil.mimic.extract import extract

    cfg = load_params("params.yaml").mimic
    cfg.reader.memory_limit_mb = memory_limit_mb
    start = time.perf_counter()
    extract(Path(folder), cfg, progress=False)
    return time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _in_child(fn: Callable[..., T], *args: object) -> T:
    """``fn(*args)`` in a fresh spawned process."""
    with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=11_000)
    parser.add_argument("--memory-limit-mb", type=int, default=None)
    parser.add_argument("--folder", default=None, help="an existing synthetic cohort to reuse")
    args = parser.parse_args()
    bound = args.memory_limit_mb or load_params("params.yaml").mimic.reader.memory_limit_mb
    folder = Path(args.folder or tempfile.mkdtemp(prefix="mimic_bench_"))
    if not (folder / MARKER).exists():
        start = time.perf_counter()
        _in_child(_generate, str(folder), args.subjects)
        print(f"generated {folder} in {time.perf_counter() - start:.0f} s")
    rows = json.loads((folder / MARKER).read_text())["rows"]
    if rows["CHARTEVENTS"] < MIN_CHART_ROWS:
        raise SystemExit(f"error: CHARTEVENTS has {rows['CHARTEVENTS']} rows, fewer than {MIN_CHART_ROWS}; "
                         "raise --subjects")
    seconds, peak_mb = _in_child(_extract, str(folder), bound)
    read = rows["CHARTEVENTS"] + rows["LABEVENTS"]
    result = {"chartevents_rows": rows["CHARTEVENTS"], "labevents_rows": rows["LABEVENTS"],
              "extract_seconds": round(seconds, 1), "rows_per_second": round(read / seconds),
              "peak_memory_mb": round(peak_mb), "memory_limit_mb": bound, "within_bound": peak_mb <= bound}
    print(json.dumps(result, indent=2))
    if peak_mb > bound:
        raise SystemExit(f"error: peak memory {peak_mb:.0f} MB exceeds the bound {bound} MB")


if __name__ == "__main__":
    main()
