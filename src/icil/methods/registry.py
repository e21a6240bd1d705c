"""The registry mapping a method name in params.yaml to its class and config schema.

An ``<base>_irm`` entry is the base method trained with IRMv1; its params section holds the
base method's own knobs under ``<base>`` and the IRM knobs under ``irm``.
"""

from __future__ import annotations

import sys
from dataclasses import field, make_dataclass
from typing import Any

from icil.config import ConfigError, IRMConfig, TrainConfig
from icil.methods.base import Method, RiskMethod, TaskSpec
from icil.methods.bc import BC, BCConfig
from icil.methods.edm import EDM, EDMConfig
from icil.methods.icil import ICIL, ICILConfig
from icil.methods.rcal import RCAL, RCALConfig
from icil.methods.valuedice import ValueDICE, ValueDICEConfig

BASE_METHODS: dict[str, tuple[type[Method], type]] = {
    "bc": (BC, BCConfig),
    "rcal": (RCAL, RCALConfig),
    "edm": (EDM, EDMConfig),
    "valuedice": (ValueDICE, ValueDICEConfig),
    "icil": (ICIL, ICILConfig),
}
IRM_SUFFIX = "_irm"


def _irm_schema(base: str, base_schema: type, module: str = __name__) -> type:
    """``{<base>: <base config>, irm: IRMConfig}``, defined in ``module`` (this one for the built-in
    methods; a registered method's own, whose import registers it) so that it pickles to workers."""
    schema = make_dataclass(
        f"{base_schema.__name__}IRM",
        [(base, base_schema, field(default_factory=base_schema)),
         ("irm", IRMConfig, field(default_factory=IRMConfig))],
    )
    schema.__module__ = module
    setattr(sys.modules[module], schema.__name__, schema)
    return schema


IRM_SCHEMAS: dict[str, type] = {
    f"{name}{IRM_SUFFIX}": _irm_schema(name, schema)
    for name, (cls, schema) in BASE_METHODS.items() if issubclass(cls, RiskMethod)
}


def register(name: str, cls: type[Method], schema: type) -> None:
    """Add method ``name`` (class ``cls``, config dataclass ``schema``) to the registry, with its
    ``<name>_irm`` variant when it is a :class:`RiskMethod`: the same as its line in
    :data:`BASE_METHODS`, for a method defined outside this package (docs/extending.md)."""
    if name in BASE_METHODS or name in IRM_SCHEMAS:
        raise ValueError(f"method {name!r} is registered already")
    BASE_METHODS[name] = (cls, schema)
    if issubclass(cls, RiskMethod):
        IRM_SCHEMAS[f"{name}{IRM_SUFFIX}"] = _irm_schema(name, schema, schema.__module__)


def registered_methods() -> list[str]:
    """Every method name the registry can build."""
    return [*BASE_METHODS, *IRM_SCHEMAS]


def method_schema(name: str, key: str) -> type:
    """The config dataclass of method ``name``; ``key`` names it in error messages."""
    if name in BASE_METHODS:
        return BASE_METHODS[name][1]
    if name in IRM_SCHEMAS:
        return IRM_SCHEMAS[name]
    raise ConfigError(f"params.yaml key '{key}': unknown method {name!r} (registered: {registered_methods()})")


def build_method(name: str, config: Any, task: TaskSpec, train: TrainConfig, seeds: list[int]) -> Method:
    """An untrained method with one member per seed."""
    if name in BASE_METHODS:
        cls, _ = BASE_METHODS[name]
        return cls(task, train, config, seeds)
    if name in IRM_SCHEMAS:
        base = name[: -len(IRM_SUFFIX)]
        cls, _ = BASE_METHODS[base]
        return cls(task, train, getattr(config, base), seeds, irm=config.irm)
    raise ConfigError(f"params.yaml key 'methods.{name}': unknown method {name!r}")
