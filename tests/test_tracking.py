"""Tracking never fails the science: an unreachable or broken store warns once and the stage goes on."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from icil.tracking import NullTracker, stage_run


def test_an_unreachable_server_warns_and_the_stage_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://127.0.0.1:9")  # nothing listens on the discard port
    start = time.perf_counter()
    with pytest.warns(UserWarning, match=r"127\.0\.0\.1:9.*tracking\.enabled: false"):
        with stage_run(True, tmp_path, "train", "train@x", {}) as tracker:
            tracker.log_metrics({"a": 1.0})
            done = True
    assert done and isinstance(tracker, NullTracker)
    assert time.perf_counter() - start < 60


def test_a_store_that_breaks_mid_stage_warns_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    with pytest.warns(UserWarning) as caught:
        with stage_run(True, tmp_path, "train", "train@x", {}) as tracker:
            tracker.log_metrics({"a": 1.0})
            tracker.inner.client.log_batch = lambda *a, **k: (_ for _ in ()).throw(OSError("disk gone"))
            tracker.log_metrics({"b": 2.0})
            tracker.log_params({"c": 3})
    messages = [str(w.message) for w in caught if "MLflow tracking" in str(w.message)]
    assert len(messages) == 1 and "disk gone" in messages[0]


def test_a_killed_stages_run_is_marked_killed_next_time(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A stage process that died (SIGKILL) left its parent run RUNNING; the next stage marks it KILLED."""
    import os
    import signal
    import subprocess
    import sys

    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    code = ("import os, signal\n"
            "from pathlib import Path\n"
            "from icil.tracking import stage_run\n"
            f"with stage_run(True, Path({str(tmp_path)!r}), 'train', 'train@dies', {{}}):\n"
            "    os.kill(os.getpid(), signal.SIGKILL)\n")
    proc = subprocess.run([sys.executable, "-c", code], env={**os.environ, "MLFLOW_TRACKING_URI": uri})
    assert proc.returncode == -signal.SIGKILL
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name("icil/train")
    (dead,) = client.search_runs([exp.experiment_id])
    assert dead.info.status == "RUNNING"
    with stage_run(True, tmp_path, "train", "train@next", {}):
        pass
    statuses = {r.data.tags["mlflow.runName"]: r.info.status for r in client.search_runs([exp.experiment_id])}
    assert statuses == {"train@dies": "KILLED", "train@next": "FINISHED"}


def test_tags_of_the_process_reach_every_run_and_child(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """What `setup(..., profile=...)` sets (the Atari profile) tags the stage's run and its member runs."""
    from mlflow.tracking import MlflowClient

    from icil import tracking

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setattr(tracking, "PROCESS_TAGS", {})
    with stage_run(True, tmp_path, "train", "train@plain", {"env": "x"}):
        pass
    tracking.tag_this_process({"profile": "reduced"})
    with stage_run(True, tmp_path, "train", "train@profiled", {"env": "x"}) as tracker:
        tracker.log_children([tracking.ChildRun("member-0", {"seed": "0"}, {}, {"loss": 1.0})])
    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("icil/train").experiment_id])
    profiles = {r.data.tags["mlflow.runName"]: r.data.tags.get("profile") for r in runs}
    assert profiles == {"train@plain": None, "train@profiled": "reduced", "member-0": "reduced"}
