"""The energy model of the expert observations (appendix B, Algorithm 1), on the member axis.

Each member fits its own energy E(x) (a 2x64 ReLU MLP) to its own demonstrations by persistent
contrastive divergence: negatives start from a replay buffer (probability 1 - reinit) or from
U(-1, 1), take K Langevin steps ``x <- x - alpha * grad_x E(x) + omega``, omega ~ N(0, sigma^2),
are detached, and go back into the buffer. The loss is
``mean E(x+) - mean E(x-) + reg * (mean E(x+)^2 + mean E(x-)^2)``.

Observations are standardised with the member's own data statistics before the energy network
(``scaling: standardise``), so the U(-1, 1) starts cover the data's range; ``scaling: none`` is
the released code's raw-input model.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from icil.config import bounded
from icil.methods.base import adam
from icil.nn.batched import BatchedMLP, member_generators
from icil.seeding import derive_seed


@dataclass
class EBMConfig:
    """Algorithm 1's settings (control tasks by default; MIMIC has its own section)."""

    hidden: list[int] = bounded([64, 64])
    activation: str = bounded("relu", choices=("relu", "elu", "tanh"))
    iterations: int = bounded(1000, ge=1)
    batch_size: int = bounded(64, ge=1, doc="N: positives and negatives per iteration")
    learning_rate: float = bounded(1e-3, gt=0.0)
    langevin_steps: int = bounded(100, ge=1, doc="K")
    step_size: float = bounded(0.01, gt=0.0, doc="alpha")
    noise_std: float = bounded(0.01, ge=0.0, doc="sigma: standard deviation of the Langevin noise")
    buffer_size: int = bounded(10_000, ge=1)
    reinit_prob: float = bounded(0.05, ge=0.0, le=1.0, doc="probability a negative starts from U(-1, 1)")
    reg_weight: float = bounded(1.0, ge=0.0)
    grad_clip: float = bounded(0.1, ge=0.0, doc="per-member gradient-norm clip (released code: 0.1); 0 = off")
    scaling: str = bounded("standardise", choices=("standardise", "none"))
    released_langevin_ascent: bool = bounded(False, doc="released code: Langevin steps go *up* the energy")


