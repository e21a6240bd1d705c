"""Stage scripts: bad inputs stop with a message naming the file; outputs are all-or-nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO

from icil.stage import atomic_dir, atomic_write_text


def run_stage(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "stages" / f"{name}.py"), *args,
                           "--params", str(REPO / "params.yaml")], capture_output=True, text=True, cwd=cwd)


def test_missing_expert_is_named(tmp_path: Path) -> None:
    proc = run_stage("demos", "--env", "cartpole", "--experts", str(tmp_path / "nowhere"),
                     "--out", str(tmp_path / "d.npz"), cwd=tmp_path)
    assert proc.returncode != 0
    assert f"expert model not found: {tmp_path / 'nowhere' / 'model.zip'}" in proc.stderr
    assert not (tmp_path / "d.npz").exists()


def test_corrupt_demonstrations_are_named(tmp_path: Path) -> None:
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(b"PK\x03\x04 definitely not a zip")
    proc = run_stage("train", "--env", "cartpole", "--method", "bc", "--demos", str(bad),
                     "--ebm", str(tmp_path / "ebm"), "--out", str(tmp_path / "out"),
                     "--summary", str(tmp_path / "s.csv"), "--curves", str(tmp_path / "c.csv"), cwd=tmp_path)
    assert proc.returncode != 0 and str(bad) in proc.stderr
    assert not (tmp_path / "out").exists()


def test_missing_checkpoint_is_named(tmp_path: Path) -> None:
    proc = run_stage("evaluate", "--env", "cartpole", "--method", "bc", "--model", str(tmp_path / "m"),
                     "--experts", str(tmp_path / "e"), "--table3", str(tmp_path / "t.json"),
                     "--out", str(tmp_path / "o.csv"), cwd=tmp_path)
    assert proc.returncode != 0 and str(tmp_path / "m" / "model.pt") in proc.stderr


def test_atomic_dir_is_all_or_nothing(tmp_path: Path) -> None:
    out = tmp_path / "out"
    with atomic_dir(out) as tmp:
        (tmp / "a").write_text("first")
    assert (out / "a").read_text() == "first"
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as tmp:
            (tmp / "a").write_text("half")
            raise RuntimeError("killed")
    assert (out / "a").read_text() == "first"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    atomic_write_text(tmp_path / "t.txt", "x")
    assert (tmp_path / "t.txt").read_text() == "x"


def test_table3_rows_name_a_stray_task_and_write_frame_shapes(tmp_path: Path) -> None:
    sys.path.insert(0, str(REPO / "stages"))
    try:
        import report
    finally:
        sys.path.remove(str(REPO / "stages"))
    from icil.params import load_params

    params = load_params(REPO / "params.yaml")
    cartpole = (REPO / "results" / "table3" / "cartpole.json").read_text()
    (tmp_path / "cartpole.json").write_text(cartpole)
    (tmp_path / "beamrider.json").write_text(cartpole.replace('"CartPole-v1"', '"BeamRiderNoFrameskip-v4"'))
    rows = report.table3_rows(tmp_path, ["cartpole"], params)
    assert [row["obs_dim"] for row in rows] == [4, params.env("beamrider").atari.frame_shape] == [4, "4×84×84"]
    (tmp_path / "pong.json").write_text(cartpole)
    with pytest.raises(SystemExit, match=f"{tmp_path / 'pong'}.json: Table 3 of a task"):
        report.table3_rows(tmp_path, ["cartpole"], params)
