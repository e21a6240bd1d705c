"""Train, save, load and batch-query the SB3 demonstrators (DQN / PPO on the raw state)."""

from __future__ import annotations

import copy
import inspect
import json
import os
import pickle
import re
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import (
    VecEnv,
    VecNormalize,
    sync_envs_normalization,
)
from tqdm import tqdm

from icil.atomic import atomic_file

ALGOS: dict[str, type[BaseAlgorithm]] = {"dqn": DQN, "ppo": PPO}

MODEL_FILE = "model.zip"
VECNORMALIZE_FILE = "vecnormalize.pkl"

_SCHEDULE_KEYS = ("learning_rate", "clip_range")
_RESERVED_KEYS = ("env", "seed", "device", "verbose", "_init_setup_model")
_MAX_EVAL_ENVS = 10
_EVAL_SEED_OFFSET = 10_000


@dataclass(frozen=True)
class ExpertTrainResult:
    """Outcome of `train_expert`.

    `kept_timesteps` is when the saved model was taken: the stopping point if
    `reached_target`, else the best periodic evaluation.
    `eval_history` holds (timesteps, mean return, std return) per evaluation.
    """

    timesteps: int
    reached_target: bool
    best_eval_mean: float
    kept_timesteps: int
    eval_history: list[tuple[int, float, float]]
    wall_seconds: float


def _plain(value: Any) -> Any:
    """Deep-convert mappings / sequences (e.g. OmegaConf containers) to dict / list."""
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, Sequence) and not isinstance(value, str):
        return [_plain(v) for v in value]
    return value


def quiet_logger() -> Any:
    """An SB3 logger that writes nowhere (SB3's default creates a /tmp/SB3-<date> folder per run and
    leaves it behind; our callbacks report progress)."""
    from stable_baselines3.common.logger import Logger

    return Logger(folder=None, output_formats=[])


def _parse_schedule(key: str, value: Any) -> Any:
    """`"lin_1e-3"` -> schedule decaying linearly from 1e-3 (progress 1) to 0 (progress 0)."""
    if not (isinstance(value, str) and value.startswith("lin_")):
        return value
    try:
        start = float(value[len("lin_") :])
    except ValueError as err:
        raise ValueError(f"hyperparameter {key!r}: bad linear schedule {value!r} (want e.g. 'lin_1e-3')") from err
    return LinearSchedule(start, 0.0, 1.0)


