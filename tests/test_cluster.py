"""The Ray executor on a real Ray cluster of two nodes on this machine (a head and a second node, one
CPU each, token authentication on): the ebm, train and evaluate stages of the tiny profile give the
local executor's outputs bit for bit; a worker killed once is retried; a group that always fails
stops naming it; an unreachable address, missing GPUs or other package versions stop before training."""

from __future__ import annotations

import functools
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pandas as pd
import pytest
import ray
import torch
from conftest import REPO
from helpers import TEST_MEMBERS, bc_job
from pipeline_utils import stage_env, tiny_params

from icil import cluster
from icil.cluster import ClusterError, map_on_ray
from icil.config import RuntimeConfig
from icil.training import merge_results, split_members, train_members

pytestmark = pytest.mark.slow
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers run this file's fault functions


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cluster_cpus(address: str, env: dict[str, str]) -> float:
    probe = ("import ray; ray.init(address=%r, log_to_driver=False, logging_level='ERROR'); "
             "print(ray.cluster_resources().get('CPU', 0))" % address)
    proc = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, timeout=120)
    return float(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else 0.0


def start_node(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    """``ray start --block`` in a session of its own, so that stopping it stops exactly its processes."""
    with open(log, "ab") as out:
        return subprocess.Popen([str(Path(sys.executable).parent / "ray"), "start", "--block", "--num-cpus", "1",
                                 "--object-store-memory", str(100 * 1024**2), "--disable-usage-stats", *args],
                                env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)


def stop_node(proc: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            os.killpg(proc.pid, signal.SIGKILL)  # whatever of its session is left
        except ProcessLookupError:
            return
        except subprocess.TimeoutExpired:
            continue


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, str]]:
    """A head and a second node on 127.0.0.1: yields the address and the environment to reach it."""
    logs = tmp_path_factory.mktemp("ray")
    env = stage_env(RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    port = free_port()
    address = f"127.0.0.1:{port}"
    temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths
    nodes = [start_node(["--head", "--port", str(port), "--node-ip-address", "127.0.0.1", "--include-dashboard",
                         "false", "--temp-dir", str(temp)], env, logs / "head.log")]
    try:
        for want in (1, 2):
            if want == 2:
                nodes.append(start_node(["--address", address, "--node-ip-address", "127.0.0.1"], env,
                                        logs / "node.log"))
            deadline = time.monotonic() + 180
            while cluster_cpus(address, env) < want:
                assert time.monotonic() < deadline, (logs / "head.log").read_text()[-3000:]
                time.sleep(2)
        yield {"address": address, "token": env["RAY_AUTH_TOKEN"]}
    finally:
        for proc in reversed(nodes):
            stop_node(proc)
        shutil.rmtree(temp, ignore_errors=True)


def stage(name: str, *args: str, env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "stages" / f"{name}.py"), *args, "--params", "params.yaml",
                           "--set", "tracking.enabled=false", "--set", "runtime.progress=false"],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=900)


def run_slice(cwd: Path, demos: Path, executor: list[str], env: dict[str, str]) -> None:
    """The ebm, train (ICIL) and evaluate stages of one CartPole slice into ``cwd``."""
    commands = [
        ("ebm", "--env", "cartpole", "--demos", str(demos), "--out", "ebm", "--diagnostics", "ebm.json"),
        ("train", "--env", "cartpole", "--method", "icil", "--demos", str(demos), "--ebm", "ebm", "--out", "model",
         "--summary", "members.csv", "--curves", "curves.csv"),
        ("evaluate", "--env", "cartpole", "--method", "icil", "--model", "model", "--experts",
         str(REPO / "experts" / "cartpole"), "--table3", str(REPO / "results" / "table3" / "cartpole.json"),
         "--out", "eval.csv"),
    ]
    for name, *args in commands:
        proc = stage(name, *args, *executor, env=env, cwd=cwd)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def test_stages_on_the_cluster_give_the_local_executors_outputs(ray_cluster: dict[str, str], cartpole_demos: Path,
                                                                tmp_path: Path) -> None:
    env = stage_env(RAY_AUTH_TOKEN=ray_cluster["token"])
    local, remote = tmp_path / "local", tmp_path / "ray"
    for folder in (local, remote):
        folder.mkdir()
        tiny_params(folder / "params.yaml")
    run_slice(local, cartpole_demos, ["--set", "runtime.workers=2"], env)
    run_slice(remote, cartpole_demos, ["--set", "runtime.executor=ray", "--set",
                                       f"runtime.ray_address={ray_cluster['address']}", "--set", "runtime.workers=0"],
              env)
    assert (remote / "ebm.json").read_bytes() == (local / "ebm.json").read_bytes()
    for name in ("ebm/model.pt", "model/model.pt"):
        ours, theirs = (torch.load(f / name, weights_only=True) for f in (local, remote))
        assert ours["state_dict"].keys() == theirs["state_dict"].keys()
        assert all(torch.equal(ours["state_dict"][k], theirs["state_dict"][k]) for k in ours["state_dict"]), name
    for name in ("members.csv", "curves.csv", "eval.csv"):
        pd.testing.assert_frame_equal(pd.read_csv(local / name), pd.read_csv(remote / name), check_exact=True)


