"""The versioned on-disk demonstration format (one ``.npz`` per task) and per-member selection.

Layout (N transitions, P episodes, D observation dims, S raw-state dims):

=====================  =============  =====================================================
array                  shape / dtype  meaning
=====================  =============  =====================================================
observations           [N, D] f32     state followed by the spurious noise variables
next_observations      [N, D] f32     the observation ``next_state_horizon`` steps later
states                 [N, S] f32     the raw state behind ``observations``
actions                [N] i64        the expert's action
env_ids                [N] i64        training environment of the transition
episode_ids            [N] i64        index into the episode arrays below
episode_env            [P] i64        training environment of each episode
episode_rank           [P] i64        position of the episode in its environment's pool
episode_returns        [P] f64        undiscounted return of the episode
episode_lengths        [P] i64        steps of the episode
=====================  =============  =====================================================

``meta`` (a JSON string in the archive) holds the format version, the task, and the factor
matrices of the training environments.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from icil.atomic import atomic_file

if TYPE_CHECKING:
    from icil.data.frames import FrameDemonstrations

FORMAT_VERSION = 1
ARRAYS: dict[str, tuple[int, str]] = {
    "observations": (2, "f"), "next_observations": (2, "f"), "states": (2, "f"),
    "actions": (1, "i"), "env_ids": (1, "i"), "episode_ids": (1, "i"),
    "episode_env": (1, "i"), "episode_rank": (1, "i"),
    "episode_returns": (1, "f"), "episode_lengths": (1, "i"),
}
PER_TRANSITION = ("observations", "next_observations", "states", "actions", "env_ids", "episode_ids")
PER_EPISODE = ("episode_env", "episode_rank", "episode_returns", "episode_lengths")


class DemoFormatError(ValueError):
    """A demonstration file is missing, corrupt, or of another format version."""


@dataclass(frozen=True)
class EpisodeTable:
    """What every demonstration set holds besides its observations (shapes in the module doc): per
    transition its action, environment and episode; per episode its environment, rank in that
    environment's pool, return and length."""

    actions: np.ndarray
    env_ids: np.ndarray
    episode_ids: np.ndarray
    episode_env: np.ndarray
    episode_rank: np.ndarray
    episode_returns: np.ndarray
    episode_lengths: np.ndarray

    @property
    def n_envs(self) -> int:
        return int(self.episode_env.max()) + 1

    def episodes_per_env(self) -> np.ndarray:
        """Episodes in each training environment's pool, int64 [E]."""
        return np.bincount(self.episode_env, minlength=self.n_envs)

    def select(self, env: int, ranks: range) -> np.ndarray:
        """Transition indices (int64 [n]) of environment ``env``'s episodes whose rank is in ``ranks``."""
        return select_transitions(self.episode_env, self.episode_rank, self.episode_ids, env, ranks)


@dataclass(frozen=True)
class Demonstrations(EpisodeTable):
    """Expert transitions of every training environment of one task, with their observations as
    vectors (shapes in the module doc)."""

    observations: np.ndarray
    next_observations: np.ndarray
    states: np.ndarray
    meta: dict[str, Any]

    @property
    def obs_dim(self) -> int:
        return self.observations.shape[1]

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.observations.shape[1:])


def select_transitions(episode_env: np.ndarray, episode_rank: np.ndarray, episode_ids: np.ndarray, env: int,
                       ranks: range) -> np.ndarray:
    """Transition indices (int64 [n]) of environment ``env``'s episodes whose rank is in ``ranks``."""
    wanted = np.flatnonzero((episode_env == env) & np.isin(episode_rank, np.asarray(ranks)))
    if len(wanted) != len(ranks):
        raise DemoFormatError(
            f"environment {env} has {int((episode_env == env).sum())} episodes; "
            f"ranks {ranks.start}..{ranks.stop - 1} were asked for")
    return np.flatnonzero(np.isin(episode_ids, wanted))


