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
"""Which parameter groups each loss term updates (Algorithm 2, lines 16-28). :meth:`ICIL.loss_terms`
builds each term's graph from this table: a network off a term's route runs frozen in it, a latent
from a group off the route enters detached."""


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

    def _next_obs(self, s: torch.Tensor, eta: torch.Tensor, onehot: torch.Tensor, term: str) -> torch.Tensor:
        """psi(g_s(s, a), g_eta_e(eta_e, a)) in loss term ``term``: s, eta [M, E*b, R] (environment blocks),
        onehot [M, E*b, A]; each network frozen where the term's route leaves it out."""
        m, n, _ = s.shape
        e = self.task.n_envs
        next_s = self.g_s(torch.cat([s, onehot], -1), frozen=self._frozen(term, "g_s"))
        next_eta = self.g_eta(torch.cat([eta, onehot], -1).reshape(m * e, n // e, -1),
                              frozen=self._frozen(term, "g_eta")).reshape(m, n, -1)
        return self.psi(torch.cat([next_s, next_eta], -1), frozen=self._frozen(term, "psi"))

    def _mi(self, s: torch.Tensor, eta: torch.Tensor, perm: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """MINE's Donsker-Varadhan bound per member: mean T(s, eta) - log mean exp T(s, eta[perm])."""
        shuffled = torch.gather(eta, 1, perm.unsqueeze(-1).expand_as(eta))
        pairs = torch.cat([torch.cat([s, eta], -1), torch.cat([s, shuffled], -1)], 1)  # one pass for both
        joint, marginal = self.mine(pairs, frozen=frozen).squeeze(-1).split(s.shape[1], 1)
        return joint.mean(1) - (torch.logsumexp(marginal, 1) - math.log(marginal.shape[1]))

    def _latent(self, term: str, group: str, value: torch.Tensor) -> torch.Tensor:
        """``value`` (phi's s or mu's eta) as the input of ``term``: live if :data:`ROUTES` sends the term
        to the group that produced it, else detached."""
        return value if group in ROUTES[term] else value.detach()

    def _frozen(self, term: str, net: str) -> bool:
        """Whether network ``net`` runs with constant parameters in ``term`` (not on its route)."""
        return net not in ROUTES[term]

    def loss_terms(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Every loss of one iteration, per member [M]: Algorithm 2's five terms, the environment
        classifier's cross entropy and MINE's bound, each computed so that its gradient reaches exactly
        the parameter groups :data:`ROUTES` gives it (inputs from groups off the route detached,
        networks off the route frozen). MINE's bound is one forward pass for two routes: T ascends it
        ("mine") and phi and mu descend it weighted by ``w_mi`` ("mi"), through a gradient scale on T's inputs."""
        if self.energy_model is None:
            raise RuntimeError("ICIL needs the energy model of the expert observations (stage `ebm`)")
        cfg = self.config
        m, e, b = batch.actions.shape
        obs, actions, next_obs = batch.flat()
        s = self.phi(obs)
        eta = self.mu(batch.obs.reshape(m * e, b, *batch.obs.shape[3:])).reshape(m, e * b, -1)  # [M, E*b, R]
        env_ids = torch.arange(e, device=obs.device).repeat_interleave(b).expand(m, -1)

        def env_log_probs(term: str) -> torch.Tensor:
            env_logits = self.c_s(self._latent(term, "phi", s), frozen=self._frozen(term, "c_s"))
            return env_logits - env_logits.logsumexp(-1, keepdim=True)

        log_probs = env_log_probs("inv")
        neg_entropy = (log_probs.exp() * log_probs).sum(-1).mean(1)
        classifier = -env_log_probs("classifier").gather(-1, env_ids.unsqueeze(-1)).squeeze(-1)  # its cross entropy
        onehot = F.one_hot(actions, self.task.n_actions).float()
        dyn = (self._next_obs(self._latent("dyn", "phi", s), self._latent("dyn", "mu", eta), onehot, "dyn")
               - next_obs).pow(2).reshape(m, e * b, -1).sum(-1).mean(1)
        rep_scale = 0.0 if cfg.released_code else -cfg.w_mi  # the "mine" term is -mi: phi and mu get +w_mi * dmi
        mi = self._mi(self._mi_input("phi", s, rep_scale), self._mi_input("mu", eta, rep_scale),
                      self._permutation(e * b), frozen=self._frozen("mine", "mine"))
        logits = self.policy(self._latent("pi", "phi", s), frozen=self._frozen("pi", "policy"))
        ce = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none")
        gumbel = self.gumbel_noise(tuple(logits.shape[1:]))
        with torch.set_grad_enabled(not cfg.released_code):
            energy_logits = self.policy(self._latent("energy", "phi", s), frozen=self._frozen("energy", "policy"))
            sampled = straight_through_gumbel(energy_logits, gumbel, cfg.gumbel_temperature)
            predicted = self._next_obs(self._latent("energy", "phi", s), self._latent("energy", "mu", eta), sampled,
                                       "energy")
            energy = self.energy_model(predicted).mean(1)
        return {"inv": neg_entropy, "dyn": dyn, "mi": mi, "pi": ce.reshape(m, -1).mean(1), "energy": energy,
                "classifier": classifier.mean(1)}

    def _mi_input(self, group: str, value: torch.Tensor, scale: float) -> torch.Tensor:
        """s or eta as MINE's input: the "mi" term's gradient (``scale`` times T's) reaches the group if
        :data:`ROUTES` sends "mi" to it."""
        if group not in ROUTES["mi"] or scale == 0.0:
            return value.detach()
        return scale_gradient(value, scale)

    @torch.inference_mode()
    def diagnostics(self, batch: Batch) -> dict[str, torch.Tensor]:
        """What the energy term can teach, per member [M], on its own demonstrations: for every action a,
        the energy of the next observation predicted under a (psi(g_s(s, a), g_eta(eta, a))).
        ``energy_prefers_expert``: how often the lowest-energy action is the expert's; ``energy_action_gap``:
        the mean spread (max - min over actions) of those energies, and ``energy_spread``: their standard
        deviation over the samples, for scale (a gap far below it: the energy barely tells actions apart)."""
        m, e, b = batch.actions.shape
        obs, actions, _ = batch.flat()
        s = self.phi(obs)
        eta = self.mu(batch.obs.reshape(m * e, b, *batch.obs.shape[3:])).reshape(m, e * b, -1)
        energies = []
        for a in range(self.task.n_actions):
            onehot = F.one_hot(torch.full_like(actions, a), self.task.n_actions).float()
            energies.append(self.energy_model(self._next_obs(s, eta, onehot, "energy")))
        by_action = torch.stack(energies, -1)  # [M, E*b, A]
        return {"energy_prefers_expert": (by_action.argmin(-1) == actions).float().mean(1),
                "energy_action_gap": (by_action.amax(-1) - by_action.amin(-1)).mean(1),
                "energy_spread": by_action.reshape(m, -1).std(1)}

    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        metrics = self.compute_gradients(batch)
        for opt in self.optimisers():
            opt.step()
        return metrics

    def compute_gradients(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Set every parameter's ``.grad`` to the gradient of exactly its :data:`ROUTES` terms, in one
        backward pass of ``w_inv inv + w_dyn dyn + w_pi pi + w_energy energy + classifier - mi`` (the
        routes are in the forward graph, :meth:`loss_terms`). The released-code variant keeps MI and
        energy out of the representation and policy gradients."""
        cfg = self.config
        terms = self.loss_terms(batch)
        total = (cfg.w_inv * terms["inv"] + cfg.w_dyn * terms["dyn"] + cfg.w_pi * terms["pi"]
                 + terms["classifier"] - terms["mi"])
        if terms["energy"].requires_grad:
            total = total + cfg.w_energy * terms["energy"]
        for p in self.parameters():
            p.grad = None
        total.sum().backward()
        loss = sum(getattr(cfg, f"w_{k}") * terms[k] for k in ("inv", "dyn", "mi", "pi", "energy"))
        return {**{k: v.detach() for k, v in terms.items()}, "loss": loss.detach()}


class _ScaleGradient(torch.autograd.Function):
    """Identity forward; the backward multiplies the gradient by ``scale``."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, scale: float) -> torch.Tensor:
        ctx.scale = scale
        return x.view_as(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return grad * ctx.scale, None


def scale_gradient(x: torch.Tensor, scale: float) -> torch.Tensor:
    """``x`` whose gradient is multiplied by ``scale`` on the way back."""
    return _ScaleGradient.apply(x, scale)
