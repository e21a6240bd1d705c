"""The training benchmark runs end to end on a tiny budget and prints what the README quotes."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import train_throughput  # benchmarks/ is not a package


@pytest.mark.parametrize("n, sample", [(50, 10), (50, 5), (50, 50), (50, 1), (7, 3)])
def test_spread_sample_covers_the_grid(n: int, sample: int) -> None:
    picked = train_throughput._spread(n, sample)
    assert len(picked) == len(set(picked)) == sample
    assert picked[0] == 0 and all(0 <= i < n for i in picked)
    if n == 50 and sample >= 5:  # members are n_traj-major: 10 repetitions of each n_traj
        assert {i // train_throughput.REPETITIONS for i in picked} == set(range(len(train_throughput.N_TRAJ)))


def test_bc_benchmark_prints_the_median_of_its_rounds() -> None:
    result = subprocess.run(
        [sys.executable, str(BENCHMARKS / "train_throughput.py"), "--methods", "bc", "--iterations", "200",
         "--sequential-sample", "2", "--rounds", "2"],
        capture_output=True, text=True, timeout=600, check=True)
    lines = result.stdout.strip().splitlines()
    ratios = [float(m.group(1)) for line in lines if (m := re.search(r"round \d: .* ratio ([0-9.]+)$", line))]
    assert len(ratios) == 2
    assert "max |loss_sequential - loss_batched| over 2 members = 0.00e+00" in result.stdout
    last = re.fullmatch(r"speedup_vs_sequential: ([0-9.]+)", lines[-1])
    assert last is not None
    assert float(last.group(1)) == pytest.approx(sum(ratios) / 2, abs=0.01)  # the median of two


def test_bad_rounds_is_refused() -> None:
    result = subprocess.run([sys.executable, str(BENCHMARKS / "train_throughput.py"), "--methods", "bc", "--rounds", "0"],
                            check=False, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "--rounds must be >= 1" in result.stderr