class EnergyModel(torch.nn.Module):
    """M energy networks with each member's input standardisation.

    mean, std: [M, 1, D]; forward: x [M, B, D] -> energies [M, B].
    """

    def __init__(self, obs_dim: int, cfg: EBMConfig, seeds: list[int]):
        super().__init__()
        gens = member_generators([derive_seed(s, "energy-init") for s in seeds])
        self.net = BatchedMLP(obs_dim, 1, cfg.hidden, cfg.activation, gens)
        self.register_buffer("mean", torch.zeros(len(seeds), 1, obs_dim))
        self.register_buffer("std", torch.ones(len(seeds), 1, obs_dim))

    def scale(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def energy_scaled(self, z: torch.Tensor) -> torch.Tensor:
        """Energy of already standardised inputs z [M, B, D] -> [M, B]."""
        return self.net(z).squeeze(-1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.energy_scaled(self.scale(x))


def clip_grad_norm_per_member(params: list[torch.nn.Parameter], max_norm: float) -> torch.Tensor:
    """Scale each member's gradient (leading axis) to a global L2 norm <= max_norm; returns norms [M]."""
    grads = [p.grad for p in params if p.grad is not None]
    sq = sum(g.pow(2).reshape(g.shape[0], -1).sum(1) for g in grads)
    norms = sq.sqrt()
    factor = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(factor.reshape(-1, *([1] * (g.dim() - 1))))
    return norms


@dataclass
class EBMHistory:
    """Per-iteration means of the loss terms, each [iterations, M]."""

    loss: torch.Tensor
    energy_pos: torch.Tensor
    energy_neg: torch.Tensor


class PCDTrainer:
    """Persistent contrastive divergence for M members at once.

    data: float32 [M, Nmax, D] with counts [M] valid rows per member (its pooled demonstrations).
    """

    def __init__(self, data: torch.Tensor, counts: torch.Tensor, cfg: EBMConfig, seeds: list[int]):
        self.cfg = cfg
        self.data = data
        self.counts = counts
        m, _, d = data.shape
        self.model = EnergyModel(d, cfg, seeds)
        if cfg.scaling == "standardise":
            mask = (torch.arange(data.shape[1]).reshape(1, -1) < counts.reshape(-1, 1)).unsqueeze(-1)
            n = counts.reshape(-1, 1, 1).float()
            mean = (data * mask).sum(1, keepdim=True) / n
            var = (((data - mean) * mask) ** 2).sum(1, keepdim=True) / n
            self.model.mean.copy_(mean)
            self.model.std.copy_(var.sqrt().clamp(min=1e-3))
        self.gens = member_generators([derive_seed(s, "energy-pcd") for s in seeds])
        self.buffer = torch.stack([torch.rand(cfg.buffer_size, d, generator=g) * 2 - 1 for g in self.gens])
        self.opt = adam(self.model.parameters(), cfg.learning_rate)
        self.offsets = (torch.arange(m) * data.shape[1]).reshape(m, 1)

    def _draws(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per member: positive rows, buffer slots, reinit mask, fresh starts, Langevin noise."""
        cfg, d = self.cfg, self.data.shape[2]
        pos, slots, reinit, fresh, noise = [], [], [], [], []
        for g, count in zip(self.gens, self.counts.tolist()):
            pos.append((torch.rand(cfg.batch_size, generator=g) * count).long())
            slots.append(torch.randint(cfg.buffer_size, (cfg.batch_size,), generator=g))
            reinit.append(torch.rand(cfg.batch_size, 1, generator=g) < cfg.reinit_prob)
            fresh.append(torch.rand(cfg.batch_size, d, generator=g) * 2 - 1)
            noise.append(torch.randn(cfg.langevin_steps, cfg.batch_size, d, generator=g) * cfg.noise_std)
        return (torch.stack(pos), torch.stack(slots), torch.stack(reinit), torch.stack(fresh),
                torch.stack(noise, 1))

    def sample(self, start: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """K Langevin steps from start [M, N, D] (standardised space); noise [K, M, N, D]."""
        sign = 1.0 if self.cfg.released_langevin_ascent else -1.0
        x = start
        for k in range(self.cfg.langevin_steps):
            x = x.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.model.energy_scaled(x).sum(), x)
            x = x + sign * self.cfg.step_size * grad + noise[k]
        return x.detach()

    def step(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One PCD update of every member; returns (loss, mean E(x+), mean E(x-)), each [M]."""
        cfg = self.cfg
        pos_idx, slots, reinit, fresh, noise = self._draws()
        m = len(self.gens)
        rows = torch.arange(m).reshape(m, 1)
        start = torch.where(reinit, fresh, self.buffer[rows, slots])
        negatives = self.sample(start, noise)
        self.buffer[rows, slots] = negatives
        positives = self.model.scale(self.data.reshape(-1, self.data.shape[2])[(pos_idx + self.offsets).reshape(-1)]
                                     .reshape(m, cfg.batch_size, -1))
        e_pos = self.model.energy_scaled(positives)
        e_neg = self.model.energy_scaled(negatives)
        loss = (e_pos.mean(1) - e_neg.mean(1)
                + cfg.reg_weight * (e_pos.pow(2).mean(1) + e_neg.pow(2).mean(1)))
        self.opt.zero_grad(set_to_none=True)
        loss.sum().backward()
        if cfg.grad_clip > 0:
            clip_grad_norm_per_member(list(self.model.parameters()), cfg.grad_clip)
        self.opt.step()
        return loss.detach(), e_pos.detach().mean(1), e_neg.detach().mean(1)

    def train(self, progress=None) -> EBMHistory:
        rows = [self.step() for _ in (progress or range(self.cfg.iterations))]
        return EBMHistory(*(torch.stack([r[i] for r in rows]) for i in range(3)))