def build_kwargs(algo: str, hyperparams: Mapping[str, Any]) -> dict[str, Any]:
    """Check YAML-style hyperparameters against the SB3 constructor and resolve schedules."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algo {algo!r}; expected one of {sorted(ALGOS)}")
    accepted = set(inspect.signature(ALGOS[algo].__init__).parameters) - {"self", *_RESERVED_KEYS}
    kwargs: dict[str, Any] = {"policy": "MlpPolicy"}
    for key, value in _plain(hyperparams).items():
        if key in _RESERVED_KEYS:
            raise ValueError(f"hyperparameter {key!r} is set by train_expert, not by hyperparams")
        if key not in accepted:
            raise ValueError(f"unknown {algo.upper()} hyperparameter {key!r}")
        kwargs[key] = _parse_schedule(key, value) if key in _SCHEDULE_KEYS else value
    return kwargs


RUN_DEPENDENT_PARAMS = ["start_time", "ep_info_buffer", "ep_success_buffer"]
"""What SB3 saves that depends on when and how fast training ran (wall-clock start, episode
timestamps), not on the weights: left out of the saved model."""
MACHINE_DEPENDENT_ENTRIES = ("system_info.txt",)
"""Zip entries describing the machine that saved the model (OS, versions), left out."""
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def save_model(model: BaseAlgorithm, path: Path) -> None:
    """Save an SB3 model so that the file's bytes depend on its weights and settings only: no wall
    times, no machine description, no memory addresses (in the human-readable reprs that SB3 writes beside
    each serialized object, which its loader ignores), fixed zip timestamps and entry order."""
    raw = path.with_name(f".{path.name}.raw.zip")
    try:
        model.save(raw, exclude=RUN_DEPENDENT_PARAMS)
        with zipfile.ZipFile(raw) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
            for name in sorted(src.namelist()):
                if name in MACHINE_DEPENDENT_ENTRIES:
                    continue
                info = zipfile.ZipInfo(name, date_time=ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                content = src.read(name)
                if name == "data":  # object reprs beside each ':serialized:' value name memory addresses
                    content = re.sub(rb" at 0x[0-9a-f]+", b"", content)
                dst.writestr(info, content)
    finally:
        raw.unlink(missing_ok=True)


def _atomic_save(save: Callable[[Path], None], path: Path) -> None:
    """Run `save(tmp)` on a temp file beside `path`, fsync it, then rename it onto `path`."""
    with atomic_file(path) as tmp:
        save(tmp)
        with tmp.open("rb") as handle:
            os.fsync(handle.fileno())


class _Progress(BaseCallback):
    """tqdm bar over environment steps."""

    def __init__(self, total: int) -> None:
        super().__init__()
        self._total = total
        self._bar: tqdm | None = None

    def _on_training_start(self) -> None:
        self._bar = tqdm(total=self._total, unit="step", dynamic_ncols=True)

    def _on_step(self) -> bool:
        assert self._bar is not None
        self._bar.update(self.num_timesteps - self._bar.n)
        return True

    def _on_training_end(self) -> None:
        assert self._bar is not None
        self._bar.close()


class _EvalStop(BaseCallback):
    """Evaluate every `eval_every` env steps; stop at the first mean >= target; snapshot the best."""

    def __init__(self, eval_env: VecEnv, eval_every: int, eval_episodes: int, target_return: float) -> None:
        super().__init__()
        self.eval_env = eval_env
        self.eval_every = eval_every
        self.eval_episodes = eval_episodes
        self.target_return = target_return
        self.history: list[tuple[int, float, float]] = []
        self.reached = False
        self.best_mean = -np.inf
        self.best_timesteps = 0
        self._best_state: tuple[dict[str, torch.Tensor], Any] | None = None
        self._next_eval = eval_every

    def _on_step(self) -> bool:
        if self.num_timesteps < self._next_eval:
            return True
        self._next_eval = (self.num_timesteps // self.eval_every + 1) * self.eval_every
        self.evaluate()
        return not self.reached

    def evaluate(self) -> None:
        """Evaluate the current policy with the training obs normalisation frozen."""
        train_env = self.model.get_env()
        assert train_env is not None
        sync_envs_normalization(train_env, self.eval_env)
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.eval_episodes, deterministic=True)
        self.history.append((self.num_timesteps, float(mean), float(std)))
        self.reached = bool(mean >= self.target_return)
        if mean > self.best_mean:
            self.best_mean, self.best_timesteps = float(mean), self.num_timesteps
            obs_rms = copy.deepcopy(train_env.obs_rms) if isinstance(train_env, VecNormalize) else None
            self._best_state = (copy.deepcopy(self.model.policy.state_dict()), obs_rms)

    def restore_best(self) -> None:
        """Put the best evaluated weights (and obs statistics) back into the model."""
        assert self._best_state is not None
        state, obs_rms = self._best_state
        self.model.policy.load_state_dict(state)
        train_env = self.model.get_env()
        if isinstance(train_env, VecNormalize):
            train_env.obs_rms = obs_rms


def train_expert(
    env_id: str,
    algo: str,
    hyperparams: Mapping[str, Any],
    max_timesteps: int,
    target_return: float,
    eval_every: int,
    eval_episodes: int,
    seed: int,
    n_envs: int,
    normalize_obs: bool,
    out_dir: Path,
    progress: bool = True,
) -> ExpertTrainResult:
    """Train an SB3 expert from scratch until a periodic evaluation reaches `target_return`.

    Stale outputs are removed first; then `out_dir/vecnormalize.pkl` (if `normalize_obs`) and
    `out_dir/model.zip` are written atomically, model.zip last, so its presence marks a finished run.
    """
    if max_timesteps <= 0 or eval_every <= 0 or eval_episodes <= 0 or n_envs <= 0:
        raise ValueError("max_timesteps, eval_every, eval_episodes and n_envs must be positive")
    kwargs = build_kwargs(algo, hyperparams)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model_path, vecnorm_path = out_dir / MODEL_FILE, out_dir / VECNORMALIZE_FILE
    model_path.unlink(missing_ok=True)
    vecnorm_path.unlink(missing_ok=True)

    start = time.perf_counter()
    env: VecEnv = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    eval_env: VecEnv = make_vec_env(env_id, n_envs=min(eval_episodes, _MAX_EVAL_ENVS), seed=seed + _EVAL_SEED_OFFSET)
    if normalize_obs:
        env = VecNormalize(env, norm_obs=True, norm_reward=False)
        eval_env = VecNormalize(eval_env, training=False, norm_obs=True, norm_reward=False)
    try:
        model = ALGOS[algo](env=env, seed=seed, device="cpu", verbose=0, **kwargs)
        model.set_logger(quiet_logger())
        evaluator = _EvalStop(eval_env, eval_every, eval_episodes, target_return)
        callbacks: list[BaseCallback] = [evaluator] + ([_Progress(max_timesteps)] if progress else [])
        model.learn(total_timesteps=max_timesteps, callback=CallbackList(callbacks))
        if not evaluator.reached and (not evaluator.history or evaluator.history[-1][0] != model.num_timesteps):
            evaluator.evaluate()  # the final model counts as a candidate too
        kept = model.num_timesteps
        if not evaluator.reached:
            evaluator.restore_best()
            kept = evaluator.best_timesteps
        if isinstance(env, VecNormalize):
            _atomic_save(lambda p: env.save(str(p)), vecnorm_path)
        _atomic_save(lambda p: save_model(model, p), model_path)
    finally:
        env.close()
        eval_env.close()
    return ExpertTrainResult(
        timesteps=int(model.num_timesteps),
        reached_target=bool(evaluator.reached),
        best_eval_mean=evaluator.best_mean,
        kept_timesteps=int(kept),
        eval_history=evaluator.history,
        wall_seconds=time.perf_counter() - start,
    )


SAFE_GLOBALS = frozenset({
    ("numpy", "dtype"), ("numpy", "ndarray"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.numeric", "_frombuffer"), ("numpy.core.numeric", "_frombuffer"),
    ("numpy.random._pickle", "__generator_ctor"), ("numpy.random._pickle", "__bit_generator_ctor"),
    ("numpy.random._pickle", "__randomstate_ctor"), ("numpy.random._pcg64", "PCG64"),
    ("numpy.random._mt19937", "MT19937"), ("numpy.random.bit_generator", "__pyx_unpickle_SeedSequence"),
    ("numpy.random.bit_generator", "SeedSequence"), ("numpy.random._generator", "Generator"),
    ("gymnasium.spaces.box", "Box"), ("gymnasium.spaces.discrete", "Discrete"),
    ("stable_baselines3.common.vec_env.vec_normalize", "VecNormalize"),
    ("stable_baselines3.common.running_mean_std", "RunningMeanStd"),
    ("collections", "OrderedDict"), ("collections", "deque"),
    ("torch.nn.modules.activation", "ReLU"), ("torch.nn.modules.activation", "Tanh"),
})
"""What an expert's files may hold: arrays, spaces, normalisation statistics, the episode statistics of a
training checkpoint (deques of plain dicts). Unpickling anything else could run code that a crafted
file carries, so it is refused."""


class _SafeUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in SAFE_GLOBALS:
            raise pickle.UnpicklingError(f"refusing to load {module}.{name} (not an array, space or statistics)")
        return super().find_class(module, name)


def safe_unpickle(handle: Any) -> Any:
    """``pickle.load`` restricted to :data:`SAFE_GLOBALS`."""
    return _SafeUnpickler(handle).load()


UNPICKLED_DATA = ("observation_space", "action_space", "_last_obs", "_last_episode_starts", "_last_original_obs",
                  "policy_kwargs", "ep_info_buffer", "ep_success_buffer")
"""Entries of an SB3 zip's ``data`` that are read with :func:`safe_unpickle`."""
TRAINING_ONLY_DATA = ("learning_rate", "lr_schedule", "clip_range", "clip_range_vf", "exploration_schedule", "train_freq",
                      "rollout_buffer_class", "replay_buffer_class", "rollout_buffer_kwargs", "replay_buffer_kwargs",
                      "action_noise")
