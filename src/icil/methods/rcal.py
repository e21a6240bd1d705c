"""RCAL: reward-regularised classification for apprenticeship learning (Piot et al. 2014; appendix E.2).

The policy network's logits are Q-values Q(s, .). The risk of environment e is the cross entropy
of softmax(Q(s, .)) on the expert's actions plus a sparsity (L1) penalty on the rewards the
Q-values imply, r(s, a) = Q(s, a) - gamma * max_a' Q(s', a'), weighted by ``sparsity_weight``
(0.01 in the appendix). With ``sparsity_weight = 0`` RCAL is BC.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from icil.config import NetworkConfig, bounded
from icil.methods.base import Batch, networks_field
from icil.methods.bc import BC


@dataclass
class RCALConfig:
    """RCAL's own knobs; the policy network and optimiser are in `train`."""

    sparsity_weight: float = bounded(0.01, ge=0.0, doc="coefficient of the L1 penalty on the implied rewards")
    discount: float = bounded(0.99, ge=0.0, le=1.0, doc="gamma of the implied rewards")
    networks: dict[str, NetworkConfig] = networks_field()


class RCAL(BC):
    """R_e = mean CE(Q(s, .), a) + sparsity_weight * mean |Q(s, a) - gamma max_a' Q(s', a')| on environment e;
    BC's policy network holds the Q-values."""

    name = "rcal"
    uses_next_obs = True

    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None, draws: None) -> torch.Tensor:
        m, e, b = batch.actions.shape
        both = torch.cat([batch.obs, batch.next_obs], 2).reshape(m, 2 * e * b, *batch.obs.shape[3:])
        q_both = self.policy(both).reshape(m, e, 2 * b, -1)
        if logit_scale is not None:
            q_both = q_both * logit_scale
        q, q_next = q_both[:, :, :b], q_both[:, :, b:]
        q_taken = q.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
        ce = q.logsumexp(-1) - q_taken  # cross entropy, sharing the gather
        implied_reward = q_taken - self.config.discount * q_next.amax(-1)
        return ce.mean(-1) + self.config.sparsity_weight * implied_reward.abs().mean(-1)
