"""End to end: `dvc repro` of the control tasks' stages (experts to report, every study) on the tiny
profile, in a temporary git repository, with real SB3 experts, real DVC and a real MLflow store; then
a no-op repro, a one-key change, a fresh clone, a bad key, experiments and a queued sweep. The image
task's and MIMIC's stages run in ``test_pipeline_images_and_mimic.py`` (beside this one under xdist):
together the two run every stage of dvc.yaml."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient
from omegaconf import OmegaConf
from pipeline_utils import dvc, make_repo, run, stage_env

pytestmark = pytest.mark.slow


CONTROL = ("report", "cross_machine")
"""The stages whose ancestors are every control-task stage (the grid, the ablation, noise and set-up studies),
and the image tasks' experts (their Table 3 rows)."""


def ran_stages(output: str) -> set[str]:
    return set(re.findall(r"Running stage '([^']+)'", output))


@pytest.fixture(scope="module")
def repo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    root = make_repo(tmp_path_factory.mktemp("pipeline"))
    return root, dvc("repro", *CONTROL, cwd=root, timeout=2400)  # about 15 min on a 2-core machine


def control_stages(params) -> set[str]:
    """The names of every control-task stage for ``params``, and of the image tasks' experts (whose Table 3
    rows the report reads)."""
    envs, methods, studies = list(params.grid.envs), list(params.grid.methods), params.studies
    return ({f"{s}@{e}" for s in ("experts", "demos", "ebm") for e in envs}
            | {f"{s}@{e}-{m}" for s in ("train", "evaluate") for e in envs for m in methods}
            | {f"ablation_{s}@{e}-{m}" for s in ("train", "evaluate") for e in studies.ablation_envs
               for m in studies.ablation_methods}
            | {f"noise_{s}@{n}" for s in ("demos", "ebm") for n in studies.noise_sizes}
            | {f"noise_{s}@{n}-{m}" for s in ("train", "evaluate") for n in studies.noise_sizes
               for m in studies.noise_methods}
            | {n for kind in ("data", "train", "evaluate") for n in study_stages(params.studies.setup, kind)}
            | {f"atari_experts@{t}" for t in params.atari.tasks}
            | {"report", "cross_machine"})


def test_full_repro_runs_every_control_task_stage(repo: tuple[Path, str]) -> None:
    root, output = repo
    params = OmegaConf.load(root / "params.yaml")
    envs, methods = list(params.grid.envs), list(params.grid.methods)
    assert ran_stages(output) == control_stages(params)
    for name in ("figure3_scaled_test_return.png", "figure5_ablation.png", "figure6_train_vs_test.png",
                 "figure7_noise_size.png", "figure_setup_study.png", "table3.md", "summary.md",
                 "ebm_diagnostics.md", "setup_study.md", "claims.md", "cross_machine.md", "metrics.json"):
        assert (root / "reports" / name).stat().st_size > 100
    table = pd.read_csv(root / "results/eval/cartpole/bc.csv")
    members = len(params.grid.n_traj) * params.grid.repetitions
    assert len(table) == 2 * members and set(table.split) == {"test", "train"}
    assert table.scaled_return.notna().all()
    table3 = (root / "reports/table3.md").read_text()
    assert "CartPole" in table3 and "| BeamRider (`BeamRiderNoFrameskip-v4`) | 4×84×84 | 9 | PPO |" in table3
    slice_metrics = OmegaConf.load(root / "metrics/cartpole/bc.json")
    assert set(slice_metrics) == {"test_return", "train_return", "test_action_match"}
    assert len(pd.read_csv(root / "reports/summary.csv")) >= len(envs) * len(methods) * len(params.grid.n_traj)


def study_stages(study, kind: str) -> set[str]:
    """The set-up study's stage names: `setup_<kind>` and `switch_<kind>` (kind = data | train | evaluate),
    and `test_switch_evaluate` (the test switches have no data or training of their own)."""
    groups = {"setup": (study.compared, study.compared_methods), "switch": (study.switches, study.switch_methods)}
    if kind == "evaluate":
        groups["test_switch"] = (study.test_switches, study.switch_methods)
    return {f"{group}_{kind}@{machine}-{env}-{setup}" + (f"-{method}" if kind != "data" else "")
            for group, (setups, methods) in groups.items() for machine in study.machines for env in study.envs
            for setup in setups for method in (methods if kind != "data" else [None])}