"""Entries only training reads (schedules, buffers): not unpickled at all; acting does not use them."""


def _zero_schedule(progress_remaining: float) -> float:
    """A schedule for a model that will only act (its optimiser never steps)."""
    return 0.0


def _training_only_placeholder(key: str) -> Any:
    """What stands in for a training-only entry: a schedule, a train frequency, or the buffer defaults."""
    from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

    if key == "train_freq":
        return TrainFreq(1, TrainFrequencyUnit.STEP)
    if key in ("learning_rate", "lr_schedule", "clip_range", "clip_range_vf", "exploration_schedule"):
        return _zero_schedule
    return None


def safe_custom_objects(model_path: Path, algo: type[BaseAlgorithm]) -> dict[str, Any]:
    """SB3's ``custom_objects`` for ``model_path`` such that loading unpickles no foreign object: the
    policy class is the algorithm's own, spaces and arrays go through :func:`safe_unpickle`, training-only
    entries are left out; any other serialized entry is refused (ValueError naming the file and entry)."""
    import base64
    import io

    with zipfile.ZipFile(model_path) as archive:
        data = json.loads(archive.read("data"))
    objects: dict[str, Any] = {}
    for key, item in data.items():
        if not (isinstance(item, dict) and ":serialized:" in item):
            continue
        if key == "policy_class":
            objects[key] = _policy_class(model_path, algo, item[":serialized:"])
        elif key in TRAINING_ONLY_DATA:
            objects[key] = _training_only_placeholder(key)
        elif key in UNPICKLED_DATA:
            try:
                objects[key] = safe_unpickle(io.BytesIO(base64.b64decode(item[":serialized:"])))
            except Exception as err:
                raise ValueError(f"{model_path}: entry {key!r} could not be read safely ({err})") from None
        else:
            raise ValueError(f"{model_path}: entry {key!r} would need arbitrary unpickling; refused")
    return objects


