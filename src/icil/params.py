"""The whole params file, validated: every section against its schema (:mod:`icil.config`) and the
``methods`` entries against the method registry's schemas, then the cross-section checks.

This module sits above both the schema and the registry (which imports the schema), so neither
imports the other's caller.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from icil.config import (
    AtariExperimentConfig,
    ConfigError,
    DemosConfig,
    MAX_ROTATION_DEGREES,
    EBMConfig,
    EnvConfig,
    EvaluateConfig,
    ExpertsConfig,
    GridConfig,
    MimicConfig,
    ReportConfig,
    RuntimeConfig,
    SetupStudyConfig,
    SpuriousConfig,
    TEST_ENVIRONMENT_KEYS,
    StudiesConfig,
    TrackingConfig,
    TrainConfig,
    parse_section,
    read_params,
)
from icil.machine import parse_machine
from icil.methods.registry import method_schema

SECTIONS: dict[str, type] = {
    "grid": GridConfig,
    "spurious": SpuriousConfig,
    "experts": ExpertsConfig,
    "demos": DemosConfig,
    "train": TrainConfig,
    "ebm": EBMConfig,
    "ebm_mimic": EBMConfig,
    "mimic": MimicConfig,
    "mimic_train": TrainConfig,
    "evaluate": EvaluateConfig,
    "report": ReportConfig,
    "studies": StudiesConfig,
    "atari": AtariExperimentConfig,
    "runtime": RuntimeConfig,
    "tracking": TrackingConfig,
}
"""Top-level sections with a fixed schema; `envs` and `methods` are keyed by name."""

FREE_SECTIONS = ("envs", "methods")
VARIANT_KEY = "variant_of"
"""A methods entry with ``variant_of: <registered method>`` is that method with other settings
(an ablation): ``icil_no_inv: {<<: *icil, variant_of: icil, w_inv: 0.0}``."""


@dataclass(frozen=True)
class Params:
    """The validated params file. Sections a stage does not need are still validated."""

    grid: GridConfig
    envs: dict[str, EnvConfig]
    spurious: SpuriousConfig
    experts: ExpertsConfig
    demos: DemosConfig
    train: TrainConfig
    ebm: EBMConfig
    ebm_mimic: EBMConfig
    mimic: MimicConfig
    mimic_train: TrainConfig
    methods: dict[str, Any]
    evaluate: EvaluateConfig
    report: ReportConfig
    studies: StudiesConfig
    atari: AtariExperimentConfig
    runtime: RuntimeConfig
    tracking: TrackingConfig
    method_kinds: dict[str, str] = field(default_factory=dict)

    def env(self, name: str) -> EnvConfig:
        if name not in self.envs:
            raise ConfigError(f"params.yaml key 'envs.{name}': unknown environment (have {sorted(self.envs)})")
        return self.envs[name]

    def method_kind(self, name: str) -> str:
        """The registered method behind entry ``name`` (itself, or its ``variant_of``)."""
        self.method(name)
        return self.method_kinds.get(name, name)

    def method(self, name: str) -> Any:
        if name not in self.methods:
            raise ConfigError(f"params.yaml key 'methods.{name}': unknown method (have {sorted(self.methods)})")
        return self.methods[name]


def load_params(path: Path | str = "params.yaml", overrides: list[str] | None = None,
                setup: str | None = None, profile: str | None = None) -> Params:
    """Read and validate the whole params file (every section, so a typo anywhere stops early).
    ``setup`` names a set-up of the set-up study (``studies.setup.setups``): its overrides replace
    the matching keys of ``spurious``; ``profile`` names a profile of the Atari experiment
    (``atari.profiles``): its dotted keys override the file's, and ``overrides`` override both."""
    path = Path(path)
    data = read_params(path, overrides)
    params = _validated(data, setup)  # the file itself first, so that its own errors are not the profile's
    if profile is None:
        return params
    profiles = params.atari.profiles
    if profile not in profiles:
        raise ConfigError(f"params.yaml key 'atari.profiles.{profile}': unknown profile (have {sorted(profiles)})")
    changes = [f"{key}={json.dumps(value)}" for key, value in (profiles[profile] or {}).items()]
    try:
        return _validated(read_params(path, [*changes, *(overrides or [])]), setup)
    except ConfigError as err:
        raise ConfigError(f"params.yaml key 'atari.profiles.{profile}' (with its overrides): {err}") from None