def test_setup_study_runs_on_both_machines_and_compares_them(repo: tuple[Path, str]) -> None:
    """Each machine's members ran under its CPU capability and operators, every cell of the study was
    evaluated in the test and a training environment, and the reports name the set-ups and machines."""
    root, _ = repo
    params = OmegaConf.load(root / "params.yaml")
    study = params.studies.setup
    for machine in study.machines:
        table = pd.read_csv(root / f"results/setups/{machine}/cartpole/released/eval/icil.csv")
        assert set(table.split) == {"test", "train"} and table.scaled_return.notna().all()
        operators = set(pd.read_csv(root / f"results/setups/{machine}/cartpole/released/train/icil.csv")
                        .run_operators)
        assert operators == {"torch"} if machine.endswith("-torch") else operators <= {"ours", "torch"}
    native = pd.read_csv(root / "results/setups/native/cartpole/released/eval/bc.csv").run_cpu_capability
    lowered = pd.read_csv(root / "results/setups/lower-torch/cartpole/released/eval/bc.csv").run_cpu_capability
    assert set(native) != set(lowered)
    claims = (root / "reports/claims.md").read_text()
    assert all(s in claims for s in ("| grid |", "| released |"))
    cross = (root / "reports/cross_machine.md").read_text()
    assert "`native` against `lower-torch`" in cross and "cells' intervals overlap" in cross
    # a test switch evaluates the base set-up's members: in the training environment, the same returns
    test_switch = pd.read_csv(root / "results/setups/native/cartpole/released_factor_test/eval/bc.csv")
    released = pd.read_csv(root / "results/setups/native/cartpole/released/eval/bc.csv")
    assert set(test_switch.split) == {"test", "train"}
    assert (test_switch[test_switch.split == "train"].scaled_return.to_numpy()
            == released[released.split == "train"].scaled_return.to_numpy()).all()
    cells = (1 * 2 + 1 * 1) * 2 * 2  # (set-ups x methods + test switches x switch methods) x splits x N_traj
    assert OmegaConf.load(root / "reports/cross_machine.json").cells == cells


def test_mlflow_store_has_parent_and_child_runs(repo: tuple[Path, str]) -> None:
    root, _ = repo
    client = MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")
    exp = client.get_experiment_by_name("icil/train")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if "mlflow.parentRunId" not in r.data.tags]
    children = [r for r in runs if "mlflow.parentRunId" in r.data.tags]
    grid = {f"train@{e}-{m}" for e in ("acrobot", "cartpole") for m in ("bc", "bc_irm", "icil")}
    assert grid <= {r.data.tags["dvc.stage"] for r in parents}
    assert any(r.data.tags["dvc.stage"].startswith("setup_train@") for r in parents)  # one script, several stages
    assert all(r.data.tags["mlflow.runName"] == r.data.tags["dvc.stage"] for r in parents)
    assert len([r for r in children if r.data.tags["dvc.stage"] in grid]) == 6 * 4
    child = next(r for r in children if r.data.tags["dvc.stage"] in grid)
    assert {"env", "method", "n_traj", "seed", "git.commit"} <= set(child.data.tags)
    curve = client.get_metric_history(child.info.run_id, "loss")
    assert len(curve) == 4 and sorted(m.step for m in curve) == [50, 100, 150, 200]
    assert client.get_experiment_by_name("icil/evaluate") is not None


def test_a_fresh_clone_can_ask_what_would_run(repo: tuple[Path, str], tmp_path: Path) -> None:
    """A clone holds dvc.lock and the small results but none of the large outputs: `dvc repro --dry
    --allow-missing` reports the committed results as up to date (plain `--dry` cannot hash the absent
    upstream outputs, treeverse/dvc#9818), `dvc status` and `python -m icil.repro_plan` name the stages a changed
    key would re-run, and a changed report key rebuilds the reports from `results/` alone, training nothing."""
    root, _ = repo
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "add", "dvc.lock", "metrics", "reports", "results"], root)
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "results"], root)
    clone = tmp_path / "clone"
    run(["git", "clone", "-q", str(root), str(clone)], tmp_path)
    assert "Data and pipelines are up to date" in dvc("repro", "--dry", "--allow-missing", *CONTROL, cwd=clone)
    params = clone / "params.yaml"
    params.write_text(params.read_text().replace("n_boot: 100", "n_boot: 50"))
    assert "modified:           report" in dvc("status", "report", cwd=clone)
    assert "modified:           report" in dvc("status", "cross_machine", cwd=clone)
    assert "params.yaml" not in dvc("status", "train@cartpole-bc", cwd=clone)  # only its outputs are absent
    plan = run([sys.executable, "-m", "icil.repro_plan", *CONTROL], clone).splitlines()
    assert plan[0] == "`dvc repro --allow-missing` would run 2 stage(s):"
    assert {line.split(":")[0].strip() for line in plan[1:3]} == set(CONTROL)
    rebuilt = dvc("repro", "--allow-missing", "report", "cross_machine", cwd=clone)
    assert ran_stages(rebuilt) == {"report", "cross_machine"}
    assert (clone / "reports/claims.md").read_text() != ""


def test_second_repro_does_nothing_and_one_key_reruns_only_what_depends_on_it(repo: tuple[Path, str]) -> None:
    root, _ = repo
    assert ran_stages(dvc("repro", *CONTROL, cwd=root)) == set()
    params = root / "params.yaml"
    p = OmegaConf.load(params)
    p.methods.bc_irm.irm.penalty_weight = 20.0  # one method's key: only its slices and the report re-run
    OmegaConf.save(p, params)
    changed = ran_stages(dvc("repro", *CONTROL, cwd=root, timeout=1800))
    assert changed == ({f"{stage}@{e}-bc_irm" for stage in ("train", "evaluate") for e in p.grid.envs}
                       | {"report"})
    diff = dvc("metrics", "diff", cwd=root)  # against the commit of the fresh-clone test
    assert "bc_irm.json" in diff and "metrics/cartpole/bc.json" not in diff
    # a runtime-only setting changes no result, so nothing re-runs
    params.write_text(params.read_text().replace("workers: 1", "workers: 2"))
    assert ran_stages(dvc("repro", *CONTROL, cwd=root)) == set()


