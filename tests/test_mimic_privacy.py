"""The MIMIC stages end to end on a tiny synthetic cohort with a real MLflow store: no file under
reports/ and no MLflow artifact holds a patient-level row, and everything is labelled synthetic."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf
from pipeline_utils import stage_env

from icil.mimic.schema import table_path

pytestmark = pytest.mark.slow
TINY = {"mimic": {"methods": ["bc"], "repetitions": 2, "synthetic": {"n_subjects": 60},
                  "environments": {"sizes": [12, 12, 12]}},
        "mimic_train": {"iterations": 40, "log_every": 20}, "report": {"n_boot": 50},
        "runtime": {"workers": 1, "progress": False}}


def stage(root: Path, name: str, *args: str) -> None:
    proc = subprocess.run([sys.executable, str(REPO / "stages" / f"{name}.py"), *args, "--params", "params.yaml"],
                          cwd=root, env=stage_env(), capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mimic_run")
    OmegaConf.save(OmegaConf.merge(OmegaConf.load(REPO / "params.yaml"), TINY), root / "params.yaml")
    stage(root, "mimic_synthetic", "--out", "data/mimic/synthetic")
    stage(root, "mimic_extract", "--source", "data/mimic/synthetic", "--out", "data/mimic/demos")
    stage(root, "mimic_train", "--method", "bc", "--demos", "data/mimic/demos/train.npz", "--ebm", "runs/mimic/ebm",
          "--out", "runs/mimic/train/bc")
    stage(root, "mimic_evaluate", "--method", "bc", "--model", "runs/mimic/train/bc", "--test",
          "data/mimic/demos/test.npz", "--out", "runs/mimic/eval/bc.csv")
    stage(root, "mimic_report", "--eval", "runs/mimic/eval", "--demos", "data/mimic/demos", "--out", "reports")
    return root


def patient_tokens(folder: Path) -> set[str]:
    """Identifiers and charted timestamps of the synthetic patients."""
    stays = pd.read_csv(table_path(folder, "ICUSTAYS"))
    tokens = {str(v) for c in ("SUBJECT_ID", "HADM_ID", "ICUSTAY_ID") for v in stays[c]}
    tokens |= set(stays.INTIME.dropna()) | set(stays.OUTTIME.dropna())
    tokens |= set(pd.read_csv(table_path(folder, "CHARTEVENTS"), nrows=2000).CHARTTIME)
    return tokens


def assert_aggregate_only(path: Path, tokens: set[str]) -> None:
    assert path.suffix in {".md", ".json", ".csv", ".png"}, f"unexpected artifact type {path}"
    if path.suffix == ".png":
        return
    text = path.read_text()
    words = set(re.findall(r"[0-9][0-9:\- ]*[0-9]", text)) | set(re.findall(r"\d+", text))
    leaked = sorted(words & tokens)
    assert not leaked, f"{path} holds patient-level values {leaked[:5]}"
    assert not re.search(r"SUBJECT_ID|HADM_ID|ICUSTAY_ID|CHARTTIME", text, re.IGNORECASE), path


def test_reports_hold_aggregates_only_and_are_labelled_synthetic(run: Path) -> None:
    tokens = patient_tokens(run / "data/mimic/synthetic")
    files = sorted((run / "reports").iterdir())
    assert {f.name for f in files} == {"mimic_table.md", "mimic_datacard.md", "mimic_metrics.json"}
    for path in files:
        assert_aggregate_only(path, tokens)
    table = (run / "reports/mimic_table.md").read_text()
    assert "SYNTHETIC" in table and "a different dataset" in table and "| BC | synthetic (ours) |" in table
    assert "SYNTHETIC" in (run / "reports/mimic_datacard.md").read_text()


def test_mlflow_artifacts_hold_aggregates_only_and_runs_are_tagged_synthetic(run: Path, tmp_path: Path) -> None:
    tokens = patient_tokens(run / "data/mimic/synthetic")
    client = MlflowClient(tracking_uri=f"sqlite:///{run / 'mlflow.db'}")
    experiments = [e for e in client.search_experiments() if e.name.startswith("icil/mimic_")]
    assert {e.name for e in experiments} == {f"icil/mimic_{s}" for s in ("extract", "train", "evaluate", "report")}
    runs = client.search_runs([e.experiment_id for e in experiments], max_results=1000)
    downloaded = 0
    for r in runs:
        assert r.data.tags["dataset"] == "synthetic" and r.data.tags["synthetic"] == "true"
        for art in client.list_artifacts(r.info.run_id):
            local = Path(client.download_artifacts(r.info.run_id, art.path, str(tmp_path)))
            assert_aggregate_only(local, tokens)
            downloaded += 1
    assert downloaded >= 5  # datacard, evaluation table, the three report files
