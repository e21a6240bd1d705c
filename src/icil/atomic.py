"""Outputs written atomically: into a temp file or folder beside the output, renamed onto it only when
complete, so that a stopped or killed writer never leaves a half-written output that looks complete.

Temps are named ``.<output>.<pid>.<random>.tmp`` (``.old`` for an output being replaced): the next
writer of the same output removes those whose process is gone (a ``kill -9`` runs no clean-up), and
a writer stopped by an exception or a signal that Python sees (:func:`icil.stage.setup` turns SIGTERM
and SIGHUP into an exit) removes its own. Files and folders get the user's permissions (the umask),
not ``tempfile``'s private 0600 / 0700.
"""

from __future__ import annotations

import glob
import os
import secrets
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _temp(out: Path, kind: str) -> Path:
    return out.parent / f".{out.name}.{os.getpid()}.{secrets.token_hex(4)}.{kind}"


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def sweep_stale(out: Path) -> list[Path]:
    """Remove the temps of ``out`` left by writers that no longer run; returns what it removed."""
    removed = []
    for kind in ("tmp", "old"):
        for leftover in out.parent.glob(f".{glob.escape(out.name)}.*.*.{kind}"):
            pid = leftover.name[len(out.name) + 2:].split(".", 1)[0]
            if pid.isdigit() and int(pid) != os.getpid() and not process_alive(int(pid)):
                _remove(leftover)
                removed.append(leftover)
    return removed


@contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """Yield a temp path beside ``path`` to write; on success it is renamed onto ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(path)
    tmp = _temp(path, "tmp")
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path, text: str) -> None:
    with atomic_file(path) as tmp:
        tmp.write_text(text)


@contextmanager
def atomic_dir(out: Path) -> Iterator[Path]:
    """Yield a temp folder beside ``out``; on success it replaces ``out`` (the old one is renamed aside
    first and removed after, so that ``out`` is missing only between two renames)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    sweep_stale(out)
    tmp, old = _temp(out, "tmp"), _temp(out, "old")
    tmp.mkdir(mode=0o777 & ~_umask())
    try:
        yield tmp
        if out.exists():
            os.replace(out, old)
        os.replace(tmp, out)
    finally:
        for leftover in (tmp, old):
            if leftover.exists():
                _remove(leftover)
