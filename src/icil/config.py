"""The typed schema of ``params.yaml`` and its validation.

Every stage reads the sections it needs through :func:`icil.params.load_params`. Each section is an
OmegaConf structured config (a dataclass below): an unknown key, a wrong type or an
out-of-range value raises :class:`ConfigError` naming the key, before any work is done.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, TypeVar

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

T = TypeVar("T")


class ConfigError(ValueError):
    """A params.yaml key is unknown, mistyped or out of range."""


def bounded(default: Any, *, ge: float | None = None, gt: float | None = None,
            le: float | None = None, lt: float | None = None,
            choices: tuple[Any, ...] | None = None, doc: str = "") -> Any:
    """A dataclass field with range / choice constraints checked by :func:`validate`."""
    meta = {"ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices, "doc": doc}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- sections


@dataclass
class GridConfig:
    """The experiment grid: which environments and methods, and the member axis."""

    envs: list[str] = bounded(["acrobot", "cartpole", "lunarlander"], doc="control tasks (keys of `envs`)")
    methods: list[str] = bounded(["bc", "bc_irm"], doc="methods (keys of `methods`)")
    n_traj: list[int] = bounded([1, 5, 10, 15, 20], doc="trajectories per training environment")
    repetitions: int = bounded(10, ge=1, doc="independent repetitions per (env, method, n_traj)")
    seed: int = bounded(0, ge=0, doc="root seed; every member, demonstration and test factor derives from it")


ACTIVATION_CHOICES = ("elu", "relu", "tanh")


@dataclass
class EncoderConfig:
    """A convolutional encoder for frame observations [C, H, W] (appendix E.2: 32-64-64 filters, then
    a 64-unit layer, ReLU): conv layer i has ``channels[i]`` filters of ``kernels[i]`` with ``strides[i]``."""

    channels: list[int] = bounded([32, 64, 64], doc="filters of each convolutional layer")
    kernels: list[int] = bounded([8, 4, 3], doc="kernel size of each layer")
    strides: list[int] = bounded([4, 2, 1], doc="stride of each layer")
    features: int = bounded(64, ge=1, doc="units of the dense layer after the convolutions")
    activation: str = bounded("relu", choices=ACTIVATION_CHOICES)


@dataclass
class DecoderConfig:
    """A transposed-convolution decoder back to a frame (appendix E.2, ICIL's psi: 64 and 64x7x7 units,
    then transposed convolutions). Layer i has ``channels[i]`` filters (the last has the frame's
    channels), ``kernels[i]`` and ``strides[i]``; it must reach the frame's height and width."""

    start: list[int] = bounded([64, 7, 7], doc="[channels, height, width] the dense layers reshape to")
    channels: list[int] = bounded([64, 32], doc="filters of every transposed convolution but the last")
    kernels: list[int] = bounded([3, 4, 8], doc="kernel size of each transposed convolution")
    strides: list[int] = bounded([1, 2, 4], doc="stride of each transposed convolution")
    activation: str = bounded("relu", choices=ACTIVATION_CHOICES)


@dataclass
class NetworkConfig:
    """One network of the factory (:mod:`icil.nn.factory`): an MLP of ``hidden`` widths and
    ``activation`` (the last layer linear), behind the task's encoder where its input is a frame and
    before the task's decoder where its output is one."""

    hidden: list[int] = bounded([64, 64], doc="hidden widths (any depth; [] = one linear layer)")
    activation: str = bounded("elu", choices=ACTIVATION_CHOICES)


MAX_ROTATION_DEGREES = 45.0


