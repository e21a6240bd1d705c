"""Behaviour cloning: cross entropy of the policy network on the expert's actions (appendix E.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from icil.config import IRMConfig, TrainConfig
from icil.methods.base import Batch, RiskMethod, TaskSpec
from icil.nn import fused
from icil.nn.batched import BatchedMLP


@dataclass
class BCConfig:
    """BC has no knobs of its own: the policy network and optimiser are in `train`."""


class BC(RiskMethod):
    """R_e = mean cross entropy of pi(.|x) on environment e's expert actions."""

    name = "bc"
    uses_next_obs = False

    def __init__(self, task: TaskSpec, train: TrainConfig, config: Any, seeds: list[int],
                 irm: IRMConfig | None = None):
        super().__init__(task, train, config, seeds, irm)
        self.policy = BatchedMLP(task.obs_dim, task.n_actions, train.hidden, train.activation, self.generators)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)

    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None) -> torch.Tensor:
        m, e, b, d = batch.obs.shape
        logits = self.policy(batch.obs.reshape(m, e * b, d)).reshape(m, e, b, -1)
        flat, actions = logits.reshape(-1, logits.shape[-1]), batch.actions.reshape(-1)
        if logit_scale is None:
            ce = fused.cross_entropy(flat, actions)
        else:  # IRMv1 differentiates the risk twice: torch's op (see fused.cross_entropy)
            ce = F.cross_entropy((logits * logit_scale).reshape(flat.shape), actions, reduction="none")
        return ce.reshape(m, e, b).mean(-1)
