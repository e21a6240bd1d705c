"""The cohort: ICU stays that pass the criteria of ``mimic.cohort``, with a count after each."""

from __future__ import annotations

import numpy as np
import pandas as pd

from icil.config import MimicCohortConfig

SECONDS_PER_YEAR = 365.2425 * 24 * 3600


def age_years(dob: pd.Series, intime: pd.Series, cap: float) -> np.ndarray:
    """Age at INTIME in years; MIMIC-III's shifted ages of patients over 89 (about 300) become ``cap``."""
    years = (intime.to_numpy() - dob.to_numpy()) / np.timedelta64(1, "s") / SECONDS_PER_YEAR
    return np.where(years > 89.0 + 100.0, cap, np.minimum(years, cap))


def build_cohort(patients: pd.DataFrame, admissions: pd.DataFrame, icustays: pd.DataFrame,
                 cfg: MimicCohortConfig) -> tuple[pd.DataFrame, list[tuple[str, int]]]:
    """The stays of the cohort and the count after each criterion.

    Returns (stays: SUBJECT_ID, HADM_ID, ICUSTAY_ID, DBSOURCE, FIRST_CAREUNIT, INTIME, OUTTIME, AGE,
    LOS_HOURS sorted by ICUSTAY_ID; counts: [(criterion, stays left)]).
    """
    stays = icustays.merge(admissions[["HADM_ID", "ADMITTIME"]], on="HADM_ID", how="left")
    stays = stays.merge(patients[["SUBJECT_ID", "DOB"]], on="SUBJECT_ID", how="left")
    counts = [("ICU stays in ICUSTAYS", len(stays))]

    def keep(mask: np.ndarray | pd.Series, name: str) -> None:
        nonlocal stays
        stays = stays[np.asarray(mask, bool)]
        counts.append((name, len(stays)))

    if cfg.first_admission_only:  # hospstay_seq = 1, ranked over every admission of the subject
        first = admissions.groupby("SUBJECT_ID").ADMITTIME.min()
        keep(stays.ADMITTIME.to_numpy() == stays.SUBJECT_ID.map(first).to_numpy(),
             "first hospital admission of the subject")
    if cfg.first_icu_stay_only:  # icustay_seq = 1, ranked over every ICU stay of the admission
        first = icustays.groupby("HADM_ID").INTIME.min()
        keep(stays.INTIME.to_numpy() == stays.HADM_ID.map(first).to_numpy(), "first ICU stay of the admission")
    keep(stays.OUTTIME.notna() & stays.INTIME.notna() & stays.DOB.notna(), "INTIME, OUTTIME and DOB present")
    stays = stays.assign(AGE=age_years(stays.DOB, stays.INTIME, cfg.age_cap))
    keep(stays.AGE >= cfg.min_age, f"age >= {cfg.min_age:g} years")
    if cfg.exclude_units:
        keep(~stays.FIRST_CAREUNIT.isin(cfg.exclude_units), f"first care unit not in {', '.join(cfg.exclude_units)}")
    stays = stays.assign(LOS_HOURS=(stays.OUTTIME - stays.INTIME).dt.total_seconds() / 3600.0)
    keep(stays.LOS_HOURS >= cfg.min_icu_hours, f"ICU stay >= {cfg.min_icu_hours:g} h")
    if cfg.max_icu_hours > 0:
        keep(stays.LOS_HOURS <= cfg.max_icu_hours, f"ICU stay <= {cfg.max_icu_hours:g} h")
    columns = ["SUBJECT_ID", "HADM_ID", "ICUSTAY_ID", "DBSOURCE", "FIRST_CAREUNIT", "INTIME", "OUTTIME", "AGE",
               "LOS_HOURS"]
    return stays[columns].sort_values("ICUSTAY_ID").reset_index(drop=True), counts


def trajectory_hours(stays: pd.DataFrame, hours: int) -> np.ndarray:
    """int64 [n_stays]: complete hours of each stay within the first ``hours`` (1 ... hours)."""
    return np.clip(np.floor(stays.LOS_HOURS.to_numpy()), 1, hours).astype(np.int64)