@dataclass
class AtariConfig:
    """An Atari task (appendix E.1): SB3's Atari preprocessing, and the training environments' frames
    rotated by ``train_angles`` (degrees, positive = to the left, counter-clockwise), the test
    environment's by ``test_angle``; the expert always sees the unrotated frames."""

    frame_skip: int = bounded(4, ge=1, doc="emulator frames per step (the last two max-pooled)")
    screen_size: int = bounded(84, ge=16, doc="frames are resized to screen_size x screen_size, grey")
    noop_max: int = bounded(30, ge=0, doc="up to this many no-op actions at an episode's start")
    frame_stack: int = bounded(4, ge=1, doc="frames stacked into one observation (the expert's and the imitators')")
    train_angles: list[float] = bounded([10.0, -10.0], doc="rotation of each training environment's frames")
    test_angle: float = bounded(0.0, ge=-MAX_ROTATION_DEGREES, le=MAX_ROTATION_DEGREES)
    rotate: str = bounded("preprocessed", choices=("preprocessed", "raw"),
                          doc="rotate the 84x84 grey frame, or the raw 210x160 RGB frame before preprocessing")
    fill: int = bounded(0, ge=0, le=255, doc="grey level of the corners a rotation uncovers")
    life_restart: str = bounded("serve", choices=("serve", "none"),
                                doc="after a life is lost: 'serve' steps NOOP, FIRE, UP (SB3's EpisodicLifeEnv and "
                                    "FireResetEnv at each life), 'none' leaves the next serve to the policy")
    sticky_actions: float = bounded(0.25, ge=0.0, lt=1.0,
                                    doc="probability that the emulator repeats the previous action at a frame (ALE's "
                                        "repeat_action_probability; 0.25 as ALE v5): the games' randomness")
    max_episode_steps: int = bounded(27_000, ge=1, doc="steps before an episode is cut (108k frames, as SB3's zoo)")
    pool: int = bounded(8, ge=1, doc="episodes played side by side (demonstrations and evaluation)")
    memory_gb: float = bounded(8.0, gt=0.0, doc="bound on a demonstration pool's frames (the machines have 24 GB)")

    @property
    def frame_shape(self) -> str:
        """An observation's shape as Table 3 writes it, ``"4×84×84"`` (frames stacked × height × width)."""
        return "×".join(map(str, (self.frame_stack, self.screen_size, self.screen_size)))


@dataclass
class EnvConfig:
    """One task. ``encoder`` / ``decoder`` describe the convolutional networks of a task whose
    observations are frames; a task of vector observations leaves them null; ``atari`` makes it an
    Atari task with rotated training environments."""

    gym_id: str = "CartPole-v1"
    encoder: Optional[EncoderConfig] = None
    decoder: Optional[DecoderConfig] = None
    atari: Optional[AtariConfig] = None


FACTOR_BOUND = 1000.0
"""Largest magnitude of a spurious factor: the states' scale is O(1-10), so larger factors only drown them."""


@dataclass
class SpuriousConfig:
    """Appendix E.1: spurious noise variables appended to the state.

    Noise variable j is ``factor_j * s[-source_dims + (j mod source_dims)]``.
    """

    n_noise: int = bounded(3, ge=0, doc="number of noise variables (Figure 7: 3, 6, 9, 12)")
    source_dims: int = bounded(3, ge=1, doc="the last k state variables the noise variables copy")
    train_factors: list[float] = bounded([1.0, 2.0], ge=-FACTOR_BOUND, le=FACTOR_BOUND,
                                         doc="multiplicative factor of each training environment")
    test_factor_low: float = bounded(-1.0, ge=-FACTOR_BOUND, le=FACTOR_BOUND)
    test_factor_high: float = bounded(1.0, ge=-FACTOR_BOUND, le=FACTOR_BOUND)
    orthogonal_test_matrix: bool = bounded(False, doc="released code: a random orthogonal test matrix instead of U(low, high) factors")
    env_index_feature: bool = bounded(False, doc="released code: append the environment index (train 0, 1, ...; test 3) as a feature")
    state_noise_std: float = bounded(0.0, ge=0.0, doc="released code: N(0, std^2) on the copied state variables (0.001)")
    next_state_horizon: int = bounded(1, ge=1, doc="released code: next observation h steps ahead, every h-th step kept (5)")


TEST_ENVIRONMENT_KEYS = ("test_factor_low", "test_factor_high", "orthogonal_test_matrix")
"""The `spurious` keys only the test environment reads (demonstrations, energy models and training do not)."""


