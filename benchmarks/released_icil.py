"""A stand-in for the released code's ICIL update, to time it beside ours in one run.

The released implementation cannot be installed any more (TensorFlow 1.15, stable-baselines 2), so
this module re-states its training step in plain torch, one member per process, from the account of
its behaviour in ``shared/research/official_code.md`` (section 5): every network ``nn.Sequential`` of
3 linear layers with ELU (2 x 64 hidden), the energy model 2 x 64 ReLU; per iteration one batch of 64
``(o, a, o', e)``; the noise encoders and noise dynamics applied environment by environment into
clones of the causal latent; the MI and energy terms under ``no_grad``; ``rep_loss.backward`` then
``policy_loss.backward``, the representation and policy optimisers stepped, then the discriminator's
and MINE's own backward and step (MINE's moving average updated twice). Only its cost matters here:
it is not used for any result. Its unmodified original measured 159 member-iterations per second on
an Intel Xeon vCPU with one thread (``RELEASED_XEON_MEMBER_ITERATIONS_PER_S``).
"""

from __future__ import annotations

import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

WIDTH = 64
REP_SIZE = 16
BATCH = 64
MINE_EMA_RATE = 0.01
RELEASED_XEON_MEMBER_ITERATIONS_PER_S = 159.0
"""The unmodified released update: 6.3 s per 1000 iterations (Intel Xeon vCPU, 1 thread, obs 7, 2 actions)."""


def _mlp(inputs: int, outputs: int, activation: type[nn.Module] = nn.ELU) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inputs, WIDTH), activation(), nn.Linear(WIDTH, WIDTH), activation(),
                         nn.Linear(WIDTH, outputs))


class ReleasedStyleICIL:
    """One member's networks and optimisers, laid out as the released student holds them."""

    def __init__(self, obs_dim: int, n_actions: int, n_envs: int, seed: int, lr: float = 1e-3):
        torch.manual_seed(seed)
        r = REP_SIZE
        self.n_actions, self.n_envs = n_actions, n_envs
        self.phi = _mlp(obs_dim, r)
        self.noise_encoders = nn.ModuleList(_mlp(obs_dim, r) for _ in range(n_envs))
        self.causal_dynamics = _mlp(r + n_actions, r)
        self.noise_dynamics = nn.ModuleList(_mlp(r + n_actions, r) for _ in range(n_envs))
        self.decoder = _mlp(2 * r, obs_dim)
        self.policy = _mlp(r, n_actions)
        self.discriminator = _mlp(r, n_envs)
        self.mine = _mlp(2 * r, 1)
        self.energy = _mlp(obs_dim, 1, nn.ReLU)
        self.mine_ema = 1.0
        rep = [*self.phi.parameters(), *self.noise_encoders.parameters(), *self.causal_dynamics.parameters(),
               *self.noise_dynamics.parameters(), *self.decoder.parameters(), *self.policy.parameters()]
        self.rep_opt = torch.optim.Adam(rep, lr)
        self.policy_opt = torch.optim.Adam([*self.phi.parameters(), *self.policy.parameters()], lr)
        self.disc_opt = torch.optim.Adam(self.discriminator.parameters(), lr)
        self.mine_opt = torch.optim.Adam(self.mine.parameters(), 1e-4)

    def _noise(self, nets: nn.ModuleList, x: torch.Tensor, like: torch.Tensor, envs: torch.Tensor) -> torch.Tensor:
        """Each environment's rows through its own network, filled into a clone of ``like``."""
        out = like.clone()
        for e, net in enumerate(nets):
            rows = (envs == e).nonzero().squeeze(-1)
            if rows.numel() == 0:
                rows = torch.zeros(1, dtype=torch.long)
            out[rows] = net(x[rows])
        return out

    def _mi_terms(self, c: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        joint = self.mine(torch.cat([c, n], 1))
        marginal = self.mine(torch.cat([c, n[torch.randperm(len(n))]], 1))
        batch_mean = marginal.exp().mean().detach()
        self.mine_ema = (1 - MINE_EMA_RATE) * self.mine_ema + MINE_EMA_RATE * float(batch_mean)
        return joint.mean(), marginal.exp().mean() / self.mine_ema

    def update(self, obs: torch.Tensor, actions: torch.Tensor, next_obs: torch.Tensor, envs: torch.Tensor) -> None:
        """One iteration on a batch: obs, next_obs [B, D], actions, envs [B] (int64)."""
        onehot = F.one_hot(actions, self.n_actions).float()
        c = self.phi(obs)
        ce = F.cross_entropy(self.policy(c), actions)
        p = F.softmax(self.discriminator(c), -1)
        entropy_term = (p * p.log()).mean()
        n = self._noise(self.noise_encoders, obs, c, envs)
        next_n = self._noise(self.noise_dynamics, torch.cat([n, onehot], 1), c, envs)
        next_c = self.causal_dynamics(torch.cat([c, onehot], 1))
        pred = F.mse_loss(self.decoder(torch.cat([next_c, next_n], 1)), next_obs)
        with torch.no_grad():
            joint, marginal = self._mi_terms(c, n)
            mi = joint - marginal.log()
            sampled = F.gumbel_softmax(self.policy(c), tau=1.0, hard=True)
            next_c_e = self.causal_dynamics(torch.cat([c, sampled], 1))
            next_n_e = self._noise(self.noise_dynamics, torch.cat([n, sampled], 1), c, envs)
            energy = self.energy(self.decoder(torch.cat([next_c_e, next_n_e], 1))).mean()
        rep_loss = entropy_term + pred + mi
        policy_loss = ce + energy
        self.rep_opt.zero_grad()
        self.policy_opt.zero_grad()
        rep_loss.backward(retain_graph=True)
        policy_loss.backward()
        self.rep_opt.step()
        self.policy_opt.step()
        self.disc_opt.zero_grad()
        F.cross_entropy(self.discriminator(c.detach()), envs).backward()
        self.disc_opt.step()
        joint, marginal = self._mi_terms(c.detach(), n.detach())
        self.mine_opt.zero_grad()
        (-(joint - marginal)).backward()
        self.mine_opt.step()


def member_iterations_per_s(obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, envs: np.ndarray,
                            n_actions: int, iterations: int, seed: int = 0, warmup: int = 20) -> float:
    """Iterations per second of one member trained on batches of 64 drawn from the arrays (obs,
    next_obs [N, D]; actions, envs [N]), after ``warmup`` untimed iterations, in this process."""
    tensors = [torch.as_tensor(a) for a in (obs, actions, next_obs, envs)]
    tensors = [t.float() if t.is_floating_point() else t.long() for t in tensors]
    model = ReleasedStyleICIL(obs.shape[1], n_actions, int(envs.max()) + 1, seed)
    gen = torch.Generator().manual_seed(seed)

    def step() -> None:
        rows = torch.randint(len(tensors[0]), (BATCH,), generator=gen)
        model.update(*(t[rows] for t in tensors))

    for _ in range(warmup):
        step()
    start = time.perf_counter()
    for _ in range(iterations):
        step()
    return iterations / (time.perf_counter() - start)