def _validated(data: dict[str, Any], setup: str | None) -> Params:
    """The params of the plain containers ``data``, every section and cross-check validated."""
    setups = ((data.get("studies") or {}).get("setup") or {}).get("setups") or {}
    file_spurious = dict(data.get("spurious") or {})
    if setup is not None:
        if setup not in setups:
            raise ConfigError(f"params.yaml key 'studies.setup.setups.{setup}': unknown set-up (have {sorted(setups)})")
        data["spurious"] = {**(data.get("spurious") or {}), **(setups[setup] or {})}
    unknown = sorted(set(data) - set(SECTIONS) - set(FREE_SECTIONS))
    if unknown:
        raise ConfigError(f"params.yaml key '{unknown[0]}': unknown section "
                          f"(known: {sorted([*SECTIONS, *FREE_SECTIONS])})")
    parsed = {name: parse_section(data.get(name), schema, name) for name, schema in SECTIONS.items()}
    setup_spurious = {name: parse_section({**file_spurious, **(changes or {})}, SpuriousConfig,
                                          f"studies.setup.setups.{name}") for name, changes in setups.items()}
    envs = {k: parse_section(v, EnvConfig, f"envs.{k}") for k, v in (data.get("envs") or {}).items()}
    methods, kinds = {}, {}
    for name, raw in (data.get("methods") or {}).items():
        section = dict(raw or {})
        kinds[name] = str(section.pop(VARIANT_KEY, name))
        methods[name] = parse_section(section, method_schema(kinds[name], f"methods.{name}"), f"methods.{name}")
    params = Params(envs=envs, methods=methods, method_kinds=kinds, **parsed)
    _cross_check(params)
    _check_test_switches(params.studies.setup, setup_spurious)
    return params


def _cross_check(p: Params) -> None:
    for i, env in enumerate(p.grid.envs):
        if env not in p.envs:
            raise ConfigError(f"params.yaml key 'grid.envs[{i}]': {env!r} has no section under 'envs'")
        if env not in p.experts.agents:
            raise ConfigError(f"params.yaml key 'grid.envs[{i}]': {env!r} has no section under 'experts.agents'")
    for i, method in enumerate(p.grid.methods):
        if method not in p.methods:
            raise ConfigError(f"params.yaml key 'grid.methods[{i}]': {method!r} has no section under 'methods'")
    for key in ("ablation_methods", "noise_methods"):
        for i, method in enumerate(getattr(p.studies, key)):
            if method not in p.methods:
                raise ConfigError(f"params.yaml key 'studies.{key}[{i}]': {method!r} has no section under 'methods'")
    for i, env in enumerate(p.studies.ablation_envs):
        if env not in p.grid.envs:
            raise ConfigError(f"params.yaml key 'studies.ablation_envs[{i}]': {env!r} is not a task of grid.envs "
                              f"{list(p.grid.envs)} (its demonstrations and energy models come from the grid)")
    _check_atari(p)
    _check_setup_study(p)
    for i, n in enumerate(p.grid.n_traj):
        if n < 1:
            raise ConfigError(f"params.yaml key 'grid.n_traj[{i}]': must be >= 1, got {n}")
    need = p.grid.repetitions * max(p.grid.n_traj)
    if p.demos.trajectories_per_env < need:
        raise ConfigError(
            f"params.yaml key 'demos.trajectories_per_env': {p.demos.trajectories_per_env} is too few for "
            f"{p.grid.repetitions} disjoint repetitions of n_traj={max(p.grid.n_traj)} (need {need})")
    if len(p.spurious.train_factors) < 2:
        raise ConfigError("params.yaml key 'spurious.train_factors': need at least 2 training environments")
    n_envs = len(p.spurious.train_factors)
    if p.train.batch_size % n_envs:
        raise ConfigError(f"params.yaml key 'train.batch_size': {p.train.batch_size} is not divisible by "
                          f"the {n_envs} training environments")
    for i, method in enumerate(p.mimic.methods):
        if method not in p.methods:
            raise ConfigError(f"params.yaml key 'mimic.methods[{i}]': {method!r} has no section under 'methods'")
    envs = p.mimic.environments
    if len(envs.sizes) != 3 or min(envs.sizes) < 1:
        raise ConfigError(f"params.yaml key 'mimic.environments.sizes': need 3 sizes >= 1, got {envs.sizes}")
    if len(envs.train_p) != 2 or not all(0.0 <= q <= 1.0 for q in envs.train_p):
        raise ConfigError(f"params.yaml key 'mimic.environments.train_p': need 2 probabilities, got {envs.train_p}")
    if p.mimic_train.batch_size % 2:
        raise ConfigError(f"params.yaml key 'mimic_train.batch_size': {p.mimic_train.batch_size} is not divisible "
                          "by the 2 training environments")
    if p.spurious.test_factor_low > p.spurious.test_factor_high:
        raise ConfigError("params.yaml key 'spurious.test_factor_low': greater than test_factor_high")


