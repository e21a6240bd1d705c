"""The interface every imitation method implements, on the member axis.

A method holds M independent members (leading dimension of every parameter) and its own
optimisers. The training engine (:mod:`icil.training`) samples one :class:`Batch` per iteration
and calls :meth:`Method.train_step`; evaluation calls :meth:`Method.policy_logits`.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from icil.config import ConfigError, DecoderConfig, EncoderConfig, IRMConfig, NetworkConfig, TrainConfig, parse_section
from icil.methods.irm import irmv1_objective
from icil.nn.batched import member_generators
from icil.nn.factory import MemberNetwork, Shape, is_frame
from icil.nn.optim import MemberAdam, adam


@dataclass(frozen=True)
class TaskSpec:
    """What a method needs to know of the task: the observation shape ([D] vectors or [C, H, W]
    frames), the number of actions and of training environments, and, for frames, the task's
    convolutional encoder and decoder (``envs.<env>.encoder`` / ``decoder``)."""

    obs_shape: tuple[int, ...]
    n_actions: int
    n_envs: int
    encoder: EncoderConfig | None = None
    decoder: DecoderConfig | None = None
    env: str = "task"

    def __post_init__(self) -> None:
        shape = (self.obs_shape,) if isinstance(self.obs_shape, int) else tuple(int(n) for n in self.obs_shape)
        object.__setattr__(self, "obs_shape", shape)
        if self.encoder is not None and not is_frame(shape):
            raise ConfigError(f"params.yaml key 'envs.{self.env}.encoder': the observations are vectors of "
                              f"{math.prod(shape)}, not frames; a convolutional encoder needs [C, H, W] frames")

    @property
    def obs_dim(self) -> int:
        """Numbers in one observation."""
        return math.prod(self.obs_shape)

    def to_dict(self) -> dict[str, Any]:
        """Plain containers (for checkpoints)."""
        return {"obs_shape": list(self.obs_shape), "n_actions": self.n_actions, "n_envs": self.n_envs, "env": self.env,
                "encoder": None if self.encoder is None else dataclasses.asdict(self.encoder),
                "decoder": None if self.decoder is None else dataclasses.asdict(self.decoder)}

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> "TaskSpec":
        return cls(tuple(raw["obs_shape"]), raw["n_actions"], raw["n_envs"],
                   None if raw.get("encoder") is None else parse_section(raw["encoder"], EncoderConfig, "encoder"),
                   None if raw.get("decoder") is None else parse_section(raw["decoder"], DecoderConfig, "decoder"),
                   raw.get("env", "task"))


@dataclass(frozen=True)
class Batch:
    """One minibatch per member, stratified over training environments.

    obs: float32 [M, E, b, *obs_shape]; actions: int64 [M, E, b]; next_obs: float32 [M, E, b, *obs_shape],
    or None for a method that does not read it (``Method.uses_next_obs`` False).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    next_obs: torch.Tensor | None

    def flat(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The batch with environments merged: [M, E*b, *obs_shape], [M, E*b], [M, E*b, *obs_shape] (or None)."""
        m, e, b = self.actions.shape
        shape = self.obs.shape[3:]
        return (self.obs.reshape(m, e * b, *shape), self.actions.reshape(m, e * b),
                None if self.next_obs is None else self.next_obs.reshape(m, e * b, *shape))


def straight_through_gumbel(logits: torch.Tensor, gumbel: torch.Tensor, temperature: float) -> torch.Tensor:
    """Straight-through Gumbel-softmax: one-hot forward, softmax gradient. [..., A] -> [..., A]."""
    soft = torch.softmax((logits + gumbel) / temperature, -1)
    hard = torch.nn.functional.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype)
    return hard + soft - soft.detach()


def network_spec(config: Any, train: TrainConfig, role: str) -> NetworkConfig:
    """``config.networks[role]`` where the method's config names the role, else ``train.network``."""
    return getattr(config, "networks", {}).get(role, train.network)


def networks_field(**defaults: NetworkConfig) -> Any:
    """The ``networks`` field of a method's config: descriptions by role (:mod:`icil.nn.factory`);
    a role not listed takes ``train.network``."""
    return field(default_factory=lambda: {k: dataclasses.replace(v) for k, v in defaults.items()},
                 metadata={"doc": "network descriptions by role; a role not listed takes train.network"})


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

    @property
    def device(self) -> torch.device:
        """Where the members' parameters are (the CPU for a method without any)."""
        first = next(self.parameters(), None)
        return torch.device("cpu") if first is None else first.device

    def network(self, role: str, in_shape: Shape, out_shape: Shape, *, copies: int = 1, extra_in: int = 0,
                generators: list[torch.Generator] | None = None) -> MemberNetwork:
        """The factory's network for ``role``: the method's ``networks.<role>`` description if it has one,
        else ``train.network``; the task's encoder / decoder where inputs / outputs are frames."""
        spec = network_spec(self.config, self.train_cfg, role)
        return MemberNetwork(in_shape, out_shape, spec, generators or self.generators, copies=copies, extra_in=extra_in,
                             encoder=self.task.encoder, decoder=self.task.decoder,
                             encoder_key=f"envs.{self.task.env}.encoder", decoder_key=f"envs.{self.task.env}.decoder")

    def build_optimisers(self) -> list[MemberAdam]:
        """The method's optimisers over its parameter groups (called once, by :meth:`optimisers`)."""
        raise NotImplementedError

    def optimisers(self) -> list[MemberAdam]:
        """The optimisers, built on first use: after the method has moved to its device, since
        :class:`MemberAdam` holds views of the parameters."""
        if "_optimisers" not in self.__dict__:
            self.__dict__["_optimisers"] = self.build_optimisers()
        return self.__dict__["_optimisers"]

    @abstractmethod
    def policy_logits(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [M, B, *obs_shape] -> action logits [M, B, A]."""

    @abstractmethod
    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        """One update of every member. Returns detached per-member metrics [M]; key "loss" is required."""

    def member_draws(self, draw, *args) -> torch.Tensor:
        """``draw(*args, generator=g)`` for each member's generator (on the CPU, so that draws do not
        depend on the device), stacked [M, ...] and moved to the members' device."""
        return torch.stack([draw(*args, generator=g) for g in self.generators]).to(self.device)

    def gumbel_noise(self, shape: tuple[int, ...]) -> torch.Tensor:
        """Standard Gumbel noise [M, *shape] from each member's own generator."""
        u = self.member_draws(torch.rand, shape)
        return -torch.log(-torch.log(u.clamp(1e-10, 1.0 - 1e-7)))

    def diagnostics(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Per-member [M] diagnostics of the trained members on ``batch`` (their own demonstrations);
        none by default."""
        return {}

    @torch.inference_mode()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Greedy actions: obs [M, B, *obs_shape] -> int64 [M, B]."""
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

    def risk_draws(self, batch: Batch) -> Any:
        """What this iteration's risks draw at random (EDM's SGLD samples, ValueDICE's Gumbel noise):
        drawn once per iteration, before the objective, and handed to :meth:`env_risks`, so that the
        risk is a plain function of IRMv1's dummy scale. None by default."""
        return None

    @abstractmethod
    def env_risks(self, batch: Batch, logit_scale: torch.Tensor | None, draws: Any) -> torch.Tensor:
        """Per-member, per-environment risk [M, E]. ``logit_scale`` [M, E, 1, 1] multiplies the
        predictor's output (IRMv1's dummy classifier w); None means w = 1 without a graph.
        ``draws``: this iteration's :meth:`risk_draws`."""

    def extra_loss(self, batch: Batch) -> dict[str, torch.Tensor]:
        """Terms outside the per-environment risk (per member [M]); none by default."""
        return {}

    def build_optimisers(self) -> list[MemberAdam]:
        return [adam(self.parameters(), self.train_cfg.learning_rate)]

    def risk_objective(self, batch: Batch, iteration: int, draws: Any
                       ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """``sum_e R_e`` (or IRMv1's objective) per member [M], the risks [M, E] and IRM metrics;
        ``draws``: this iteration's :meth:`risk_draws`."""
        if self.irm is None:
            risks = self.env_risks(batch, None, draws)
            return risks.sum(1), risks, {}
        loss, risks, penalty = irmv1_objective(lambda w: self.env_risks(batch, w, draws), self.irm, iteration,
                                               self.n_members, self.task.n_envs)
        return loss, risks, {"irm_penalty": penalty.detach().sum(1)}

    def train_step(self, batch: Batch, iteration: int) -> dict[str, torch.Tensor]:
        loss, risks, metrics = self.risk_objective(batch, iteration, self.risk_draws(batch))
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