def test_a_bad_key_stops_the_stage_and_loses_no_output(repo: tuple[Path, str]) -> None:
    """Every output is `persist: true` and written atomically: a stage stopped by a bad value in
    params.yaml leaves what it wrote before in place, and the whole-file check names a typo in a
    section no stage lists (`runtime`)."""
    root, _ = repo
    params = root / "params.yaml"
    good = params.read_text()
    outputs = [root / "runs/train/cartpole/bc/model.pt", root / "results/train/cartpole/bc.csv",
               root / "results/eval/cartpole/bc.csv"]
    before = {p: p.read_bytes() for p in outputs}
    try:
        params.write_text(good.replace("iterations: 200", "iterations: ten", 1))
        proc = subprocess.run([str(Path(sys.executable).parent / "dvc"), "repro", "train@cartpole-bc",
                               "evaluate@cartpole-bc"], cwd=root, env=stage_env(), capture_output=True, text=True)
        assert proc.returncode != 0 and "'train.iterations'" in proc.stdout + proc.stderr
        assert {p: p.read_bytes() for p in outputs} == before
        params.write_text(good.replace("torch_threads: 1", "torch_thread: 1", 1))
        check = subprocess.run([sys.executable, "-m", "icil.params", str(params)], capture_output=True, text=True)
        assert check.returncode != 0 and "runtime" in check.stderr and "torch_thread" in check.stderr
    finally:
        params.write_text(good)


def test_an_experiment_on_one_slice_shows_in_metrics_and_plots_diff(repo: tuple[Path, str], tmp_path: Path) -> None:
    """`dvc exp run -S` of one slice re-runs that slice only; `dvc metrics diff` shows its slice metrics
    change and `dvc plots diff` draws its curves and the figures' data for both revisions."""
    root, _ = repo
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "add", "-A"], root)
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "baseline", "--allow-empty"], root)
    ran = ran_stages(dvc("exp", "run", "-S", "methods.bc_irm.irm.penalty_weight=1000", "train@cartpole-bc_irm",
                         "evaluate@cartpole-bc_irm", cwd=root))
    assert ran == {"train@cartpole-bc_irm", "evaluate@cartpole-bc_irm"}
    metrics = dvc("metrics", "diff", cwd=root)
    assert "metrics/cartpole/bc_irm.json" in metrics and "test_return" in metrics
    page = tmp_path / "plots"
    dvc("plots", "diff", "-o", str(page), cwd=root)
    html = (page / "index.html").read_text()
    assert "results/curves/cartpole/bc_irm.csv" in html and "reports/plots/figure3.csv" in html
    assert "workspace" in html and "HEAD" in html


def test_queued_experiments_run_side_by_side(repo: tuple[Path, str]) -> None:
    """A sweep as README documents it: two values of one key queued with `dvc exp run --queue -S`,
    run by `dvc queue start --jobs 2`; each experiment re-runs its slice only, and their metrics differ."""
    root, _ = repo
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "add", "-A"], root)
    run(["git", "-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "sweep base", "--allow-empty"], root)
    for weight in (5, 500):
        dvc("exp", "run", "--queue", "-n", f"irm-{weight}", "-S", f"methods.bc_irm.irm.penalty_weight={weight}",
            "evaluate@cartpole-bc_irm", cwd=root)
    try:
        dvc("queue", "start", "--jobs", "2", cwd=root)
        deadline = time.monotonic() + 900
        while re.search(r"\b(Queued|Running)\b", dvc("queue", "status", cwd=root)):
            assert time.monotonic() < deadline, dvc("queue", "status", cwd=root)
            time.sleep(5)
    finally:
        dvc("queue", "stop", "--kill", cwd=root)
    status = dvc("queue", "status", cwd=root)
    assert len(re.findall(r"irm-(?:5|500)\s.*Success", status)) == 2, status
    shown = json.loads(dvc("exp", "show", "--json", cwd=root))
    metrics = {}
    for commit in shown:
        for exp in commit.get("experiments") or []:
            for rev in exp.get("revs", []):
                if rev.get("name") in ("irm-5", "irm-500"):
                    data = rev["data"]["metrics"]["metrics/cartpole/bc_irm.json"]["data"]
                    metrics[rev["name"]] = data["test_return"]
                    log = Path(exp["executor"]["local"]["log"]).read_text()
                    assert ran_stages(log) == {"train@cartpole-bc_irm", "evaluate@cartpole-bc_irm"}, log[-2000:]
    assert set(metrics) == {"irm-5", "irm-500"} and metrics["irm-5"] != metrics["irm-500"], metrics
