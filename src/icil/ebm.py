"""The energy model of the expert observations (appendix B, Algorithm 1), on the member axis.

Each member fits its own energy E(x) (``ebm.network``, the appendix's 2x64 ReLU MLP; behind the
task's convolutional encoder for frames) to its own demonstrations by persistent
contrastive divergence: negatives start from a replay buffer (probability 1 - reinit) or from
U(-1, 1), take K Langevin steps ``x <- x - alpha * grad_x E(x) + omega``, omega ~ N(0, sigma^2),
are detached, and go back into the buffer. The loss is
``mean E(x+) - mean E(x-) + reg * (mean E(x+)^2 + mean E(x-)^2)``.

Observations are standardised with the member's own data statistics before the energy network
(``scaling: standardise``), so the U(-1, 1) starts cover the data's range; ``scaling: none`` is
the released code's raw-input model.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import torch

from icil.config import ConfigError, EBMConfig, EncoderConfig, RuntimeConfig, parse_section
from icil.data.pooled import Pooled
from icil.nn.batched import member_generators
from icil.nn.factory import MemberNetwork
from icil.parallel import group_count, map_jobs, member_groups
from icil.nn.optim import MemberAdam
from icil.seeding import derive_seed
from icil.versioned_file import load_versioned, save_versioned


class EnergyModel(torch.nn.Module):
    """M energy networks with each member's input standardisation.

    obs_shape: one observation's shape (an int for vectors); mean, std: [M, 1, *obs_shape];
    forward: x [M, B, *obs_shape] -> energies [M, B].
    """

    def __init__(self, obs_shape: tuple[int, ...] | int, cfg: EBMConfig, seeds: list[int],
                 encoder: EncoderConfig | None = None):
        super().__init__()
        shape = (obs_shape,) if isinstance(obs_shape, int) else tuple(obs_shape)
        gens = member_generators([derive_seed(s, "energy-init") for s in seeds])
        self.net = MemberNetwork(shape, (1,), cfg.network, gens, encoder=encoder)
        self.register_buffer("mean", torch.zeros(len(seeds), 1, *shape))
        self.register_buffer("std", torch.ones(len(seeds), 1, *shape))

    def scale(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def energy_scaled(self, z: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """Energy of already standardised inputs z [M, B, D] -> [M, B]."""
        return self.net(z, frozen=frozen).squeeze(-1)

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


class NonFiniteEnergyError(RuntimeError):
    """A member's energy model diverged (NaN or infinite loss or energies)."""


