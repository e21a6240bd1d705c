"""EDM: energy-based distribution matching (Jarrett, Bica, van der Schaar 2020; appendix E.2).

The policy network's logits f(s) define both the policy softmax(f(s)) and an energy over states,
E(s) = -logsumexp_a f(s)[a]. Negatives come from persistent SGLD run jointly with training: each
iteration draws starts from a per-member replay buffer (re-initialised from U(-1, 1) with
probability ``sgld_reinit``), takes ``sgld_steps`` steps ``s <- s + alpha grad_s logsumexp f(s)
+ sigma N(0, I)`` and writes the samples back; the samples carry no gradient into the policy.

The risk of environment e is the cross entropy on its expert actions plus the contrastive term
of the reference code on its states, L_rho + L_rho^2 with
L_rho = mean logsumexp f(s~) - mean logsumexp f(s), each environment against its own share of the
negatives (so that IRMv1 can take the whole risk per environment; docs/deviations.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from icil.config import IRMConfig, NetworkConfig, TrainConfig, bounded
from icil.methods.base import Batch, RiskMethod, TaskSpec, networks_field


@dataclass
class EDMConfig:
    """EDM's joint SGLD settings (appendix E.2, confirmed by the reference code)."""

    sgld_buffer_size: int = bounded(10000, ge=1, doc="kappa: persistent samples per member")
    sgld_steps: int = bounded(20, ge=1, doc="l: SGLD steps per training iteration")
    sgld_step_size: float = bounded(0.01, gt=0.0, doc="alpha")
    sgld_noise: float = bounded(0.01, ge=0.0, doc="sigma")
    sgld_reinit: float = bounded(0.05, ge=0.0, le=1.0, doc="delta: probability a start is redrawn from U(-1, 1)")
    negatives_per_env: int = bounded(32, ge=1, doc="SGLD samples per training environment and iteration")
    networks: dict[str, NetworkConfig] = networks_field()


class EDM(RiskMethod):
    """R_e = CE_e + L_rho_e + L_rho_e^2 (module doc); ``sgld_buffer`` [M, kappa, *obs_shape] holds the persistent
    samples (training state only: not saved with the weights)."""

    name = "edm"
    uses_next_obs = False

    def __init__(self, task: TaskSpec, train: TrainConfig, config: EDMConfig, seeds: list[int],
                 irm: IRMConfig | None = None):
        super().__init__(task, train, config, seeds, irm)
        self.policy = self.network("policy", task.obs_shape, (task.n_actions,))
        buffer = torch.stack([self._uniform((config.sgld_buffer_size, *task.obs_shape), g) for g in self.generators])
        self.register_buffer("sgld_buffer", buffer, persistent=False)

    @staticmethod
    def _uniform(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
        return torch.rand(shape, generator=generator) * 2.0 - 1.0

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)

    def sample_negatives(self) -> torch.Tensor:
        """One persistent-SGLD round for every member: returns detached samples [M, E*n, *obs_shape]
        (n = ``negatives_per_env``) and writes them back into each member's buffer."""
        cfg = self.config
        n, shape, kappa = cfg.negatives_per_env * self.task.n_envs, self.task.obs_shape, cfg.sgld_buffer_size
        index, reinit, fresh, noise = [], [], [], []
        for g in self.generators:
            index.append(torch.randint(0, kappa, (n,), generator=g))
            reinit.append(torch.rand(n, *[1] * len(shape), generator=g) < cfg.sgld_reinit)
            fresh.append(self._uniform((n, *shape), g))
            noise.append(torch.randn(cfg.sgld_steps, n, *shape, generator=g))
        device = self.device
        index_t = torch.stack(index).to(device)  # [M, n]
        flat_index = (index_t + kappa * torch.arange(self.n_members, device=device).unsqueeze(1)).reshape(-1)
        flat_buffer = self.sgld_buffer.view(-1, *shape)
        starts = flat_buffer.index_select(0, flat_index).reshape(self.n_members, n, *shape)
        x = torch.where(torch.stack(reinit).to(device), torch.stack(fresh).to(device), starts)
        steps = torch.stack(noise, 1).to(device) * cfg.sgld_noise  # [L, M, n, *obs_shape]
        for step in steps:
            x = x.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.policy(x, frozen=True).logsumexp(-1).sum(), x)
            x = x + cfg.sgld_step_size * grad + step
        x = x.detach()
        flat_buffer.index_copy_(0, flat_index, x.reshape(-1, *shape))
        return x

    def risk_draws(self, batch: Batch) -> torch.Tensor:
        """This iteration's SGLD samples [M, E*n, *obs_shape] (:meth:`sample_negatives`)."""
        return self.sample_negatives()

    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None, draws: torch.Tensor) -> torch.Tensor:
        """R_e with ``draws``, the SGLD samples of :meth:`risk_draws`."""
        m, e, b = batch.actions.shape
        shape = batch.obs.shape[3:]
        n = self.config.negatives_per_env
        both = torch.cat([batch.obs, draws.reshape(m, e, n, *shape)], 2).reshape(m, e * (b + n), *shape)
        f = self.policy(both).reshape(m, e, b + n, -1)
        if logit_scale is not None:
            f = f * logit_scale
        f_pos, f_neg = f[:, :, :b], f[:, :, b:]
        lse_pos = f_pos.logsumexp(-1)
        ce = lse_pos - f_pos.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)  # cross entropy, sharing the logsumexp
        rho = f_neg.logsumexp(-1).mean(-1) - lse_pos.mean(-1)  # [M, E]
        return ce.mean(-1) + rho + rho.pow(2)
