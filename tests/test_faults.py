"""Fault injection on the tiny profile, with real processes, a real `mlflow server` and real signals:
tracking that breaks (server down at start and killed mid-stage, a locked store, a read-only one),
kill -9 of a stage with two workers, SIGTERM and kill -9 during a stage that writes a folder, a stale
build lock, crafted files, non-finite and diverging values, bad demonstration files and pinned-expert
keys, output permissions, and the MIMIC-III inputs that used to pass silently. Each asserts that what
was written before survives and that nothing half-written is left.

Elsewhere: crafted SB3 expert files (``test_experts.py``), a killed stage's MLflow run marked KILLED
(``test_tracking.py``), the schema's non-finite values (``test_config.py``), a diverging energy model
and SGLD (``test_ebm.py``, ``test_baselines.py``), bad params that lose no output (``test_pipeline.py``).
"""

from __future__ import annotations

import gzip
import json
import os
import re
import select
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from conftest import REPO
from helpers import Payload, crafted_zip
from pipeline_utils import stage_env, tiny_params
from test_mlflow_server import free_port

from icil.mimic.synthetic import generate

pytestmark = pytest.mark.slow


def stage(name: str, *args: str, cwd: Path, env: dict[str, str] | None = None, timeout: int = 600,
          background: bool = False) -> subprocess.CompletedProcess | subprocess.Popen:
    cmd = [sys.executable, str(REPO / "stages" / f"{name}.py"), "--set", "runtime.progress=false", *args,
           "--params", "params.yaml"]  # a later --set runtime.progress in args wins
    if background:
        return subprocess.Popen(cmd, cwd=cwd, env=env or stage_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
    return subprocess.run(cmd, cwd=cwd, env=env or stage_env(), capture_output=True, text=True, timeout=timeout)


@pytest.fixture()
def workdir(tmp_path: Path, cartpole_demos: Path) -> Path:
    tiny_params(tmp_path / "params.yaml")
    (tmp_path / "demos.npz").write_bytes(cartpole_demos.read_bytes())
    return tmp_path


def train_bc(cwd: Path, out: str, *sets: str, env: dict[str, str] | None = None, background: bool = False):
    args = ["--env", "cartpole", "--method", "bc", "--demos", "demos.npz", "--ebm", "ebm", "--out", out,
            "--summary", f"{out}.csv", "--curves", f"{out}-curves.csv"]
    for item in sets:
        args += ["--set", item]
    return stage("train", *args, cwd=cwd, env=env, background=background)


def same_training(cwd: Path, a: str, b: str) -> None:
    """Two train outputs hold the same members and the same tables (provenance aside)."""
    ours, theirs = (torch.load(cwd / out / "model.pt", weights_only=True)["state_dict"] for out in (a, b))
    assert all(torch.equal(ours[k], theirs[k]) for k in ours)
    for suffix in (".csv", "-curves.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(cwd / f"{a}{suffix}"), pd.read_csv(cwd / f"{b}{suffix}"))


def no_temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith((".tmp", ".old")))


# --------------------------------------------------------------------------- tracking


def start_server(tmp_path: Path) -> tuple[str, subprocess.Popen]:
    import urllib.request

    port = free_port()
    proc = subprocess.Popen(
        [str(Path(sys.executable).parent / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(port),
         "--workers", "1", "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
         "--artifacts-destination", str(tmp_path / "artifacts")],
        cwd=tmp_path, env=stage_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while True:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                if resp.status == 200:
                    return url, proc
        except OSError:
            assert proc.poll() is None and time.monotonic() < deadline, "mlflow server did not start"
            time.sleep(0.5)


def test_tracking_that_breaks_never_fails_the_stage(workdir: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """Undisturbed, with the server down at start, with the server killed mid-stage, with the store
    locked and with it read-only: every stage succeeds in bounded time, warns once naming the store,
    and writes the undisturbed run's outputs."""
    long = "train.iterations=3000"
    assert train_bc(workdir, "quiet", long, "tracking.enabled=false").returncode == 0
    runs = {}
    started = time.monotonic()
    down = train_bc(workdir, "down", long, env=stage_env(MLFLOW_TRACKING_URI=f"http://127.0.0.1:{free_port()}"))
    runs["down"] = (down, time.monotonic() - started)

    url, server = start_server(tmp_path_factory.mktemp("server"))
    try:
        proc = train_bc(workdir, "killed", long, env=stage_env(MLFLOW_TRACKING_URI=url), background=True)
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=url)
        deadline = time.monotonic() + 300
        while not (client.get_experiment_by_name("icil/train")
                   and client.search_runs([client.get_experiment_by_name("icil/train").experiment_id])):
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.3)
        killed_at = time.monotonic()
        os.killpg(server.pid, signal.SIGKILL)
        out, err = proc.communicate(timeout=600)
        runs["killed"] = (subprocess.CompletedProcess(proc.args, proc.returncode, out, err), time.monotonic() - killed_at)
    finally:
        if server.poll() is None:
            os.killpg(server.pid, signal.SIGKILL)
        server.wait()

    store = workdir / "locked.db"
    sqlite3.connect(store).execute("CREATE TABLE t (x)").connection.commit()
    holder = sqlite3.connect(store, timeout=0, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        started = time.monotonic()
        runs["locked"] = (train_bc(workdir, "locked", long, env=stage_env(MLFLOW_TRACKING_URI=f"sqlite:///{store}")),
                          time.monotonic() - started)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    started = time.monotonic()
    read_only = f"sqlite:///file:{store}?mode=ro&uri=true"
    runs["read-only"] = (train_bc(workdir, "readonly", long, env=stage_env(MLFLOW_TRACKING_URI=read_only)),
                         time.monotonic() - started)

    for name, (result, seconds) in runs.items():
        assert result.returncode == 0, (name, result.stderr[-3000:])
        warnings = [line for line in result.stderr.splitlines() if "MLflow tracking at" in line]
        assert len(warnings) == 1 and "tracking.enabled: false" in warnings[0], (name, result.stderr[-3000:])
        assert seconds < 240, (name, seconds)
    for out in ("down", "killed", "locked", "readonly"):
        same_training(workdir, "quiet", out)


# --------------------------------------------------------------------------- processes


def descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc)."""
    parents: dict[int, int] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def wait_for_text(proc: subprocess.Popen, texts: list[str], seconds: float) -> None:
    """Read the running ``proc``'s stderr until every one of ``texts`` has appeared in it."""
    seen, deadline = "", time.monotonic() + seconds
    while not all(text in seen for text in texts):
        assert proc.poll() is None and time.monotonic() < deadline, seen[-3000:]
        if select.select([proc.stderr], [], [], 0.2)[0]:
            seen += os.read(proc.stderr.fileno(), 65536).decode(errors="replace")


def test_kill_9_of_a_stage_with_two_workers_leaves_no_process(workdir: Path) -> None:
    proc = train_bc(workdir, "model", "train.iterations=100000", "runtime.workers=2", "tracking.enabled=false",
                    "runtime.progress=true", background=True)
    # both workers' progress bars: each worker is past its start (:func:`icil.parallel.start_worker`), which a
    # loaded machine can take long to reach, since a spawned worker first imports torch
    wait_for_text(proc, ["[worker 1:", "[worker 2:"], seconds=300)
    children = descendants(proc.pid)
    assert len(children) >= 2
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 30
    while (alive := [p for p in children if running(p)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive
    assert not (workdir / "model").exists() and no_temps(workdir) == []


def expert_stage(cwd: Path, out: str) -> subprocess.Popen:
    args = ["--env", "cartpole", "--out", out, "--table3", f"{out}.json", "--set", "tracking.enabled=false",
            "--set", "experts.agents.cartpole.pretrained=null", "--set", "experts.agents.cartpole.max_timesteps=200000",
            "--set", "experts.agents.cartpole.eval_every=200000"]
    return stage("experts", *args, cwd=cwd, background=True)


def wait_for_temp(cwd: Path, proc: subprocess.Popen) -> None:
    deadline = time.monotonic() + 300
    while not no_temps(cwd):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()[1][-3000:]
        time.sleep(0.2)
    time.sleep(1)


def test_a_stopped_expert_stage_leaves_no_temporary_folder(workdir: Path) -> None:
    """SIGTERM: the stage removes its temp folder and exits; kill -9 leaves it, and the next writer of
    that output removes it. The output written before is untouched either way; no /tmp/SB3-* folder."""
    (workdir / "expert").mkdir()
    (workdir / "expert" / "model.zip").write_text("written before")
    sb3_before = set(Path("/tmp").glob("SB3-*"))
    proc = expert_stage(workdir, "expert")
    wait_for_temp(workdir, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0 and "stopped by SIGTERM" in err
    assert no_temps(workdir) == []
    proc = expert_stage(workdir, "expert")
    wait_for_temp(workdir, proc)
    proc.kill()
    proc.wait()
    assert len(no_temps(workdir)) == 1
    from icil.atomic import atomic_dir

    with atomic_dir(workdir / "expert") as tmp:
        (tmp / "model.zip").write_text("written after")
    assert no_temps(workdir) == [] and (workdir / "expert" / "model.zip").read_text() == "written after"
    assert set(Path("/tmp").glob("SB3-*")) == sb3_before


def test_a_stale_build_lock_left_by_a_killed_build_is_cleared_at_once(tmp_path: Path) -> None:
    """A process killed while it builds our operators leaves torch's lock file behind; the next build
    goes on within seconds, with a warning, instead of waiting on it forever."""
    script = ("import sys, time, pathlib\nfrom icil.nn.accel import build_guard\n"
              "folder = pathlib.Path(sys.argv[1])\nwith build_guard(folder):\n"
              "    (folder / 'lock').write_text('')\n    print('building', flush=True)\n    time.sleep(600)\n")
    builder = subprocess.Popen([sys.executable, "-c", script, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert builder.stdout.readline().strip() == "building"
    builder.kill()
    builder.wait()
    assert (tmp_path / "lock").exists()
    from icil.nn import accel

    started = time.monotonic()
    with pytest.warns(UserWarning, match="stale build lock"), accel.build_guard(tmp_path):
        pass
    assert time.monotonic() - started < 5 and not (tmp_path / "lock").exists()


# --------------------------------------------------------------------------- foreign code


def test_a_crafted_atari_checkpoint_runs_no_code_when_training_resumes(tmp_path: Path) -> None:
    from icil.atari_expert import CHECKPOINT, AtariExpertRun, train

    out = tmp_path / "beamrider"
    run = AtariExpertRun("BeamRiderNoFrameskip-v4", out, total_timesteps=2048, checkpoint_every=1024,
                         steps_this_call=1024)
    train(run)
    marker = tmp_path / "payload-ran"
    crafted_zip(out / CHECKPOINT, tmp_path / "crafted.zip", "policy_kwargs", Payload(marker))
    (tmp_path / "crafted.zip").replace(out / CHECKPOINT)
    with pytest.raises(ValueError, match=re.escape(str(out / CHECKPOINT))):
        train(run)
    assert not marker.exists()


def test_crafted_checkpoints_and_energy_models_run_no_code(tmp_path: Path) -> None:
    """model.pt and energy model files are read with torch's weights-only loader: a pickled payload in
    them is refused, naming the file, and never runs."""
    from icil.ebm import load_energy
    from icil.training import load_checkpoint

    marker = tmp_path / "payload-ran"
    crafted = tmp_path / "model.pt"
    torch.save({"format_version": 2, "state_dict": Payload(marker)}, crafted)
    with pytest.raises(ValueError, match=re.escape(str(crafted))):
        load_checkpoint(crafted)
    with pytest.raises(ValueError, match=re.escape(str(crafted))):
        load_energy(crafted, [1])
    assert not marker.exists()


# --------------------------------------------------------------------------- non-finite and diverging values


def test_a_diverging_method_stops_naming_stage_member_and_iteration(workdir: Path) -> None:
    """BC with learning rate 1e6 (losses of 1e21 once) stops; with mark_failed every member fails, and a
    slice of failures stops too. Nothing is written."""
    result = train_bc(workdir, "model", "train.learning_rate=1e6", "tracking.enabled=false")
    assert result.returncode != 0
    assert "stage train@cartpole-bc: method 'bc' on cartpole: member n_traj=" in result.stderr
    assert "diverging loss" in result.stderr or "non-finite" in result.stderr
    assert "at iteration" in result.stderr
    failed = train_bc(workdir, "model", "train.learning_rate=1e6", "train.on_nonfinite=mark_failed",
                      "tracking.enabled=false")
    assert failed.returncode != 0 and "every member failed in training" in failed.stderr
    assert not (workdir / "model").exists() and not (workdir / "model.csv").exists()


def test_a_diverging_energy_model_stops_and_writes_nothing(workdir: Path) -> None:
    result = stage("ebm", "--env", "cartpole", "--demos", "demos.npz", "--out", "ebm", "--diagnostics", "ebm.json",
                   "--set", "ebm.learning_rate=1e4", "--set", "ebm.grad_clip=0", "--set", "tracking.enabled=false",
                   cwd=workdir)
    assert result.returncode != 0 and "stage ebm@cartpole: ebm cartpole: the energy model of the member with seed" in result.stderr
    assert not (workdir / "ebm").exists() and not (workdir / "ebm.json").exists()


@pytest.mark.parametrize("key, value", [("spurious.train_factors", "[1.0,1e300]"), ("spurious.test_factor_high", "1e300"),
                                        ("train.learning_rate", ".inf"), ("spurious.test_factor_low", ".nan")])
def test_the_schema_rejects_unbounded_and_non_finite_values(workdir: Path, key: str, value: str) -> None:
    result = train_bc(workdir, "model", f"{key}={value}", "tracking.enabled=false")
    assert result.returncode != 0 and f"'{key}" in result.stderr


def test_failed_members_are_named_and_a_slice_of_failures_stops_evaluation(workdir: Path) -> None:
    from icil.training import load_checkpoint

    assert train_bc(workdir, "model", "tracking.enabled=false").returncode == 0
    ckpt_path = workdir / "model" / "model.pt"
    raw = torch.load(ckpt_path, weights_only=True)
    raw["failed"] = [True] + [False] * (len(raw["failed"]) - 1)
    torch.save(raw, ckpt_path)
    evaluate = ("--env", "cartpole", "--method", "bc", "--model", "model", "--experts", str(REPO / "experts/cartpole"),
                "--table3", str(REPO / "results/table3/cartpole.json"), "--out", "eval.csv", "--metrics", "metrics.json",
                "--set", "tracking.enabled=false")
    result = stage("evaluate", *evaluate, cwd=workdir)
    assert result.returncode == 0, result.stderr[-3000:]
    m = load_checkpoint(ckpt_path).members[0]
    assert "1 of 4 members failed in training" in result.stderr and f"n{m.n_traj}-r{m.repetition}" in result.stderr
    table = pd.read_csv(workdir / "eval.csv")
    assert table.failed.sum() == 2 and table[~table.failed].mean_return.notna().all()
    metrics = json.loads((workdir / "metrics.json").read_text())  # valid JSON: no NaN
    assert all(v is None or np.isfinite(v) for v in metrics.values())
    raw["failed"] = [True] * len(raw["failed"])
    torch.save(raw, ckpt_path)
    before = (workdir / "eval.csv").read_bytes()
    result = stage("evaluate", *evaluate, cwd=workdir)
    assert result.returncode != 0 and "every member failed in training" in result.stderr
    assert (workdir / "eval.csv").read_bytes() == before


# --------------------------------------------------------------------------- small leaks


def test_a_demonstration_file_with_a_bad_meta_is_named(workdir: Path) -> None:
    with np.load(workdir / "demos.npz") as archive:
        arrays = {k: archive[k] for k in archive.files}
    for meta, words in (("{not json", "not valid JSON"), ("[1, 2]", "not an object")):
        np.savez(workdir / "bad.npz", **{**arrays, "meta": np.array(meta)})
        result = stage("train", "--env", "cartpole", "--method", "bc", "--demos", "bad.npz", "--ebm", "ebm", "--out", "m",
                       "--summary", "m.csv", "--curves", "c.csv", "--set", "tracking.enabled=false", cwd=workdir)
        assert result.returncode != 0 and "bad.npz" in result.stderr and words in result.stderr
        assert "Traceback" not in result.stderr
    observations = arrays["observations"].copy()
    observations[3, 0] = np.nan
    np.savez(workdir / "nan.npz", **{**arrays, "observations": observations})
    result = stage("train", "--env", "cartpole", "--method", "bc", "--demos", "nan.npz", "--ebm", "ebm", "--out", "m",
                   "--summary", "m.csv", "--curves", "c.csv", "--set", "tracking.enabled=false", cwd=workdir)
    assert result.returncode != 0 and "'observations' has non-finite values (first in row 3)" in result.stderr


def test_a_missing_pretrained_expert_is_named_by_its_key_before_any_work(workdir: Path) -> None:
    started = time.monotonic()
    result = stage("experts", "--env", "cartpole", "--out", "expert", "--table3", "t.json", "--set",
                   "experts.agents.cartpole.pretrained=nowhere/model.zip", "--set", "tracking.enabled=false", cwd=workdir)
    assert result.returncode != 0 and "'experts.agents.cartpole.pretrained': no such file nowhere/model.zip" in result.stderr
    assert "Traceback" not in result.stderr and time.monotonic() - started < 120


def test_outputs_have_the_users_permissions(workdir: Path) -> None:
    env = stage_env()
    result = subprocess.run(["bash", "-c", "umask 022 && exec \"$@\"", "_", sys.executable, str(REPO / "stages/demos.py"),
                             "--env", "cartpole", "--experts", str(REPO / "experts/cartpole"), "--out", "d.npz",
                             "--params", "params.yaml", "--set", "tracking.enabled=false",
                             "--set", "runtime.progress=false"], cwd=workdir, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (workdir / "d.npz").stat().st_mode & 0o777 == 0o644
    train = subprocess.run(["bash", "-c", "umask 022 && exec \"$@\"", "_", sys.executable, str(REPO / "stages/train.py"),
                            "--env", "cartpole", "--method", "bc", "--demos", "d.npz", "--ebm", "ebm", "--out", "m",
                            "--summary", "m.csv", "--curves", "c.csv", "--params", "params.yaml",
                            "--set", "tracking.enabled=false", "--set", "runtime.progress=false"],
                           cwd=workdir, env=env, capture_output=True, text=True)
    assert train.returncode == 0, train.stderr[-3000:]
    assert (workdir / "m").stat().st_mode & 0o777 == 0o755
    assert {(workdir / n).stat().st_mode & 0o777 for n in ("m/model.pt", "m.csv", "c.csv")} == {0o644}


# --------------------------------------------------------------------------- MIMIC-III input


@pytest.fixture(scope="module")
def mimic_pristine(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from icil.config import MimicSyntheticConfig

    folder = tmp_path_factory.mktemp("mimic")
    generate(folder, MimicSyntheticConfig(n_subjects=40, file_style="upper_gz", seed=5))
    return folder


def mimic_copy(pristine: Path, dest: Path) -> Path:
    import shutil

    return Path(shutil.copytree(pristine, dest))


def extract_events(folder: Path):
    from icil.config import MimicConfig
    from icil.mimic.extract import extract

    cfg = MimicConfig()
    cfg.environments.sizes = [8, 8, 8]
    return extract(folder, cfg, progress=False, warn=lambda msg: None)


def rewrite(path: Path, edit) -> None:
    with gzip.open(path, "rt") as fh:
        text = fh.read()
    with gzip.open(path, "wt") as fh:
        fh.write(edit(text))


def test_mimic_a_chartevents_file_with_no_rows_stops_before_any_work(mimic_pristine: Path, tmp_path: Path) -> None:
    from icil.mimic.schema import MimicInputError

    folder = mimic_copy(mimic_pristine, tmp_path / "m")
    rewrite(folder / "CHARTEVENTS.csv.gz", lambda text: text.splitlines(keepends=True)[0])
    with pytest.raises(MimicInputError, match=r"CHARTEVENTS\.csv\.gz has a header but no rows"):
        extract_events(folder)


def test_mimic_times_without_seconds_read_as_times(mimic_pristine: Path, tmp_path: Path) -> None:
    """Times without seconds read as the same times with ``:00``: the same ventilation and features;
    any other text in a time column stops naming the file and the column."""
    from icil.mimic.schema import MimicInputError

    minutes = mimic_copy(mimic_pristine, tmp_path / "minutes")
    zeroed = mimic_copy(mimic_pristine, tmp_path / "zeroed")
    for table in ("CHARTEVENTS", "LABEVENTS", "ICUSTAYS", "PROCEDUREEVENTS_MV"):
        rewrite(minutes / f"{table}.csv.gz", lambda t: re.sub(r"(\d{4}-\d\d-\d\d \d\d:\d\d):\d\d", r"\1", t))
        rewrite(zeroed / f"{table}.csv.gz", lambda t: re.sub(r"(\d{4}-\d\d-\d\d \d\d:\d\d):\d\d", r"\1:00", t))
    short, full = extract_events(minutes), extract_events(zeroed)
    assert short.train.actions.sum() > 0
    np.testing.assert_array_equal(short.train.actions, full.train.actions)
    np.testing.assert_array_equal(short.train.observations, full.train.observations)
    garbled = mimic_copy(mimic_pristine, tmp_path / "garbled")
    rewrite(garbled / "ICUSTAYS.csv.gz", lambda t: re.sub(r"(\d{4})-(\d\d)-(\d\d) (\d\d:\d\d:\d\d)", r"\3/\2/\1 \4", t))
    with pytest.raises(MimicInputError, match=r"ICUSTAYS\.csv\.gz, column INTIME: .* is not a time"):
        extract_events(garbled)


def test_mimic_a_corrupt_labevents_body_stops_before_chartevents_is_read(mimic_pristine: Path, tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from icil.mimic import reader
    from icil.mimic.schema import MimicInputError

    folder = mimic_copy(mimic_pristine, tmp_path / "m")
    body = bytearray((folder / "LABEVENTS.csv.gz").read_bytes())
    body[len(body) // 2: len(body) // 2 + 64] = b"\x00" * 64  # the header is intact
    (folder / "LABEVENTS.csv.gz").write_bytes(bytes(body))
    streamed = []
    real = reader.stream
    monkeypatch.setattr(reader, "stream", lambda path, *a, **k: streamed.append(path.name) or real(path, *a, **k))
    with pytest.raises(MimicInputError, match=r"LABEVENTS\.csv\.gz is corrupt or truncated"):
        extract_events(folder)
    assert "CHARTEVENTS.csv.gz" not in streamed
