"""ValueDICE (Kostrikov et al. 2020; appendix E.2), strictly offline, for discrete actions.

Networks (roles ``actor`` and ``nu``, 2x64 ReLU as the appendix states): the actor, whose
logits give actions by straight-through Gumbel-softmax, and nu(s, onehot(a)) -> R. On an expert
batch (s, a, s') of environment e, with the batch's own states as initial states s0 = s, policy
actions a0 ~ pi(s) and a' ~ pi(s'):

    d = nu(s, a) - gamma * nu(s', a')
    J_e = log mean_b exp(d) - (1 - gamma) * mean_b nu(s, a0)

J_e estimates -KL(d_pi || d_expert), so the actor's risk is R_e = -J_e (IRMv1 takes this risk,
its dummy scale multiplying the actor's logits). nu minimises sum_e J_e + ``nu_grad_penalty`` *
GP, GP = mean (||grad nu|| - 1)^2 at random interpolations between expert pairs (s, a) and
policy pairs (s, a0), and at the policy's next pairs (s', a') (no replay buffer offline:
docs/deviations.md). The actor minimises sum_e R_e + ``orthogonal_reg`` * sum_layers
||W^T W (1 - I)||_F^2 and receives gradient only through its Gumbel-softmax actions and that
penalty. Actor and nu have their own Adams (learning rates 1e-5 and 1e-3, appendix E.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from icil.config import IRMConfig, NetworkConfig, TrainConfig, bounded
from icil.methods.base import Batch, RiskMethod, TaskSpec, networks_field, straight_through_gumbel
from icil.nn.batched import BatchedLinear
from icil.nn.optim import MemberAdam, adam


@dataclass
class ValueDICEConfig:
    """ValueDICE's own knobs (appendix E.2 and the reference code's defaults)."""

    discount: float = bounded(0.99, ge=0.0, lt=1.0, doc="gamma")
    actor_learning_rate: float = bounded(1e-5, gt=0.0, doc="appendix E.2")
    nu_learning_rate: float = bounded(1e-3, gt=0.0, doc="appendix E.2 (the discriminator)")
    nu_grad_penalty: float = bounded(10.0, ge=0.0, doc="weight of nu's gradient penalty (reference code: 10)")
    orthogonal_reg: float = bounded(1e-4, ge=0.0, doc="actor's orthogonal regularisation (reference code: 1e-4)")
    gumbel_temperature: float = bounded(1.0, gt=0.0)
    networks: dict[str, NetworkConfig] = networks_field(actor=NetworkConfig(activation="relu"),
                                                        nu=NetworkConfig(activation="relu"))


class ValueDICE(RiskMethod):
    """ValueDICE with M members; ``env_risks`` is the actor's risk -J_e."""

    name = "valuedice"

    def __init__(self, task: TaskSpec, train: TrainConfig, config: ValueDICEConfig, seeds: list[int],
                 irm: IRMConfig | None = None):
        super().__init__(task, train, config, seeds, irm)
        a = task.n_actions
        self.actor = self.network("actor", task.obs_shape, (a,))
        self.nu = self.network("nu", task.obs_shape, (1,), extra_in=a)

    def build_optimisers(self) -> list[MemberAdam]:
        return [adam(self.actor.parameters(), self.config.actor_learning_rate),
                adam(self.nu.parameters(), self.config.nu_learning_rate)]

    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs)

    def sample_actions(self, logits: torch.Tensor, gumbel: torch.Tensor) -> torch.Tensor:
        """Straight-through Gumbel-softmax actions [..., A] at the configured temperature."""
        return straight_through_gumbel(logits, gumbel, self.config.gumbel_temperature)

    def risk_draws(self, batch: Batch) -> torch.Tensor:
        """This iteration's Gumbel noise [M, E, 2b, A]: for a0 ~ pi(s) and a' ~ pi(s')."""
        e, b = batch.actions.shape[1:]
        return self.gumbel_noise((e, 2 * b, self.task.n_actions))

    def policy_actions(self, batch: Batch, logit_scale: torch.Tensor | None, noise: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy's one-hot actions a0 ~ pi(s) and a' ~ pi(s') [M, E, b, A] under ``noise``, the
        actor's logits multiplied by ``logit_scale`` (IRMv1's dummy w) where given."""
        m, e, b = batch.actions.shape
        states = torch.cat([batch.obs, batch.next_obs], 2).reshape(m, 2 * e * b, *batch.obs.shape[3:])
        logits = self.actor(states).reshape(m, e, 2 * b, -1)
        if logit_scale is not None:
            logits = logits * logit_scale
        actions = self.sample_actions(logits, noise)
        return actions[:, :, :b], actions[:, :, b:]

    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None, draws: torch.Tensor) -> torch.Tensor:
        """-J_e [M, E], the policy's actions drawn with ``draws`` (:meth:`risk_draws`)."""
        gamma = self.config.discount
        m, e, b = batch.actions.shape
        shape = batch.obs.shape[3:]
        a0, a_next = self.policy_actions(batch, logit_scale, draws)
        states = torch.cat([batch.obs, batch.next_obs, batch.obs], 2)  # expert, following, initial pairs
        actions = torch.cat([self.expert_actions(batch), a_next, a0], 2)
        nu = self.nu(states.reshape(m, 3 * e * b, *shape), actions.reshape(m, 3 * e * b, -1)).reshape(m, e, 3 * b)
        nu_expert, nu_next, nu_initial = nu[:, :, :b], nu[:, :, b:2 * b], nu[:, :, 2 * b:]
        diff = nu_expert - gamma * nu_next
        log_mean_exp = torch.logsumexp(diff, -1) - math.log(b)
        objective = log_mean_exp - (1.0 - gamma) * nu_initial.mean(-1)
        return -objective

    def expert_actions(self, batch: Batch) -> torch.Tensor:
        """The expert's actions one-hot [M, E, b, A]."""
        return F.one_hot(batch.actions, self.task.n_actions).to(batch.obs.dtype)

    def gradient_penalty(self, batch: Batch, noise: torch.Tensor) -> torch.Tensor:
        """Per member [M]: mean (||grad nu(s, a)|| - 1)^2, the gradient with respect to both the state and
        the action, at interpolations of the expert and policy pairs (s, a) and (s, a0) and at the
        policy's next pairs (s', a'), the policy's actions drawn with this iteration's ``noise``."""
        with torch.no_grad():
            a0, a_next = self.policy_actions(batch, None, noise)
        expert = self.expert_actions(batch)
        m, e, b = expert.shape[:3]
        shape = batch.obs.shape[3:]
        alpha = self.member_draws(torch.rand, (e, b, 1))
        mixed_actions = torch.cat([alpha * expert + (1.0 - alpha) * a0, a_next], 2).reshape(m, 2 * e * b, -1)
        states = torch.cat([batch.obs, batch.next_obs], 2).reshape(m, 2 * e * b, *shape)  # interpolated states equal s
        states.requires_grad_(True)
        mixed_actions.requires_grad_(True)
        nu = self.nu(states, mixed_actions, twice_differentiable=True)
        grad_s, grad_a = torch.autograd.grad(nu.sum(), [states, mixed_actions], create_graph=True)
        # As the reference code: float32's eps added to the gradient before its norm, so that the norm
        # stays differentiable where nu is flat (a zero gradient, e.g. every ReLU off, has an infinite
        # derivative of its norm and turns nu's weights to NaN).
        eps = torch.finfo(torch.float32).eps
        sq = (grad_s + eps).pow(2).reshape(m, 2 * e * b, -1).sum(-1) + (grad_a + eps).pow(2).sum(-1)
        return (sq.sqrt() - 1.0).pow(2).mean(-1)

    def orthogonality(self) -> torch.Tensor:
        """Per member [M]: sum over the actor's layers of ||W^T W * (1 - I)||_F^2."""
        total = torch.zeros(self.n_members, device=self.device)
        for layer in self.actor.modules():
            if isinstance(layer, BatchedLinear):
                gram = layer.weight.transpose(1, 2) @ layer.weight  # [M, out, out]
                off_diagonal = gram * (1.0 - torch.eye(gram.shape[-1], device=gram.device))
                total = total + off_diagonal.pow(2).sum((1, 2))
        return total

    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        e = batch.actions.shape[1]
        noise = self.risk_draws(batch)
        actor_loss, risks, metrics = self.risk_objective(batch, iteration, noise)
        orthogonality = self.orthogonality()
        actor_loss = actor_loss + self.config.orthogonal_reg * orthogonality
        gp = self.gradient_penalty(batch, noise)
        nu_loss = -risks.sum(1) + self.config.nu_grad_penalty * gp
        self._step_both(actor_loss, nu_loss)
        metrics.update({f"risk_env{i}": risks[:, i].detach() for i in range(e)})
        metrics.update({"nu_loss": nu_loss.detach(), "grad_penalty": gp.detach(), "orthogonality": orthogonality.detach(),
                        "loss": actor_loss.detach()})
        return metrics

    def _step_both(self, actor_loss: torch.Tensor, nu_loss: torch.Tensor) -> None:
        """Set the actor's gradient from ``actor_loss`` and nu's from ``nu_loss`` (both [M]); step both."""
        groups: list[tuple[nn.Module, torch.Tensor]] = [(self.actor, actor_loss), (self.nu, nu_loss)]
        params = [list(net.parameters()) for net, _ in groups]
        grads = [torch.autograd.grad(loss.sum(), ps, retain_graph=True, allow_unused=True)
                 for (_, loss), ps in zip(groups, params)]
        for ps, gs in zip(params, grads):
            for p, g in zip(ps, gs):
                p.grad = torch.zeros_like(p) if g is None else g
        for opt in self.optimisers():
            opt.step()
