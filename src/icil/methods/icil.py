"""Invariant Causal Imitation Learning (appendix C, Algorithm 2), on the member axis.

Networks (by role, from the factory; the appendix's 2x64 ELU by default): causal encoder phi, one noise
encoder mu_e and one noise dynamics model g_eta_e per training environment (each family held as
one network with E copies per member, so the E environments' networks run as one), causal dynamics g_s,
decoder psi(next causal latent, next noise latent) -> next observation, environment classifier
c_s on phi, MINE statistics network T, and the policy pi on phi.

Every parameter group is updated by exactly the loss terms of Algorithm 2 (lines 16-28), see
:data:`ROUTES`: the representation terms reach phi, mu_e, g_s, g_eta_e and psi as listed, the
energy term reaches only pi, c_s learns from its own cross entropy on a detached phi, and T
ascends the MI bound on detached latents. The frozen energy model of the member's expert
observations (stage `ebm`) scores the predicted next observation under a straight-through
Gumbel-softmax action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from icil.config import NetworkConfig, TrainConfig, bounded
from icil.methods.base import Batch, Method, TaskSpec, networks_field, straight_through_gumbel
from icil.nn.optim import MemberAdam, adam

ROUTES: dict[str, tuple[str, ...]] = {
    "inv": ("phi",),
    "dyn": ("phi", "g_s", "psi", "mu", "g_eta"),
    "mi": ("phi", "mu"),
    "pi": ("phi", "policy"),
    "energy": ("policy",),
    "classifier": ("c_s",),
    "mine": ("mine",),
}
"""Which parameter groups each loss term updates (Algorithm 2, lines 16-28)."""


@dataclass
class ICILConfig:
    """ICIL's own knobs; the shared optimisation settings are in `train`."""

    rep_size: int = bounded(16, ge=1, doc="size of the causal and noise representations (released code: 16)")
    w_inv: float = bounded(1.0, ge=0.0)
    w_dyn: float = bounded(1.0, ge=0.0)
    w_mi: float = bounded(1.0, ge=0.0)
    w_pi: float = bounded(1.0, ge=0.0)
    w_energy: float = bounded(1.0, ge=0.0)
    gumbel_temperature: float = bounded(1.0, gt=0.0)
    mine_learning_rate: float = bounded(1e-4, gt=0.0, doc="T's Adam learning rate (released code: 1e-4)")
    released_code: bool = bounded(False, doc="released code: MI and energy terms without gradient, phi and pi stepped twice")
    networks: dict[str, NetworkConfig] = networks_field()


