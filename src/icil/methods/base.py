"""The interface every imitation method implements, on the member axis.

A method holds M independent members (leading dimension of every parameter) and its own
optimisers. The training engine (:mod:`icil.training`) samples one :class:`Batch` per iteration
and calls :meth:`Method.train_step`; evaluation calls :meth:`Method.policy_logits`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from icil.config import IRMConfig, TrainConfig
from icil.methods.irm import irmv1_objective
from icil.nn.batched import member_generators
from icil.nn.optim import MemberAdam


@dataclass(frozen=True)
class TaskSpec:
    """What a method needs to know of the task."""

    obs_dim: int
    n_actions: int
    n_envs: int


@dataclass(frozen=True)
class Batch:
    """One minibatch per member, stratified over training environments.

    obs: float32 [M, E, b, D]; actions: int64 [M, E, b]; next_obs: float32 [M, E, b, D], or None
    for a method that does not read it (``Method.uses_next_obs`` False).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor | None

    def flat(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The batch with environments merged: [M, E*b, D], [M, E*b], [M, E*b, D] (or None)."""
        m, e, b, d = self.obs.shape
        return (self.obs.reshape(m, e * b, d), self.actions.reshape(m, e * b),
                None if self.next_obs is None else self.next_obs.reshape(m, e * b, d))


def straight_through_gumbel(logits: torch.Tensor, gumbel: torch.Tensor, temperature: float) -> torch.Tensor:
    """Straight-through Gumbel-softmax: one-hot forward, softmax gradient. [..., A] -> [..., A]."""
    soft = torch.softmax((logits + gumbel) / temperature, -1)
    hard = torch.nn.functional.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype)
    return hard + soft - soft.detach()


def adam(params, lr: float) -> MemberAdam:
    """Adam over member-batched parameters: elementwise, so exactly M independent Adams, and
    bit-identical whichever members share the batch (:class:`icil.nn.optim.MemberAdam`)."""
    return MemberAdam(params, lr)


class Method(nn.Module, ABC):
    """Base of every method. Subclasses build their member-batched networks in ``__init__``.

    ``seeds`` [M] are the members' seeds; ``self.generators`` gives each member its own torch
    generator (for initialisation and any noise the method draws).
    """

    name: str = ""
    needs_energy_model: bool = False
    """True if the method scores predictions with the `ebm` stage's energy model (``set_energy_model``)."""
    uses_next_obs: bool = True
    """False if the method never reads ``Batch.next_obs``: the sampler then skips gathering it."""

    def __init__(self, task: TaskSpec, train: TrainConfig, config: Any, seeds: list[int]):
        super().__init__()
        self.task = task
        self.train_cfg = train
        self.config = config
        self.seeds = list(seeds)
        self.generators = member_generators(self.seeds)

    @property
    def n_members(self) -> int:
        return len(self.seeds)

    @abstractmethod
    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [M, B, D] -> action logits [M, B, A]."""

    @abstractmethod
    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        """One update of every member. Returns detached per-member metrics [M]; key "loss" is required."""

    def gumbel_noise(self, shape: tuple[int, ...]) -> torch.Tensor:
        """Standard Gumbel noise [M, *shape] from each member's own generator."""
        u = torch.stack([torch.rand(shape, generator=gen) for gen in self.generators])
        return -torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))

    @torch.inference_mode()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Greedy actions: obs [M, B, D] -> int64 [M, B]."""
        return self.policy_logits(obs).argmax(-1)


class RiskMethod(Method):
    """A method whose objective is a sum of per-environment imitation risks R_e.

    Without IRM the loss is ``sum_e R_e``; with IRM it is IRMv1's ``sum_e R_e + lambda * P_e``
    (:func:`icil.methods.irm.irmv1_objective`), the one IRM mechanism every method shares.
    """

    def __init__(self, task: TaskSpec, train: TrainConfig, config: Any, seeds: list[int],
                 irm: IRMConfig | None = None):
        super().__init__(task, train, config, seeds)
        self.irm = irm

    @abstractmethod
    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None) -> torch.Tensor:
        """Per-member, per-environment risk [M, E]. ``logit_scale`` [M, E, 1, 1] multiplies the
        predictor's output (IRMv1's dummy classifier w); None means w = 1 without a graph."""

    def extra_loss(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Terms outside the per-environment risk (per member [M]); none by default."""
        return {}

    def optimisers(self) -> list[MemberAdam]:
        if not hasattr(self, "_optimisers"):
            self._optimisers = [adam(self.parameters(), self.train_cfg.learning_rate)]
        return self._optimisers

    def risk_objective(self, batch: Batch, iteration: int) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """``sum_e R_e`` (or IRMv1's objective) per member [M], the risks [M, E] and IRM metrics."""
        if self.irm is None:
            risks = self.env_risks(batch, None)
            return risks.sum(1), risks, {}
        loss, risks, penalty = irmv1_objective(lambda w: self.env_risks(batch, w), self.irm, iteration,
                                               self.n_members, self.task.n_envs)
        return loss, risks, {"irm_penalty": penalty.detach().sum(1)}

    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        loss, risks, metrics = self.risk_objective(batch, iteration)
        extras = self.extra_loss(batch)
        for term in extras.values():
            loss = loss + term
        for opt in self.optimisers():
            opt.zero_grad()
        loss.sum().backward()
        for opt in self.optimisers():
            opt.step()
        metrics.update({f"risk_env{e}": risks[:, e].detach() for e in range(risks.shape[1])})
        metrics.update({k: v.detach() for k, v in extras.items()})
        metrics["loss"] = loss.detach()
        return metrics