@dataclass
class ExpertAgentConfig:
    """The expert of one task (an SB3 agent trained on the raw state, or a given .zip)."""

    algo: str = bounded("ppo", choices=("ppo", "dqn"))
    pretrained: Optional[str] = bounded(None, doc="path to an existing SB3 .zip; skips training")
    pretrained_vecnormalize: Optional[str] = None
    max_timesteps: int = bounded(1_000_000, ge=1)
    target_return: float = 0.0
    eval_every: int = bounded(10_000, ge=1)
    eval_episodes: int = bounded(50, ge=1)
    n_envs: int = bounded(1, ge=1)
    normalize_obs: bool = False
    hyperparams: dict[str, Any] = field(default_factory=dict)
    table3_episodes: Optional[int] = bounded(None, ge=1, doc="this task's Table 3 episodes (default experts.table3_episodes)")
    paper_random: str = ""
    paper_expert: str = ""


@dataclass
class ExpertsConfig:
    """Stage `experts`: train the demonstrators and measure Table 3."""

    table3_episodes: int = bounded(1000, ge=1, doc="episodes for each Table 3 average")
    untrained_nets: int = bounded(100, ge=1, doc="untrained policy networks the random baseline averages over")
    random_baseline: str = bounded("untrained_network", choices=("untrained_network", "uniform"),
                                   doc="which random policy defines scaled return 0")
    seed: int = bounded(0, ge=0)
    agents: dict[str, ExpertAgentConfig] = field(default_factory=dict)


@dataclass
class DemosConfig:
    """Stage `demos`: expert trajectories per training environment."""

    trajectories_per_env: int = bounded(200, ge=1, doc="pool size; must be >= repetitions * max(n_traj)")


@dataclass
class TrainConfig:
    """Stage `train`: the shared optimisation settings (appendix E.2)."""

    iterations: int = bounded(10_000, ge=1)
    batch_size: int = bounded(64, ge=1, doc="transitions per member per iteration, split evenly over training environments")
    learning_rate: float = bounded(1e-3, gt=0.0)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    """Every network of every method, unless the method's ``networks`` names the role."""
    log_every: int = bounded(100, ge=1, doc="iterations between recorded training-curve points")
    on_nonfinite: str = bounded("error", choices=("error", "mark_failed"),
                                doc="a member whose loss is non-finite or diverges stops the run, or is marked failed")
    divergence_factor: float = bounded(1e6, ge=0.0, doc="a member diverges when a logged window's mean |loss| "
                                       "exceeds this times its loss at iteration 0 (at least 1); 0 = off")


@dataclass
class IRMConfig:
    """IRMv1 (appendix D): sum_e R_e + lambda * (dR_e/dw at w=1)^2."""

    penalty_weight: float = bounded(10.0, ge=0.0, doc="lambda after annealing")
    anneal_iters: int = bounded(1000, ge=0, doc="iterations with weight `anneal_weight` before lambda applies")
    anneal_weight: float = bounded(1.0, ge=0.0)
    rescale: bool = bounded(True, doc="divide the loss by lambda once it applies (as in Arjovsky et al.'s code)")


@dataclass
class EBMConfig:
    """Stage `ebm`, appendix B / Algorithm 1 (control tasks; `ebm_mimic` holds MIMIC's values)."""

    network: NetworkConfig = field(default_factory=lambda: NetworkConfig(activation="relu"))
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
    divergence_factor: float = bounded(1e6, ge=0.0, doc="a member's fit diverges when its energies' magnitude "
                                       "exceeds this times their first iteration's (at least 1); 0 = off")


@dataclass
class EvaluateConfig:
    """Stage `evaluate`: rollouts of every member."""

    test_episodes: int = bounded(300, ge=1)
    train_episodes: int = bounded(300, ge=0, doc="episodes in training environment 0 (Figure 6); 0 to skip")
    train_split_envs: list[str] = bounded(["acrobot", "cartpole"],
                                          doc="tasks whose members are also evaluated in training environment 0")
    chunk_slots: int = bounded(5000, ge=1, doc="episodes stepped together (memory bound for pooled envs)")


@dataclass
class ReportConfig:
    """Stage `report`: figures and tables."""

    n_boot: int = bounded(2000, ge=10)
    confidence: float = bounded(0.95, gt=0.0, lt=1.0)
    seed: int = 0
    figure6_env: str = "cartpole"
    figure6_methods: list[str] = bounded(["bc", "bc_irm", "icil"])
    near_expert: float = bounded(0.9, ge=0.0, le=1.0,
                                 doc="scaled training return from which BC counts as near the demonstrator (claim 2)")


