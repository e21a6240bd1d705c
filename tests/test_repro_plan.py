"""`python -m icil.repro_plan`: what `dvc repro --allow-missing` would run, on a clone without DVC's cache
(where `dvc repro --dry` stops at the first absent upstream output, treeverse/dvc#9818). A real DVC
pipeline of three copying stages in a temporary git repository, cloned."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from pipeline_utils import dvc, run

from icil.repro_plan import change_reason, make_plan, parse_dag, stale_inputs

DVC_YAML = """\
stages:
  first:
    cmd: python -c "import yaml; open('a.txt', 'w').write(str(yaml.safe_load(open('params.yaml'))['scale']))"
    params: [scale]
    outs: [a.txt]
  second:
    cmd: cp a.txt b.txt
    deps: [a.txt]
    outs: [b.txt]
  side:
    cmd: cp source.txt c.txt
    deps: [source.txt]
    outs: [c.txt]
"""


def plan_of(repo: Path, *targets: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "icil.repro_plan", *targets], cwd=repo, capture_output=True,
                          text=True, check=True)
    return proc.stdout


@pytest.fixture(scope="module")
def clone(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("plan")
    origin = root / "origin"
    origin.mkdir()
    (origin / "dvc.yaml").write_text(DVC_YAML)
    (origin / "params.yaml").write_text("scale: 1\n")
    (origin / "source.txt").write_text("x\n")
    git = ["git", "-c", "user.email=t@t", "-c", "user.name=t"]
    run(["git", "init", "-q"], origin)
    dvc("init", "-q", cwd=origin)
    dvc("repro", cwd=origin)
    run([*git, "add", "-A"], origin)
    run([*git, "commit", "-qm", "pipeline and its lock"], origin)
    run(["git", "clone", "-q", str(origin), str(root / "clone")], root)
    return root / "clone"


def test_a_fresh_clone_with_nothing_changed_runs_nothing(clone: Path) -> None:
    out = plan_of(clone)
    assert "would run 0 stage(s)" in out
    assert "3 more stage(s) only lack their data" in out


def test_a_changed_key_runs_its_stage_and_everything_downstream(clone: Path) -> None:
    params = clone / "params.yaml"
    params.write_text("scale: 2\n")
    try:
        lines = plan_of(clone).splitlines()
        assert lines[0] == "`dvc repro --allow-missing` would run 2 stage(s):"
        assert lines[1] == "  first: params.yaml: scale modified"
        assert lines[2] == "  second: upstream runs: first"
        assert "1 more stage(s) only lack their data" in lines[3]
        assert "would run 0 stage(s)" in plan_of(clone, "side")  # a target limits the plan to its ancestors
    finally:
        params.write_text("scale: 1\n")


def test_an_input_rewritten_upstream_counts_though_absent(clone: Path, tmp_path: Path) -> None:
    """`first` re-ran and its new lock entry was committed, `second` did not: DVC's `--allow-missing` re-runs
    `second` although its input is absent, and so does the plan."""
    other = tmp_path / "other"
    run(["git", "clone", "-q", str(clone.parent / "origin"), str(other)], tmp_path)
    (other / "params.yaml").write_text("scale: 3\n")
    dvc("repro", "first", cwd=other)
    (other / "a.txt").unlink()
    lines = plan_of(other).splitlines()
    assert lines[:2] == ["`dvc repro --allow-missing` would run 1 stage(s):", "  second: a.txt modified upstream"]


def test_an_unknown_target_is_named() -> None:
    with pytest.raises(SystemExit, match="not a stage of dvc.yaml: nope"):
        make_plan({}, {"first": set()}, ["nope"], {})


def test_absent_data_alone_is_not_a_change() -> None:
    assert change_reason([{"changed outs": {"a.txt": "not in cache"}}, {"changed deps": {"b": "deleted"}}]) is None
    assert change_reason(["changed command"]) == "changed command"
    assert change_reason([{"changed deps": {f"f{i}": "modified" for i in range(5)}}]) == (
        "f0 modified; f1 modified; f2 modified; and 2 more")


def test_stale_inputs_compare_what_a_stage_read_with_what_its_producer_wrote() -> None:
    lock = {"stages": {"first": {"outs": [{"path": "a.txt", "md5": "new"}]},
                       "second": {"deps": [{"path": "a.txt", "md5": "old"}, {"path": "code.py", "md5": "x"}]},
                       "third": {"deps": [{"path": "a.txt", "md5": "new"}]}}}
    assert stale_inputs(lock) == {"second": {"a.txt"}}
    assert change_reason([{"changed deps": {"a.txt": "deleted"}}], {"a.txt"}) == "a.txt modified upstream"


def test_the_dag_is_read_from_dvc_dag_dot() -> None:
    dot = 'strict digraph {\n"first";\n"second";\n"lone";\n"first" -> "second";\n}\n'
    assert parse_dag(dot) == {"first": set(), "second": {"first"}, "lone": set()}
