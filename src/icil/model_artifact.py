"""The model a train run logs to MLflow (artifact folder ``model/``): the stage's checkpoint
``model.pt`` and ``model.json``, what rebuilding it needs (the registered method, its settings and
the training settings), so that a downloaded artifact loads back into a policy that acts::

    path = mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path="model")
    method = load_model(Path(path))
    actions = method.policy_logits(obs).argmax(-1)   # obs [M, B, *obs_shape] -> [M, B]
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from icil.config import TrainConfig, parse_section
from icil.methods.base import Method
from icil.methods.registry import method_schema
from icil.training import load_checkpoint, load_method

CHECKPOINT = "model.pt"
CONFIG = "model.json"


def model_config(kind: str, method_config: Any, train: TrainConfig) -> dict[str, Any]:
    """``model.json``'s contents: the registered method, its settings, the training settings."""
    return {"method_kind": kind, "method_config": dataclasses.asdict(method_config),
            "train": dataclasses.asdict(train)}


def load_model(folder: Path) -> Method:
    """The trained members of a logged model folder (``model.pt`` and ``model.json``), in eval mode."""
    config = json.loads((folder / CONFIG).read_text())
    kind = config["method_kind"]
    ckpt = load_checkpoint(folder / CHECKPOINT)
    settings = parse_section(config["method_config"], method_schema(kind, f"{folder / CONFIG}: method_config"),
                             f"methods.{ckpt.method}")
    train = parse_section(config["train"], TrainConfig, "train")
    return load_method(kind, settings, ckpt.task, train, ckpt.members, ckpt.state_dict)