def _check_setup_study(p: Params) -> None:
    study, key = p.studies.setup, "studies.setup"
    for i, env in enumerate(study.envs):
        if env not in p.envs or env not in p.experts.agents:
            raise ConfigError(f"params.yaml key '{key}.envs[{i}]': {env!r} needs sections under 'envs' and "
                              "'experts.agents'")
    for i, env in enumerate(study.compare_envs):
        if env not in study.envs:
            raise ConfigError(f"params.yaml key '{key}.compare_envs[{i}]': {env!r} is not a task of '{key}.envs' "
                              f"{study.envs}")
    for group in ("compared", "switches", "test_switches"):
        for i, name in enumerate(getattr(study, group)):
            if name not in study.setups:
                raise ConfigError(f"params.yaml key '{key}.{group}[{i}]': {name!r} is not a set-up of "
                                  f"'{key}.setups' (have {sorted(study.setups)})")
    groups = ("compared", "switches", "test_switches")
    for i, later in enumerate(groups):
        for earlier in groups[:i]:
            both = sorted(set(getattr(study, earlier)) & set(getattr(study, later)))
            if both:
                raise ConfigError(f"params.yaml key '{key}.{later}': {both[0]!r} is also in '{key}.{earlier}' "
                                  "(their outputs would collide)")
    for group in ("compared_methods", "switch_methods"):
        for i, method in enumerate(getattr(study, group)):
            if method not in p.methods:
                raise ConfigError(f"params.yaml key '{key}.{group}[{i}]': {method!r} has no section under 'methods'")
    for i, name in enumerate(study.machines):
        parse_machine(name, f"{key}.machines[{i}]")
    if study.machines and study.reference_machine not in study.machines:
        raise ConfigError(f"params.yaml key '{key}.reference_machine': {study.reference_machine!r} is not one of "
                          f"'{key}.machines' {study.machines}")


