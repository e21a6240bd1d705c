"""A stage logging over HTTP to a real `mlflow server` on 127.0.0.1 (MLFLOW_TRACKING_URI)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import REPO
from mlflow.tracking import MlflowClient
from pipeline_utils import run, stage_env, tiny_params

pytestmark = pytest.mark.slow


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture()
def mlflow_server(tmp_path: Path):
    port = free_port()
    mlflow = Path(sys.executable).parent / "mlflow"
    proc = subprocess.Popen(
        [str(mlflow), "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1",
         "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
         "--artifacts-destination", str(tmp_path / "artifacts")],
        cwd=tmp_path, env=stage_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("mlflow server did not start") from None
                time.sleep(0.5)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_train_stage_logs_parent_and_member_runs_to_a_server(mlflow_server: str, cartpole_demos: Path,
                                                             tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    tiny_params(params)
    out = tmp_path / "train"
    run([sys.executable, str(REPO / "stages" / "train.py"), "--env", "cartpole", "--method", "bc",
         "--demos", str(cartpole_demos), "--ebm", str(tmp_path / "ebm"), "--out", str(out),
         "--summary", str(tmp_path / "members.csv"), "--curves", str(tmp_path / "curves.csv"), "--params", str(params)],
        tmp_path, env=stage_env(MLFLOW_TRACKING_URI=mlflow_server))
    assert (out / "model.pt").exists() and not (tmp_path / "mlflow.db").exists()
    client = MlflowClient(tracking_uri=mlflow_server)
    exp = client.get_experiment_by_name("icil/train")
    runs = client.search_runs([exp.experiment_id])
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    assert len(runs) == 1 + 4 and len(children) == 4
    assert {r.data.tags["n_traj"] for r in children} == {"1", "2"}
    assert all(r.data.metrics["final_loss"] > 0 for r in children)
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"  # the classic ML view

    # The evaluate stage's run links to the train run that wrote its model, and spans its work.
    table3 = tmp_path / "table3.json"
    table3.write_text(json.dumps({"expert": {"mean": 500.0}, "untrained_network": {"mean": 20.0}}))
    started = time.time()
    run([sys.executable, str(REPO / "stages" / "evaluate.py"), "--env", "cartpole", "--method", "bc",
         "--model", str(out), "--experts", str(REPO / "experts" / "cartpole"), "--table3", str(table3),
         "--out", str(tmp_path / "eval.csv"), "--params", str(params)],
        tmp_path, env=stage_env(MLFLOW_TRACKING_URI=mlflow_server))
    written = (tmp_path / "eval.csv").stat().st_mtime
    (train_run,) = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    evals = client.search_runs([client.get_experiment_by_name("icil/evaluate").experiment_id],
                               filter_string="tags.`mlflow.runName` = 'evaluate@cartpole-bc'")
    (eval_run,) = evals
    assert eval_run.data.tags["lineage.train.run_id"] == train_run.info.run_id
    assert train_run.info.run_id in eval_run.data.tags["mlflow.note.content"]
    assert eval_run.data.tags["dvc.stage"] and eval_run.data.tags["git.commit"]
    assert started * 1000 <= eval_run.info.start_time <= written * 1000 <= eval_run.info.end_time

    # The logged model loads back into members that act.
    import mlflow
    import torch

    from icil.model_artifact import load_model

    folder = mlflow.artifacts.download_artifacts(run_id=train_run.info.run_id, artifact_path="model",
                                                 tracking_uri=mlflow_server, dst_path=str(tmp_path / "download"))
    method = load_model(Path(folder))
    with torch.no_grad():
        actions = method.policy_logits(torch.zeros(method.n_members, 3, method.task.obs_dim)).argmax(-1)
    assert actions.shape == (4, 3) and set(actions.flatten().tolist()) <= {0, 1}