MACHINE_CAPABILITIES = ("native", "lower", "default", "avx2", "avx512")
"""`native`: the CPU's best; `lower`: one capability below it; or torch's ATEN_CPU_CAPABILITY names."""


@dataclass
class SetupStudyConfig:
    """The set-up study: the paper's data set-up against the released code's, and each released switch
    alone (reproducibility issue). Each set-up overrides `spurious`; each machine is a CPU capability
    and an operator choice the whole study runs under (the cross-machine reproduction)."""

    envs: list[str] = bounded(["acrobot", "cartpole", "lunarlander"], doc="tasks of the study")
    setups: dict[str, dict[str, Any]] = bounded({}, doc="set-up name -> overrides of `spurious`")
    compared: list[str] = bounded([], doc="set-ups trained with every method of `compared_methods`")
    compared_methods: list[str] = bounded([], doc="methods under the `compared` set-ups")
    switches: list[str] = bounded([], doc="set-ups trained with the methods of `switch_methods`")
    switch_methods: list[str] = bounded([], doc="methods under the `switches` and `test_switches` set-ups")
    test_switches: list[str] = bounded([], doc="set-ups that change only the test environment: the "
                                       "`test_switch_base` set-up's members, evaluated under them")
    test_switch_base: str = bounded("paper", doc="the `compared` set-up whose members the `test_switches` reuse")
    machines: list[str] = bounded(["native"], doc="<capability>-<operators> (or `native`) the study runs under")
    reference_machine: str = bounded("native", doc="the machine the report's figure and verdicts use")
    compare_envs: list[str] = bounded([], doc="tasks the `cross_machine` stage compares; [] = every task of `envs`")


@dataclass
class AtariExperimentConfig:
    """The Atari experiment (BeamRider, appendix E.1-E.2), opt-in: `dvc repro` runs its stages for
    ``tasks`` only. A profile is a set of overrides (dotted params keys -> values, as ``--set``) its
    stages run with: the paper's settings for a GPU, or a reduced budget for a 2-core CPU."""

    tasks: list[str] = bounded([], doc="Atari tasks (envs entries with `atari`) to run; [] = off")
    methods: list[str] = bounded([], doc="methods trained on them")
    profile: str = bounded("reduced", doc="the `profiles` entry the stages run with")
    profiles: dict[str, dict[str, Any]] = bounded({}, doc="profile name -> {dotted params key: value}")


@dataclass
class StudiesConfig:
    """Appendix F: the ablation (Figure 5) and noise-size (Figure 7) studies, and the set-up study."""

    ablation_envs: list[str] = bounded(["cartpole"], doc="tasks of the ablation study (Figure 5, claim 3), each with every variant")
    ablation_methods: list[str] = bounded([],
                                          doc="variants trained beside the grid's methods (Figure 5 adds icil and bc)")
    noise_env: str = "cartpole"
    noise_n_traj: int = bounded(5, ge=1)
    noise_sizes: list[int] = bounded([3, 6, 9, 12], doc="numbers of noise variables (Figure 7)")
    noise_methods: list[str] = bounded([], doc="methods of Figure 7 (the paper: ICIL, BC, EDM)")
    setup: SetupStudyConfig = field(default_factory=SetupStudyConfig)


@dataclass
class MimicSyntheticConfig:
    """Stage `mimic_synthetic`: a synthetic cohort written in MIMIC-III v1.4's schema."""

    n_subjects: int = bounded(7500, ge=1, doc="subjects generated (about 88% end up in the cohort)")
    file_style: str = bounded("upper_gz", choices=("upper_gz", "lower_csv"),
                              doc="NAME.csv.gz with upper-case headers (full release) or NAME.csv lower-case (demo)")
    simulated_hours: int = bounded(48, ge=24, doc="hours of each ICU stay with charted events")
    seed: int = bounded(0, ge=0)


