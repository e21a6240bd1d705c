"""The set-up study's parts: a set-up's overrides, the machines a stage runs as, and the claims' tests."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import REPO

from icil import claims, setup_study
from icil.stats import Boot
from icil.config import ConfigError
from icil.machine import environment, parse_machine, target_capability
from icil.params import load_params

BOOT = Boot(n_boot=200, confidence=0.95, seed=0)


def test_a_setup_replaces_only_its_spurious_keys() -> None:
    plain = load_params(REPO / "params.yaml")
    released = load_params(REPO / "params.yaml", setup="released")
    noise = load_params(REPO / "params.yaml", setup="state_noise")
    assert (released.spurious.env_index_feature, released.spurious.orthogonal_test_matrix,
            released.spurious.state_noise_std, released.spurious.next_state_horizon) == (True, True, 0.001, 5)
    assert noise.spurious.state_noise_std == 0.001
    assert noise.spurious.next_state_horizon == plain.spurious.next_state_horizon
    assert noise.spurious.n_noise == plain.spurious.n_noise
    with pytest.raises(ConfigError, match="'studies.setup.setups.nowhere'"):
        load_params(REPO / "params.yaml", setup="nowhere")


def test_a_stage_given_an_unknown_setup_names_the_key(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(REPO / "stages" / "demos.py"), "--env", "cartpole",
                           "--experts", str(REPO / "experts" / "cartpole"), "--setup", "nowhere",
                           "--out", str(tmp_path / "d.npz"), "--params", str(REPO / "params.yaml")],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode != 0 and "'studies.setup.setups.nowhere'" in proc.stderr
    assert not (tmp_path / "d.npz").exists()


@pytest.mark.parametrize("name, best, capability", [
    ("native", "avx512", "avx512"), ("lower-torch", "avx512", "avx2"), ("lower-torch", "avx2", "default"),
    ("lower-auto", "sve256", "default"), ("avx2-torch", "avx512", "avx2"), ("default-ours", "avx2", "default"),
])
def test_machine_capability(name: str, best: str, capability: str) -> None:
    assert target_capability(parse_machine(name), best) == capability


def test_machine_environment_caps_every_library_and_sets_the_operators() -> None:
    base = {"PATH": "/bin", "ATEN_CPU_CAPABILITY": "avx2", "ICIL_OPERATORS": "ours"}
    native = environment(parse_machine("native"), "avx512", base)
    assert native == {"PATH": "/bin", "ICIL_OPERATORS": "auto"}  # an inherited cap does not leak in
    lowered = environment(parse_machine("lower-torch"), "avx2", base)
    assert lowered["ATEN_CPU_CAPABILITY"] == "default" and lowered["ICIL_OPERATORS"] == "torch"
    assert lowered["MKL_ENABLE_INSTRUCTIONS"] == "SSE4_2" and lowered["ONEDNN_MAX_CPU_ISA"] == "SSE41"
    with pytest.raises(ConfigError, match="needs avx512"):
        environment(parse_machine("avx512-torch"), "avx2", base)
    with pytest.raises(ConfigError, match="'machine'"):
        parse_machine("fast")


def test_a_script_run_as_the_lowered_machine_sees_a_lower_capability(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text("import os, torch\nprint(torch.backends.cpu.get_cpu_capability(), os.environ['ICIL_OPERATORS'])\n")

    def seen(machine: str) -> list[str]:
        out = subprocess.run([sys.executable, "-m", "icil.machine", machine, str(probe)], capture_output=True,
                             text=True, check=True).stdout
        return out.split()

    native, lowered = seen("native"), seen("lower-torch")
    assert native[1] == "auto" and lowered[1] == "torch"
    order = ["DEFAULT", "AVX2", "AVX512"]
    if native[0] in order and native[0] != "DEFAULT":
        assert order.index(lowered[0]) == order.index(native[0]) - 1


def members(method: str, values: np.ndarray, split: str = "test", **extra) -> pd.DataFrame:
    """Rows of one method: 2 N_traj x len(values) / 2 repetitions."""
    n = len(values)
    return pd.DataFrame({"method": method, "split": split, "n_traj": np.repeat([1, 5], n // 2),
                         "repetition": np.tile(np.arange(n // 2), 2), "scaled_return": values, "failed": False,
                         **extra})


def noisy(level: float, n: int = 20, seed: int = 0) -> np.ndarray:
    return level + np.random.default_rng(seed).normal(0.0, 0.02, n)


def test_claim_one_holds_fails_or_is_inconclusive() -> None:
    above = pd.concat([members("icil", noisy(0.8)), members("bc", noisy(0.5, seed=1)),
                       members("icil_released", noisy(0.95, seed=2))])  # a variant is no baseline
    assert claims.icil_above_baselines(above, "cartpole", "paper", BOOT).verdict == "holds"
    below = pd.concat([members("icil", noisy(0.5)), members("bc", noisy(0.8, seed=1)),
                       members("edm", noisy(0.2, seed=2))])
    assert claims.icil_above_baselines(below, "cartpole", "paper", BOOT).verdict == "fails"
    level = pd.concat([members("icil", noisy(0.5)), members("bc", noisy(0.5, seed=1))])
    assert claims.icil_above_baselines(level, "cartpole", "paper", BOOT).verdict == "inconclusive"
    alone = members("icil", noisy(0.5))
    assert claims.icil_above_baselines(alone, "cartpole", "paper", BOOT).verdict == "not measured"


def test_claim_two_needs_bc_near_the_expert_in_training_and_lower_in_test() -> None:
    gap = pd.concat([members("bc", noisy(0.98), "train"), members("bc", noisy(0.2, seed=1))])
    verdict = claims.bc_train_high_test_low(gap, "cartpole", "released", 0.9, BOOT)
    assert verdict.verdict == "holds" and "train minus test 0.7" in verdict.evidence
    no_gap = pd.concat([members("bc", noisy(0.98), "train"), members("bc", noisy(0.98, seed=1))])
    assert claims.bc_train_high_test_low(no_gap, "cartpole", "paper", 0.9, BOOT).verdict == "inconclusive"
    weak = pd.concat([members("bc", noisy(0.6), "train"), members("bc", noisy(0.2, seed=1))])
    assert claims.bc_train_high_test_low(weak, "cartpole", "paper", 0.9, BOOT).verdict == "fails"


def test_claim_three_and_four() -> None:
    ablation = pd.concat([members("icil", noisy(0.8)), members("icil_no_inv", noisy(0.3, seed=1)),
                          members("icil_no_mi", noisy(0.7, seed=2))])
    assert claims.inv_removal_hurts_most(ablation, "cartpole", "paper", BOOT).verdict == "holds"
    swapped = ablation.replace({"method": {"icil_no_inv": "icil_no_mi", "icil_no_mi": "icil_no_inv"}})
    assert claims.inv_removal_hurts_most(swapped, "cartpole", "paper", BOOT).verdict == "fails"
    noise = pd.concat([members("icil", noisy(0.8), n_noise=3), members("icil", noisy(0.75, seed=1), n_noise=12),
                       members("bc", noisy(0.8, seed=2), n_noise=3), members("bc", noisy(0.3, seed=3), n_noise=12)])
    verdict = claims.icil_degrades_least(noise, "cartpole", "paper", BOOT)
    assert verdict.verdict == "holds" and "from 3 to 12 noise variables" in verdict.evidence
    flipped = noise.replace({"method": {"icil": "bc", "bc": "icil"}})
    assert claims.icil_degrades_least(flipped, "cartpole", "paper", BOOT).verdict == "fails"


def test_the_cross_machine_report_says_where_each_machines_rows_ran() -> None:
    """A study that ran its cells on two kinds of CPU shows both, with their share of the slices."""
    rows = pd.DataFrame({"env": ["cartpole"] * 4, "setup": ["paper", "paper", "released", "released"],
                         "method": ["bc"] * 4, "run_cpu_capability": ["AVX2", "AVX2", "AVX512", "AVX512"],
                         "run_operators": ["torch"] * 4, "run_device": ["cpu"] * 4})
    assert setup_study.where_it_ran(rows) == ("AVX2, operators torch, cpu (1 of 2 slices); "
                                              "AVX512, operators torch, cpu (1 of 2 slices)")
    assert setup_study.where_it_ran(rows.drop(columns="run_device")) == "not recorded"


def test_the_cross_machine_report_gives_the_numbers_behind_a_verdict_that_differs() -> None:
    """A verdict that holds on one machine and is inconclusive on the other shows both machines' evidence."""
    clear = pd.concat([members("icil", noisy(0.8)), members("bc", noisy(0.5, seed=1))])
    level = pd.concat([members("icil", noisy(0.5)), members("bc", noisy(0.5, seed=1))])
    tables = {m: df.assign(env="cartpole", setup="paper") for m, df in (("native", clear), ("lower", level))}
    verdicts = {m: setup_study.study_verdicts(t, ["paper"], 0.9, BOOT) for m, t in tables.items()}
    cells = setup_study.compare_machines(tables["native"], tables["lower"], BOOT)
    ran = {"native": "AVX512", "lower": "AVX2"}
    text = setup_study.cross_machine_markdown(cells, verdicts, ("native", "lower"), BOOT, ran)
    claim_one = next(v for v in verdicts["native"] if v.claim == "icil_above_baselines")
    assert "## Where the verdicts differ" in text
    assert f"  - `native` holds: {claim_one.evidence}" in text
    assert "  - `lower` inconclusive: ICIL 0." in text
    same = setup_study.cross_machine_markdown(cells, {"native": verdicts["native"], "lower": verdicts["native"]},
                                              ("native", "lower"), BOOT, ran)
    assert "Where the verdicts differ" not in same
    assert "not compared here" not in same
    partial = setup_study.cross_machine_markdown(cells, verdicts, ("native", "lower"), BOOT, ran, ["lunarlander"])
    assert "Tasks of the study not compared here (`studies.setup.compare_envs` names the compared ones): " \
           "LunarLander." in partial