def _policy_class(model_path: Path, algo: type[BaseAlgorithm], serialized: str) -> type:
    """The algorithm's own MLP or CNN policy class that ``serialized`` (a pickled class reference) names,
    read from the pickle's opcodes without running it; any other class is refused."""
    import base64
    import pickletools

    try:
        names = [arg for op, arg, _ in pickletools.genops(base64.b64decode(serialized)) if isinstance(arg, str)]
    except Exception as err:
        raise ValueError(f"{model_path}: unreadable policy class ({err})") from None
    for alias in ("MlpPolicy", "CnnPolicy"):
        cls = algo.policy_aliases[alias]
        if names[-2:] == [cls.__module__, cls.__name__]:
            return cls
    raise ValueError(f"{model_path}: policy {'.'.join(names[-2:])} is not {algo.__name__}'s MlpPolicy or CnnPolicy")


def _detect_algo(model_path: Path) -> type[BaseAlgorithm]:
    """Read the policy class module from an SB3 zip's `data` entry -> DQN or PPO."""
    try:
        with zipfile.ZipFile(model_path) as archive:
            data = json.loads(archive.read("data"))
        module = data["policy_class"]["__module__"]
    except (zipfile.BadZipFile, KeyError, TypeError, ValueError, OSError) as err:
        raise ValueError(f"{model_path}: not a readable SB3 model zip ({err})") from err
    if module.startswith("stable_baselines3.dqn."):
        return DQN
    if module.startswith("stable_baselines3.common.policies"):
        return PPO
    raise ValueError(f"{model_path}: policy {module} is neither a DQN nor a PPO (actor-critic) policy")