class ICIL(Method):
    """ICIL with M members; ``set_energy_model`` must be called before training."""

    name = "icil"
    needs_energy_model = True

    def __init__(self, task: TaskSpec, train: TrainConfig, config: ICILConfig, seeds: list[int]):
        super().__init__(task, train, config, seeds)
        obs, a, r, e = task.obs_shape, task.n_actions, config.rep_size, task.n_envs
        self.phi = self.network("phi", obs, (r,))
        self.mu = self.network("mu", obs, (r,), copies=e)  # mu_e is copy e: obs of environment e [M*E, b, ...] -> [M*E, b, R]
        self.g_eta = self.network("g_eta", (r + a,), (r,), copies=e)
        self.g_s = self.network("g_s", (r + a,), (r,))
        self.psi = self.network("psi", (2 * r,), obs)
        self.c_s = self.network("c_s", (r,), (e,))
        self.mine = self.network("mine", (2 * r,), (1,))
        self.policy = self.network("policy", (r,), (a,))
        object.__setattr__(self, "energy_model", None)  # frozen and external: not in the state dict
        groups = self.groups()
        # The two backward passes of compute_gradients: their parameters, fixed once built.
        self.first_pass = [p for k in ("phi", "g_s", "psi", "mu", "g_eta", "policy") for p in groups[k]]
        self.second_pass = groups["c_s"] + groups["mine"] + groups["policy"]

    def build_optimisers(self) -> list[MemberAdam]:
        groups, cfg, lr = self.groups(), self.config, self.train_cfg.learning_rate
        rep = [p for k in ("phi", "g_s", "psi", "mu", "g_eta") for p in groups[k]]
        if cfg.released_code:
            optimisers = [adam(rep + groups["policy"], lr), adam(groups["phi"] + groups["policy"], lr)]
        else:
            optimisers = [adam(rep + groups["policy"], lr)]
        return optimisers + [adam(groups["c_s"], lr), adam(groups["mine"], cfg.mine_learning_rate)]

    def groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameter groups by the names used in :data:`ROUTES`."""
        return {name: list(getattr(self, name).parameters())
                for name in ("phi", "g_s", "psi", "mu", "g_eta", "c_s", "mine", "policy")}

    def set_energy_model(self, energy: nn.Module) -> None:
        """The members' frozen expert energy models (x [M, B, D] -> [M, B])."""
        for p in energy.parameters():
            p.requires_grad_(False)
        object.__setattr__(self, "energy_model", energy)

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(self.phi(obs))

    def _permutation(self, n: int) -> torch.Tensor:
        return self.member_draws(torch.randperm, n)

    def _next_obs(self, s: torch.Tensor, eta: torch.Tensor, onehot: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """psi(g_s(s, a), g_eta_e(eta_e, a)): s, eta [M, E*b, R] (environment blocks), onehot [M, E*b, A].
        ``frozen``: the three networks' parameters as constants (the energy term, routed to pi only)."""
        m, n, _ = s.shape
        e = self.task.n_envs
        next_s = self.g_s(torch.cat([s, onehot], -1), frozen=frozen)
        next_eta = self.g_eta(torch.cat([eta, onehot], -1).reshape(m * e, n // e, -1), frozen=frozen).reshape(m, n, -1)
        return self.psi(torch.cat([next_s, next_eta], -1), frozen=frozen)

    def _mi(self, s: torch.Tensor, eta: torch.Tensor, perm: torch.Tensor) -> torch.Tensor:
        """MINE's Donsker-Varadhan bound per member: mean T(s, eta) - log mean exp T(s, eta[perm])."""
        shuffled = torch.gather(eta, 1, perm.unsqueeze(-1).expand_as(eta))
        pairs = torch.cat([torch.cat([s, eta], -1), torch.cat([s, shuffled], -1)], 1)  # one pass for both
        joint, marginal = self.mine(pairs).squeeze(-1).split(s.shape[1], 1)
        return joint.mean(1) - (torch.logsumexp(marginal, 1) - math.log(marginal.shape[1]))

    def loss_terms(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Every loss of one iteration, per member [M]: Algorithm 2's five terms, the environment
        classifier's cross entropy and MINE's bound (both from the same forward pass)."""
        if self.energy_model is None:
            raise RuntimeError("ICIL needs the energy model of the expert observations (stage `ebm`)")
        cfg = self.config
        m, e, b = batch.actions.shape
        obs, actions, next_obs = batch.flat()
        s = self.phi(obs)
        eta = self.mu(batch.obs.reshape(m * e, b, *batch.obs.shape[3:])).reshape(m, e * b, -1)  # [M, E*b, R]
        env_logits = self.c_s(s)
        log_probs = env_logits - env_logits.logsumexp(-1, keepdim=True)
        neg_entropy = (log_probs.exp() * log_probs).sum(-1).mean(1)
        env_ids = torch.arange(e, device=obs.device).repeat_interleave(b).expand(m, -1)
        classifier = -log_probs.gather(-1, env_ids.unsqueeze(-1)).squeeze(-1)  # its cross entropy
        onehot = F.one_hot(actions, self.task.n_actions).float()
        dyn = (self._next_obs(s, eta, onehot) - next_obs).pow(2).reshape(m, e * b, -1).sum(-1).mean(1)
        mi = self._mi(s, eta, self._permutation(e * b))
        logits = self.policy(s)
        ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none")
        with torch.set_grad_enabled(not cfg.released_code):
            sampled = straight_through_gumbel(logits, self.gumbel_noise(tuple(logits.shape[1:])), cfg.gumbel_temperature)
            energy = self.energy_model(self._next_obs(s, eta, sampled, frozen=True)).mean(1)
        return {"inv": neg_entropy, "dyn": dyn, "mi": mi, "pi": ce.reshape(m, -1).mean(1), "energy": energy,
                "classifier": classifier.mean(1)}

    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        metrics = self.compute_gradients(batch)
        for opt in self.optimisers():
            opt.step()
        return metrics

    def compute_gradients(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Set every parameter's ``.grad`` to the gradient of exactly its :data:`ROUTES` terms.

        Two backward passes serve all routes: (1) inv + dyn + mi + pi with respect to phi, mu,
        g_eta, g_s, psi and pi (each of these terms depends only on groups it is routed to);
        (2) classifier - mi + energy with respect to c_s, T and pi (c_s sees only the classifier,
        T only the MI bound, pi only the energy). The released-code variant keeps MI and energy
        out of the representation and policy gradients.
        """
        cfg = self.config
        terms = self.loss_terms(batch)
        mi_for_rep = terms["mi"].detach() if cfg.released_code else terms["mi"]
        representation = (cfg.w_inv * terms["inv"] + cfg.w_dyn * terms["dyn"] + cfg.w_mi * mi_for_rep
                          + cfg.w_pi * terms["pi"]).sum()
        adversaries = (terms["classifier"] - terms["mi"]).sum()
        if terms["energy"].requires_grad:
            adversaries = adversaries + cfg.w_energy * terms["energy"].sum()
        first, second = self.first_pass, self.second_pass
        grads_first = torch.autograd.grad(representation, first, retain_graph=True, allow_unused=True)
        grads_second = torch.autograd.grad(adversaries, second, allow_unused=True)
        for p in first + second:
            p.grad = None
        for p, g in [*zip(first, grads_first), *zip(second, grads_second)]:
            if g is not None:
                p.grad = g if p.grad is None else p.grad + g
        loss = sum(getattr(cfg, f"w_{k}") * terms[k] for k in ("inv", "dyn", "mi", "pi", "energy"))
        return {**{k: v.detach() for k, v in terms.items()}, "loss": loss.detach()}
