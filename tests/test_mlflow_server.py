"""A stage logging over HTTP to a real `mlflow server` on 127.0.0.1 (MLFLOW_TRACKING_URI)."""

from __future__ import annotations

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
