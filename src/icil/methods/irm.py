"""IRMv1 (Arjovsky et al. 2019; ICIL appendix D) over any method's per-environment risk.

For each member and training environment, the risk R_e(w) is evaluated with a dummy scale
w = 1.0 on the predictor's output, and the penalty is the squared gradient (dR_e/dw)^2 at w = 1.
The objective is ``sum_e R_e + lambda * sum_e P_e``, with lambda = ``anneal_weight`` for the first
``anneal_iters`` iterations and ``penalty_weight`` after, optionally divided by lambda once it is
above 1 (as in the IRM authors' code) so the risk's gradient keeps a comparable size.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from icil.config import IRMConfig


def penalty_weight(cfg: IRMConfig, iteration: int) -> float:
    """lambda at ``iteration`` (0-based)."""
    return cfg.anneal_weight if iteration < cfg.anneal_iters else cfg.penalty_weight


def irmv1_objective(risk_fn: Callable[[torch.Tensor], torch.Tensor], cfg: IRMConfig, iteration: int,
                    n_members: int, n_envs: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """IRMv1 loss per member.

    risk_fn: dummy scale w [M, E, 1, 1] -> risks [M, E] (risk[m, e] depends on w[m, e] only).
    Returns (loss [M], risks [M, E], penalty [M, E]).
    """
    scale = torch.ones(n_members, n_envs, 1, 1, requires_grad=True)
    risks = risk_fn(scale)
    (grad,) = torch.autograd.grad(risks.sum(), scale, create_graph=True)
    penalty = grad.reshape(n_members, n_envs).pow(2)
    weight = penalty_weight(cfg, iteration)
    loss = risks.sum(1) + weight * penalty.sum(1)
    if cfg.rescale and weight > 1.0:
        loss = loss / weight
    return loss, risks, penalty