class ExpertPolicy:
    """A loaded SB3 expert acting deterministically on batches of raw states."""

    def __init__(self, model: BaseAlgorithm, vecnormalize: VecNormalize | None) -> None:
        self.model = model
        self.vecnormalize = vecnormalize

    @property
    def state_dim(self) -> int:
        """S, the length of one raw state."""
        shape = self.model.observation_space.shape
        assert shape is not None and len(shape) == 1
        return int(shape[0])

    @classmethod
    def load(cls, model_path: Path, vecnormalize_path: Path | None = None) -> ExpertPolicy:
        """Load a DQN or PPO `.zip` and, optionally, the saved VecNormalize statistics."""
        model_path = Path(model_path)
        if not model_path.is_file():
            raise FileNotFoundError(f"expert model not found: {model_path}")
        algo = _detect_algo(model_path)
        custom_objects = safe_custom_objects(model_path, algo)
        try:
            model = algo.load(model_path, device="cpu", custom_objects=custom_objects)
        except Exception as err:
            raise ValueError(f"{model_path}: could not load as {algo.__name__} ({err})") from err
        vecnormalize = None
        if vecnormalize_path is not None:
            vecnormalize_path = Path(vecnormalize_path)
            if not vecnormalize_path.is_file():
                raise FileNotFoundError(f"VecNormalize statistics not found: {vecnormalize_path}")
            try:
                with vecnormalize_path.open("rb") as handle:
                    vecnormalize = safe_unpickle(handle)
            except Exception as err:
                raise ValueError(f"{vecnormalize_path}: not a readable VecNormalize pickle ({err})") from err
            if not isinstance(vecnormalize, VecNormalize):
                raise ValueError(f"{vecnormalize_path}: holds {type(vecnormalize).__name__}, not VecNormalize")
        return cls(model, vecnormalize)

    @property
    def obs_shape(self) -> tuple[int, ...]:
        """The shape of one observation: (S,) for a raw state, (k, H, W) for stacked frames."""
        return tuple(int(d) for d in self.model.observation_space.shape)

    def act(self, states: np.ndarray) -> np.ndarray:
        """Raw states float [N, S] (or stacked frames uint8 [N, k, H, W] for an image expert) ->
        deterministic actions int64 [N] (one batched forward pass)."""
        if len(self.obs_shape) == 3:
            frames = np.asarray(states, dtype=np.uint8)
            if frames.shape[1:] != self.obs_shape:
                raise ValueError(f"frames must have shape [N, {', '.join(map(str, self.obs_shape))}], "
                                 f"got {frames.shape}")
            with torch.inference_mode():
                actions, _ = self.model.policy.predict(frames, deterministic=True)
            return np.asarray(actions, dtype=np.int64).reshape(len(frames))
        states = np.asarray(states, dtype=np.float32)
        if states.ndim != 2 or states.shape[1] != self.state_dim:
            raise ValueError(f"states must have shape [N, {self.state_dim}], got {states.shape}")
        obs = self.vecnormalize.normalize_obs(states) if self.vecnormalize is not None else states
        with torch.inference_mode():
            actions, _ = self.model.policy.predict(obs, deterministic=True)
        return np.asarray(actions, dtype=np.int64).reshape(len(states))
