"""The MIMIC-III v1.4 tables the extraction reads: exact column lists and how to find the files.

Both file styles of the release are accepted: ``NAME.csv.gz`` with upper-case headers (the full
credentialed release) and ``NAME.csv`` with lower-case headers (the public demo). Column names are
upper-cased on reading, so code below only ever sees upper case.
"""

from __future__ import annotations

import gzip
import zlib
from pathlib import Path

TABLES: dict[str, tuple[str, ...]] = {
    "PATIENTS": ("ROW_ID", "SUBJECT_ID", "GENDER", "DOB", "DOD", "DOD_HOSP", "DOD_SSN", "EXPIRE_FLAG"),
    "ADMISSIONS": ("ROW_ID", "SUBJECT_ID", "HADM_ID", "ADMITTIME", "DISCHTIME", "DEATHTIME", "ADMISSION_TYPE",
                   "ADMISSION_LOCATION", "DISCHARGE_LOCATION", "INSURANCE", "LANGUAGE", "RELIGION",
                   "MARITAL_STATUS", "ETHNICITY", "EDREGTIME", "EDOUTTIME", "DIAGNOSIS", "HOSPITAL_EXPIRE_FLAG",
                   "HAS_CHARTEVENTS_DATA"),
    "ICUSTAYS": ("ROW_ID", "SUBJECT_ID", "HADM_ID", "ICUSTAY_ID", "DBSOURCE", "FIRST_CAREUNIT", "LAST_CAREUNIT",
                 "FIRST_WARDID", "LAST_WARDID", "INTIME", "OUTTIME", "LOS"),
    "CHARTEVENTS": ("ROW_ID", "SUBJECT_ID", "HADM_ID", "ICUSTAY_ID", "ITEMID", "CHARTTIME", "STORETIME", "CGID",
                    "VALUE", "VALUENUM", "VALUEUOM", "WARNING", "ERROR", "RESULTSTATUS", "STOPPED"),
    "LABEVENTS": ("ROW_ID", "SUBJECT_ID", "HADM_ID", "ITEMID", "CHARTTIME", "VALUE", "VALUENUM", "VALUEUOM",
                  "FLAG"),
    "PROCEDUREEVENTS_MV": ("ROW_ID", "SUBJECT_ID", "HADM_ID", "ICUSTAY_ID", "STARTTIME", "ENDTIME", "ITEMID",
                           "VALUE", "VALUEUOM", "LOCATION", "LOCATIONCATEGORY", "STORETIME", "CGID", "ORDERID",
                           "LINKORDERID", "ORDERCATEGORYNAME", "SECONDARYORDERCATEGORYNAME",
                           "ORDERCATEGORYDESCRIPTION", "ISOPENBAG", "CONTINUEINNEXTDEPT", "CANCELREASON",
                           "STATUSDESCRIPTION", "COMMENTS_EDITEDBY", "COMMENTS_CANCELEDBY", "COMMENTS_DATE"),
    "D_ITEMS": ("ROW_ID", "ITEMID", "LABEL", "ABBREVIATION", "DBSOURCE", "LINKSTO", "CATEGORY", "UNITNAME",
                "PARAM_TYPE", "CONCEPTID"),
    "D_LABITEMS": ("ROW_ID", "ITEMID", "LABEL", "FLUID", "CATEGORY", "LOINC_CODE"),
}
"""Every column of each table (MIMIC-III v1.4 DDL, mimic-code ``postgres_create_tables.sql``)."""

USED: dict[str, tuple[str, ...]] = {
    "PATIENTS": ("SUBJECT_ID", "DOB"),
    "ADMISSIONS": ("SUBJECT_ID", "HADM_ID", "ADMITTIME"),
    "ICUSTAYS": ("SUBJECT_ID", "HADM_ID", "ICUSTAY_ID", "DBSOURCE", "FIRST_CAREUNIT", "INTIME", "OUTTIME"),
    "CHARTEVENTS": ("ICUSTAY_ID", "ITEMID", "CHARTTIME", "VALUE", "VALUENUM", "ERROR"),
    "LABEVENTS": ("HADM_ID", "ITEMID", "CHARTTIME", "VALUENUM"),
    "PROCEDUREEVENTS_MV": ("ICUSTAY_ID", "STARTTIME", "ITEMID"),
}
"""The columns the extraction reads; a file lacking one of them is refused before any work."""