@dataclass
class MimicCohortConfig:
    """Cohort criteria, applied in this order (each count goes to the data card)."""

    min_age: float = bounded(18.0, ge=0.0, doc="adults: age at INTIME in years")
    age_cap: float = bounded(91.4, gt=0.0, doc="ages above 89 are shown as ~300 in MIMIC-III; they become this")
    first_admission_only: bool = bounded(True, doc="only each subject's first hospital admission")
    first_icu_stay_only: bool = bounded(True, doc="only the first ICU stay of the admission")
    exclude_units: list[str] = bounded(["NICU"], doc="FIRST_CAREUNIT values left out")
    min_icu_hours: float = bounded(12.0, ge=0.0, doc="minimum ICU length of stay")
    max_icu_hours: float = bounded(0.0, ge=0.0, doc="maximum ICU length of stay; 0 = no limit")
    hours: int = bounded(24, ge=2, doc="trajectory length: the first `hours` hours after INTIME")


@dataclass
class MimicReaderConfig:
    """Streaming of CHARTEVENTS / LABEVENTS."""

    memory_limit_mb: int = bounded(3000, ge=64, doc="peak memory bound of the extraction (fits a 16 GB laptop)")
    lab_hours_before: float = bounded(6.0, ge=0.0, doc="labs this many hours before INTIME count as hour 0")


@dataclass
class MimicFeaturesConfig:
    """Observation windows."""

    window: int = bounded(4, ge=1, doc="hours concatenated into one observation (4 x 52 = 208)")
    padding: str = bounded("repeat_first", choices=("repeat_first", "zeros", "drop"),
                           doc="hours before hour 0 of the window: repeat hour 0, the training mean (0), or "
                               "start each trajectory at hour window-1")


@dataclass
class MimicEnvironmentsConfig:
    """Three disjoint random patient sets and their spurious channels."""

    sizes: list[int] = bounded([2000, 2000, 2000], doc="patients in training env 0, training env 1, test env")
    train_p: list[float] = bounded([0.1, 0.2], doc="P(channel = action) in each training environment")
    test_p: float = bounded(0.8, ge=0.0, le=1.0, doc="P(channel = action) in the test environment")
    n_channels: int = bounded(20, ge=0, doc="spurious channels appended to every observation")
    otherwise: str = bounded("opposite", choices=("opposite", "random"),
                             doc="a channel not equal to the action is the opposite action or a fair random bit")
    on_too_few: str = bounded("shrink", choices=("shrink", "error"),
                              doc="cohort smaller than sum(sizes): shrink the sizes proportionally (warning) or stop")
    seed: int = bounded(0, ge=0)


@dataclass
class MimicEvaluateConfig:
    """Stage `mimic_evaluate`: metrics on every step of the test environment."""

    average_precision: str = bounded("macro", choices=("macro", "positive"),
                                     doc="AP averaged over both classes (released code) or of the ventilated class")


@dataclass
class MimicConfig:
    """The healthcare experiment (appendix E.1): extraction, environments and members."""

    source: str = bounded("data/mimic/synthetic", doc="folder of MIMIC-III v1.4 tables (default: the synthetic one)")
    methods: list[str] = bounded(["bc", "bc_irm", "icil"], doc="methods trained (keys of `methods`)")
    repetitions: int = bounded(10, ge=1)
    synthetic: MimicSyntheticConfig = field(default_factory=MimicSyntheticConfig)
    cohort: MimicCohortConfig = field(default_factory=MimicCohortConfig)
    reader: MimicReaderConfig = field(default_factory=MimicReaderConfig)
    features: MimicFeaturesConfig = field(default_factory=MimicFeaturesConfig)
    environments: MimicEnvironmentsConfig = field(default_factory=MimicEnvironmentsConfig)
    evaluate: MimicEvaluateConfig = field(default_factory=MimicEvaluateConfig)
    paper_icil: dict[str, float] = field(default_factory=lambda: {"accuracy": 0.855, "roc_auc": 0.856,
                                                                  "average_precision": 0.789})