class PCDTrainer:
    """Persistent contrastive divergence for M members at once, on each member's pooled observations
    (:mod:`icil.data.pooled`: vectors, or stacked frames behind the task's ``encoder``).

    The Langevin noise of one iteration is drawn ahead from each member's generator where it is small
    (vectors); for frames, where it would take hundreds of MB, it is drawn step by step from a second
    generator per member. The replay buffer is bounded by :data:`BUFFER_BOUND_GB` (``ebm.buffer_size``).
    """

    def __init__(self, pool: Pooled, cfg: EBMConfig, seeds: list[int], device: str = "cpu",
                 encoder: EncoderConfig | None = None):
        self.cfg = cfg
        self.device = torch.device(device)
        self.pool = pool.to(self.device)
        self.seeds = list(seeds)
        self.counts = pool.counts
        self.shape = pool.obs_shape
        check_buffer_memory(len(seeds), self.shape, cfg.buffer_size)
        self.model = EnergyModel(self.shape, cfg, seeds, encoder).to(self.device)
        if cfg.scaling == "standardise":
            mean, var = self.pool.moments()
            self.model.mean.copy_(mean)
            self.model.std.copy_(var.sqrt().clamp(min=1e-3))
        self.gens = member_generators([derive_seed(s, "energy-pcd") for s in seeds])
        self.noise_ahead = cfg.langevin_steps * cfg.batch_size * math.prod(self.shape) * 4 <= NOISE_AHEAD_BYTES
        self.noise_gens = None if self.noise_ahead else member_generators([derive_seed(s, "energy-langevin")
                                                                            for s in seeds])
        self.buffer = torch.stack([torch.rand(cfg.buffer_size, *self.shape, generator=g) * 2 - 1
                                   for g in self.gens]).to(self.device)
        self.opt = MemberAdam(self.model.parameters(), cfg.learning_rate)

    def _draws(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Per member: positive rows, buffer slots, reinit mask, fresh starts, Langevin noise (None:
        drawn per step)."""
        cfg = self.cfg
        pos, slots, reinit, fresh, noise = [], [], [], [], []
        for g, count in zip(self.gens, self.counts.tolist()):
            pos.append((torch.rand(cfg.batch_size, generator=g) * count).long())
            slots.append(torch.randint(cfg.buffer_size, (cfg.batch_size,), generator=g))
            reinit.append(torch.rand(cfg.batch_size, *([1] * len(self.shape)), generator=g) < cfg.reinit_prob)
            fresh.append(torch.rand(cfg.batch_size, *self.shape, generator=g) * 2 - 1)
            if self.noise_ahead:
                noise.append(torch.randn(cfg.langevin_steps, cfg.batch_size, *self.shape, generator=g) * cfg.noise_std)
        drawn = [torch.stack(t).to(self.device) for t in (pos, slots, reinit, fresh)]
        return (*drawn, torch.stack(noise, 1).to(self.device) if self.noise_ahead else None)

    def _noise(self, noise: torch.Tensor | None, k: int) -> torch.Tensor:
        """Langevin step k's noise [M, N, *obs_shape]."""
        if noise is not None:
            return noise[k]
        cfg = self.cfg
        return torch.stack([torch.randn(cfg.batch_size, *self.shape, generator=g) * cfg.noise_std
                            for g in self.noise_gens]).to(self.device)

    def sample(self, start: torch.Tensor, noise: torch.Tensor | None) -> torch.Tensor:
        """K Langevin steps from start [M, N, *obs_shape] (standardised space); noise [K, M, N, *obs_shape]
        drawn ahead, or None (drawn per step)."""
        sign = 1.0 if self.cfg.released_langevin_ascent else -1.0
        x = start
        for k in range(self.cfg.langevin_steps):
            x = x.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.model.energy_scaled(x, frozen=True).sum(), x)
            x = x + sign * self.cfg.step_size * grad + self._noise(noise, k)
        return x.detach()

    def step(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One PCD update of every member; returns (loss, mean E(x+), mean E(x-)), each [M]."""
        cfg = self.cfg
        pos_idx, slots, reinit, fresh, noise = self._draws()
        m = len(self.gens)
        rows = torch.arange(m, device=self.device).reshape(m, 1)
        start = torch.where(reinit, fresh, self.buffer[rows, slots])
        negatives = self.sample(start, noise)
        self.buffer[rows, slots] = negatives
        positives = self.model.scale(self.pool.gather(pos_idx))
        e_pos = self.model.energy_scaled(positives)
        e_neg = self.model.energy_scaled(negatives)
        loss = (e_pos.mean(1) - e_neg.mean(1)
                + cfg.reg_weight * (e_pos.pow(2).mean(1) + e_neg.pow(2).mean(1)))
        self.opt.zero_grad()
        loss.sum().backward()
        if cfg.grad_clip > 0:
            clip_grad_norm_per_member(list(self.model.parameters()), cfg.grad_clip)
        self.opt.step()
        return loss.detach(), e_pos.detach().mean(1), e_neg.detach().mean(1)

    def train(self, progress=None, label: str = "") -> EBMHistory:
        """Every iteration; a member whose loss or energies turn non-finite, or whose energies grow past
        ``ebm.divergence_factor`` times their first magnitude, stops the fit (:class:`NonFiniteEnergyError`
        naming the member's seed and the iteration)."""
        rows = []
        reference = None  # [M] the first iteration's energy magnitude, at least 1
        for it in progress or range(self.cfg.iterations):
            row = self.step()
            bad = ~(torch.isfinite(row[0]) & torch.isfinite(row[1]) & torch.isfinite(row[2]))
            if bool(bad.any()):
                seed = self.seeds[int(torch.nonzero(bad)[0])]
                raise NonFiniteEnergyError(
                    f"ebm {label}: the energy model of the member with seed {seed} became non-finite at iteration "
                    f"{it} (loss {float(row[0][bad][0])}); lower ebm.learning_rate or ebm.step_size")
            level = torch.maximum(row[1].abs(), row[2].abs())
            if reference is None:
                reference = level.clamp(min=1.0)
            elif self.cfg.divergence_factor > 0 and bool((level > self.cfg.divergence_factor * reference).any()):
                i = int(torch.nonzero(level > self.cfg.divergence_factor * reference)[0])
                raise NonFiniteEnergyError(
                    f"ebm {label}: the energy model of the member with seed {self.seeds[i]} diverged at iteration "
                    f"{it} (energies of magnitude {float(level[i]):.3g}, over ebm.divergence_factor "
                    f"{self.cfg.divergence_factor:g} x the first iteration's {float(reference[i]):.3g}); lower "
                    "ebm.learning_rate or ebm.step_size")
            rows.append(row)
        return EBMHistory(*(torch.stack([r[i] for r in rows]) for i in range(3)))


ENERGY_VERSION = 2
NOISE_AHEAD_BYTES = 16 << 20
"""Most bytes of Langevin noise (or of diagnostic draws) drawn at once per member (vectors: all of it)."""
ENERGY_CHUNK = 256
"""Rows per energy evaluation of frames (diagnostics)."""
BUFFER_BOUND_GB = 8.0
"""Most memory of the replay buffers of one process's members."""


def check_buffer_memory(members: int, shape: tuple[int, ...], buffer_size: int) -> None:
    """Raise ConfigError naming ``ebm.buffer_size`` when the members' buffers exceed :data:`BUFFER_BOUND_GB`."""
    need = members * buffer_size * math.prod(shape) * 4
    if need > BUFFER_BOUND_GB * 2**30:
        raise ConfigError(f"params.yaml key 'ebm.buffer_size': {members} members' replay buffers of {buffer_size} "
                          f"observations of shape {list(shape)} take {need / 2**30:.1f} GiB, over the bound of "
                          f"{BUFFER_BOUND_GB} GiB per process; lower it (or use more workers)")


@torch.no_grad()
def diagnostics(trainer: PCDTrainer, n_random: int = 1000) -> dict[str, list[float]]:
    """Mean energy per member of its expert observations, of U(-1, 1) draws in the model's input
    space (where the sampler starts; ``n_random`` of them, fewer for frames) and of the final buffer
    samples."""
    model, shape = trainer.model, trainer.shape
    e_data = trainer.pool.mean_energy(model)
    n_random = n_random if math.prod(shape) * n_random * 4 <= NOISE_AHEAD_BYTES else ENERGY_CHUNK
    draws = torch.stack([torch.rand(n_random, *shape, generator=g) * 2 - 1
                         for g in member_generators([derive_seed(s, "energy-diagnostics") for s in trainer.seeds])])
    e_random = chunked_energy(model.energy_scaled, draws.to(trainer.device)).mean(1)
    e_samples = chunked_energy(model.energy_scaled, trainer.buffer).mean(1)
    return {"expert": e_data.tolist(), "random": e_random.tolist(), "samples": e_samples.tolist(),
            "expert_below_random": (e_data < e_random).tolist()}


def chunked_energy(energy, x: torch.Tensor) -> torch.Tensor:
    """energy (z [M, n, *shape] -> [M, n]) of x [M, N, *shape], :data:`ENERGY_CHUNK` rows at a time for frames."""
    if x[0, 0].numel() * x.shape[1] * 4 <= NOISE_AHEAD_BYTES:
        return energy(x)
    return torch.cat([energy(x[:, i:i + ENERGY_CHUNK]) for i in range(0, x.shape[1], ENERGY_CHUNK)], 1)


def save_energy(path: Path, env: str, members: list, cfg: EBMConfig, obs_shape: tuple[int, ...] | int,
                state_dict: dict[str, torch.Tensor], encoder: EncoderConfig | None = None) -> None:
    """Write the members' energy models (``state_dict`` of an :class:`EnergyModel`)."""
    shape = [obs_shape] if isinstance(obs_shape, int) else list(obs_shape)
    save_versioned(path, ENERGY_VERSION, {
        "env": env, "obs_shape": shape, "config": dataclasses.asdict(cfg),
        "encoder": None if encoder is None else dataclasses.asdict(encoder),
        "members": [m.__dict__ for m in members], "state_dict": state_dict})


def load_energy(path: Path, seeds: list[int]) -> EnergyModel:
    """The frozen energy models of the members with ``seeds`` (in that order) from an ebm checkpoint."""
    raw = load_versioned(path, ENERGY_VERSION, "energy model", "`dvc repro ebm`")
    saved = [m["seed"] for m in raw["members"]]
    missing = sorted(set(seeds) - set(saved))
    if missing:
        raise ValueError(f"energy model {path} has no member with seed {missing[0]} (re-run `dvc repro ebm`)")
    index = torch.tensor([saved.index(s) for s in seeds])
    encoder = None if raw.get("encoder") is None else parse_section(raw["encoder"], EncoderConfig, "encoder")
    model = EnergyModel(tuple(raw["obs_shape"]), parse_section(raw["config"], EBMConfig, "ebm"), seeds, encoder)
    model.load_state_dict({k: v.index_select(0, index) for k, v in raw["state_dict"].items()})
    return model.eval()


@dataclass
class EnergyFit:
    """A fitted group of members: weights, per-iteration history and diagnostics."""

    state_dict: dict[str, torch.Tensor]
    history: EBMHistory
    diagnostics: dict[str, list]


def fit_members(pool: Pooled, cfg: EBMConfig, seeds: list[int], progress: bool = False, label: str = "",
                device: str = "cpu", encoder: EncoderConfig | None = None, position: int = 0) -> EnergyFit:
    """Fit the energy models of one group of members (their pooled observations, :mod:`icil.data.pooled`)."""
    from tqdm.auto import tqdm

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    trainer = PCDTrainer(pool, cfg, seeds, device, encoder)
    bar = tqdm(range(cfg.iterations), desc=f"ebm {label} [worker {position + 1}: {len(seeds)} members]",
               disable=not progress, mininterval=2.0, position=position)
    history = trainer.train(bar, label)
    state = {k: v.detach().cpu().clone() for k, v in trainer.model.state_dict().items()}  # not views of the optimiser
    history = EBMHistory(*(t.cpu() for t in (history.loss, history.energy_pos, history.energy_neg)))
    return EnergyFit(state, history, diagnostics(trainer))


@dataclass(frozen=True)
class EnergyJob:
    """One group of members to fit (the arguments of :func:`fit_members`)."""

    pool: Pooled
    cfg: EBMConfig
    seeds: list[int]
    progress: bool
    label: str
    device: str
    encoder: EncoderConfig | None = None


def fit_job(job: EnergyJob, position: int = 0) -> EnergyFit:
    """:func:`fit_members` of one job (a worker's entry point)."""
    return fit_members(job.pool, job.cfg, job.seeds, job.progress, job.label, job.device, job.encoder, position)


def fit_parallel(pool: Pooled, cfg: EBMConfig, seeds: list[int], runtime: RuntimeConfig, label: str = "",
                 encoder: EncoderConfig | None = None) -> EnergyFit:
    """:func:`fit_members` with the members split into :func:`icil.parallel.group_count` groups on the
    executor ``runtime`` names (results unchanged; its ``progress`` and ``device`` apply); a replay
    buffer over the memory bound stops before any work (ConfigError naming the key)."""
    groups = member_groups(len(seeds), group_count(runtime))
    check_buffer_memory(max(len(g) for g in groups), pool.obs_shape, cfg.buffer_size)
    progress, device = runtime.progress, runtime.device
    if len(groups) == 1 and runtime.executor == "local":
        return fit_members(pool, cfg, seeds, progress, label, device, encoder)
    jobs = [EnergyJob(pool.select(list(g)), cfg, [seeds[i] for i in g], progress, label, device, encoder)
            for g in groups]
    parts = map_jobs(fit_job, jobs, runtime, f"ebm {label}")
    return EnergyFit(
        {k: torch.cat([p.state_dict[k] for p in parts]) for k in parts[0].state_dict},
        EBMHistory(*(torch.cat([getattr(p.history, f) for p in parts], 1) for f in ("loss", "energy_pos", "energy_neg"))),
        {k: [v for p in parts for v in p.diagnostics[k]] for k in parts[0].diagnostics},
    )