def _check_atari(p: Params) -> None:
    exp = p.atari
    for i, task in enumerate(exp.tasks):
        if task not in p.envs or p.envs[task].atari is None:
            raise ConfigError(f"params.yaml key 'atari.tasks[{i}]': {task!r} has no section with `atari` under 'envs'")
        if task not in p.experts.agents:
            raise ConfigError(f"params.yaml key 'atari.tasks[{i}]': {task!r} has no section under 'experts.agents'")
    for i, method in enumerate(exp.methods):
        if method not in p.methods:
            raise ConfigError(f"params.yaml key 'atari.methods[{i}]': {method!r} has no section under 'methods'")
    if exp.tasks and exp.profile not in exp.profiles:
        raise ConfigError(f"params.yaml key 'atari.profile': {exp.profile!r} is not one of atari.profiles "
                          f"({sorted(exp.profiles)})")
    if exp.tasks:
        _check_atari_games(p)
    for name, env in p.envs.items():
        if env.atari is None:
            continue
        key = f"envs.{name}.atari.train_angles"
        if len(env.atari.train_angles) < 2:
            raise ConfigError(f"params.yaml key '{key}': need at least 2 training environments")
        for i, angle in enumerate(env.atari.train_angles):
            if abs(angle) > MAX_ROTATION_DEGREES:
                raise ConfigError(f"params.yaml key '{key}[{i}]': {angle} is outside "
                                  f"[-{MAX_ROTATION_DEGREES}, {MAX_ROTATION_DEGREES}] degrees")


def _check_atari_games(p: Params) -> None:
    """ale-py is installed and has each Atari task's game (its ROMs ship with it), before any work."""
    import gymnasium

    from icil.envs.atari import require_ale

    try:
        require_ale()
    except RuntimeError as err:
        raise ConfigError(f"params.yaml key 'atari.tasks': {err}") from None
    for task in p.atari.tasks:
        gym_id = p.envs[task].gym_id
        if gym_id not in gymnasium.registry:
            raise ConfigError(f"params.yaml key 'envs.{task}.gym_id': {gym_id!r} is not a game of the installed "
                              "ale-py, whose ROMs ship with it (e.g. BeamRiderNoFrameskip-v4)")


def training_keys(spec: SpuriousConfig) -> dict[str, Any]:
    """The keys of ``spec`` that the demonstrations, energy models or training read."""
    return {k: v for k, v in asdict(spec).items() if k not in TEST_ENVIRONMENT_KEYS}


def _check_test_switches(study: SetupStudyConfig, spurious: dict[str, SpuriousConfig]) -> None:
    """Each test switch must train exactly as ``test_switch_base``: its members are that set-up's."""
    key = "studies.setup"
    if not study.test_switches:
        return
    base = study.test_switch_base
    if base not in study.compared:
        raise ConfigError(f"params.yaml key '{key}.test_switch_base': {base!r} is not one of '{key}.compared' "
                          f"{study.compared} (the test switches reuse its trained members)")
    missing = [m for m in study.switch_methods if m not in study.compared_methods]
    if missing:
        raise ConfigError(f"params.yaml key '{key}.switch_methods': {missing[0]!r} is not trained under "
                          f"'{key}.test_switch_base' {base!r} (not in '{key}.compared_methods')")
    base_training = training_keys(spurious[base])
    for i, name in enumerate(study.test_switches):
        changed = sorted(k for k, v in training_keys(spurious[name]).items() if base_training[k] != v)
        if changed:
            raise ConfigError(f"params.yaml key '{key}.test_switches[{i}]': {name!r} trains differently from "
                              f"{base!r} (spurious.{changed[0]}); only {list(TEST_ENVIRONMENT_KEYS)} may differ, "
                              f"else list it under '{key}.switches'")


def main(argv: list[str] | None = None) -> int:
    """``python -m icil.params [params.yaml]``: validate the whole file (every section, ``runtime`` and
    ``tracking`` included, and every Atari profile); exit 1 naming the first bad key."""
    import argparse
    import sys

    parser = argparse.ArgumentParser(description="Validate the whole params file.")
    parser.add_argument("path", nargs="?", default="params.yaml")
    args = parser.parse_args(argv)
    try:
        params = load_params(args.path)
        for profile in params.atari.profiles:
            load_params(args.path, profile=profile)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"{args.path}: valid")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
