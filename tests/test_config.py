"""params.yaml validation: a bad key, type or value stops with a message naming the key."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import yaml
from conftest import REPO

from icil.config import ConfigError, EnvConfig
from icil.params import SECTIONS, VARIANT_KEY, load_params, method_schema


def write_params(tmp_path: Path, edit) -> Path:
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    edit(data)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_repository_params_are_valid() -> None:
    params = load_params(REPO / "params.yaml")
    assert params.train.iterations == 10_000 and params.train.batch_size == 64
    assert set(params.grid.methods) <= set(params.methods)


def _unspelled(schema, raw, prefix: str) -> list[str]:
    """The keys of dataclass ``schema`` that ``raw`` (a params section) leaves to the schema's default,
    nested sections included; a field whose default is empty (None, {}, []) is an optional override."""
    hints = typing.get_type_hints(schema)
    missing = []
    for f in dataclasses.fields(schema):
        key = f"{prefix}.{f.name}"
        if isinstance(raw, dict) and f.name in raw:
            if dataclasses.is_dataclass(hints[f.name]):
                missing += _unspelled(hints[f.name], raw[f.name], key)
            continue
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if default not in (None, {}, []):
            missing.append(key)
    return missing


def test_params_file_spells_every_setting() -> None:
    """Every setting a stage reads is written in params.yaml, none left to the schema's defaults: DVC
    hashes the file's values, so a default changed in src/icil/config.py would change results unseen."""
    data = yaml.safe_load((REPO / "params.yaml").read_text())
    missing = [key for name, schema in SECTIONS.items() for key in _unspelled(schema, data.get(name), name)]
    for name, raw in data["methods"].items():
        section = dict(raw or {})
        missing += _unspelled(method_schema(section.pop(VARIANT_KEY, name), name), section, f"methods.{name}")
    for name, raw in data["envs"].items():
        missing += _unspelled(EnvConfig, raw, f"envs.{name}")
    assert missing == []


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["train"].update(batch_sise=32), "train.batch_sise"),
    (lambda d: d["train"].update(batch_size="many"), "train.batch_size"),
    (lambda d: d["train"].update(learning_rate=-1.0), "train.learning_rate"),
    (lambda d: d["train"]["network"].update(activation="gelu"), "train.network.activation"),
    (lambda d: d["methods"]["bc_irm"]["irm"].update(penalty_weight=-3), "methods.bc_irm.irm.penalty_weight"),
    (lambda d: d["methods"]["bc_irm"]["irm"].update(lambda_=3), "methods.bc_irm.irm.lambda_"),
    (lambda d: d["experts"]["agents"]["cartpole"].update(algo="sac"), "experts.agents.cartpole.algo"),
    (lambda d: d["grid"].update(methods=["bc", "gail"]), "grid.methods[1]"),
    (lambda d: d["grid"].update(repetitions=0), "grid.repetitions"),
    (lambda d: d.update(trian={}), "trian"),
    (lambda d: d["demos"].update(trajectories_per_env=50), "demos.trajectories_per_env"),
    (lambda d: d["evaluate"].update(test_episodes=0), "evaluate.test_episodes"),
    (lambda d: d["spurious"].update(n_noise=-1), "spurious.n_noise"),
    (lambda d: d["train"].update(learning_rate=float("inf")), "train.learning_rate"),
    (lambda d: d["spurious"].update(train_factors=[1.0, float("nan")]), "spurious.train_factors[1]"),
    (lambda d: d["experts"]["agents"]["cartpole"]["hyperparams"].update(learning_rate=float("nan")),
     "experts.agents.cartpole.hyperparams.learning_rate"),
    (lambda d: d["runtime"].update(operators="fast"), "runtime.operators"),
    (lambda d: d["runtime"].update(device="tpu"), "runtime.device"),
    (lambda d: d["studies"]["setup"]["setups"]["released"].update(state_nosie_std=0.1),
     "studies.setup.setups.released.state_nosie_std"),
    (lambda d: d["studies"]["setup"]["setups"]["released"].update(next_state_horizon=0),
     "studies.setup.setups.released.next_state_horizon"),
    (lambda d: d["studies"]["setup"].update(compared=["paper", "relesed"]), "studies.setup.compared[1]"),
    (lambda d: d["studies"]["setup"].update(switch_methods=["bc", "gail"]), "studies.setup.switch_methods[1]"),
    (lambda d: d["studies"]["setup"].update(switches=["paper"]), "studies.setup.switches"),
    (lambda d: d["studies"]["setup"].update(test_switches=["env_index"], switches=["state_noise"]),
     "studies.setup.test_switches[0]"),  # the index feature changes the training data
    (lambda d: d["studies"]["setup"].update(test_switches=["orthogonal_test", "paper"]), "studies.setup.test_switches"),
    (lambda d: d["studies"]["setup"].update(test_switches=["orthogonal_tset"]), "studies.setup.test_switches[0]"),
    (lambda d: d["studies"]["setup"].update(test_switch_base="env_index"), "studies.setup.test_switch_base"),
    (lambda d: d["studies"]["setup"].update(switch_methods=["bc", "edm"]), "studies.setup.switch_methods"),
    (lambda d: d["studies"]["setup"].update(machines=["native", "avx1-torch"]), "studies.setup.machines[1]"),
    (lambda d: d["studies"]["setup"].update(reference_machine="laptop"), "studies.setup.reference_machine"),
    (lambda d: d["studies"]["setup"].update(envs=["cartpole"], compare_envs=["cartpole", "acrobot"]),
     "studies.setup.compare_envs[1]"),
    (lambda d: d["studies"].update(ablation_envs=["cartpole", "pendulum"]), "studies.ablation_envs[1]"),
])
def test_bad_params_name_the_key(tmp_path: Path, edit, key: str) -> None:
    path = write_params(tmp_path, edit)
    with pytest.raises(ConfigError) as err:
        load_params(path)
    assert f"'{key}'" in str(err.value)