@dataclass
class RuntimeConfig:
    """Where to run. Never changes results, so no stage lists it as a DVC param."""

    torch_threads: int = bounded(1, ge=1)
    workers: int = bounded(0, ge=0, doc="processes the members of a train/evaluate stage are split over; 0 = one per core")
    device: str = bounded("auto", choices=("auto", "cpu", "cuda"), doc="auto = CUDA when present")
    operators: str = bounded("auto", choices=("auto", "ours", "torch"),
                             doc="our CPU operators (auto: where they build and pass a self-check) or torch's")
    progress: bool = True
    executor: str = bounded("local", choices=("local", "ray"),
                            doc="local worker processes, or Ray tasks on the cluster at ray_address (docs/cluster.md)")
    ray_address: str = bounded("auto", doc="the Ray cluster: host:port of its head, ray://host:port, auto (RAY_ADDRESS "
                                           "or the cluster `ray start` runs here) or local (a private one-machine instance)")
    ray_retries: int = bounded(2, ge=0, doc="times Ray reruns a member group whose worker died")

    def n_workers(self) -> int:
        """``workers``, with 0 resolved to the number of cores."""
        return self.workers or os.cpu_count() or 1


@dataclass
class TrackingConfig:
    """MLflow. The store is sqlite:///<repo>/mlflow.db unless MLFLOW_TRACKING_URI is set."""

    enabled: bool = True
    experiment_prefix: str = "icil"


# --------------------------------------------------------------------------- validation


def _check_value(path: str, value: Any, meta: dict[str, Any]) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"params.yaml key '{path}': {value!r} is not a finite number")
    if isinstance(value, list):
        for i, item in enumerate(value):
            if isinstance(item, float) and not math.isfinite(item):
                raise ConfigError(f"params.yaml key '{path}[{i}]': {item!r} is not a finite number")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"params.yaml key '{path}': {value!r} is not one of {list(choices)}")
    if isinstance(value, list):
        for i, item in enumerate(value):
            if isinstance(item, (int, float)) and not isinstance(item, bool):
                _check_bounds(f"{path}[{i}]", item, meta)
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return
    _check_bounds(path, value, meta)


def _check_bounds(path: str, value: float, meta: dict[str, Any]) -> None:
    for op, bound, ok in (
        (">=", meta.get("ge"), lambda v, b: v >= b),
        (">", meta.get("gt"), lambda v, b: v > b),
        ("<=", meta.get("le"), lambda v, b: v <= b),
        ("<", meta.get("lt"), lambda v, b: v < b),
    ):
        if bound is not None and not ok(value, bound):
            raise ConfigError(f"params.yaml key '{path}': must be {op} {bound}, got {value!r}")


def validate(obj: Any, path: str) -> None:
    """Check every bounded field of the dataclass tree ``obj``; ``path`` is its params key."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            _check_value(f"{path}.{f.name}", value, dict(f.metadata))
            validate(value, f"{path}.{f.name}")
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_value(f"{path}.{k}", v, {})
            validate(v, f"{path}.{k}")


def parse_section(raw: Any, schema: type[T], path: str) -> T:
    """Merge ``raw`` (a mapping from params.yaml) onto ``schema``'s defaults and validate it."""
    if raw is None:
        raw = {}
    if not isinstance(raw, (dict, DictConfig)):
        raise ConfigError(f"params.yaml key '{path}': expected a mapping, got {type(raw).__name__}")
    try:
        merged = OmegaConf.merge(OmegaConf.structured(schema), raw)
        obj = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or ""
        full = f"{path}.{key}" if key else path
        msg = str(err).splitlines()[0]
        raise ConfigError(f"params.yaml key '{full}': {msg}") from None
    validate(obj, path)
    return obj  # type: ignore[return-value]


def read_params(path: Path, overrides: list[str] | None = None) -> dict[str, Any]:
    """The whole params file as plain containers (interpolations resolved), with dotlist
    ``overrides`` such as ``spurious.n_noise=9`` applied on top."""
    if not path.exists():
        raise ConfigError(f"params file not found: {path}")
    try:
        cfg = OmegaConf.load(path)
        if overrides:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        data = OmegaConf.to_container(cfg, resolve=True)
    except Exception as err:  # yaml or interpolation errors
        raise ConfigError(f"cannot read params file {path}: {err}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"params file {path} must hold a mapping at the top level")
    return data
