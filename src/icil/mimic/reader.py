"""Chunked streaming of MIMIC-III tables, keeping only the rows the extraction needs.

CHARTEVENTS has 330 million rows, so no table is loaded whole: each is read in chunks of
:func:`chunk_rows` rows (derived from ``mimic.reader.memory_limit_mb``), only the needed columns,
and each chunk is filtered (cohort stays, needed item ids) before the next is read. A tqdm bar per
table follows the bytes read from the (possibly compressed) file.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from pathlib import Path

import pandas as pd
from tqdm.auto import tqdm

from icil.mimic.schema import DATE_COLUMNS, TIME_TEXT, MimicInputError

RAW_ROW_BYTES = 600
"""Bytes pandas needs per parsed row of the read columns (strings as objects), measured generously."""
CHUNK_SHARE = 0.25
"""Share of the memory bound one parsed chunk may take (the rest: kept rows, parser buffers)."""
KEPT_SHARE = 0.5
"""Share of the memory bound the kept rows of all tables may take before the reader stops."""
DTYPES = {"SUBJECT_ID": "float64", "HADM_ID": "float64", "ICUSTAY_ID": "float64", "ITEMID": "float64",
          "VALUE": "string", "VALUENUM": "float64", "ERROR": "float64", "FIRST_CAREUNIT": "string",
          "DBSOURCE": "string"}


class MemoryBoundError(RuntimeError):
    """The kept rows outgrow ``mimic.reader.memory_limit_mb``."""


def chunk_rows(memory_limit_mb: int) -> int:
    """Rows per chunk so that one parsed chunk stays within :data:`CHUNK_SHARE` of the bound."""
    return max(10_000, int(memory_limit_mb * 2**20 * CHUNK_SHARE / RAW_ROW_BYTES))


def to_times(values: pd.Series, path: Path, column: str) -> pd.Series:
    """MIMIC timestamps (``YYYY-MM-DD HH:MM:SS``, also without seconds; empty = NaT) as datetimes; any
    other text stops naming the file and the column (rather than turning into blanks)."""
    times = pd.to_datetime(values, format="ISO8601", errors="coerce")
    unparsed = values[times.isna() & values.notna()].astype(str).str.strip()
    unparsed = unparsed[unparsed != ""]
    if len(unparsed):
        raise MimicInputError(f"MIMIC-III file {path}, column {column}: {unparsed.iloc[0]!r} is not a time "
                              f"(expected {TIME_TEXT}; {len(unparsed)} such values in this part of the file)")
    return times


def parse_times(df: pd.DataFrame, path: Path) -> pd.DataFrame:
    """Parse the MIMIC timestamp columns of ``df``, read from ``path`` (:func:`to_times`)."""
    for col in DATE_COLUMNS:
        if col in df:
            df[col] = to_times(df[col], path, col)
    return df


def stream(path: Path, columns: tuple[str, ...], memory_limit_mb: int,
           keep: Callable[[pd.DataFrame], dict[str, pd.DataFrame]], progress: bool = True,
           kept_budget: list[int] | None = None) -> dict[str, pd.DataFrame]:
    """Read ``columns`` of the table at ``path`` chunk by chunk; ``keep`` turns each chunk
    (upper-case column names, timestamps still text) into named frames of the rows to keep, and
    each name's frames are concatenated.

    ``kept_budget`` (a one-element list of bytes left, shared by the tables of one extraction)
    bounds the kept rows; running out raises :class:`MemoryBoundError` naming the table."""
    wanted = set(columns)
    dtype = {c: DTYPES[c] for c in columns if c in DTYPES}
    parts: dict[str, list[pd.DataFrame]] = {}
    size = path.stat().st_size
    try:
        with open(path, "rb") as raw, tqdm.wrapattr(raw, "read", total=size, desc=f"read {path.name}",
                                                    disable=not progress, mininterval=2.0) as fh:
            reader = pd.read_csv(fh, compression="gzip" if path.name.endswith(".gz") else None,
                                 usecols=lambda c: c.strip().upper() in wanted, chunksize=chunk_rows(memory_limit_mb),
                                 dtype={k.lower(): v for k, v in dtype.items()} | dtype)
            for chunk in reader:
                chunk.columns = [c.strip().upper() for c in chunk.columns]
                for name, kept in keep(chunk).items():
                    parts.setdefault(name, []).append(kept)
                    if kept_budget is not None:
                        kept_budget[0] -= int(kept.memory_usage(deep=True).sum())
                        if kept_budget[0] < 0:
                            raise MemoryBoundError(
                                f"rows kept from {path} exceed the memory bound; raise "
                                f"mimic.reader.memory_limit_mb ({memory_limit_mb} MB)")
    except (OSError, EOFError, UnicodeDecodeError, zlib.error, pd.errors.ParserError) as err:
        raise MimicInputError(f"cannot read MIMIC-III file {path}: {err}") from None
    return {name: pd.concat(frames, ignore_index=True) for name, frames in parts.items()}


def read_table(path: Path, columns: tuple[str, ...], memory_limit_mb: int, progress: bool = True) -> pd.DataFrame:
    """A small table (PATIENTS, ADMISSIONS, ICUSTAYS) whole, with parsed timestamps."""
    table = stream(path, columns, memory_limit_mb, lambda c: {"rows": c}, progress).get("rows")
    if table is None:
        raise MimicInputError(f"MIMIC-III file {path} has a header but no rows")
    return parse_times(table, path)