def test_method_sections_are_typed(tmp_path: Path) -> None:
    path = write_params(tmp_path, lambda d: d["methods"].update(unknown_method={}))
    with pytest.raises(ConfigError, match="methods.unknown_method"):
        load_params(path)


def test_stage_stops_before_any_work_and_names_the_key(tmp_path: Path) -> None:
    path = write_params(tmp_path, lambda d: d["train"].update(iterations="ten"))
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(REPO / "stages" / "train.py"), "--env", "cartpole", "--method", "bc",
                           "--demos", str(tmp_path / "missing.npz"), "--ebm", str(tmp_path / "ebm"),
                           "--out", str(out), "--summary", str(tmp_path / "s.csv"), "--curves", str(tmp_path / "c.csv"),
                           "--params", str(path)],
                          capture_output=True, text=True, cwd=tmp_path)
    assert proc.returncode != 0
    assert "'train.iterations'" in proc.stderr
    assert not out.exists() and not (tmp_path / "s.csv").exists()


def test_an_atari_profile_overrides_the_sections_it_names() -> None:
    reduced = load_params(REPO / "params.yaml", ["atari.tasks=[beamrider]"], profile="reduced")
    assert reduced.grid.repetitions == 2 and reduced.train.iterations == 500
    assert reduced.envs["beamrider"].atari.max_episode_steps == 10000
    assert load_params(REPO / "params.yaml").train.iterations == 10_000  # no profile: the file's own values
    override = load_params(REPO / "params.yaml", ["train.iterations=7"], profile="reduced")
    assert override.train.iterations == 7  # --set beats the profile


def test_the_paper_profile_is_the_papers_budget_on_a_gpu() -> None:
    """BeamRider's `paper` profile: appendix E.2's 50 members, 10,000 iterations and 300 games, on CUDA;
    without a GPU its device stops the stage naming the key."""
    import torch

    from icil.nn.device import resolve_device

    paper = load_params(REPO / "params.yaml", ["atari.tasks=[beamrider]"], profile="paper")
    assert len(paper.grid.n_traj) * paper.grid.repetitions == 50
    assert (paper.train.iterations, paper.evaluate.test_episodes, paper.runtime.device) == (10_000, 300, "cuda")
    assert paper.envs["beamrider"].atari.max_episode_steps == 27_000
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match=re.escape("'runtime.device'")):
            resolve_device(paper.runtime.device)


@pytest.mark.parametrize("edit, profile, key", [
    (lambda d: None, "nonexistent", "atari.profiles.nonexistent"),
    (lambda d: d["atari"]["profiles"]["reduced"].update({"train.iterationz": 3}), "reduced", "atari.profiles.reduced"),
    (lambda d: d["atari"].update(tasks=["cartpole"]), None, "atari.tasks[0]"),
    (lambda d: d["atari"].update(tasks=["beamrider"], methods=["nope"]), None, "atari.methods[0]"),
    (lambda d: d["atari"].update(tasks=["beamrider"], profile="gpu"), None, "atari.profile"),
    (lambda d: d["atari"].update(tasks=["beamrider"]) or d["envs"]["beamrider"].update(gym_id="BeamRidrNoFrameskip-v4"),
     None, "envs.beamrider.gym_id"),
])
def test_a_bad_atari_experiment_names_the_key(tmp_path: Path, edit, profile: str | None, key: str) -> None:
    path = write_params(tmp_path, edit)
    with pytest.raises(ConfigError, match=re.escape(f"'{key}'")):
        load_params(path, profile=profile)


def test_the_checker_command_accepts_the_repositorys_params() -> None:
    """`python -m icil.params` (the README's whole-file check) runs every check as a fresh process would."""
    proc = subprocess.run([sys.executable, "-m", "icil.params", str(REPO / "params.yaml")], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    assert "valid" in proc.stdout