def save(demos: Demonstrations, path: Path) -> None:
    """Write ``demos`` to ``path`` atomically (temp file in the same folder, then rename)."""
    write_archive(path, {**demos.meta, "format_version": FORMAT_VERSION}, {k: getattr(demos, k) for k in ARRAYS})


def load(path: Path) -> "Demonstrations | FrameDemonstrations":
    """Read and check a demonstration file, of vectors or (``kind: frames``) of frames
    (:mod:`icil.data.frames`); any problem raises :class:`DemoFormatError` naming it."""
    contents, meta = read_archive(path)
    if meta.get("kind") == "frames":
        from icil.data import frames

        return frames.checked(path, contents, meta)
    if meta.get("format_version") != FORMAT_VERSION:
        raise DemoFormatError(f"demonstration file {path} has format version {meta.get('format_version')}, "
                              f"expected {FORMAT_VERSION}; re-run the demos stage")
    check_arrays(path, contents, ARRAYS, (PER_TRANSITION, PER_EPISODE))
    for name, (_, kind) in ARRAYS.items():
        if kind == "f" and not np.isfinite(contents[name]).all():
            row = int(np.flatnonzero(~np.isfinite(contents[name]).reshape(len(contents[name]), -1).all(1))[0])
            raise DemoFormatError(f"demonstration file {path}: array {name!r} has non-finite values (first in row {row})")
    if contents["episode_ids"].size and contents["episode_ids"].max() >= len(contents["episode_env"]):
        raise DemoFormatError(f"demonstration file {path}: episode_ids point past the episode table")
    return Demonstrations(meta=meta, **contents)


def write_archive(path: Path, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """``arrays`` and the JSON ``meta`` as one ``.npz`` at ``path``, atomically (temp file, then rename)."""
    with atomic_file(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, meta=np.array(json.dumps(meta)), **arrays)


def read_archive(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays and the meta of a demonstration ``.npz``; a missing or unreadable file raises
    DemoFormatError naming it (a missing meta reads as {})."""
    if not path.exists():
        raise DemoFormatError(f"demonstration file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as archive:
            contents = {k: archive[k] for k in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise DemoFormatError(f"cannot read demonstration file {path}: {err}") from None
    try:
        meta = json.loads(str(contents.pop("meta"))) if "meta" in contents else {}
    except json.JSONDecodeError as err:
        raise DemoFormatError(f"demonstration file {path}: its meta is not valid JSON ({err})") from None
    if not isinstance(meta, dict):
        raise DemoFormatError(f"demonstration file {path}: its meta is a JSON {type(meta).__name__}, not an object")
    return contents, meta


def check_arrays(path: Path, contents: dict[str, np.ndarray], arrays: dict[str, tuple[int, str]],
                 groups: tuple[tuple[str, ...], ...]) -> None:
    """Every array of ``arrays`` is present with its dimensions and dtype kind, and the arrays of each
    group agree in length; else DemoFormatError naming ``path``."""
    missing = sorted(set(arrays) - set(contents))
    if missing:
        raise DemoFormatError(f"demonstration file {path} lacks arrays {missing}")
    for name, (ndim, kind) in arrays.items():
        arr = contents[name]
        if arr.ndim != ndim or arr.dtype.kind != kind:
            raise DemoFormatError(f"demonstration file {path}: array {name!r} has shape {arr.shape} "
                                  f"and dtype {arr.dtype}, expected {ndim}-d of kind {kind!r}")
    for group in groups:
        sizes = {name: len(contents[name]) for name in group}
        if len(set(sizes.values())) != 1:
            raise DemoFormatError(f"demonstration file {path}: arrays disagree in length: {sizes}")


def transitions(obs: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Pair observations [T+1, D] of one episode into (start index [n], target index [n]).

    Horizon 1 gives every step (o_t, o_{t+1}); horizon h keeps every h-th step with o_{t+h}
    (the released code's ``SAMPLING_RATE``).
    """
    starts = np.arange(0, len(obs) - horizon, horizon)
    return starts, starts + horizon
