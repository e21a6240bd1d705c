"""Behaviour cloning: cross entropy of the policy network on the expert's actions (appendix E.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from icil.config import IRMConfig, NetworkConfig, TrainConfig
from icil.methods.base import Batch, RiskMethod, TaskSpec, networks_field


@dataclass
class BCConfig:
    """BC's networks (role ``policy``); the optimiser is in `train`."""

    networks: dict[str, NetworkConfig] = networks_field()


class BC(RiskMethod):
    """R_e = mean cross entropy of pi(.|x) on environment e's expert actions."""

    name = "bc"
    uses_next_obs = False

    def __init__(self, task: TaskSpec, train: TrainConfig, config: Any, seeds: list[int],
                 irm: IRMConfig | None = None):
        super().__init__(task, train, config, seeds, irm)
        self.policy = self.network("policy", task.obs_shape, (task.n_actions,))

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)

    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None, draws: None) -> torch.Tensor:
        m, e, b = batch.actions.shape
        obs, actions, _ = batch.flat()
        logits = self.policy(obs).reshape(m, e, b, -1)
        if logit_scale is not None:
            logits = logits * logit_scale
        ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none")
        return ce.reshape(m, e, b).mean(-1)