DATE_COLUMNS = ("DOB", "ADMITTIME", "INTIME", "OUTTIME", "CHARTTIME", "STARTTIME")
TIME_TEXT = "YYYY-MM-DD HH:MM:SS or YYYY-MM-DD HH:MM"


class MimicInputError(ValueError):
    """A MIMIC-III folder lacks a table or column, or a file cannot be read; the message names it."""


def table_path(folder: Path, table: str) -> Path:
    """The file of ``table`` in ``folder`` (``NAME.csv.gz`` or ``NAME.csv``, either name case)."""
    for name in (table, table.lower()):
        for suffix in (".csv.gz", ".csv"):
            path = folder / f"{name}{suffix}"
            if path.is_file():
                return path
    raise MimicInputError(f"MIMIC-III table {table} not found in {folder} (expected {table}.csv.gz or {table}.csv)")


def file_name(table: str, style: str) -> str:
    """The file name of ``table`` in a file ``style``: ``upper_gz`` (``NAME.csv.gz``, the full
    release) or ``lower_csv`` (``NAME.csv``, the demo)."""
    return f"{table}.csv.gz" if style == "upper_gz" else f"{table}.csv"


def read_header(path: Path) -> list[str]:
    """The upper-cased column names in the first line of ``path``; an unreadable file, or one without a
    header or without rows, names itself."""
    opener = gzip.open if path.name.endswith(".gz") else open
    try:
        with opener(path, "rt", newline="") as fh:
            line, first_row = fh.readline(), fh.readline()
    except (OSError, EOFError, UnicodeDecodeError, zlib.error) as err:
        raise MimicInputError(f"cannot read MIMIC-III file {path}: {err}") from None
    if not line.strip():
        raise MimicInputError(f"MIMIC-III file {path} is empty (no header line)")
    if not first_row.strip():
        raise MimicInputError(f"MIMIC-III file {path} has a header but no rows")
    return [c.strip().strip('"').upper() for c in line.rstrip("\r\n").split(",")]


def verify_compressed(paths: dict[str, Path], progress: bool = True) -> None:
    """Decompress every ``.gz`` file of ``paths`` end to end (its CRC checked), so that a truncated or
    corrupt download stops before the long read, naming the file. Plain CSV files are read as they are."""
    from tqdm.auto import tqdm

    for path in paths.values():
        if not path.name.endswith(".gz"):
            continue
        try:
            with open(path, "rb") as raw, tqdm.wrapattr(raw, "read", total=path.stat().st_size,
                                                        desc=f"check {path.name}", disable=not progress,
                                                        mininterval=2.0) as fh, gzip.open(fh) as unzipped:
                while unzipped.read(1 << 24):
                    pass
        except (OSError, EOFError, zlib.error) as err:
            raise MimicInputError(f"MIMIC-III file {path} is corrupt or truncated ({type(err).__name__}: {err}); "
                                  "download it again") from None


def check_folder(folder: Path, tables: dict[str, tuple[str, ...]] | None = None) -> dict[str, Path]:
    """Find every table of ``tables`` (default :data:`USED`) and check its header has the columns.

    Returns table -> path; raises :class:`MimicInputError` naming the folder, file or column.
    """
    if not folder.is_dir():
        raise MimicInputError(f"MIMIC-III folder not found: {folder} (set mimic.source in params.yaml)")
    paths = {}
    for table, columns in (tables or USED).items():
        path = table_path(folder, table)
        header = read_header(path)
        missing = [c for c in columns if c not in header]
        if missing:
            raise MimicInputError(f"MIMIC-III file {path} lacks column {missing[0]} (header: {', '.join(header)})")
        paths[table] = path
    return paths
