"""End to end: `dvc repro` of the image task's stages (BeamRider on a handful of frames) and of the
MIMIC-III stages (the synthetic cohort) on the tiny profile, in a temporary git repository with real
DVC, SB3, ALE and MLflow; then a no-op repro. ``test_pipeline.py`` runs the control tasks' stages:
together the two run every stage of dvc.yaml."""

from __future__ import annotations

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf
from pipeline_utils import dvc, make_repo
from test_pipeline import control_stages, ran_stages

pytestmark = pytest.mark.slow

TARGETS = ("atari_report", "mimic_report")


def test_the_image_task_and_mimic_stages_run_and_a_second_repro_does_nothing(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    root = make_repo(tmp_path_factory.mktemp("images_mimic"))
    output = dvc("repro", *TARGETS, cwd=root, timeout=2400)
    params = OmegaConf.load(root / "params.yaml")
    expected = ({"mimic_synthetic", "mimic_extract", "mimic_ebm", "mimic_report"}
                | {f"mimic_{s}@{m}" for s in ("train", "evaluate") for m in params.mimic.methods}
                | {f"atari_{s}@{t}" for s in ("experts", "demos", "ebm", "report") for t in params.atari.tasks}
                | {f"atari_{s}@{t}-{m}" for s in ("train", "evaluate") for t in params.atari.tasks
                   for m in params.atari.methods})
    assert ran_stages(output) == expected
    assert set(dvc("stage", "list", "--name-only", cwd=root).split()) == expected | control_stages(params)
    beamrider = pd.read_csv(root / "results/atari/beamrider/eval/icil.csv")
    assert set(beamrider.split) == {"test", "train"} and len(beamrider) == 2 * params.grid.repetitions
    assert beamrider.mean_return.notna().all() and beamrider.action_match.between(0, 1).all()
    assert "profile `tiny`" in (root / "reports/beamrider.md").read_text()
    client = MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], max_results=50000)
    profiles = {r.data.tags["dvc.stage"]: r.data.tags.get("profile") for r in runs
                if "mlflow.parentRunId" not in r.data.tags}
    assert {s for s, p in profiles.items() if p == "tiny"} == {s for s in expected if s.startswith("atari_")}
    assert {p for s, p in profiles.items() if not s.startswith("atari_")} == {None}
    mimic = (root / "reports/mimic_table.md").read_text()
    assert "SYNTHETIC" in mimic and "ICIL (paper)" in mimic and "0.855" in mimic
    assert ran_stages(dvc("repro", *TARGETS, cwd=root)) == set()
