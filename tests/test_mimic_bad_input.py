"""Bad MIMIC-III folders: each stops (or warns) with a message naming the file, column or count,
before the events are read where possible, and leaves no output behind."""

from __future__ import annotations

import gzip
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from conftest import REPO

from icil.config import MimicConfig, MimicSyntheticConfig
from icil.mimic import extract as extract_mod
from icil.mimic.extract import extract
from icil.mimic.schema import MimicInputError
from icil.mimic.synthetic import generate


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("pristine")
    generate(folder, MimicSyntheticConfig(n_subjects=40, file_style="lower_csv", seed=5))
    return folder


@pytest.fixture
def folder(pristine: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(pristine, tmp_path / "mimic"))


def small() -> MimicConfig:
    cfg = MimicConfig()
    cfg.environments.sizes = [8, 8, 8]
    return cfg


def run_extract(source: Path, out: Path, *overrides: str) -> subprocess.CompletedProcess:
    sets = [a for o in ("tracking.enabled=false", "runtime.progress=false",
                        "mimic.environments.sizes=[8,8,8]", *overrides) for a in ("--set", o)]
    return subprocess.run([sys.executable, str(REPO / "stages" / "mimic_extract.py"), "--source", str(source),
                           "--out", str(out), "--params", str(REPO / "params.yaml"), *sets],
                          capture_output=True, text=True, cwd=out.parent, check=False)


def test_a_good_folder_extracts(folder: Path, tmp_path: Path) -> None:
    proc = run_extract(folder, tmp_path / "out")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["datacard.json", "test.npz", "train.npz"]


def test_missing_table_is_named_and_nothing_is_written(folder: Path, tmp_path: Path) -> None:
    (folder / "LABEVENTS.csv").unlink()
    proc = run_extract(folder, tmp_path / "out")
    assert proc.returncode != 0
    assert f"MIMIC-III table LABEVENTS not found in {folder}" in proc.stderr
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mimic"]


def test_missing_column_is_named(folder: Path, tmp_path: Path) -> None:
    path = folder / "CHARTEVENTS.csv"
    pd.read_csv(path).drop(columns=["valuenum"]).to_csv(path, index=False)
    proc = run_extract(folder, tmp_path / "out")
    assert proc.returncode != 0
    assert f"MIMIC-III file {path} lacks column VALUENUM" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_unreadable_file_is_named_before_any_event_is_read(folder: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bad = folder / "CHARTEVENTS.csv.gz"
    (folder / "CHARTEVENTS.csv").unlink()
    bad.write_bytes(b"this is not gzip data at all")
    streamed: list[Path] = []
    monkeypatch.setattr(extract_mod.reader, "stream", lambda path, *a, **k: streamed.append(path))
    with pytest.raises(MimicInputError, match=f"cannot read MIMIC-III file {bad}"):
        extract(folder, small(), progress=False)
    assert streamed == []


def test_truncated_file_is_named_before_it_is_streamed(folder: Path, tmp_path: Path) -> None:
    path = folder / "CHARTEVENTS.csv"
    data = gzip.compress(path.read_bytes())
    path.unlink()
    (folder / "CHARTEVENTS.csv.gz").write_bytes(data[: len(data) // 2])
    proc = run_extract(folder, tmp_path / "out")
    assert proc.returncode != 0
    assert f"MIMIC-III file {folder / 'CHARTEVENTS.csv.gz'} is corrupt or truncated" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_missing_folder_is_named(tmp_path: Path) -> None:
    with pytest.raises(MimicInputError, match=f"MIMIC-III folder not found: {tmp_path / 'nowhere'}"):
        extract(tmp_path / "nowhere", small(), progress=False)


def test_empty_cohort_names_the_counts(folder: Path, tmp_path: Path) -> None:
    proc = run_extract(folder, tmp_path / "out", "mimic.cohort.min_age=200")
    assert proc.returncode != 0
    assert f"the cohort of {folder} is empty" in proc.stderr and "age >= 200 years: 0" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_a_demo_sized_folder_warns_with_the_count_and_shrinks(folder: Path, tmp_path: Path) -> None:
    proc = run_extract(folder, tmp_path / "out", "mimic.environments.sizes=[2000,2000,2000]")
    assert proc.returncode == 0, proc.stderr
    n = int(proc.stderr.split(" gives ")[1].split()[0])
    assert f"{folder / 'ICUSTAYS.csv'} gives {n} cohort stays, fewer than the 6000" in proc.stderr
    assert f"using sizes {[n // 3] * 3}" in proc.stderr


def test_a_demo_sized_folder_can_be_an_error(folder: Path, tmp_path: Path) -> None:
    proc = run_extract(folder, tmp_path / "out", "mimic.environments.sizes=[2000,2000,2000]",
                       "mimic.environments.on_too_few=error")
    assert proc.returncode != 0 and "fewer than the 6000" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_bad_params_are_named(folder: Path, tmp_path: Path) -> None:
    proc = run_extract(folder, tmp_path / "out", "mimic.features.padding=mirror")
    assert proc.returncode != 0 and "mimic.features.padding" in proc.stderr
    proc = run_extract(folder, tmp_path / "out", "mimic.environments.sizes=[10,10]")
    assert proc.returncode != 0 and "mimic.environments.sizes" in proc.stderr
