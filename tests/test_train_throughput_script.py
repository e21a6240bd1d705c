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


def test_icil_ratio_is_against_the_released_update_timed_in_the_same_run() -> None:
    result = subprocess.run(
        [sys.executable, str(BENCHMARKS / "train_throughput.py"), "--methods", "icil", "--iterations", "20",
         "--sequential-sample", "1", "--rounds", "1", "--icil-iterations", "20", "--workers", "1"],
        capture_output=True, text=True, timeout=600, check=True)
    ours = float(re.search(r"^icil_member_iterations_per_s: ([0-9.]+)$", result.stdout, re.M).group(1))
    released = float(re.search(r"one member, one process\): ([0-9.]+) member-iterations/s here", result.stdout).group(1))
    ratio = float(re.search(r"^icil_speedup_vs_released: ([0-9.]+)$", result.stdout, re.M).group(1))
    assert released > 0 and ratio == pytest.approx(ours / released, rel=0.02)


def test_the_released_update_stand_in_learns_the_demonstrations(tmp_path: Path) -> None:
    """The stand-in is timed, not used for results; it must still do the released step's work."""
    import torch
    from helpers import scripted_cartpole_demos
    from released_icil import ReleasedStyleICIL

    demos = scripted_cartpole_demos(tmp_path / "demos.npz", 4, 60)
    obs, nxt = torch.as_tensor(demos.observations).float(), torch.as_tensor(demos.next_observations).float()
    actions, envs = torch.as_tensor(demos.actions).long(), torch.as_tensor(demos.env_ids).long()
    model = ReleasedStyleICIL(obs.shape[1], 2, 2, seed=0)

    def agreement() -> float:
        with torch.no_grad():
            return float((model.policy(model.phi(obs)).argmax(-1) == actions).float().mean())

    before = agreement()
    for _ in range(300):
        rows = torch.randint(len(obs), (64,))
        model.update(obs[rows], actions[rows], nxt[rows], envs[rows])
    assert agreement() > max(before, 0.8)