@pytest.fixture()
def connected(ray_cluster: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> Iterator[RuntimeConfig]:
    """This test process as a driver of the cluster."""
    monkeypatch.setenv("RAY_AUTH_TOKEN", ray_cluster["token"])
    runtime = RuntimeConfig(executor="ray", ray_address=ray_cluster["address"], ray_retries=1, progress=False,
                            workers=2)
    cluster.connect(runtime)
    try:
        yield runtime
    finally:
        ray.shutdown()


def die_once(job, position: int, marker: str):
    """Kill this worker the first time (the marker file says it happened), then train."""
    if not os.path.exists(marker):
        Path(marker).touch()
        os._exit(1)
    return train_members(job, position)


def always_fail(job, position: int):
    raise RuntimeError("this group cannot train")


def always_die(job, position: int):
    os._exit(1)


def test_a_worker_killed_once_is_retried_and_gives_the_same_members(connected: RuntimeConfig, cartpole_demos: Path,
                                                                     tmp_path: Path) -> None:
    job = bc_job(cartpole_demos, TEST_MEMBERS[:4])
    jobs = [job.__class__(**{**job.__dict__, "members": g, "progress": False}) for g in split_members(job.members, 2)]
    marker = tmp_path / "killed"
    retried = merge_results(map_on_ray(functools.partial(die_once, marker=str(marker)), jobs, connected, "train"))
    assert marker.exists()
    alone = train_members(job)
    assert all(torch.equal(alone.state_dict[k], retried.state_dict[k]) for k in alone.state_dict)


@pytest.mark.parametrize("fn, cause", [(always_fail, "this group cannot train"), (always_die, "")])
def test_a_group_that_always_fails_stops_naming_it(connected: RuntimeConfig, cartpole_demos: Path, fn, cause) -> None:
    job = bc_job(cartpole_demos, TEST_MEMBERS[:4])
    jobs = [job.__class__(**{**job.__dict__, "members": g}) for g in split_members(job.members, 2)]
    with pytest.raises(ClusterError, match=r"train cartpole/bc: member group [12]/2 \(n\d-r\d \.\. n\d-r\d, 2 members\)"
                       ) as err:
        map_on_ray(fn, jobs, connected, "train cartpole/bc")
    assert cause in str(err.value)


def test_other_package_versions_on_a_worker_stop_naming_the_package(connected: RuntimeConfig,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    driver = os.getpid()
    real = cluster.package_versions

    def versions() -> dict[str, str]:  # this driver claims another torch; the workers report their own
        found = real()
        return {**found, "torch": "0.0.1"} if os.getpid() == driver else found

    monkeypatch.setattr(cluster, "package_versions", versions)
    with pytest.raises(ClusterError, match=r"node [\d.]+/\w+: torch 2\.13\.0\S* \(driver: 0\.0\.1\)"):
        cluster._check_versions(ray)


def test_bad_clusters_stop_the_stage_before_training(ray_cluster: dict[str, str], cartpole_demos: Path,
                                                      tmp_path: Path) -> None:
    tiny_params(tmp_path / "params.yaml")
    env = stage_env(RAY_AUTH_TOKEN=ray_cluster["token"])
    train = ("--env", "cartpole", "--method", "bc", "--demos", str(cartpole_demos), "--ebm", "ebm", "--out", "model",
             "--summary", "members.csv", "--curves", "curves.csv", "--set", "runtime.executor=ray")
    started = time.monotonic()
    nowhere = stage("train", *train, "--set", f"runtime.ray_address=127.0.0.1:{free_port()}", env=env, cwd=tmp_path)
    assert nowhere.returncode != 0 and "'runtime.ray_address': nothing answers" in nowhere.stderr
    assert time.monotonic() - started < 60
    no_gpu = stage("train", *train, "--set", f"runtime.ray_address={ray_cluster['address']}",
                   "--set", "runtime.device=cuda", env=env, cwd=tmp_path)
    assert no_gpu.returncode != 0 and "'runtime.device': cuda, but the Ray cluster" in no_gpu.stderr
    assert not (tmp_path / "model").exists() and not (tmp_path / "members.csv").exists()
