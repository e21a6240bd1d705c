"""Worker processes start with glibc's malloc on transparent huge pages; this process's environment is kept."""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

import pytest

from icil.nn.allocator import HUGE_PAGES_TUNABLE, huge_pages_for_workers


def _worker_tunables(_: int) -> str | None:
    return os.environ.get("GLIBC_TUNABLES")


@pytest.mark.parametrize("before", [None, "glibc.malloc.arena_max=2"])
def test_workers_get_the_tunable_and_the_environment_is_restored(before: str | None,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    if before is None:
        monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    else:
        monkeypatch.setenv("GLIBC_TUNABLES", before)
    with huge_pages_for_workers(), ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        (seen,) = pool.map(_worker_tunables, [0])
    assert seen == (HUGE_PAGES_TUNABLE if before is None else f"{before}:{HUGE_PAGES_TUNABLE}")
    assert os.environ.get("GLIBC_TUNABLES") == before


def test_environment_restored_after_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("GLIBC_TUNABLES", raising=False)
    with pytest.raises(RuntimeError), huge_pages_for_workers():
        raise RuntimeError("a worker failed")
    assert "GLIBC_TUNABLES" not in os.environ
